"""The swarm ranging node: one per radio, holding a ranging table per neighbour.

:class:`SwarmRanging` is sans-I/O. It is driven by

* :meth:`~SwarmRanging.build_message` -- a local command: make the next message
  (the runtime or simulator decides *when*, from :meth:`~SwarmRanging.period`);
* :meth:`~SwarmRanging.tx_done` -- our transmission went out at ``tx_ts``;
* :meth:`~SwarmRanging.receive` / :meth:`~SwarmRanging.receive_frame` -- a
  neighbour's message arrived at ``rx_ts``;
* :meth:`~SwarmRanging.handle_timer` -- the deadline of :meth:`~SwarmRanging.get_timer`
  passed (neighbour expiry);

each taking ``now`` in seconds of the caller's clock. Results are pulled with
:meth:`~SwarmRanging.events`. The protocol (``srv2``, ``srv1``, ``srv1-paper``,
``ieee``) is chosen by name; all four share this node and its event types, so
any experiment can switch protocol by name.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Final

from swarmd.mac.dstwr import MAX_TOF_TICKS, Fidelity
from swarmd.mac.events import (
    DistanceMeasured,
    MessageDropped,
    NeighborAdded,
    NeighborExpired,
    NeighborReset,
    RangingEvent,
)
from swarmd.mac.message import (
    MAX_ADDRESS,
    MAX_STAMP_AGE,
    MIN_ADDRESS,
    BodyUnit,
    RangingMessage,
    SenderState,
    Stamp,
    unwrap_seq,
)
from swarmd.mac.srv1_paper import PaperSrv1Table
from swarmd.mac.srv2 import Mode, NeighborTable, RangingTable, TableOptions

#: How far a neighbour's sequence number may step back and still be a late frame (the
#: medium reordered it; the authentication window accepts 64) rather than a restart,
#: which begins again at 1. A neighbour that restarts within its first 64 frames is
#: dropped as late until its new numbers pass the old ones (or the old table expires,
#: the late frames do not refresh it); the old table then goes on, and its sequence
#: checks keep the two lives' timestamps from making a distance (about 2 s lost).
REORDER_WINDOW: Final = 64


def tdma_hears(dropped: str | None) -> bool:
    """Whether a message :meth:`SwarmRanging.receive` returned ``dropped`` for goes to TDMA.

    A processed one does, and one dropped for want of a table: a neighbour without a
    ranging table takes slots all the same, and its schedule must be heard. After any
    other drop the message goes no further (no TDMA, no estimation).
    """
    return dropped is None or dropped == "table-full"


class ProtocolName(StrEnum):
    """The ranging protocols, by the names experiments and the CLI use."""

    SRV2 = "srv2"
    #: The reference code's SRv1 mode (k = 1, no compensatory ranging).
    SRV1 = "srv1"
    #: SRv1 as the journal paper describes it (seed 002, spec §7 resolutions).
    SRV1_PAPER = "srv1-paper"
    #: Plain DS-TWR rounds in the reference code's IEEE 802.15.4z mode.
    IEEE = "ieee"


class Selection(StrEnum):
    """Which neighbours' reports ride in a message when they do not all fit."""

    #: Ascending address, as the reference firmware does (starves high addresses).
    ADDRESS = "address"
    #: Seed 002 §III-E: most urgent next-expected-delivery time first.
    BUS_BOARDING = "bus-boarding"

    @classmethod
    def for_swarm(cls, nodes: int, max_units: int | None = None) -> Selection:
        """Address order (the firmware's) while a node's peers all fit a message, else bus boarding.

        In address order the peers beyond the ``max_units``-th (default: the
        configuration's, 24) never get a report, so they never range with the node;
        bus boarding takes every peer in turn.
        """
        limit = RangingConfig().max_units if max_units is None else max_units
        return cls.ADDRESS if nodes - 1 <= limit else cls.BUS_BOARDING


