"""The SRv2 ranging table: one per neighbour, and the whole of its state machine.

Theory of operation
-------------------
Every node broadcasts one kind of message. It carries the TX timestamps of the
sender's k previous messages and, per neighbour, the sender's latest reception
from that neighbour (a body unit). From its own table for neighbour Y, node A
collects the six timestamps of a DS-TWR exchange without ever addressing Y:

* regular ranging (send-receive-send A_p, Y_r, A_f) completes when a message of
  Y reports A_f's reception; the candidate Y_r is the newest Y message received
  between A_p and A_f whose TX time Y has since carried;
* compensatory ranging (receive-send-receive Y_b, A_p, Y_r) reuses the exchange
  of the last successful regular ranging when the next report is missing
  (SRv2's addition, seed 000 §IV), once per inconsistent duration (Lemma 1).

The table is driven by exactly three inputs, each taking ``now``:

* :meth:`RangingTable.on_tx_event` -- our message was built and this neighbour
  was included in it (the TX event of spec §4, fired at build time; with spec D3's
  option by every message);
* :meth:`RangingTable.on_message` -- a message of Y was received: pre-processing
  P2-P5 of spec §4 turns it into the RX (a new valid report of one of our
  messages) or RX_NO event;
* the node's timer expires the table (:attr:`RangingTable.expiry`).

The transitions are the table :data:`TRANSITIONS` below (spec §5), one per
mode: ``srv2``, the code's ``srv1`` mode and the code's ``ieee`` (plain DS-TWR)
mode share every handler and differ only in which handler a cell names. All
state changes of a table happen in this file.

States (spec §5): S1 no TX event yet; S2 transmitted, no Tp/Rp yet; S3 Tp/Rp
known, no TX since; S4 Tp/Rp known and transmitted since. Whether a
compensatory ranging is possible is not a state: it is whether (Tb, Rb) is set.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Final

from swarmd.mac.dstwr import (
    MAX_TOF_TICKS,
    METRES_PER_TICK,
    TS_MASK,
    Fidelity,
    compensatory_tof_ticks,
    delta,
    tof_ticks,
    tof_to_distance_m,
)
from swarmd.mac.events import DistanceMeasured, RangingKind, Timestamps
from swarmd.mac.message import BodyUnit, RangingMessage, Stamp

#: Candidate (Tr, Rr) slots per table (the firmware's TrRrBuffer).
CANDIDATE_SLOTS = 6


class State(IntEnum):
    """Ranging-table states (spec §5)."""

    #: No TX event yet (new table, or reset after a DS-TWR round in ``ieee`` mode).
    S1 = 1
    #: Transmitted at least once, no (Tp, Rp) yet.
    S2 = 2
    #: (Tp, Rp) known, not transmitted since.
    S3 = 3
    #: (Tp, Rp) known, transmitted at least once since.
    S4 = 4


class Input(IntEnum):
    """The three events a table reacts to."""

    #: We transmitted, with this neighbour in the message's body units.
    TX = 0
    #: A message of the neighbour carried a new valid report of one of our messages.
    RX = 1
    #: A message of the neighbour carried no new valid report.
    RX_NO = 2


class Mode(Enum):
    """Which protocol the table runs (spec §7, code modes)."""

    SRV2 = "srv2"
    SRV1 = "srv1"
    IEEE = "ieee"


@dataclass(frozen=True, slots=True)
class TableOptions:
    """Per-node settings that change how tables compute, shared by all tables of a node."""

    mode: Mode = Mode.SRV2
    fidelity: Fidelity = Fidelity.FIXED
    #: Added to every computed ToF (antenna-delay calibration, ticks).
    antenna_delay_correction_ticks: int = 0
    #: Largest accepted ToF in ``fixed`` fidelity (ticks); 2131 ticks = 10 m, as the firmware.
    max_tof_ticks: int = MAX_TOF_TICKS
    #: ``fixed`` fidelity: how far the two clocks' rate ratio may move between exchanges
    #: (ppm, plus :data:`CLOCK_SLACK_TICKS`) before a distance is refused; None: no check.
    max_clock_ppm: float | None = None
    #: Require Rb < Tp < Rr before a compensatory ranging (spec D4; off = firmware).
    compensatory_order_check: bool = False


#: Timestamp noise and motion allowed on top of ``max_clock_ppm``, ticks (1 ns, 30 cm).
CLOCK_SLACK_TICKS: Final = 64
#: Refusals in a row after which the clock check trusts the new rate ratio.
CLOCK_RESEED: Final = 3

# A handler performs the action of one transition cell; it may return a distance.
Handler = Callable[["RangingTable", float], DistanceMeasured | None]


class NeighborTable:
    """The bookkeeping every per-neighbour table keeps, whatever the protocol.

    The node schedules, selects and expires neighbours through these fields;
    each protocol's table adds its timestamps and implements :meth:`on_message`.
    """

    __slots__ = (
        "clock_ratio",
        "clock_refusals",
        "clock_rejected",
        "clock_span",
        "distance_m",
        "expiry",
        "last_rx_time",
        "last_send_time",
        "latest_unit",
        "opts",
        "peer",
        "period",
        "ranged",
        "received",
        "reports",
        "tn",
    )

    def __init__(self, peer: int, opts: TableOptions, *, period: float = 0.2) -> None:
        self.peer = peer
        self.opts = opts
        #: Our latest reception from this neighbour, as reported in our body unit.
        self.latest_unit: BodyUnit | None = None
        #: Bus boarding: repeat period P and next expected delivery time tn.
        self.period = period
        self.tn = 0.0
        self.expiry = 0.0
        self.last_send_time: float | None = None
        self.last_rx_time: float | None = None
        #: Last valid distance, m.
        self.distance_m: float | None = None
        #: Messages received from this neighbour and distances computed (node bookkeeping).
        self.received = 0
        self.ranged = 0
        #: Our messages that carried a report for this neighbour (bus boarding's tie-break).
        self.reports = 0
        #: Our clock's rate over the neighbour's, from the latest exchange (clock check).
        self.clock_ratio: float | None = None
        #: The span (our ticks) that ratio was measured over: its error is about the
        #: timestamp noise over this span, so a longer span tests it with more slack.
        self.clock_span = 0
        #: Distances refused because the clocks disagreed (a jump, a bad timestamp), in
        #: total and in a row.
        self.clock_rejected = 0
        self.clock_refusals = 0

    def report(self) -> BodyUnit | None:
        """The body unit our next message carries for this neighbour: always the latest."""
        return self.latest_unit

    def on_tx(self, now: float) -> None:
        """Our message carrying this neighbour's body unit is being sent."""
        self.tn = now + self.period
        self.last_send_time = now
        self.reports += 1
        self.on_tx_event()

    def on_tx_event(self) -> None:
        """Our message is being sent, with or without this neighbour's unit (spec D3)."""

    def on_tx_done(self, stamp: Stamp) -> None:
        """Our TX time is known (``stamp``); SRv2 keeps it in the node's Tf buffer instead."""

    def on_message(
        self,
        msg: RangingMessage,
        rx_ts: int,
        now: float,
        my_addr: int,
        lookup_tx: Callable[[int], Stamp | None],
        unwrap: Callable[[int], int],
    ) -> DistanceMeasured | None:
        """Process a message of this neighbour received at ``rx_ts``; maybe a distance.

        ``lookup_tx`` finds one of our recent TX stamps by seq (the Tf buffer);
        ``unwrap`` restores the full value of a seq carried modulo 2^16.
        """
        raise NotImplementedError

    def _distance(
        self, tof: int | None, kind: RangingKind, seq: int, now: float, stamps: Timestamps
    ) -> DistanceMeasured | None:
        """The distance of an exchange, if it passes the validity filters and the clock check."""
        result = measured_distance(self.opts, tof, self.peer, kind, seq, now, stamps)
        max_ppm = self.opts.max_clock_ppm
        if result is None or max_ppm is None or self.opts.fidelity is Fidelity.FIRMWARE:
            return result
        # Both sides timed the same span: first to third TX on one side, first to third
        # RX on the other. Their ratio is the crystals' rate ratio, which moves only
        # slowly; a clock that jumped inside the span (a reset, a bad timestamp) breaks
        # it, and the ToF would be off by up to half the jump.
        first = (stamps[4] - stamps[0]) & TS_MASK
        second = (stamps[5] - stamps[1]) & TS_MASK
        if kind is RangingKind.REGULAR:  # we sent first: ours is the first span
            ours, theirs = first, second
        else:  # compensatory: the neighbour sent first
            ours, theirs = second, first
        if theirs == 0:
            return None
        ratio = ours / theirs
        previous = self.clock_ratio
        # The trusted ratio came from a span of its own: timestamp noise over that span,
        # projected onto a longer one (a TDMA slot pair 3 ms apart, then a whole cycle),
        # grows in proportion.
        if previous is not None and abs(ours - theirs * previous) > (
            ours * max_ppm * 1e-6 + CLOCK_SLACK_TICKS * max(1.0, ours / max(1, self.clock_span))
        ):
            # Keep the trusted ratio: the next exchanges may still straddle the jump.
            # Only a lasting change (CLOCK_RESEED refusals in a row) replaces it.
            self.clock_rejected += 1
            self.clock_refusals += 1
            if self.clock_refusals >= CLOCK_RESEED:
                self.clock_ratio = ratio
                self.clock_span = ours
                self.clock_refusals = 0
            return None
        self.clock_ratio = ratio
        self.clock_span = ours
        self.clock_refusals = 0
        return result


