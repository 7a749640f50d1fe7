"""SRv1 as the journal paper describes it (seed 002, Procedures 1-5), with the spec's resolutions.

This is not the firmware's ``srv1`` mode (that one is :class:`swarmd.mac.srv2.RangingTable`
in :attr:`~swarmd.mac.srv2.Mode.SRV1`): here a message carries only the sender's
previous TX time, a report is sent only for messages heard since the sender's
last TX, and Tf is simply our last TX. Spec §7 resolutions: all fields start
empty; ComputeS also requires index(Tp) = index(Rp) and index(Tf) = index(Rf).

The table is driven by the same inputs as the SRv2 table, so the node treats
both alike.
"""

from __future__ import annotations

from collections.abc import Callable

from swarmd.mac.dstwr import tof_ticks
from swarmd.mac.events import DistanceMeasured, RangingKind, Timestamps
from swarmd.mac.message import BodyUnit, RangingMessage, Stamp
from swarmd.mac.srv2 import NeighborTable, TableOptions


class PaperSrv1Table(NeighborTable):
    """The seven-timestamp ranging table of seed 002 Table I / IV."""

    __slots__ = ("fresh", "re", "rf", "rp", "rr", "tf", "tp", "tr")

    def __init__(self, peer: int, opts: TableOptions, *, period: float = 0.2) -> None:
        super().__init__(peer, opts, period=period)
        self.tp: Stamp | None = None
        self.rp: Stamp | None = None
        self.tr: Stamp | None = None
        self.rr: Stamp | None = None
        self.tf: Stamp | None = None
        self.rf: Stamp | None = None
        self.re: Stamp | None = None
        #: A message of this neighbour arrived since our last TX (GenerateS reports it).
        self.fresh = False

    def report(self) -> BodyUnit | None:
        """GenerateS: report the latest reception only if it came after our last TX."""
        return self.latest_unit if self.fresh else None

    def on_tx(self, now: float) -> None:
        """Our message reports the latest reception: a later one waits for the next message.

        Cleared here, at the message's making, not at its TX report: a reception
        between the two (the daemon's TX lead is 5 ms) is in neither message otherwise.
        """
        super().on_tx(now)
        self.fresh = False

    def on_tx_done(self, stamp: Stamp) -> None:
        """UpdateTX-S (Procedure 2): every table's Tf becomes our last TX."""
        self.tf = stamp

    def on_message(
        self,
        msg: RangingMessage,
        rx_ts: int,
        now: float,
        my_addr: int,
        lookup_tx: Callable[[int], Stamp | None],
        unwrap: Callable[[int], int],
    ) -> DistanceMeasured | None:
        """UpdateRX-S, UpdateRX-M, then ComputeS (Procedures 3-5)."""
        self.latest_unit = BodyUnit(self.peer, msg.seq, rx_ts)
        self.fresh = True
        self.last_rx_time = now
        # UpdateRX-S: Tr <- carried previous TX, Rf <- report for us, Re <- this reception.
        self.tr = msg.tx_stamps[0] if msg.tx_stamps else None
        unit = msg.report_for(my_addr)
        self.rf = Stamp(unit.rx_ts, unwrap(unit.seq)) if unit is not None else None
        self.re = Stamp(rx_ts, msg.seq)
        # UpdateRX-M: loss and mismatch cases.
        if self.rf is None:
            self.rr, self.tr, self.tf, self.re = self.re, None, None, None
            return None
        if self.tr is None or self.rr is None or self.tr.seq != self.rr.seq:
            self.rp, self.tp, self.rr = self.rf, self.tf, self.re
            self.tr = self.rf = self.tf = self.re = None
            return None
        return self._compute(now, msg.seq)

    def _compute(self, now: float, seq: int) -> DistanceMeasured | None:
        """ComputeS (Procedure 4); an incomplete table computes nothing and shifts nothing."""
        tp, rp, tr, rr, tf, rf, re = self.tp, self.rp, self.tr, self.rr, self.tf, self.rf, self.re
        if tp is None or rp is None or tr is None or rr is None or tf is None or rf is None:
            return None
        if re is None or tp.seq != rp.seq or tf.seq != rf.seq:
            return None
        tof = tof_ticks(tp.ts, rp.ts, tr.ts, rr.ts, tf.ts, rf.ts)
        result = self._distance(
            tof, RangingKind.REGULAR, seq, now,
            Timestamps(tp.ts, rp.ts, tr.ts, rr.ts, tf.ts, rf.ts),
        )  # fmt: skip
        if result is not None:
            self.distance_m = result.distance_m
        self.rp, self.tp, self.rr = rf, tf, re
        self.tr = self.rf = self.tf = self.re = None
        return result