@dataclass(frozen=True, slots=True)
class AdaptivePeriod:
    """Seed 002 Eq. (6)/(8): P <= e0/(1 - e0) * d / v per neighbour, the node uses the minimum."""

    #: Tolerated relative ToF error caused by motion during one exchange.
    e0: float = 0.05
    min_s: float = 0.05
    max_s: float = 0.5
    #: Weight of the newest sample in the smoothed closing speed.
    smoothing: float = 0.3


#: Own TX stamps a node remembers by default (at least the k a message carries).
DEFAULT_TX_HISTORY: Final = 6


@dataclass(frozen=True, slots=True)
class RangingConfig:
    """Settings of one ranging node. Defaults follow the reference firmware (spec §2-§6)."""

    protocol: ProtocolName = ProtocolName.SRV2
    #: Carried TX stamps; None = the protocol's default (5 for srv2, 1 otherwise).
    k: int | None = None
    fidelity: Fidelity = Fidelity.FIXED
    #: Body units per message at most (24 fit a 256-byte DW3000 frame with k = 5).
    max_units: int = 24
    #: Ranging tables at most; a message from a new neighbour is dropped when all are live.
    max_neighbors: int = 32
    #: A neighbour silent for this long is expired, s.
    hold_time_s: float = 3.0
    #: Own TX stamps remembered (the Tf buffer); None: DEFAULT_TX_HISTORY, or k if more.
    tx_history: int | None = None
    selection: Selection = Selection.ADDRESS
    #: Fire the TX event on every table, not only on those in the body units (spec D3).
    tx_event_all_tables: bool = False
    #: Require Rb < Tp < Rr before a compensatory ranging (spec D4).
    compensatory_order_check: bool = False
    #: Antenna-delay calibration added to every ToF, ticks (see docs/calibration.md).
    antenna_delay_correction_ticks: int = 0
    #: Largest accepted ToF in ``fixed`` fidelity, ticks (2131 = 10 m).
    max_tof_ticks: int = MAX_TOF_TICKS
    #: ``fixed`` fidelity: refuse a distance when the two clocks' rate ratio moved by more
    #: than this since the previous exchange with that neighbour (ppm), as across a clock
    #: jump; crystals drift far more slowly. None turns the check off.
    max_clock_ppm: float | None = 0.05
    #: A neighbour's repeat period before any of its messages has been timed, s.
    default_period_s: float = 0.2
    #: Seed 002's adaptive period; None keeps the caller's own schedule.
    adaptive: AdaptivePeriod | None = None

    @property
    def carried_stamps(self) -> int:
        if self.k is not None:
            return self.k
        return 5 if self.protocol is ProtocolName.SRV2 else 1

    @property
    def history_size(self) -> int:
        """Own TX stamps remembered: ``tx_history``, or at least the k a message carries."""
        if self.tx_history is not None:
            return self.tx_history
        return max(DEFAULT_TX_HISTORY, self.carried_stamps)

    def __post_init__(self) -> None:
        if self.k is not None and not 1 <= self.k <= 15:
            raise ValueError(f"k must be 1..15, got {self.k}")
        if self.history_size < self.carried_stamps:
            raise ValueError(
                f"tx_history ({self.tx_history}) must hold at least k = {self.carried_stamps} "
                "stamps"
            )
        if self.max_units < 0 or self.max_neighbors < 1:
            raise ValueError("max_units must be >= 0 and max_neighbors >= 1")


_MODES = {ProtocolName.SRV2: Mode.SRV2, ProtocolName.SRV1: Mode.SRV1, ProtocolName.IEEE: Mode.IEEE}


@dataclass(frozen=True, slots=True)
class NeighborInfo:
    """A summary of one neighbour, for publishing."""

    peer: int
    last_heard: float | None
    received: int
    ranged: int
    period_s: float
    distance_m: float | None