class RangingTable(NeighborTable):
    """Everything node A keeps about one neighbour Y (spec §2)."""

    __slots__ = (
        "_rr",
        "_tr",
        "_transitions",
        "cur",
        "latest",
        "rb",
        "re",
        "rf",
        "rp",
        "state",
        "tb",
        "tf",
        "tp",
    )

    def __init__(self, peer: int, opts: TableOptions, *, period: float = 0.2) -> None:
        super().__init__(peer, opts, period=period)
        self._transitions = _COMPILED[opts.mode]
        self.state = State.S1
        self.tp: Stamp | None = None
        self.rp: Stamp | None = None
        self.tf: Stamp | None = None
        self.rf: Stamp | None = None
        #: (rx timestamp, neighbour seq) of the reception being processed.
        self.re: Stamp | None = None
        self._tr: list[Stamp | None] = [None] * CANDIDATE_SLOTS
        self._rr: list[Stamp | None] = [None] * CANDIDATE_SLOTS
        #: Most recently completed candidate slot, and the pending one.
        self.latest = 0
        self.cur = 0
        #: Compensatory anchor: the (Tr, Rr) of the last successful regular ranging.
        self.tb: Stamp | None = None
        self.rb: Stamp | None = None

    # -- inputs --------------------------------------------------------------------------

    def on_tx_event(self) -> None:
        """The TX event of spec §4 (TX step 2), fired by every message that reports us.

        TX cells carry no action (checked when the table is compiled), only a state
        change. With ``tx_event_all_tables`` (D3) every message fires it, reported or not.
        """
        self.state = self._transitions[self.state][TX][1]

    def on_message(
        self,
        msg: RangingMessage,
        rx_ts: int,
        now: float,
        my_addr: int,
        lookup_tx: Callable[[int], Stamp | None],
        unwrap: Callable[[int], int],
    ) -> DistanceMeasured | None:
        """Process a message of this neighbour received at ``rx_ts`` (spec §4 P2-P6)."""
        # P2: bookkeeping.
        seq = msg.seq
        self.re = _new(Stamp, (rx_ts, seq))
        self.latest_unit = _new(BodyUnit, (self.peer, seq, rx_ts))
        self.last_rx_time = now
        # P3: complete the pending candidate with the carried TX stamps.
        cur = self.cur
        pend = self._rr[cur]
        if pend is not None:
            pend_seq = pend.seq
            for stamp in msg.tx_stamps:
                if stamp.seq == pend_seq:
                    self._tr[cur] = stamp
                    self.latest = cur
                    self.cur = (cur + 1) % CANDIDATE_SLOTS
                    break
        # P4/P5: a report of one of our messages newer than Tp makes this an RX.
        unit = msg.report_for(my_addr)
        event = Input.RX_NO
        if unit is not None:
            rf_seq = unwrap(unit.seq)
            tp = self.tp
            if tp is None or rf_seq != tp.seq:
                tf = lookup_tx(rf_seq)
                if tf is not None:
                    self.rf = _new(Stamp, (unit.rx_ts, rf_seq))
                    self.tf = tf
                    event = Input.RX
        # P6: dispatch.
        handler, self.state = self._transitions[self.state][event]
        return handler(self, now)

    # -- handlers (one per distinct cell action) ---------------------------------------------

    def _ignore(self, now: float) -> None:
        """Nothing beyond the pre-processing."""
        return None

    def _pend(self, now: float) -> None:
        """pend <- Re: the current reception becomes the pending candidate."""
        self._rr[self.cur] = self.re
        self.re = None
        return None

    def _first_report(self, now: float) -> None:
        """S2 + RX: the first report of one of our messages gives (Tp, Rp); no distance yet."""
        self.tp, self.rp = self.tf, self.rf
        self._rr[self.cur] = self.re
        self.tf = self.rf = self.re = None
        return None

    def _compensate(self, now: float) -> DistanceMeasured | None:
        """C: one compensatory attempt from (Tb, Rb), (Tp, Rp) and the latest candidate."""
        tb, rb = self.tb, self.rb
        self.tb = self.rb = None
        result = None
        if tb is not None and rb is not None:
            result = self._compensatory(tb, rb, now)
        self._rr[self.cur] = self.re
        self.re = None
        return result

    def _regular_shift(self, now: float) -> DistanceMeasured | None:
        """S4 + RX (srv2, srv1): regular ranging, then (Tf, Rf) becomes the next (Tp, Rp)."""
        result = self._regular(now)
        self.tp, self.rp = self.tf, self.rf
        self._rr[self.cur] = self.re
        self.tf = self.rf = self.re = None
        return result

    def _regular_reset(self, now: float) -> DistanceMeasured | None:
        """S4 + RX (ieee): regular ranging, then a fresh DS-TWR round starts from S1."""
        result = self._regular(now)
        self.tp = self.rp = None
        self._rr[self.cur] = None
        self.tf = self.rf = self.re = None
        return result

    # -- computations ------------------------------------------------------------------------

    def _window_search(self, tp: Stamp, tf: Stamp) -> int | None:
        """Newest complete candidate slot received between our Tp and Tf (spec §4)."""
        wrap_aware = self.opts.fidelity is Fidelity.FIXED
        span = delta(tf.ts, tp.ts)
        idx = self.latest
        for _ in range(CANDIDATE_SLOTS):
            tr, rr = self._tr[idx], self._rr[idx]
            if tr is not None and rr is not None and tr.seq == rr.seq:
                if wrap_aware:
                    if 0 < delta(rr.ts, tp.ts) < span:
                        return idx
                elif tp.ts < rr.ts < tf.ts:
                    return idx
            idx = (idx - 1) % CANDIDATE_SLOTS
        return None

    def _regular(self, now: float) -> DistanceMeasured | None:
        tp, rp, tf, rf, re = self.tp, self.rp, self.tf, self.rf, self.re
        if tp is None or rp is None or tf is None or rf is None or re is None:
            return None
        slot = self._window_search(tp, tf)
        if slot is None:
            return None
        tr, rr = self._tr[slot], self._rr[slot]
        assert tr is not None and rr is not None  # a complete slot
        if not (tp.seq == rp.seq and tf.seq == rf.seq and tp.seq < tf.seq and rp.seq < rf.seq):
            return None
        tof = tof_ticks(tp.ts, rp.ts, tr.ts, rr.ts, tf.ts, rf.ts)
        result = self._measured(
            tof, RangingKind.REGULAR, re.seq, now,
            Timestamps(tp.ts, rp.ts, tr.ts, rr.ts, tf.ts, rf.ts),
        )  # fmt: skip
        if result is not None:
            self.tb, self.rb = tr, rr
        return result

    def _compensatory(self, tb: Stamp, rb: Stamp, now: float) -> DistanceMeasured | None:
        tp, rp, re = self.tp, self.rp, self.re
        tr, rr = self._tr[self.latest], self._rr[self.latest]
        if tp is None or rp is None or tr is None or rr is None or re is None:
            return None
        if not (tb.seq == rb.seq and tp.seq == rp.seq and tr.seq == rr.seq and tb.seq < tr.seq):
            return None
        if self.opts.compensatory_order_check and not (
            0 < delta(tp.ts, rb.ts) < delta(rr.ts, rb.ts)
        ):
            return None
        tof = compensatory_tof_ticks(tb.ts, rb.ts, tp.ts, rp.ts, tr.ts, rr.ts)
        return self._measured(
            tof, RangingKind.COMPENSATORY, re.seq, now,
            Timestamps(tb.ts, rb.ts, tp.ts, rp.ts, tr.ts, rr.ts),
        )  # fmt: skip

    def _measured(
        self, tof: int | None, kind: RangingKind, seq: int, now: float, stamps: Timestamps
    ) -> DistanceMeasured | None:
        result = self._distance(tof, kind, seq, now, stamps)
        if result is not None:
            self.distance_m = result.distance_m
        return result


