"""Benchmarks of the hot paths (``swarmd bench ranging``, ``swarmd bench sim``).

The ranging benchmark records what one node hears in a fully connected swarm
(every node hears every other, no loss) and replays it into a fresh node,
timing only the work the node would do on hardware:

* RX path: decode one frame + the state machine + draining the events;
* TX path: build the next message + encode it.

Each figure is the median over ``repeat`` rounds of the mean per operation.

The simulator benchmark runs whole simulations (:func:`run_sim_bench`): static,
fully connected swarms of N nodes running SRv2 over the default medium, and
reports simulated seconds per wall second and the wall time per reception.
Results and the machine they were measured on are in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import gc
import math
import random
import statistics
import time
from dataclasses import dataclass
from typing import TextIO

import numpy as np
import numpy.typing as npt

from swarmd.estimation.ekf import EkfConfig, RelativeEKF, wrap_angle
from swarmd.estimation.events import RelativeInputs
from swarmd.mac import wire
from swarmd.mac.dstwr import TS_MASK, metres_to_ticks, seconds_to_ticks
from swarmd.mac.message import BodyUnit, RangingMessage, SenderState, Stamp
from swarmd.mac.ranging import RangingConfig, SwarmRanging
from swarmd.sim.engine import Simulation
from swarmd.sim.scenario import RangingSection, Scenario, parse_scenario


@dataclass(frozen=True, slots=True)
class _Rx:
    frame: bytes
    rx_ts: int
    now: float


@dataclass(frozen=True, slots=True)
class _Tx:
    now: float
    tx_ts: int


def record_inputs(
    neighbours: int, rounds: int, config: RangingConfig, seed: int = 1
) -> list[_Rx | _Tx]:
    """What node 1 hears and does in ``rounds`` rounds of a fully connected swarm."""
    rng = random.Random(seed)
    n = neighbours + 1
    nodes = [SwarmRanging(a, config) for a in range(1, n + 1)]
    offsets = [rng.randrange(1 << 40) for _ in range(n)]
    tof = round(metres_to_ticks(3.0))
    inputs: list[_Rx | _Tx] = []
    slot = 0.06 / n  # 60 ms period shared evenly
    t = 0.0
    for _ in range(rounds):
        for i, node in enumerate(nodes):
            t += slot
            true_ticks = round(seconds_to_ticks(t))
            msg = node.build_message(t)
            frame = wire.encode(msg)
            tx_ts = (true_ticks + offsets[i]) & TS_MASK
            node.tx_done(msg.seq, tx_ts, t)
            if i == 0:
                inputs.append(_Tx(t, tx_ts))
            decoded = wire.decode(frame)
            for j, other in enumerate(nodes):
                if j != i:
                    rx_ts = (true_ticks + tof + offsets[j]) & TS_MASK
                    other.receive(decoded, rx_ts, t)
                    other.events()
                    if j == 0:
                        inputs.append(_Rx(frame, rx_ts, t))
    return inputs


def time_inputs(inputs: list[_Rx | _Tx], config: RangingConfig) -> tuple[float, float, int]:
    """Mean seconds per received frame and per built message, and the distances computed."""
    node = SwarmRanging(1, config)
    decode, encode = wire.decode, wire.encode
    clock = time.perf_counter
    rx_time = tx_time = 0.0
    rx_count = tx_count = distances = 0
    for item in inputs:
        if isinstance(item, _Rx):
            start = clock()
            node.receive(decode(item.frame), item.rx_ts, item.now)
            events = node.events()
            rx_time += clock() - start
            rx_count += 1
            distances += len(events)
        else:
            start = clock()
            msg = node.build_message(item.now)
            encode(msg)
            tx_time += clock() - start
            node.tx_done(msg.seq, item.tx_ts, item.now)
            tx_count += 1
    return rx_time / rx_count, tx_time / tx_count, distances


def run_bench(target: str, *, neighbours: int, repeat: int, out: TextIO) -> int:
    """``swarmd bench ranging``: print the medians in microseconds."""
    assert target == "ranging"
    config = RangingConfig()
    inputs = record_inputs(neighbours, rounds=60, config=config)
    rx_samples, tx_samples = [], []
    gc.collect()
    gc.disable()
    try:
        distances = 0
        for _ in range(repeat):
            rx, tx, distances = time_inputs(inputs, config)
            rx_samples.append(rx)
            tx_samples.append(tx)
    finally:
        gc.enable()
    frames = sum(isinstance(i, _Rx) for i in inputs)
    out.write(
        f"ranging bench: srv2, k={config.carried_stamps}, {neighbours} neighbours, "
        f"{frames} frames and {len(inputs) - frames} messages per round, {repeat} rounds\n"
        f"  RX path (decode + state machine + events): "
        f"median {statistics.median(rx_samples) * 1e6:.2f} us per frame "
        f"({distances} distances per round)\n"
        f"  TX path (build message + encode):           "
        f"median {statistics.median(tx_samples) * 1e6:.2f} us per message\n"
    )
    return 0


# --- the simulator --------------------------------------------------------------------------

#: Swarm sizes of ``swarmd bench sim`` and the simulated time of each run (the issue's figures).
SIM_BENCH_NODES = (10, 25, 50, 100)
SIM_BENCH_DURATION_S = 200.0
#: Real-time factors asked for (simulated s per wall s), by swarm size.
SIM_BENCH_TARGETS = {25: 20.0, 100: 2.0}
#: The ranging core's default neighbour-table limit (RangingConfig.max_neighbors).
_DEFAULT_MAX_NEIGHBORS = RangingSection().max_neighbors


def sim_bench_scenario(nodes: int, duration_s: float, seed: int = 1) -> Scenario:
    """The benchmark swarm: static, fully connected, SRv2, periods U[40, 80] ms, default medium.

    Every node must keep a table for every other one, so ``max_neighbors`` is raised
    to ``nodes - 1`` where the default (32) is too small; otherwise, beyond 33 nodes,
    messages from new neighbours would be dropped as "table-full" and the core would
    do less work than a real swarm of that size. ``max_units`` keeps its default (24)
    so that frames stay DW3000-sized: each message reports 24 of the neighbours.
    """
    return parse_scenario(
        {
            "name": f"bench-sim-{nodes}",
            "nodes": nodes,
            "duration_s": duration_s,
            "seed": seed,
            "ranging": {
                "protocol": "srv2",
                "max_neighbors": max(_DEFAULT_MAX_NEIGHBORS, nodes - 1),
            },
            "schedule": {"model": "uniform", "min_ms": 40.0, "max_ms": 80.0},
            "mobility": {"model": "static-random", "box_m": [4.0, 4.0, 0.5]},
        },
        "bench",
    )


@dataclass(frozen=True, slots=True)
class SimBenchRow:
    """One simulation of the benchmark and what it cost."""

    nodes: int
    sim_s: float
    wall_s: float
    #: Fates the medium decided: one per frame and node in range (N - 1 per frame here).
    receptions: int
    #: Receptions handed to the ranging cores (the rest were lost on air or in the RX queue).
    processed: int
    max_neighbors: int
    #: Messages the cores dropped because their neighbour tables were full.
    table_full: int

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_s / self.wall_s

    @property
    def us_per_reception(self) -> float:
        """Wall time per reception, µs (NaN for a run too short to send a frame)."""
        return self.wall_s / self.receptions * 1e6 if self.receptions else math.nan


def time_sim(nodes: int, duration_s: float, seed: int = 1) -> SimBenchRow:
    """Run one benchmark simulation; the wall time covers ``Simulation.run`` only (no setup)."""
    scenario = sim_bench_scenario(nodes, duration_s, seed)
    sim = Simulation(scenario)
    gc.collect()
    start = time.perf_counter()
    result = sim.run()
    wall = time.perf_counter() - start
    totals = result["totals"]
    table_full = sum(n.core.counters.dropped.get("table-full", 0) for n in sim.nodes.values())
    return SimBenchRow(
        nodes=nodes,
        sim_s=sim.duration,
        wall_s=wall,
        receptions=totals["frames_sent_to_peers"],
        processed=totals["frames_received"],
        max_neighbors=sim.config.max_neighbors,
        table_full=table_full,
    )


def run_sim_bench(*, nodes: list[int], duration_s: float, out: TextIO) -> int:
    """``swarmd bench sim``: one simulation per swarm size, one table row as each finishes.

    Raises ValueError for a size outside 2..254 or a duration that is not positive.
    """
    bad = [n for n in nodes if not 2 <= n <= 254]
    if not nodes or bad:
        raise ValueError(f"swarm sizes must be 2..254, got {nodes!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be > 0 s, got {duration_s!r}")
    # The protocol settings shared by every size (only max_neighbors depends on N).
    config = sim_bench_scenario(nodes[0], duration_s).ranging.to_config()
    out.write(
        f"sim bench: srv2 k={config.carried_stamps}, max_units {config.max_units}, static "
        f"fully connected swarm in a 4 x 4 x 0.5 m box, periods U[40, 80] ms (mean 60 ms), "
        f"default medium, seed 1, {duration_s:g} simulated s per size\n"
        f"  receptions: one per frame and node in range (what the medium decides); "
        f"processed: handed to a ranging core\n"
        f"{'N':>5} {'sim s':>7} {'wall s':>8} {'sim s/wall s':>13} {'receptions/sim s':>17} "
        f"{'processed/sim s':>16} {'us/reception':>13}\n"
    )
    out.flush()
    rows: list[SimBenchRow] = []
    for n in nodes:
        row = time_sim(n, duration_s)
        rows.append(row)
        out.write(
            f"{row.nodes:>5} {row.sim_s:>7g} {row.wall_s:>8.2f} {row.speed:>13.2f} "
            f"{row.receptions / row.sim_s:>17,.0f} {row.processed / row.sim_s:>16,.0f} "
            f"{row.us_per_reception:>13.2f}\n"
        )
        out.flush()
    for row in rows:
        if row.max_neighbors > _DEFAULT_MAX_NEIGHBORS:
            out.write(
                f"  N={row.nodes}: max_neighbors raised from {_DEFAULT_MAX_NEIGHBORS} to "
                f"{row.max_neighbors} so every node keeps a table per neighbour"
                f" (max_units stays {config.max_units})\n"
            )
        if row.table_full:
            out.write(f"  N={row.nodes}: {row.table_full} messages dropped as table-full\n")
        target = SIM_BENCH_TARGETS.get(row.nodes)
        if target is not None:
            verdict = "met" if row.speed >= target else "NOT met"
            out.write(
                f"  N={row.nodes}: {row.speed:.2f}x real time, target >= {target:g}x: {verdict}\n"
            )
    return 0


# --- frame authentication ---------------------------------------------------------------------


def run_auth_bench(*, repeat: int, out: TextIO) -> int:
    """``swarmd bench auth``: seal and verify a typical SRv2 frame (medians in microseconds)."""
    from swarmd.mac.auth import Key, Keyring, Verifier, seal

    keys = Keyring([Key(1, bytes(32))], "bench")
    units = tuple(BodyUnit(a, 1000 + a, 5000 * a) for a in range(1, 13))
    n = 5000

    def frame(seq: int) -> bytes:
        stamps = tuple(Stamp(1000 * j, seq - j) for j in range(1, 6))
        return wire.encode(RangingMessage(5, seq, stamps, units, SenderState(0.1, 0.2, 0.3, 1.0)))

    plain = [frame(1000 + i) for i in range(n)]
    seal_s, open_s = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        sealed = [seal(f, keys, 0.0) for f in plain]
        t1 = time.perf_counter()
        verifier = Verifier(keys)
        for f in sealed:
            verifier.open(f, 0.0)
        t2 = time.perf_counter()
        seal_s.append((t1 - t0) / n)
        open_s.append((t2 - t1) / n)
    out.write(
        f"auth bench: {len(plain[0])}-byte frames (k=5, 12 units, state), +{wire.AUTH_BLOCK_SIZE} "
        f"bytes sealed, {repeat} rounds of {n}\n"
        f"  seal:   median {statistics.median(seal_s) * 1e6:.2f} us per frame\n"
        f"  verify: median {statistics.median(open_s) * 1e6:.2f} us per frame "
        f"(MIC + replay window + strip)\n"
    )
    return 0


# --- the relative EKF -------------------------------------------------------------------------


def _rot(a: float) -> npt.NDArray[np.float64]:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _rot_integral(w: float, dt: float) -> npt.NDArray[np.float64]:
    """integral_0^dt R(w s) ds."""
    if w == 0.0:
        return dt * np.eye(2)
    return np.array([[math.sin(w * dt), math.cos(w * dt) - 1.0],
                     [1.0 - math.cos(w * dt), math.sin(w * dt)]]) / w  # fmt: skip


class NumpyRelativeEKF:
    """Seed 001 Eq. (2)-(6) in textbook matrix form on numpy arrays (no gating).

    The same filter as :class:`~swarmd.estimation.ekf.RelativeEKF` (same
    discretisation, same Joseph update), written the obvious way: what the
    benchmark compares the plain-float filter with, and the tests' reference.
    """

    def __init__(
        self, config: EkfConfig, now: float, x: float = 0.0, y: float = 0.0, yaw: float = 0.0
    ) -> None:
        self.config = config
        self.t = now
        self.state: npt.NDArray[np.float64] = np.array([x, y, yaw], dtype=float)
        self.P: npt.NDArray[np.float64] = np.diag(np.array(config.p0, dtype=float))
        qv2, qr2 = config.q_velocity**2, config.q_yaw_rate**2
        self.Q = np.diag([qv2, qv2, qr2, qv2, qv2, qr2])
        self.R = config.r_distance**2

    def predict(self, u: RelativeInputs, now: float) -> None:
        remaining = now - self.t
        self.t = max(self.t, now)
        while remaining > 0.0:
            dt = min(remaining, self.config.max_step_s)
            remaining -= dt
            x, y, yaw = self.state
            vix, viy, ri, vjx, vjy, rj = u
            c, s = math.cos(yaw), math.sin(yaw)
            # The exact solution with u held: p' = R(-ri dt) (p + R(yaw) M(rj) vj - M(ri) vi),
            # M(w) = integral_0^dt R(w s) ds, by the closed form of the integral.
            back = _rot(-ri * dt)
            w = _rot(yaw) @ _rot_integral(rj, dt) @ np.array([vjx, vjy])
            p = back @ (np.array([x, y]) + w - _rot_integral(ri, dt) @ np.array([vix, viy]))
            a = np.eye(3)
            a[:2, :2] = back
            a[:2, 2] = back @ np.array([-w[1], w[0]])  # d/dyaw of R(yaw) is R(yaw + pi/2)
            b = dt * np.array([[-1.0, 0.0, y, c, -s, 0.0],
                               [0.0, -1.0, -x, s, c, 0.0],
                               [0.0, 0.0, -1.0, 0.0, 0.0, 1.0]])  # fmt: skip
            self.state = np.array([p[0], p[1], wrap_angle(yaw + (rj - ri) * dt)])
            # B Q B^T is per step dt^2; scaled to the noise per unit time of RelativeEKF.
            self.P = a @ self.P @ a.T + (self.config.q_step_s / dt) * (b @ self.Q @ b.T)

    def update(self, distance_m: float, own_height_m: float, peer_height_m: float) -> None:
        x, y, _ = self.state
        z = math.sqrt(x * x + y * y + (peer_height_m - own_height_m) ** 2)
        h = np.array([[x / z, y / z, 0.0]])
        spread = float((h @ self.P @ h.T)[0, 0]) + self.R
        k = (self.P @ h.T) / spread
        self.state = self.state + k[:, 0] * (distance_m - z)
        self.state[2] = wrap_angle(float(self.state[2]))
        g = np.eye(3) - k @ h
        self.P = g @ self.P @ g.T + self.R * (k @ k.T)


def ekf_bench_inputs(steps: int, seed: int = 1) -> list[tuple[RelativeInputs, float, float]]:
    """``(inputs, now, distance)`` of two drones meandering 2-3 m apart, one per 60 ms message."""
    rng = random.Random(seed)
    out = []
    for k in range(1, steps + 1):
        u = RelativeInputs(rng.uniform(-1, 1), rng.uniform(-1, 1), rng.gauss(0, 0.01),
                           rng.uniform(-1, 1), rng.uniform(-1, 1), rng.gauss(0, 0.01))  # fmt: skip
        out.append((u, 0.06 * k, rng.uniform(2.0, 3.0)))
    return out


#: The issue's target for one predict + update in CPython, s.
EKF_BENCH_TARGET_S = 20e-6


def run_ekf_bench(*, repeat: int, out: TextIO) -> int:
    """``swarmd bench ekf``: one predict + update, plain floats vs numpy (medians in µs)."""
    from swarmd.estimation.localizer import RelativeLocalizer
    from swarmd.mac.message import RangingMessage as Msg

    steps = 2000
    inputs = ekf_bench_inputs(steps)
    config = EkfConfig(gate_sigma=None)  # every update does the full work
    clock = time.perf_counter

    def plain() -> tuple[float, float, float]:
        ekf = RelativeEKF(2, 0.0, config, x=2.0, y=1.0)
        t_pred = t_upd = 0.0
        for u, now, d in inputs:
            t0 = clock()
            ekf.predict(u, now)
            t1 = clock()
            ekf.update(d, 1.0, 1.1, now)
            t2 = clock()
            t_pred += t1 - t0
            t_upd += t2 - t1
        return (t_pred + t_upd) / steps, t_pred / steps, t_upd / steps

    def numpy_form() -> float:
        ekf = NumpyRelativeEKF(config, 0.0, x=2.0, y=1.0)
        t0 = clock()
        for u, now, d in inputs:
            ekf.predict(u, now)
            ekf.update(d, 1.0, 1.1)
        return (clock() - t0) / steps

    def localizer() -> float:
        loc = RelativeLocalizer()
        own = SenderState(0.1, 0.0, 0.0, 1.0)
        loc.odometry(own, 0.0)
        loc.receive(Msg(2, 1, state=SenderState(0.2, 0.1, 0.0, 1.1)), 0.0)
        t0 = clock()
        for _, now, d in inputs:
            loc.distance(2, d, now)
        return (clock() - t0) / steps

    both, pred, upd, nump, loc = [], [], [], [], []
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeat):
            a, b, c = plain()
            both.append(a)
            pred.append(b)
            upd.append(c)
            nump.append(numpy_form())
            loc.append(localizer())
    finally:
        gc.enable()
    med = statistics.median
    verdict = "met" if med(both) <= EKF_BENCH_TARGET_S else "NOT met"
    out.write(
        f"ekf bench: {steps} predict + update pairs (one per 60 ms message), {repeat} rounds\n"
        f"  predict + update, plain floats: median {med(both) * 1e6:.2f} us "
        f"(predict {med(pred) * 1e6:.2f}, update {med(upd) * 1e6:.2f})\n"
        f"  predict + update, numpy 3x3:    median {med(nump) * 1e6:.2f} us\n"
        f"  RelativeLocalizer.distance:     median {med(loc) * 1e6:.2f} us "
        f"(predict + update + event)\n"
        f"  target <= {EKF_BENCH_TARGET_S * 1e6:g} us per predict + update: {verdict}\n"
    )
    return 0


# --- the TDMA scheduler ---------------------------------------------------------------------

#: ``swarmd bench tdma``: the 1000-node case of seed 003 Table III, and its wall-time bar.
TDMA_BENCH_NODES = 1000
TDMA_BENCH_FRAMES = 50
TDMA_BENCH_TARGET_S = 60.0


def run_tdma_bench(*, nodes: int, frames: int, out: TextIO) -> int:
    """``swarmd bench tdma``: one scheduling run of ``nodes`` nodes in the 50 m arena.

    Reports the wall time of the whole run (slot simulator and cores), then the
    cores' share: per frame and node (frame start + planning), per reception and
    per built block. Raises ValueError for fewer than 2 nodes or frames.
    """
    from swarmd.mac.tdma import TdmaConfig
    from swarmd.sim.tdma_check import check_schedule
    from swarmd.sim.tdma_experiments import RANGE_M, SLOT_S, scale_positions
    from swarmd.sim.tdma_slots import SlotSimulation, settled_frame

    if nodes < 2 or frames < 2:
        raise ValueError(f"need at least 2 nodes and 2 frames, got {nodes} and {frames}")
    positions = scale_positions(nodes, seed=1)
    config = TdmaConfig(n_slots=nodes, slot_s=SLOT_S)
    out.write(
        f"tdma bench: {nodes} nodes uniformly random in 50 m x 50 m, {RANGE_M:g} m range, "
        f"{SLOT_S * 1e3:g} ms slots, {frames} frames (+1 listening), seed 1\n"
    )
    out.flush()
    gc.collect()
    start = time.perf_counter()
    sim = SlotSimulation(config, positions, RANGE_M, seed=1, time_cores=True)
    run = sim.run(frames)
    wall = time.perf_counter() - start
    report = check_schedule(run.positions, RANGE_M, run.schedule(), n_slots=nodes)
    counters = sim.counters
    node_frames = sum(len(snap.send) for snap in run.frames)
    core = sim.core_time
    settled = settled_frame(run.frames)
    verdict = ""
    if (nodes, frames) == (TDMA_BENCH_NODES, TDMA_BENCH_FRAMES):
        met = "met" if wall <= TDMA_BENCH_TARGET_S else "NOT met"
        verdict = f" (target <= {TDMA_BENCH_TARGET_S:g} s: {met})"
    out.write(
        f"  wall time: {wall:.1f} s for the run{verdict}\n"
        f"  schedule: settled at frame {settled}, {len(report.conflicts)} conflicts, "
        f"{report.mean_send_slots:.2f} send slots per node, "
        f"{report.mean_neighbors:.2f} neighbours per node\n"
        f"  transmissions {counters['tx']:,} (informative {counters['tx_informative']:,}), "
        f"receptions delivered {counters['delivered']:,}\n"
        f"  cores: {core['frame'] / node_frames * 1e6:.1f} us per frame and node "
        f"(frame start: sync, expiry, Eq. (1), Algorithm 1, fairness; planning), "
        f"{core['receive'] / max(counters['delivered'], 1) * 1e6:.2f} us per reception, "
        f"{core['block'] / max(counters['tx_informative'], 1) * 1e6:.1f} us per block built\n"
        f"  cores in all: {sum(core.values()):.1f} s of the {wall:.1f} s\n"
    )
    return 0
