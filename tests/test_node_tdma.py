"""The daemon's TDMA driver (swarmd.node_tdma): radio-clock unwrapping and slot handovers."""

from __future__ import annotations

import itertools

import pytest

from swarmd.mac.dstwr import TS_WRAP
from swarmd.mac.tdma import Cycle, TdmaConfig, TxKind
from swarmd.node_tdma import NodeTdma, RadioClock
from swarmd.sim.clock import TICKS_PER_S


def _ticks(s: float) -> int:
    return round(s * TICKS_PER_S) % TS_WRAP


def test_radio_clock_unwraps_readings_and_places_rx_stamps_near_them() -> None:
    clock = RadioClock()
    before = clock.read(TS_WRAP - 10)
    after = clock.read(5)  # wrapped
    assert after - before == pytest.approx(15 / TICKS_PER_S)
    assert clock.read(2) == pytest.approx(after - 3 / TICKS_PER_S)  # a reading a little behind
    # An RX stamp from just before the wrap is just before the latest reading.
    assert clock.seconds_of(TS_WRAP - 20) == pytest.approx(after - 25 / TICKS_PER_S)
    assert clock.ticks_of(after) == 5


def test_each_slot_is_handed_over_a_lead_ahead_at_its_radio_time() -> None:
    cfg = TdmaConfig(n_slots=4, slot_s=0.01, guard_s=0.0002, listen_frames=0)
    tdma = NodeTdma(2, cfg, lead_s=0.005)
    tx, wait, _ = tdma.due(_ticks(1.0))  # the core starts: frame 0 begins now
    assert tx is None
    assert wait == pytest.approx(0.01 + 0.0002 - 0.005)  # slot 2 of cycle A, a lead early
    tx, wait, _ = tdma.due(_ticks(1.0052))
    assert tx is not None and (tx.slot, tx.cycle, tx.kind) == (2, Cycle.A, TxKind.OWN)
    assert tdma.at_ts(tx) == _ticks(1.0102)
    assert tdma.block(tx)[:1] == bytes([0x10])  # version 1, OWN
    # Alone, it is still joining: its join beacon in the second half of the slot comes next.
    assert wait == pytest.approx(0.005)
    tx, wait, _ = tdma.due(_ticks(1.0102))
    assert tx is not None and tx.kind is TxKind.BEACON and tdma.at_ts(tx) == _ticks(1.0152)
    assert wait == pytest.approx(1.0502 - 0.005 - 1.0102)  # the same slot of cycle B
    tx, wait, new_frame = tdma.due(_ticks(1.0452))
    assert tx is not None and tx.cycle is Cycle.B and not new_frame
    tx, wait, new_frame = tdma.due(_ticks(1.0502))
    assert tx is not None and tx.kind is TxKind.BEACON
    assert wait == pytest.approx(1.08 - 0.005 - 1.0502)  # the next frame start, a lead early
    tx, wait, new_frame = tdma.due(_ticks(1.075))
    assert tx is None and new_frame  # frame 1 was run a lead before its start
    assert tdma.core is not None and tdma.core.frame == 1
    # Alone, it took every free slot at that frame start: slot 1 comes first.
    assert tdma.core.send_slots == {1, 2, 3, 4}
    assert wait == pytest.approx(1.0802 - 0.005 - 1.075)


def test_a_slot_the_loop_reached_too_late_is_dropped_and_counted() -> None:
    cfg = TdmaConfig(n_slots=4, slot_s=0.01, guard_s=0.0002, listen_frames=0)
    tdma = NodeTdma(2, cfg, lead_s=0.005)
    tdma.due(_ticks(1.0))
    tx, _, _ = tdma.due(_ticks(1.0302))  # slot 2 ended 10 ms ago
    assert tx is None and tdma.late_tx == 2  # its own frame at 1.0102 and join beacon at 1.0152


@pytest.mark.parametrize(("stall_s", "missed"), [(0.025, 2), (0.1, 10), (0.3, 30)])
def test_every_slot_a_stalled_loop_slept_through_is_counted(stall_s: float, missed: int) -> None:
    """Not one per late wake-up: a 300 ms stall misses 30 slots, across frames."""
    cfg = TdmaConfig(n_slots=4, slot_s=0.01, guard_s=0.0002, listen_frames=0)

    def run(stall: float) -> tuple[NodeTdma, list[float]]:
        tdma, now, sent, stalled = NodeTdma(2, cfg, lead_s=0.005), 1.0, [], False
        while now < 1.8:
            tx, wait, _ = tdma.due(_ticks(now))
            if tx is not None:
                sent.append(tx.start)
            now += max(wait, 1e-6)
            if stall and not stalled and now >= 1.3:
                now, stalled = now + stall, True
        return tdma, sent

    _, ideal = run(0.0)
    tdma, stalled = run(stall_s)
    assert len(ideal) - len(stalled) == missed
    assert tdma.late_tx == missed


@pytest.mark.parametrize("jump_s", [-2.0, -0.5, 2.0])
def test_a_radio_clock_that_jumps_keeps_the_slots_going(jump_s: float) -> None:
    """A counter reset: the schedule goes on (a jump back used to silence it for |jump|)."""
    cfg = TdmaConfig(n_slots=4, slot_s=0.01, guard_s=0.0002, listen_frames=0)
    tdma = NodeTdma(2, cfg, lead_s=0.005)
    true_s, offset_s = 0.0, 5.0
    sent: list[tuple[float, int]] = []  # (true time of the handover, the TX's radio time)
    while true_s < 4.0:
        radio_s = offset_s + true_s
        tx, wait, _ = tdma.due(_ticks(radio_s))
        if tx is not None:
            sent.append((true_s, tdma.at_ts(tx)))
            # The radio time asked for is in the radio's clock as it reads now: a lead ahead.
            ahead = ((tdma.at_ts(tx) - _ticks(radio_s)) % TS_WRAP) / TICKS_PER_S
            assert 0.0 <= ahead <= 0.0052
        true_s += max(wait, 1e-6)
        if offset_s == 5.0 and true_s >= 1.0:
            offset_s += jump_s
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent)]
    assert max(gaps) < 0.05  # at most the frame's own gaps (80 ms frames, 3 of 4 slots taken)
    assert tdma.clock.jumps == (1 if jump_s < 0 else 0)


def test_node_config_with_tdma_needs_the_slot_count() -> None:
    from swarmd.config import ConfigError, NodeConfig, load

    env = {"SWARMD_NODE__ADDRESS": "3", "SWARMD_MAC": "tdma"}
    with pytest.raises(ConfigError, match=r"tdma\.n_slots"):
        load(NodeConfig, None, environ=env)
    with pytest.raises(ConfigError, match="at least the node's address"):
        load(NodeConfig, None, environ={**env, "SWARMD_TDMA__N_SLOTS": "2"})
    cfg = load(NodeConfig, None, environ={**env, "SWARMD_TDMA__N_SLOTS": "8"})
    assert cfg.mac == "tdma" and cfg.tdma.to_config(8).frame_s == pytest.approx(2 * 8 * 0.003)