def measured_distance(
    opts: TableOptions,
    tof: int | None,
    peer: int,
    kind: RangingKind,
    seq: int,
    now: float,
    stamps: Timestamps,
) -> DistanceMeasured | None:
    """Apply the calibration and the validity filters of spec §1 to a raw ToF."""
    if tof is None:
        return None
    tof += opts.antenna_delay_correction_ticks
    if opts.fidelity is Fidelity.FIRMWARE:
        distance = tof_to_distance_m(tof, Fidelity.FIRMWARE)
    else:
        distance = tof * METRES_PER_TICK if 0 < tof <= opts.max_tof_ticks else None
    if distance is None:
        return None
    return DistanceMeasured(now, peer, seq, kind, tof, distance, stamps)


_I, _P, _F = RangingTable._ignore, RangingTable._pend, RangingTable._first_report
_C, _RS, _RR = RangingTable._compensate, RangingTable._regular_shift, RangingTable._regular_reset
S1, S2, S3, S4 = State.S1, State.S2, State.S3, State.S4
TX, RX, RX_NO = Input.TX, Input.RX, Input.RX_NO

#: state -> input -> (handler, next state), per mode (spec §5 and §7).
TRANSITIONS: dict[Mode, dict[State, dict[Input, tuple[Handler, State]]]] = {
    Mode.SRV2: {
        S1: {TX: (_I, S2), RX: (_I, S1), RX_NO: (_I, S1)},
        S2: {TX: (_I, S2), RX: (_F, S3), RX_NO: (_I, S2)},
        S3: {TX: (_I, S4), RX: (_C, S3), RX_NO: (_C, S3)},
        S4: {TX: (_I, S4), RX: (_RS, S3), RX_NO: (_C, S4)},
    },
    Mode.SRV1: {
        S1: {TX: (_I, S2), RX: (_I, S1), RX_NO: (_I, S1)},
        S2: {TX: (_I, S2), RX: (_F, S3), RX_NO: (_I, S2)},
        S3: {TX: (_I, S4), RX: (_P, S3), RX_NO: (_P, S3)},
        S4: {TX: (_I, S4), RX: (_RS, S3), RX_NO: (_P, S4)},
    },
    Mode.IEEE: {
        S1: {TX: (_I, S2), RX: (_I, S1), RX_NO: (_I, S1)},
        S2: {TX: (_I, S2), RX: (_F, S3), RX_NO: (_I, S2)},
        S3: {TX: (_I, S4), RX: (_P, S3), RX_NO: (_P, S3)},
        S4: {TX: (_I, S4), RX: (_RR, S1), RX_NO: (_P, S4)},
    },
}