class TxHistory:
    """The Tf buffer: our most recent (TX timestamp, seq) pairs, newest last."""

    __slots__ = ("_by_seq", "_order")

    def __init__(self, size: int) -> None:
        self._order: deque[Stamp] = deque(maxlen=size)
        self._by_seq: dict[int, Stamp] = {}

    def append(self, stamp: Stamp) -> None:
        order = self._order
        if len(order) == order.maxlen:
            self._by_seq.pop(order[0].seq, None)
        order.append(stamp)
        self._by_seq[stamp.seq] = stamp

    def lookup(self, seq: int) -> Stamp | None:
        return self._by_seq.get(seq)

    def newest(self, k: int, oldest_seq: int = 1) -> tuple[Stamp, ...]:
        """The ``k`` newest stamps, newest first, of messages from ``oldest_seq`` on."""
        order = self._order
        n = len(order)
        newest = (order[i] for i in range(n - 1, max(n - k, 0) - 1, -1))
        return tuple(stamp for stamp in newest if stamp.seq >= oldest_seq)


@dataclass(slots=True)
class _Counters:
    received: int = 0
    processed: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    sent: int = 0
    distances: int = 0
    #: TX reports older than the newest one kept, ignored (see :meth:`SwarmRanging.tx_done`).
    tx_out_of_order: int = 0
    #: Distances the clock check refused with neighbours whose table is gone.
    clock_refused_retired: int = 0
    #: Neighbours the last message had no body unit left for (``max_units`` reached). In
    #: address order these are always the same peers, which then never compute a
    #: distance to us; bus boarding takes them in turn.
    left_out: int = 0


