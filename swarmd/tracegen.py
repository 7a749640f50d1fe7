"""Small synthetic delivery-trace generator: static nodes, jittered periodic TX, random loss.

It exists so that ``swarmd demo`` and property tests of the ranging cores have
traces with known ground truth (positions, clocks, distances) without the full
simulator. There is deliberately no collision or MAC model here; loss is i.i.d.
per (transmission, receiver), optionally capped in run length so that tests can
rely on a ranging exchange completing eventually.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from random import Random

from swarmd.mac.dstwr import SPEED_OF_LIGHT, TICK_S
from swarmd.mac.message import MAX_ADDRESS
from swarmd.sim.clock import NodeClock
from swarmd.trace import TraceRecord

__all__ = [
    "GeneratedTrace",
    "Position",
    "TraceGenConfig",
    "generate",
    "generate_detailed",
    "true_tof_ticks",
]

Position = tuple[float, float, float]

#: Candidate positions drawn before giving up on a box too small for the constraints.
_PLACEMENT_DRAWS = 50_000
#: Consecutive rejections after which a placement is abandoned and restarted.
_RESTART_AFTER = 500


def true_tof_ticks(d_m: float) -> float:
    """Time of flight over ``d_m`` metres in (fractional) DW3000 ticks."""
    return d_m / SPEED_OF_LIGHT / TICK_S


@dataclass(frozen=True)
class TraceGenConfig:
    """Parameters of :func:`generate`. Nodes get addresses 1..nodes."""

    nodes: int = 4
    #: Explicit node positions in m (one per node); None draws them at random in ``box_m``.
    positions: tuple[Position, ...] | None = None
    #: Size of the box (x, y, z extent in m) random positions are drawn in, from the origin.
    box_m: Position = (8.0, 8.0, 0.0)
    #: Random positions keep every pair at least this far apart ...
    min_separation_m: float = 0.5
    #: ... and closer than this (the ranging code rejects > 10 m).
    max_distance_m: float = 10.0
    #: Transmissions happen in [0, duration_s).
    duration_s: float = 10.0
    #: Each TX interval is drawn uniformly from [period_min_s, period_max_s].
    period_min_s: float = 0.04
    period_max_s: float = 0.08
    #: Each node's drift is uniform in ±max_drift_ppm (0 gives ideal-rate clocks).
    max_drift_ppm: float = 10.0
    #: Probability that one receiver misses one frame, independently.
    loss_prob: float = 0.1
    #: If set, a receiver never misses more than this many consecutive frames of one sender.
    max_consecutive_losses: int | None = None
    #: Gaussian std (m) of the error added to the distance for each RX timestamp.
    tof_noise_m: float = 0.0
    #: Constant distance bias (m) added to every RX timestamp, e.g. an antenna delay error.
    range_bias_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.nodes <= MAX_ADDRESS:
            raise ValueError(f"nodes must be 1..{MAX_ADDRESS}, got {self.nodes}")
        if self.positions is not None and len(self.positions) != self.nodes:
            raise ValueError(f"{len(self.positions)} positions given for {self.nodes} nodes")
        if not 0.0 < self.period_min_s <= self.period_max_s:
            raise ValueError("need 0 < period_min_s <= period_max_s")
        if not self.duration_s >= 0.0:
            raise ValueError("duration_s must be >= 0")
        if not 0.0 <= self.loss_prob <= 1.0:
            raise ValueError("loss_prob must be in [0, 1]")
        if self.max_consecutive_losses is not None and self.max_consecutive_losses < 0:
            raise ValueError("max_consecutive_losses must be >= 0")
        if not (self.tof_noise_m >= 0.0 and self.max_drift_ppm >= 0.0):
            raise ValueError("tof_noise_m and max_drift_ppm must be >= 0")
        if not 0.0 <= self.min_separation_m < self.max_distance_m:
            raise ValueError("need 0 <= min_separation_m < max_distance_m")


@dataclass(frozen=True)
class GeneratedTrace:
    """A generated trace together with the ground truth it was generated from."""

    records: list[TraceRecord]
    #: Address -> position, m.
    positions: dict[int, Position]
    #: Address -> clock.
    clocks: dict[int, NodeClock]


def _place(cfg: TraceGenConfig, rng: Random) -> list[Position]:
    """Random positions meeting the separation constraints (sequential rejection sampling).

    After too many rejections in a row the placement restarts from scratch; a total
    draw budget turns an infeasible box into a ValueError instead of a hang.
    """
    bx, by, bz = cfg.box_m
    placed: list[Position] = []
    rejected = 0
    for _ in range(_PLACEMENT_DRAWS):
        p = (rng.uniform(0.0, bx), rng.uniform(0.0, by), rng.uniform(0.0, bz))
        if all(cfg.min_separation_m <= math.dist(p, q) < cfg.max_distance_m for q in placed):
            placed.append(p)
            rejected = 0
            if len(placed) == cfg.nodes:
                return placed
        else:
            rejected += 1
            if rejected >= _RESTART_AFTER:
                placed, rejected = [], 0
    raise ValueError(f"cannot place {cfg.nodes} nodes in box {cfg.box_m} with these constraints")


def _schedule(cfg: TraceGenConfig, rng: Random) -> list[float]:
    """One node's TX times: random first phase, then intervals U[period_min, period_max]."""
    times: list[float] = []
    t = rng.uniform(0.0, rng.uniform(cfg.period_min_s, cfg.period_max_s))
    while t < cfg.duration_s:
        times.append(t)
        nxt = t + rng.uniform(cfg.period_min_s, cfg.period_max_s)
        while nxt - t < cfg.period_min_s:  # float rounding must not break the minimum gap
            nxt = math.nextafter(nxt, math.inf)
        t = nxt
    return times


