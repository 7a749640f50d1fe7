"""A neighbour's sequence numbers in the ranging core: duplicates, late frames, restarts."""

from __future__ import annotations

from swarmd.mac import wire
from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.events import DistanceMeasured, NeighborReset
from swarmd.mac.message import MAX_STAMP_AGE, RangingMessage
from swarmd.mac.ranging import REORDER_WINDOW, SwarmRanging

TOF = 640  # ticks, about 3 m


class Pair:
    """Node 1 hears node 2 over an ideal link; node 2's frames can be held back and reordered."""

    def __init__(self) -> None:
        self.a, self.b = SwarmRanging(1), SwarmRanging(2)
        self.t = 0.0
        self.clock = 10**12

    def send(self, node: SwarmRanging) -> tuple[RangingMessage, int]:
        self.t += 0.05
        self.clock += 3_000_000
        msg = node.build_message(self.t)
        node.tx_done(msg.seq, self.clock & TS_MASK, self.t)
        return msg, (self.clock + TOF) & TS_MASK

    def exchange(self, rounds: int) -> None:
        for _ in range(rounds):
            msg, rx = self.send(self.a)
            self.b.receive(msg, rx, self.t)
            msg, rx = self.send(self.b)
            self.a.receive(msg, rx, self.t)

    def table(self) -> tuple[int, float | None]:
        """Node 1's view of node 2: frames received, latest distance."""
        (info,) = self.a.neighbors()
        return info.received, info.distance_m

    def distances(self) -> int:
        return sum(isinstance(e, DistanceMeasured) for e in self.a.events())


def test_a_late_frame_is_dropped_and_the_table_kept() -> None:
    pair = Pair()
    pair.exchange(20)
    assert pair.distances() > 0
    received, distance = pair.table()
    early, rx_early = pair.send(pair.b)
    late, rx_late = pair.send(pair.b)
    pair.a.receive(late, rx_late, pair.t)
    pair.a.receive(early, rx_early, pair.t)  # one frame behind: the medium reordered them
    events = pair.a.events()
    assert not [e for e in events if isinstance(e, NeighborReset)]
    assert pair.a.counters.dropped == {"out-of-order": 1}
    assert pair.table() == (received + 1, distance)
    pair.exchange(3)
    assert pair.distances() == 3  # ranging goes on as if nothing happened


def test_frames_up_to_the_window_behind_are_late_and_beyond_it_a_restart() -> None:
    pair = Pair()
    pair.exchange(REORDER_WINDOW + 10)
    pair.distances()
    newest = pair.b.seq  # the last frame node 1 heard from node 2
    pair.a.receive(RangingMessage(2, newest - REORDER_WINDOW), 5, pair.t)
    assert pair.a.counters.dropped == {"out-of-order": 1}
    pair.a.receive(RangingMessage(2, newest - REORDER_WINDOW - 1), 5, pair.t)
    resets = [e for e in pair.a.events() if isinstance(e, NeighborReset)]
    assert [e.peer for e in resets] == [2]
    assert pair.a.counters.dropped == {"out-of-order": 1}  # a restart is processed, not dropped


def test_a_restarted_neighbour_is_reset_and_ranges_again() -> None:
    pair = Pair()
    pair.exchange(REORDER_WINDOW + 10)
    pair.distances()
    pair.b = SwarmRanging(2)  # back at once: its sequence numbers begin again
    pair.exchange(4)
    resets = [e for e in pair.a.events() if isinstance(e, NeighborReset)]
    assert len(resets) == 1 and pair.a.counters.dropped == {}
    pair.exchange(4)
    assert pair.distances() == 4


def test_a_spoofed_low_sequence_number_no_longer_wipes_a_young_neighbour() -> None:
    """Without authentication, one forged frame a round used to reset the table every round."""
    pair = Pair()
    for _ in range(50):
        pair.exchange(1)
        pair.a.receive(RangingMessage(2, 1), 5, pair.t)
    events = pair.a.events()
    assert not [e for e in events if isinstance(e, NeighborReset)]
    assert sum(isinstance(e, DistanceMeasured) for e in events) >= 45


def test_after_255_messages_without_a_tx_report_the_message_still_encodes() -> None:
    """A stamp more than 255 messages old is left out: the wire cannot carry it."""
    pair = Pair()
    pair.exchange(5)
    for _ in range(MAX_STAMP_AGE):  # a radio that refuses every TX (busy, late, lost)
        pair.t += 0.05
        pair.b.build_message(pair.t)
    msg = pair.b.build_message(pair.t + 0.05)
    assert msg.tx_stamps == ()
    assert wire.decode(wire.encode(msg)).seq == msg.seq
    pair.b.tx_done(msg.seq, pair.clock & TS_MASK, pair.t)
    pair.t += 0.05
    fresh = pair.b.build_message(pair.t)
    assert [s.seq for s in fresh.tx_stamps] == [msg.seq]  # a TX report again: carried again
    assert wire.decode(wire.encode(fresh)).tx_stamps == fresh.tx_stamps


def test_stamps_within_255_messages_are_still_carried() -> None:
    pair = Pair()
    pair.send(pair.b)
    for _ in range(MAX_STAMP_AGE - 1):
        pair.t += 0.05
        pair.b.build_message(pair.t)
    last = pair.b.build_message(pair.t + 0.05)
    assert [last.seq - s.seq for s in last.tx_stamps] == [MAX_STAMP_AGE]
    wire.encode(last)
