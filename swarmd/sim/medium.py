"""The UWB radio medium: airtime, range, collisions, loss, ranging noise, RX processing queue.

Theory of operation
-------------------
One implementation serves both the discrete-event simulator and, later, the
daemon's real-time virtual radio medium, so this module is sans-I/O: no
asyncio, no wall clock. Every time is an argument (seconds on one common time
axis) and every random draw comes from the ``random.Random`` handed to
:class:`Medium`, so a seed replays a run exactly.

The medium is driven by two calls per frame:

* :meth:`Medium.begin` when the frame goes on air: the airtime comes from
  :class:`PhyConfig`, and the nodes within ``range_m`` of the sender (with
  their true distances) are fixed from the positions passed in (or, for a
  medium built with ``static_positions``, computed once per sender and reused).
* :meth:`Medium.complete` at (or after) the frame's end: for every node in
  range except the sender, in ascending address order, the frame is received
  or lost for exactly one reason, checked in this order: ``"half-duplex"``
  (the receiver was transmitting, or its TX->RX turnaround was not over),
  ``"collision"`` (another frame audible at that receiver overlapped in time
  and capture did not save this one), ``"per"`` (distance-dependent packet
  error), ``"random-loss"`` (flat extra loss). Received frames get an apparent
  distance from :class:`RangingErrorConfig`, which the simulator turns into an
  RX timestamp.

Contract: ``begin`` calls come in nondecreasing ``start`` order, and a frame is
completed only once every frame starting before its end has been begun (true
in a discrete-event loop that begins frames at their start and completes them
at their end). Under that contract transmissions that ended more than
``turnaround_s`` before the earliest start still uncompleted can never matter
again and are forgotten, so memory stays bounded in long runs. Propagation
delay (~3.3 ns/m, < 0.1 us within range) is ignored for the overlap test.

:class:`ReceiveQueue` models the firmware side of reception, which the radio
does not see: the ISR-to-task queue and the ranging task's service time.
See ``docs/medium.md`` for every formula and the source of every default.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import pairwise
from random import Random
from types import MappingProxyType
from typing import Final, Literal, NamedTuple

__all__ = [
    "CHIP_RATE_HZ",
    "LOSS_REASONS",
    "PHR_SYMBOLS",
    "ChannelConfig",
    "LossReason",
    "Medium",
    "PhyConfig",
    "Positions",
    "RangingErrorConfig",
    "ReceiveQueue",
    "Reception",
    "RxProcessingConfig",
    "Transmission",
]

# --------------------------------------------------------------------------- PHY

#: IEEE 802.15.4 HRP UWB chipping rate (499.2 MHz); every symbol is a whole number of chips.
CHIP_RATE_HZ: Final = 499.2e6
#: Chips per preamble (SHR) symbol by nominal PRF: length-31 code x 16 at 16 MHz,
#: length-127 code x 4 at 64 MHz (993.59 ns and 1017.63 ns).
_PREAMBLE_SYMBOL_CHIPS: Final[dict[int, int]] = {16: 31 * 16, 64: 127 * 4}
#: Chips per BPM-BPSK data symbol (one RS-coded bit) by nominal data rate:
#: 8205.13 ns, 1025.64 ns, 128.21 ns. The same at both PRFs.
_DATA_SYMBOL_CHIPS: Final[dict[float, int]] = {110e3: 4096, 850e3: 512, 6.81e6: 64}
#: PHR length in symbols: 19 PHR bits (13 + 6 SECDED), sent as 21 symbols per the
#: DW3000 data sheet (Fig. 12) and Decawave's reference code (21 x 1025.64 ns = 21.54 us).
PHR_SYMBOLS: Final = 21
#: Reed-Solomon RS(63,55) over 6-bit symbols: 48 parity bits per (started) 330 data bits.
_RS_BLOCK_BITS: Final = 330
_RS_PARITY_BITS: Final = 48
#: Preamble lengths the DW3000 can send.
_PREAMBLE_LENGTHS: Final = frozenset({32, 64, 72, 128, 256, 512, 1024, 1536, 2048, 4096})
_SFD_LENGTHS: Final = frozenset({8, 16, 64})
#: Largest PSDU: 127 octets in standard mode, 1023 in DW proprietary long-frame mode.
_MAX_PSDU_BYTES: Final = 1023


def _nominal_rate(rate_bps: float, what: str) -> float:
    """The standard rate within 1 % of ``rate_bps`` (so 6.8e6 means 6.81 Mb/s)."""
    for nominal in _DATA_SYMBOL_CHIPS:
        if abs(rate_bps - nominal) <= 0.01 * nominal:
            return nominal
    raise ValueError(f"{what} must be 110e3, 850e3 or 6.81e6 b/s, got {rate_bps!r}")


@dataclass(frozen=True, slots=True)
class PhyConfig:
    """DW3000 PHY settings that set a frame's airtime (STS off, standard PHR mode)."""

    #: Data rate in b/s: 6.81e6 (the standard's "6.8 Mb/s") or 850e3; 110e3 is DW1000-only.
    data_rate_bps: float = 6.81e6
    #: Nominal pulse repetition frequency in MHz (64 = mean 62.4 MHz, 16 = mean 15.6 MHz).
    prf_mhz: int = 64
    #: Preamble (SYNC) length in symbols; the papers use 128.
    preamble_symbols: int = 128
    #: SFD length in symbols: 8 at 6.8 Mb/s (IEEE or Decawave 8-symbol), 16, or 64 (110 kb/s).
    sfd_symbols: int = 8
    #: PHR rate in b/s. None = the standard: 850 kb/s for 850k and 6.8M data, 110 kb/s for 110k.
    #: Setting it to the data rate models the DW3000's "PHR at data rate" option.
    phr_rate_bps: float | None = None

    def __post_init__(self) -> None:
        rate = _nominal_rate(self.data_rate_bps, "data_rate_bps")
        if self.prf_mhz not in _PREAMBLE_SYMBOL_CHIPS:
            raise ValueError(f"prf_mhz must be 16 or 64, got {self.prf_mhz!r}")
        if self.preamble_symbols not in _PREAMBLE_LENGTHS:
            raise ValueError(
                f"preamble_symbols must be one of {sorted(_PREAMBLE_LENGTHS)}, "
                f"got {self.preamble_symbols!r}"
            )
        if self.sfd_symbols not in _SFD_LENGTHS:
            raise ValueError(f"sfd_symbols must be 8, 16 or 64, got {self.sfd_symbols!r}")
        if self.phr_rate_bps is not None:
            phr = _nominal_rate(self.phr_rate_bps, "phr_rate_bps")
            if phr not in (self._standard_phr_rate(rate), rate):
                raise ValueError(
                    f"phr_rate_bps must be the standard PHR rate or the data rate, got {phr!r}"
                )

    @staticmethod
    def _standard_phr_rate(data_rate: float) -> float:
        return 110e3 if data_rate == 110e3 else 850e3

    @property
    def effective_phr_rate_bps(self) -> float:
        """The PHR rate actually used (resolves the ``None`` default)."""
        rate = _nominal_rate(self.data_rate_bps, "data_rate_bps")
        if self.phr_rate_bps is None:
            return self._standard_phr_rate(rate)
        return _nominal_rate(self.phr_rate_bps, "phr_rate_bps")

    def airtime_chips(self, psdu_bytes: int) -> int:
        """Frame duration in chips (exact): SHR + PHR + RS-coded PSDU.

        ``psdu_bytes`` is the whole PSDU, MAC header and 2-byte FCS included.
        """
        if not 1 <= psdu_bytes <= _MAX_PSDU_BYTES:
            raise ValueError(f"psdu_bytes must be 1..{_MAX_PSDU_BYTES}, got {psdu_bytes!r}")
        shr = (self.preamble_symbols + self.sfd_symbols) * _PREAMBLE_SYMBOL_CHIPS[self.prf_mhz]
        phr = PHR_SYMBOLS * _DATA_SYMBOL_CHIPS[self.effective_phr_rate_bps]
        bits = 8 * psdu_bytes
        coded = bits + _RS_PARITY_BITS * -(-bits // _RS_BLOCK_BITS)
        data = coded * _DATA_SYMBOL_CHIPS[_nominal_rate(self.data_rate_bps, "data_rate_bps")]
        return shr + phr + data

    def airtime_s(self, psdu_bytes: int) -> float:
        """Frame duration in seconds, from the first preamble symbol to the last data symbol."""
        return self.airtime_chips(psdu_bytes) / CHIP_RATE_HZ

    def shr_s(self) -> float:
        """Preamble + SFD duration; the RMARKER (the timestamped instant) is at its end."""
        chips = (self.preamble_symbols + self.sfd_symbols) * _PREAMBLE_SYMBOL_CHIPS[self.prf_mhz]
        return chips / CHIP_RATE_HZ


# ----------------------------------------------------------------------- channel

#: Why a frame in range was not received.
LossReason = Literal["half-duplex", "collision", "per", "random-loss"]
LOSS_REASONS: Final[tuple[LossReason, ...]] = ("half-duplex", "collision", "per", "random-loss")

#: 16 "symbols" of 512 chips (1.0256 us each): the receiver start-up time Decawave's
#: reference ranging code allows after a TX before a response can be received.
_DEFAULT_TURNAROUND_S: Final = 16 * 512 / CHIP_RATE_HZ


@dataclass(frozen=True, slots=True)
class ChannelConfig:
    """Who hears whom, and what kills a frame besides the receiver itself."""

    #: Hard range: beyond it a frame is neither heard nor interferes.
    range_m: float = 30.0
    #: Packet error rate vs distance: "none" or "logistic" (see :meth:`per`).
    per_model: Literal["none", "logistic"] = "none"
    #: Distance at which the logistic PER is 50 %.
    per_d50_m: float = 25.0
    #: Logistic scale: PER goes from 27 % to 73 % over d50 -/+ width.
    per_width_m: float = 2.0
    #: Extra independent loss per frame and receiver (interference, firmware drops, ...).
    loss_prob: float = 0.0
    #: TX->RX dead time: a radio cannot start receiving a frame that begins less
    #: than this after its own TX ended.
    turnaround_s: float = _DEFAULT_TURNAROUND_S
    #: Which overlaps destroy a frame at a receiver:
    #: "overlap" -- any audible overlap destroys both frames (pure ALOHA);
    #: "preamble" -- a UWB receiver locks onto the first preamble it detects, so a frame is
    #: lost if the receiver was already receiving another frame when it began, or if another
    #: frame begins during its SHR (preamble + SFD, before lock); a frame that begins after the
    #: lock only adds sparse pulse interference and does not destroy it (see docs/medium.md).
    collision_model: Literal["overlap", "preamble"] = "preamble"
    #: Capture threshold in dB; None = no capture (the overlap rule alone decides).
    capture_db: float | None = 3.0
    #: Log-distance path loss exponent (2 = free space).
    path_loss_exponent: float = 2.0
    #: Transmit power, dBm (-41.3 dBm/MHz over ~500 MHz). Only power differences matter here.
    tx_power_dbm: float = -14.3
    #: Path loss at the 1 m reference distance (free space at 6.5 GHz, channel 5), dB.
    ref_loss_db: float = 48.7

    def __post_init__(self) -> None:
        if not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"range_m must be finite and > 0, got {self.range_m!r}")
        if self.collision_model not in ("overlap", "preamble"):
            raise ValueError(
                f"collision_model must be 'overlap' or 'preamble', got {self.collision_model!r}"
            )
        if self.per_model not in ("none", "logistic"):
            raise ValueError(f"per_model must be 'none' or 'logistic', got {self.per_model!r}")
        if not self.per_width_m > 0:
            raise ValueError(f"per_width_m must be > 0, got {self.per_width_m!r}")
        if not 0.0 <= self.loss_prob <= 1.0:
            raise ValueError(f"loss_prob must be in [0, 1], got {self.loss_prob!r}")
        if not (math.isfinite(self.turnaround_s) and self.turnaround_s >= 0):
            raise ValueError(f"turnaround_s must be finite and >= 0, got {self.turnaround_s!r}")
        if self.capture_db is not None and not self.capture_db >= 0:
            raise ValueError(f"capture_db must be >= 0 or None, got {self.capture_db!r}")
        if not self.path_loss_exponent > 0:
            raise ValueError(f"path_loss_exponent must be > 0, got {self.path_loss_exponent!r}")

    def per(self, distance_m: float) -> float:
        """Packet error probability at ``distance_m`` (0 for ``per_model="none"``)."""
        if self.per_model == "none":
            return 0.0
        z = (distance_m - self.per_d50_m) / self.per_width_m
        if z < -700.0:  # math.exp overflow guard; PER is 0 to double precision anyway
            return 0.0
        return 1.0 / (1.0 + math.exp(-z))

    def rx_power_dbm(self, distance_m: float) -> float:
        """Log-distance received power; distances under 1 m count as 1 m (near-field clamp)."""
        d = max(distance_m, 1.0)
        return self.tx_power_dbm - self.ref_loss_db - 10.0 * self.path_loss_exponent * math.log10(d)