def _compile(table: dict[State, dict[Input, tuple[Handler, State]]]) -> _Compiled:
    """The table as tuples indexed by state and input: enum-keyed dicts hash in Python code."""
    rows: list[tuple[tuple[Handler, State], ...]] = [()]  # index 0: no state
    for state in State:
        row = table[state]
        if row[TX][0] is not _I:
            raise ValueError(f"{state.name}/TX must have no action")
        rows.append(tuple(row[i] for i in Input))
    return tuple(rows)


_Compiled = tuple[tuple[tuple[Handler, State], ...], ...]
_COMPILED: dict[Mode, _Compiled] = {mode: _compile(t) for mode, t in TRANSITIONS.items()}
_new = tuple.__new__  # builds a named tuple without its Python-level __new__


def transition_table_markdown(mode: Mode) -> str:
    """The transition table of one mode as a Markdown table (for the docs)."""
    names: dict[Handler, str] = {
        _I: "–", _P: "pend ← Re", _F: "Tp,Rp ← Tf,Rf; pend ← Re",
        _C: "C; pend ← Re", _RS: "regular; Tp,Rp ← Tf,Rf; pend ← Re",
        _RR: "regular; clear Tp,Rp,pend",
    }  # fmt: skip
    lines = ["| state | TX | RX | RX_NO |", "|---|---|---|---|"]
    for state, row in TRANSITIONS[mode].items():
        cells = [f"{names[h]} → {nxt.name}" for h, nxt in (row[TX], row[RX], row[RX_NO])]
        lines.append(f"| {state.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
