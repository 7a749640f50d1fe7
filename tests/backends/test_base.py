"""What every backend shares: TX accounting (PendingTx) and the lead of a delayed TX."""

from __future__ import annotations

from swarmd.backends.base import PendingTx, tx_lead_s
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


def test_clear_fails_everything_and_forgets_the_timeouts() -> None:
    pending = PendingTx()
    pending.add(1, deadline=1.0)
    pending.add(2, deadline=5.0)
    pending.expire(now=2.0)
    assert pending.clear() == [2]
    assert len(pending) == 0 and pending.next_deadline() is None
    assert pending.settle(1) == "unknown-handle"  # a new session: the old handles mean nothing


def test_the_lead_of_a_delayed_tx_counts_across_the_clock_wrap() -> None:
    now = (1 << 40) - TICKS_PER_S // 10  # 0.1 s before the 40-bit clock wraps
    assert tx_lead_s(None, now) == 0.0  # immediate
    assert abs(tx_lead_s((now + 2 * TICKS_PER_S) % (1 << 40), now) - 2.0) < 1e-9
    assert tx_lead_s(now - TICKS_PER_S, now) == 0.0  # already due: no lead
    assert tx_lead_s(now, None) == 0.0 and tx_lead_s(now, None, unknown_s=8.6) == 8.6
