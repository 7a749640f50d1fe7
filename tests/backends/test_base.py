"""What every backend shares: TX accounting (PendingTx) and the lead of a delayed TX."""

from __future__ import annotations

from swarmd.backends.base import PendingTx, RadioClockEstimate, tx_lead_s
from swarmd.sim.clock import TICKS_PER_S


def test_a_confirmation_settles_its_handle_once() -> None:
    pending = PendingTx()
    pending.add(1, deadline=10.0)
    pending.add(2, deadline=12.0)
    assert len(pending) == 2 and pending.next_deadline() == 10.0
    assert pending.settle(1) is None
    assert pending.settle(1) == "unknown-handle"  # a duplicate
    assert pending.settle(99) == "unknown-handle"  # never handed over
    assert len(pending) == 1 and pending.next_deadline() == 12.0


def test_a_confirmation_after_the_timeout_is_late_not_unknown() -> None:
    pending = PendingTx()
    pending.add(1, deadline=10.0)
    pending.add(2, deadline=12.0)
    assert pending.expire(now=11.0) == [1]
    assert pending.expire(now=11.5) == []
    assert pending.settle(1) == "tx-done-late"
    assert pending.settle(1) == "unknown-handle"  # late once; a second copy is unknown
    assert pending.settle(2) is None


def test_only_the_latest_timeouts_are_remembered() -> None:
    pending = PendingTx()
    total = PendingTx.REMEMBER + 10
    for handle in range(total):
        pending.add(handle, deadline=float(handle))
    assert len(pending.expire(now=float(total))) == total
    assert pending.settle(0) == "unknown-handle"  # forgotten: memory is bounded
    assert pending.settle(total - 1) == "tx-done-late"


def test_fail_all_fails_everything_and_a_late_confirmation_is_late() -> None:
    pending = PendingTx()
    pending.add(1, deadline=1.0)
    pending.add(2, deadline=5.0)
    assert pending.expire(now=2.0) == [1]
    assert pending.fail_all() == [2]  # the device went down
    assert len(pending) == 0 and pending.next_deadline() is None
    assert pending.settle(2) == "tx-done-late" and pending.settle(1) == "tx-done-late"
    pending.add(3, deadline=9.0)
    pending.fail_all()
    pending.add(3, deadline=9.0)  # the handle number comes round again: pending, not late
    assert pending.settle(3) is None


def test_the_lead_of_a_delayed_tx_counts_across_the_clock_wrap() -> None:
    now = (1 << 40) - TICKS_PER_S // 10  # 0.1 s before the 40-bit clock wraps
    assert tx_lead_s(None, now) == 0.0  # immediate
    assert abs(tx_lead_s((now + 2 * TICKS_PER_S) % (1 << 40), now) - 2.0) < 1e-9
    assert tx_lead_s(now - TICKS_PER_S, now) == 0.0  # already due: no lead
    assert tx_lead_s(now, None) == 0.0 and tx_lead_s(now, None, unknown_s=8.6) == 8.6


MS = TICKS_PER_S // 1000


def test_the_clock_estimate_keeps_the_least_delayed_reading() -> None:
    clock = RadioClockEstimate()
    base = (1 << 40) - 500 * MS  # wraps half a second in
    for i in range(10):  # readings every 100 ms, delayed 1 ms on the way
        clock.add((base + i * 100 * MS) % (1 << 40), at=i * 0.1 + 0.001)
    truth = (base + round(1.0005 * TICKS_PER_S)) % (1 << 40)
    lag = ((truth - (clock.read(1.0005) or 0) + (1 << 39)) % (1 << 40)) - (1 << 39)
    assert abs(lag - MS) < MS // 100  # 1 ms behind: the link delay
    # One reading delayed 8 ms (behind a long frame on the line) changes nothing.
    clock.add((base + 1000 * MS) % (1 << 40), at=1.008)
    late = ((truth - (clock.read(1.0005) or 0) + (1 << 39)) % (1 << 40)) - (1 << 39)
    assert abs(late - MS) < MS // 100


def test_the_clock_estimate_follows_a_jump_either_way() -> None:
    clock = RadioClockEstimate()
    for i in range(5):
        clock.add(10**12 + i * 100 * MS, at=i * 0.1)
    clock.add(7 * MS, at=0.5)  # the radio reset: its clock starts again near 0
    assert clock.read(0.6) == 107 * MS
    clock.add(10**11, at=0.7)  # a jump forward (another world)
    assert clock.read(0.8) == 10**11 + 100 * MS
    clock.reset()
    assert clock.read(0.9) is None