class SwarmRanging:
    """A node's ranging core. See the module docstring for its inputs."""

    def __init__(self, address: int, config: RangingConfig | None = None) -> None:
        if not MIN_ADDRESS <= address <= MAX_ADDRESS:
            raise ValueError(f"address must be {MIN_ADDRESS}..{MAX_ADDRESS}, got {address}")
        self.address = address
        self.config = config = config or RangingConfig()
        self._opts = TableOptions(
            mode=_MODES.get(config.protocol, Mode.SRV1),
            fidelity=config.fidelity,
            antenna_delay_correction_ticks=config.antenna_delay_correction_ticks,
            max_tof_ticks=config.max_tof_ticks,
            max_clock_ppm=config.max_clock_ppm,
            compensatory_order_check=config.compensatory_order_check,
        )
        self._k = config.carried_stamps
        self._paper = config.protocol is ProtocolName.SRV1_PAPER
        self._tables: dict[int, NeighborTable] = {}
        self._addresses: list[int] = []  # sorted, for address-order selection
        self._history = TxHistory(config.history_size)
        self._lookup_tx = self._history.lookup
        self._unwrap_seq = self._unwrap  # bound once: receive() passes it on every frame
        # A lower bound of the earliest table expiry: expiries only move later, and a new
        # table expires after every existing one, so get_timer/handle_timer need no scan
        # until this passes.
        self._expiry_floor = math.inf
        self._seq = 0
        self._events: list[RangingEvent] = []
        self.counters = _Counters()
        # Adaptive period: smoothed closing speed per neighbour (m/s) and last (t, d).
        self._speed: dict[int, float] = {}
        self._last_range: dict[int, tuple[float, float]] = {}

    # -- outputs ------------------------------------------------------------------------------

    def events(self) -> list[RangingEvent]:
        """Take the events produced since the last call."""
        out, self._events = self._events, []
        return out

    @property
    def seq(self) -> int:
        """Sequence number of our last built message (0 before the first)."""
        return self._seq

    @property
    def neighbor_count(self) -> int:
        return len(self._tables)

    @property
    def clock_refused(self) -> int:
        """Distances the clock check refused (a clock jump), with every neighbour ever."""
        live = sum(t.clock_rejected for t in self._tables.values())
        return self.counters.clock_refused_retired + live

    def neighbors(self) -> list[NeighborInfo]:
        return [
            NeighborInfo(a, t.last_rx_time, t.received, t.ranged, t.period, t.distance_m)
            for a in self._addresses
            for t in (self._tables[a],)
        ]

    def period(self, default: float) -> float:
        """The TX period the protocol asks for: Eq. (8) when adaptive, else ``default``."""
        adaptive = self.config.adaptive
        if adaptive is None or not self._tables:
            return default
        return min(t.period for t in self._tables.values())

    # -- inputs: transmission ---------------------------------------------------------------------

    def build_message(
        self,
        now: float,
        *,
        seq: int | None = None,
        state: SenderState | None = None,
        tdma: bytes | None = None,
    ) -> RangingMessage:
        """Make our next message and fire the TX event on the tables it reports to.

        ``seq`` overrides the next sequence number (trace replay follows the
        recorded numbering); it must be larger than the previous one. Call
        :meth:`tx_done` once the radio reports the TX timestamp.
        """
        if seq is None:
            seq = self._seq + 1
        elif seq <= self._seq:
            raise ValueError(f"seq {seq} does not follow {self._seq}")
        self._seq = seq
        units: list[BodyUnit] = []
        limit = self.config.max_units
        tables = self._tables
        if self.config.selection is Selection.BUS_BOARDING:
            order: Iterable[NeighborTable] = sorted(tables.values(), key=_urgency)
        else:
            order = map(tables.__getitem__, self._addresses)  # lazy: stops at the limit
        considered = 0
        for table in order:
            if len(units) >= limit:
                break
            considered += 1
            unit = table.report()
            if unit is not None:
                units.append(unit)
                table.on_tx(now)
        self.counters.left_out = len(tables) - considered
        if self.config.tx_event_all_tables:
            reported = {u.addr for u in units}
            for table in tables.values():
                if table.peer not in reported:
                    table.on_tx_event()  # the state only: tn stays, so it is still urgent
        self.counters.sent += 1
        return RangingMessage(
            src=self.address,
            seq=seq,
            tx_stamps=self._history.newest(self._k, oldest_seq=seq - MAX_STAMP_AGE),
            units=tuple(units),
            state=state,
            tdma=tdma,
        )

    def tx_done(self, seq: int, tx_ts: int, now: float) -> None:
        """Our message ``seq`` left the antenna at ``tx_ts`` (our radio's clock).

        A report older than the newest one kept (a radio that sent a moved frame
        after a later one) is ignored and counted (``counters.tx_out_of_order``): the
        stamps our messages carry must stay newest first.
        """
        newest = self._history.newest(1)
        if newest and seq <= newest[0].seq:
            self.counters.tx_out_of_order += 1
            return
        stamp = Stamp(tx_ts, seq)
        self._history.append(stamp)
        if self._paper:
            for table in self._tables.values():
                table.on_tx_done(stamp)

    # -- inputs: reception ------------------------------------------------------------------------

    def refuse_frame(self, now: float, reason: str) -> None:
        """Count a frame the runtime refused before decoding it (e.g. it failed authentication)."""
        self.counters.received += 1
        self._drop(now, 0, reason)

    def receive_frame(self, data: bytes, rx_ts: int, now: float) -> None:
        """Decode a frame in swarmd's wire format and process it; malformed frames are dropped."""
        from swarmd.mac.wire import DecodeError, decode

        try:
            msg = decode(data)
        except DecodeError as exc:
            self.counters.received += 1
            self._drop(now, 0, f"malformed:{exc.reason}")
            return
        self.receive(msg, rx_ts, now)

    def receive(self, msg: RangingMessage, rx_ts: int, now: float) -> str | None:
        """Process a neighbour's message received at ``rx_ts`` (our radio's clock).

        Returns None when the message was processed, else the reason it was dropped
        (also counted and emitted as :class:`MessageDropped`), so that the runtime
        gives the message's other blocks only to the parts that still want them.
        """
        counters = self.counters
        counters.received += 1
        src = msg.src
        if src == self.address:
            return self._drop(now, src, "own-address")
        table = self._tables.get(src)
        if table is None:
            table = self._add_table(src, now)
            if table is None:
                return self._drop(now, src, "table-full")
        else:
            last = table.latest_unit
            if last is not None and msg.seq <= last.seq:
                if msg.seq == last.seq:
                    return self._drop(now, src, "duplicate")
                if last.seq - msg.seq <= REORDER_WINDOW:
                    # Its timestamps are older than the ones already used: nothing to add.
                    return self._drop(now, src, "out-of-order")
                # The neighbour restarted: its sequence numbers began again.
                self._remove_table(src)
                self._events.append(NeighborReset(now, src))
                new = self._add_table(src, now)
                assert new is not None  # a slot was just freed
                table = new
        last_rx = table.last_rx_time
        if last_rx is not None and self.config.adaptive is None:
            gap = now - last_rx
            if gap > 0:
                table.period += 0.2 * (gap - table.period)
        table.expiry = expiry = now + self.config.hold_time_s
        if expiry < self._expiry_floor:
            self._expiry_floor = expiry
        table.received += 1
        counters.processed += 1
        result = table.on_message(msg, rx_ts, now, self.address, self._lookup_tx, self._unwrap_seq)
        if result is not None:
            table.ranged += 1
            counters.distances += 1
            self._events.append(result)
            if self.config.adaptive is not None:
                self._adapt(table, result)
        return None

    # -- inputs: timer ----------------------------------------------------------------------------

    def get_timer(self) -> float | None:
        """When to call :meth:`handle_timer` next (no later than the earliest expiry)."""
        return None if not self._tables else self._expiry_floor

    def handle_timer(self, now: float) -> None:
        """Expire every neighbour silent for the hold time."""
        if now < self._expiry_floor:
            return
        for peer in [a for a, t in self._tables.items() if t.expiry <= now]:
            self._remove_table(peer)
            self._events.append(NeighborExpired(now, peer))
        self._expiry_floor = min((t.expiry for t in self._tables.values()), default=math.inf)

    # -- internals --------------------------------------------------------------------------------

    def _unwrap(self, carried: int) -> int:
        return unwrap_seq(carried, self._seq)

    def _drop(self, now: float, src: int, reason: str) -> str:
        dropped = self.counters.dropped
        dropped[reason] = dropped.get(reason, 0) + 1
        self._events.append(MessageDropped(now, src, reason))
        return reason

    def _add_table(self, peer: int, now: float) -> NeighborTable | None:
        if len(self._tables) >= self.config.max_neighbors:
            self.handle_timer(now)
            if len(self._tables) >= self.config.max_neighbors:
                return None
        period = self.config.default_period_s
        table: NeighborTable
        if self._paper:
            table = PaperSrv1Table(peer, self._opts, period=period)
        else:
            table = RangingTable(peer, self._opts, period=period)
        self._tables[peer] = table
        bisect.insort(self._addresses, peer)
        self._events.append(NeighborAdded(now, peer))
        return table

    def _remove_table(self, peer: int) -> None:
        self.counters.clock_refused_retired += self._tables.pop(peer).clock_rejected
        self._addresses.remove(peer)
        self._speed.pop(peer, None)
        self._last_range.pop(peer, None)

    def _adapt(self, table: NeighborTable, result: DistanceMeasured) -> None:
        """Seed 002 Eq. (6): the period this neighbour needs, from distance and closing speed."""
        adaptive = self.config.adaptive
        assert adaptive is not None
        peer, now, d = result.peer, result.t, result.distance_m
        previous = self._last_range.get(peer)
        self._last_range[peer] = (now, d)
        if previous is None or now <= previous[0]:
            return
        speed = abs(d - previous[1]) / (now - previous[0])
        smoothed = self._speed.get(peer, speed)
        smoothed += adaptive.smoothing * (speed - smoothed)
        self._speed[peer] = smoothed
        # Not moving: the longest period is enough.
        period = adaptive.e0 / (1 - adaptive.e0) * d / smoothed if smoothed > 0 else adaptive.max_s
        table.period = min(max(period, adaptive.min_s), adaptive.max_s)


def _urgency(table: NeighborTable) -> tuple[float, int, int]:
    """Bus boarding's order: the next expected delivery, then the fewest reports so far.

    Equal periods give equal ``tn`` to every table reported together; the report
    count then takes the peers in turn where the address would favour low ones.
    """
    return (table.tn, table.reports, table.peer)