# ------------------------------------------------------------------ ranging error


@dataclass(frozen=True, slots=True)
class RangingErrorConfig:
    """Error of one reception's timestamp, expressed as extra apparent distance (m)."""

    #: Gaussian timestamp noise per reception (one-way ToF, as distance).
    sigma_m: float = 0.05
    #: Probability that a reception is non-line-of-sight (positive bias).
    nlos_prob: float = 0.0
    #: Fixed part of the NLOS excess path.
    nlos_bias_m: float = 0.3
    #: Mean of the exponential part of the NLOS excess path (0 = none).
    nlos_spread_m: float = 0.2
    #: Probability of a gross outlier (e.g. a wrong first-path pick).
    outlier_prob: float = 0.0
    #: Standard deviation of an outlier's zero-mean Gaussian error.
    outlier_sigma_m: float = 1.0
    #: Constant added to every reception; an uncalibrated DW3000 pair shows about -0.156 m.
    antenna_delay_bias_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sigma_m", "nlos_bias_m", "nlos_spread_m", "outlier_sigma_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("nlos_prob", "outlier_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        if not math.isfinite(self.antenna_delay_bias_m):
            raise ValueError("antenna_delay_bias_m must be finite")

    def sample_m(self, rng: Random) -> float:
        """Extra apparent distance for one reception.

        Draw order (fixed, for replay): Gaussian (if sigma_m > 0); NLOS coin (if
        nlos_prob > 0) and, on heads, its exponential (if nlos_spread_m > 0);
        outlier coin (if outlier_prob > 0) and, on heads, its Gaussian.
        """
        err = self.antenna_delay_bias_m
        if self.sigma_m > 0.0:
            err += rng.gauss(0.0, self.sigma_m)
        if self.nlos_prob > 0.0 and rng.random() < self.nlos_prob:
            err += self.nlos_bias_m
            if self.nlos_spread_m > 0.0:
                err += rng.expovariate(1.0 / self.nlos_spread_m)
        if self.outlier_prob > 0.0 and rng.random() < self.outlier_prob:
            err += rng.gauss(0.0, self.outlier_sigma_m)
        return err


# ------------------------------------------------------------- firmware RX path


@dataclass(frozen=True, slots=True)
class RxProcessingConfig:
    """The reference firmware's receive path: ISR-to-task queue and ranging-task cost."""

    #: Capacity of the ISR-to-task queue, frames waiting or in service.
    queue_len: int = 10
    #: Seed 001 Table II x values ("number of drones").
    table_drones: tuple[int, ...] = (3, 10, 18, 26)
    #: Seed 001 Table II: RX processing time per ranging message, ms (Crazyflie, STM32F4).
    table_ms: tuple[float, ...] = (0.346, 0.441, 0.548, 0.662)
    #: True: the table's x is the swarm size, i.e. neighbours + 1. False: x = neighbours.
    table_x_is_drones: bool = True
    #: Multiplies the service time (1.0 = Crazyflie 2.1, 168 MHz STM32F4).
    cpu_scale: float = 1.0
    #: The RX task sleeps this long after each message before taking the next.
    task_sleep_s: float = 0.001

    def __post_init__(self) -> None:
        if self.queue_len < 1:
            raise ValueError(f"queue_len must be >= 1, got {self.queue_len!r}")
        xs, ys = self.table_drones, self.table_ms
        if len(xs) < 2 or len(xs) != len(ys) or any(b <= a for a, b in pairwise(xs)):
            raise ValueError("table_drones must be >= 2 strictly increasing values, one per ms")
        if not (math.isfinite(self.cpu_scale) and self.cpu_scale >= 0):
            raise ValueError(f"cpu_scale must be finite and >= 0, got {self.cpu_scale!r}")
        if not (math.isfinite(self.task_sleep_s) and self.task_sleep_s >= 0):
            raise ValueError(f"task_sleep_s must be finite and >= 0, got {self.task_sleep_s!r}")

    def service_time_s(self, neighbours: int) -> float:
        """Processing time of one message at a node with ``neighbours`` neighbours.

        Piecewise-linear through the table, extrapolated linearly beyond its ends
        (never below 0), times ``cpu_scale``. The task sleep is not included.
        """
        x = neighbours + 1 if self.table_x_is_drones else neighbours
        xs, ys = self.table_drones, self.table_ms
        i = 1
        while i < len(xs) - 1 and x > xs[i]:
            i += 1
        x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
        ms = y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        return max(ms, 0.0) * 1e-3 * self.cpu_scale


class ReceiveQueue:
    """One node's firmware receive path: bounded FIFO in front of a single ranging task.

    The radio re-arms at once, so a frame that the medium delivered at ``now``
    enters the queue; the task serves frames in order, each taking
    ``service_time_s(neighbours)``, then sleeps ``task_sleep_s``. A frame counts
    against ``queue_len`` from its arrival until its service completes (at most
    ``queue_len`` frames waiting or in service); a frame whose completion time
    equals ``now`` has finished. Calls must come with nondecreasing ``now``.
    """

    __slots__ = ("_done", "_free_at", "_last_now", "_service_s", "accepted", "config", "dropped")

    def __init__(self, config: RxProcessingConfig | None = None) -> None:
        self.config = config if config is not None else RxProcessingConfig()
        #: service_time_s(neighbours), memoised: the table interpolation would
        #: otherwise run on every received frame, for a handful of distinct counts.
        self._service_s: dict[int, float] = {}
        #: Completion times of frames not yet finished, in FIFO (= increasing) order.
        self._done: deque[float] = deque()
        #: Earliest time the task can start the next frame (after its sleep).
        self._free_at = -math.inf
        self._last_now = -math.inf
        #: Frames accepted / dropped because the queue was full.
        self.accepted = 0
        self.dropped = 0

    def _advance(self, now: float) -> None:
        if now < self._last_now:
            raise ValueError(f"time went backwards: {now!r} < {self._last_now!r}")
        self._last_now = now
        done = self._done
        while done and done[0] <= now:
            done.popleft()

    def offer(self, now: float, neighbours: int) -> float | None:
        """Enqueue a frame received at ``now``; its completion time, or None if dropped."""
        # _advance(now), inlined: this runs for every frame delivered to every node.
        if now < self._last_now:
            raise ValueError(f"time went backwards: {now!r} < {self._last_now!r}")
        self._last_now = now
        done = self._done
        while done and done[0] <= now:
            done.popleft()
        cfg = self.config
        if len(done) >= cfg.queue_len:
            self.dropped += 1
            return None
        service = self._service_s.get(neighbours)
        if service is None:
            service = self._service_s[neighbours] = cfg.service_time_s(neighbours)
        free_at = self._free_at
        finish = (free_at if free_at > now else now) + service  # max(now, free_at) + service
        self._free_at = finish + cfg.task_sleep_s
        done.append(finish)
        self.accepted += 1
        return finish

    def pending(self, now: float) -> int:
        """Frames waiting or in service at ``now``."""
        self._advance(now)
        return len(self._done)


# ------------------------------------------------------------------------ medium


@dataclass(frozen=True, slots=True)
class Transmission:
    """A frame on air, as registered by :meth:`Medium.begin`."""

    #: Sequence number, unique per medium.
    id: int
    #: Sender address.
    src: int
    #: On-air start and end (start + airtime), seconds.
    start: float
    end: float
    psdu_bytes: int
    #: Nodes within range at ``start`` (sender excluded) -> true distance, m. Read-only.
    distances: Mapping[int, float]


class Reception(NamedTuple):
    """The fate of one transmission at one node in range.

    A named tuple rather than a frozen dataclass: just as immutable and typed,
    and several times cheaper to build, which matters because :meth:`Medium.complete`
    makes one for every node in range of every frame (165 000 a simulated
    second in a 100-node swarm).
    """

    receiver: int
    ok: bool
    #: None when ok, else one of LOSS_REASONS.
    reason: LossReason | None
    #: True distance at the transmission's start.
    distance_m: float
    #: distance_m + ranging error when ok; NaN when lost (there is no timestamp).
    apparent_distance_m: float


#: Builds a named tuple without its Python-level ``__new__`` (a third of the cost).
_new_tuple: Final = tuple.__new__

#: Where every node is: address -> (x, y, z), metres.
Positions = Mapping[int, tuple[float, float, float]]


class _Neighbourhood:
    """The nodes within range of one sender and their distances, computed once from positions.

    Kept per sender when the medium knows the nodes never move (``static_positions``),
    so a frame's ``begin`` costs no distance computations at all.
    """

    __slots__ = ("clamped", "dist", "rx", "view")

    def __init__(self, src: int, positions: Positions, range_m: float) -> None:
        try:
            here = positions[src]
        except KeyError:
            raise ValueError(f"no position for sender {src!r}") from None
        dist_fn = math.dist
        dist: dict[int, float] = {}
        for node, pos in positions.items():
            if node != src:
                d = dist_fn(here, pos)
                if d <= range_m:
                    dist[node] = d
        #: Receiver -> true distance (plain dict, for fast lookups in collision tests).
        self.dist = dist
        #: Receiver -> max(distance, 1 m), the near-field-clamped distance capture compares.
        self.clamped = {node: max(d, 1.0) for node, d in dist.items()}
        #: The same, read-only, as handed out in Transmission.distances.
        self.view: Mapping[int, float] = MappingProxyType(dist)
        #: (receiver, distance, clamped distance) in ascending address order: the order
        #: fates are decided in.
        self.rx = tuple((node, d, self.clamped[node]) for node, d in sorted(dist.items()))


class _Air:
    """Internal record of a transmission; plain dict for fast per-receiver lookups."""

    __slots__ = ("clamped", "completed", "dist", "end", "rx", "src", "start", "tx")

    def __init__(self, tx: Transmission, hood: _Neighbourhood) -> None:
        self.tx = tx
        self.src = tx.src
        self.start = tx.start
        self.end = tx.end
        self.dist = hood.dist
        self.clamped = hood.clamped
        self.rx = hood.rx
        self.completed = False


class Medium:
    """The shared UWB channel: half-duplex radios, hard range, collisions, PER, loss, noise.

    Inputs are :meth:`begin` (a frame goes on air) and :meth:`complete` (its
    end has been reached); both take all times explicitly and every random draw
    uses ``rng``, in receiver address order, so a seed replays exactly.

    ``static_positions``: the nodes never move and these are their positions.
    :meth:`begin` may then be called without positions, and each sender's
    neighbourhood (who is in range, at what distance) is computed once and
    reused for all its frames; the results are identical.
    """

    __slots__ = (
        "_airtime",
        "_capture_ratio",
        "_last_start",
        "_live",
        "_lock_s",
        "_next_id",
        "_static",
        "_static_hoods",
        "_stats",
        "_stored",
        "channel",
        "errors",
        "phy",
        "rng",
    )

    def __init__(
        self,
        phy: PhyConfig,
        channel: ChannelConfig,
        errors: RangingErrorConfig,
        rng: Random,
        *,
        static_positions: Positions | None = None,
    ) -> None:
        self.phy = phy
        self.channel = channel
        self.errors = errors
        self.rng = rng
        self._airtime: dict[int, float] = {}
        # Capture compares powers; with log-distance loss that is a distance ratio:
        # P1 - P2 >= C dB  <=>  max(d2, 1) >= max(d1, 1) * 10^(C / (10 n)).
        self._capture_ratio: float | None = (
            None
            if channel.capture_db is None
            else 10.0 ** (channel.capture_db / (10.0 * channel.path_loss_exponent))
        )
        # "preamble" collisions: another frame starting within this long after a frame's
        # start hits its SHR; "overlap": any overlap at all (infinite lock time).
        self._lock_s = phy.shr_s() if channel.collision_model == "preamble" else math.inf
        self._stored: deque[_Air] = deque()
        self._live: dict[int, _Air] = {}
        self._next_id = 0
        self._last_start = -math.inf
        self._stats: dict[str, int] = {"transmissions": 0, "ok": 0} | dict.fromkeys(LOSS_REASONS, 0)
        # A private copy: the caller cannot move a "static" node behind our back.
        self._static: Positions | None = (
            None if static_positions is None else MappingProxyType(dict(static_positions))
        )
        self._static_hoods: dict[int, _Neighbourhood] = {}

    # ---------------------------------------------------------------- inputs

    def begin(
        self,
        src: int,
        start: float,
        psdu_bytes: int,
        positions: Positions | None = None,
    ) -> Transmission:
        """Register a frame that goes on air at ``start``.

        ``positions`` holds every node currently in the world (``src`` included);
        only the distances from ``src`` are computed, once, here. It may be
        omitted when the medium was built with ``static_positions``.
        """
        if not start >= self._last_start:
            raise ValueError(
                f"transmissions must begin in nondecreasing start order: "
                f"{start!r} < {self._last_start!r}"
            )
        if positions is not None:
            hood = _Neighbourhood(src, positions, self.channel.range_m)
        elif self._static is not None:
            cached = self._static_hoods.get(src)
            if cached is None:
                cached = _Neighbourhood(src, self._static, self.channel.range_m)
                self._static_hoods[src] = cached
            hood = cached
        else:
            raise ValueError("positions are required: the medium has no static_positions")
        for o in self._stored:
            if start < o.end:
                if o.src == src:
                    raise ValueError(f"node {src!r} is already transmitting until {o.end!r}")
                if o.completed:
                    raise ValueError(
                        f"transmission {o.tx.id} was completed before its end {o.end!r}, "
                        f"but a frame starting at {start!r} overlaps it"
                    )
        airtime = self._airtime.get(psdu_bytes)
        if airtime is None:
            airtime = self._airtime[psdu_bytes] = self.phy.airtime_s(psdu_bytes)
        tx = Transmission(self._next_id, src, start, start + airtime, psdu_bytes, hood.view)
        self._next_id += 1
        self._last_start = start
        rec = _Air(tx, hood)
        self._stored.append(rec)
        self._live[tx.id] = rec
        self._stats["transmissions"] += 1
        return tx

    def complete(self, tx: Transmission) -> list[Reception]:
        """Decide the frame's fate at every node in range, ascending address order."""
        rec = self._live.pop(tx.id, None)
        if rec is None or rec.tx is not tx:
            raise ValueError(f"transmission {tx.id} is unknown or already completed")
        rec.completed = True
        start, end = rec.start, rec.end
        turnaround = self.channel.turnaround_s

        # The few other frames that matter: receivers that were busy sending
        # (their TX overlaps [start, end], or ended < turnaround before start)
        # and interferers (frames overlapping [start, end]).
        busy: set[int] = set()
        interferers: list[_Air] = []
        lock_end = start + self._lock_s
        for o in self._stored:
            if o is not rec and o.start < end and o.end + turnaround > start:
                busy.add(o.src)
                if o.end > start and o.start < lock_end:
                    interferers.append(o)

        channel = self.channel
        per_on = channel.per_model != "none"
        loss_prob = channel.loss_prob
        ratio = self._capture_ratio
        rng = self.rng
        rand = rng.random
        errors = self.errors
        sample = errors.sample_m
        # The usual error model is Gaussian noise only: then draw it right here, exactly
        # as sample_m would (same draw, same arithmetic), saving a call per receiver.
        gauss_only = errors.sigma_m > 0.0 and not errors.nlos_prob and not errors.outlier_prob
        gauss = rng.gauss
        sigma, bias = errors.sigma_m, errors.antenna_delay_bias_m
        nan = math.nan
        stats = self._stats
        out: list[Reception] = []
        append = out.append
        lost = 0
        for r, d, d_clamped in rec.rx:
            reason: LossReason | None = None
            if r in busy:
                reason = "half-duplex"
            elif interferers and _collides(r, d_clamped, interferers, ratio):
                reason = "collision"
            elif per_on and rand() < channel.per(d):
                reason = "per"
            elif loss_prob > 0.0 and rand() < loss_prob:
                reason = "random-loss"
            if reason is None:
                err = bias + gauss(0.0, sigma) if gauss_only else sample(rng)
                append(_new_tuple(Reception, (r, True, None, d, d + err)))
            else:
                append(_new_tuple(Reception, (r, False, reason, d, nan)))
                stats[reason] += 1
                lost += 1
        stats["ok"] += len(out) - lost
        self._prune()
        return out

    # --------------------------------------------------------------- queries

    @property
    def stats(self) -> dict[str, int]:
        """Counters: "transmissions", "ok" and one per loss reason (a copy)."""
        return dict(self._stats)

    @property
    def in_flight(self) -> int:
        """Transmissions begun but not yet completed."""
        return len(self._live)

    @property
    def retained(self) -> int:
        """Transmissions still kept for overlap tests (bounded; see :meth:`_prune`)."""
        return len(self._stored)

    # -------------------------------------------------------------- internals

    def _prune(self) -> None:
        """Forget frames that can no longer overlap anything.

        Every future check concerns a frame starting at or after the horizon:
        the earliest start still uncompleted (insertion order = start order), or
        the latest start if none is. A frame that ended at least
        ``turnaround_s`` before the horizon can matter to none of them.
        """
        horizon = next(iter(self._live.values())).start if self._live else self._last_start
        turnaround = self.channel.turnaround_s
        stored = self._stored
        while stored and stored[0].completed and stored[0].end + turnaround <= horizon:
            stored.popleft()


def _collides(r: int, d_clamped: float, interferers: list[_Air], ratio: float | None) -> bool:
    """True if some overlapping frame audible at ``r`` is not out-powered by ``ratio``.

    ``d_clamped`` is max(distance, 1 m) from this frame's sender to ``r``. An
    interferer out of range of ``r`` is not in its ``dist``: it does not interfere.
    """
    if ratio is None:
        return any(r in o.dist for o in interferers)
    # Capture: this frame survives an interferer whose clamped distance is at least this.
    needed = ratio * d_clamped
    for o in interferers:
        od = o.clamped.get(r)
        if od is not None and od < needed:
            return True
    return False