def generate_detailed(cfg: TraceGenConfig) -> GeneratedTrace:
    """Generate a trace and return it with the positions and clocks used.

    Deterministic for a given config: all randomness comes from ``Random(cfg.seed)``,
    drawn in a fixed order (positions, clocks, schedules, then per-delivery draws in
    trace order and receiver-address order).
    """
    rng = Random(cfg.seed)
    addrs = list(range(1, cfg.nodes + 1))
    pos_list = list(cfg.positions) if cfg.positions is not None else _place(cfg, rng)
    positions = dict(zip(addrs, pos_list, strict=True))
    clocks = {a: NodeClock.random(rng, cfg.max_drift_ppm) for a in addrs}
    events = sorted((t, a) for a in addrs for t in _schedule(cfg, rng))

    dist = {(a, b): math.dist(positions[a], positions[b]) for a in addrs for b in addrs if a != b}
    losses_in_a_row = dict.fromkeys(dist, 0)
    cap = cfg.max_consecutive_losses
    next_seq = dict.fromkeys(addrs, 1)
    records: list[TraceRecord] = []
    for t, src in events:
        rx: dict[int, int] = {}
        truth: dict[int, float] = {}
        for dst in addrs:
            if dst == src:
                continue
            d = dist[(src, dst)]
            truth[dst] = d
            lost = rng.random() < cfg.loss_prob
            if lost and cap is not None and losses_in_a_row[(src, dst)] >= cap:
                lost = False  # forced delivery keeps the loss run within the cap
            if lost:
                losses_in_a_row[(src, dst)] += 1
                continue
            losses_in_a_row[(src, dst)] = 0
            noise = rng.gauss(0.0, cfg.tof_noise_m) if cfg.tof_noise_m > 0.0 else 0.0
            flight = (d + cfg.range_bias_m + noise) / SPEED_OF_LIGHT
            rx[dst] = clocks[dst].ticks_at(t + flight)
        records.append(
            TraceRecord(
                t=t,
                src=src,
                seq=next_seq[src],
                tx_ts=clocks[src].ticks_at(t),
                rx=rx,
                truth=truth,
            )
        )
        next_seq[src] += 1
    return GeneratedTrace(records=records, positions=positions, clocks=clocks)


def generate(cfg: TraceGenConfig) -> list[TraceRecord]:
    """Generate a synthetic delivery trace, sorted by true TX time."""
    return generate_detailed(cfg).records
