"""SRv2's possible distances: the yardstick of SRv2 over a TDMA schedule with unequal rates."""

from __future__ import annotations

from swarmd.sim.engine import Simulation
from swarmd.sim.scenario import parse_scenario
from swarmd.sim.tdma_ranging import srv2_possible_distances
from swarmd.trace import TraceRecord


def _record(t: float, src: int, seq: int, receivers: tuple[int, ...]) -> TraceRecord:
    rx = dict.fromkeys(receivers, 1)
    return TraceRecord(t=t, src=src, seq=seq, tx_ts=1 + round(t * 1e6), rx=rx)


def test_a_run_of_messages_between_two_own_transmissions_counts_twice_at_most() -> None:
    # A every 100 ms, B every 20 ms (M = 5), everything received, for 1 s.
    records = [_record(i / 10, 1, i + 2, (2,)) for i in range(10)]
    records += [_record(0.01 + i / 50, 2, i + 2, (1,)) for i in range(50)]
    records.sort(key=lambda r: r.t)
    # At A: ten runs of five B messages, two each; at B: every A message alone in its run.
    assert srv2_possible_distances(records) == 10 * 2 + 10
    # A lost message shortens its run: B's first message after every A lost leaves runs of 4.
    lossy = [r if not (r.src == 2 and round((r.t - 0.01) * 50) % 5 == 0) else
             _record(r.t, r.src, r.seq, ()) for r in records]  # fmt: skip
    assert srv2_possible_distances(lossy) == 10 * 2 + 10
    # Equal rates, strictly alternating: one distance per reception.
    alternating = [_record(i / 20, 1 + i % 2, i // 2 + 2, (2 - i % 2,)) for i in range(40)]
    assert srv2_possible_distances(alternating) == 40


def test_the_bound_is_what_srv2_computes_at_a_period_mismatch() -> None:
    """fig10-mismatch's M = 5: SRv2 computes the bound (3 per period of A), no more."""
    sc = parse_scenario(
        {
            "nodes": 2, "duration_s": 20.0, "seed": 3,
            "schedule": {"model": "fixed", "fixed_ms": {1: 100.0, 2: 20.0}},
            "mobility": {"model": "static-grid", "spacing_m": 2.0},
        }
    )  # fmt: skip
    sim = Simulation(sc, seed=3, record_trace=True)
    totals = sim.run()["totals"]
    possible = srv2_possible_distances(sim.trace_records())
    assert possible <= 3 * 20.0 / 0.1 + 3
    assert 0.98 * possible <= totals["distances"]["total"] <= possible


def test_srv2_over_tdma_computes_what_unequal_send_slots_allow() -> None:
    """A multi-hop schedule gives nodes 1 to 8 send slots: the ranging rate is what that
    allows (SRv2's bound), and SRv2 over TDMA computes nearly all of it."""
    sc = parse_scenario(
        {
            "nodes": 20, "duration_s": 5.0, "seed": 1, "mac": "tdma",
            "ranging": {"protocol": "srv2", "k": 4},
            "tdma": {"slot_ms": 3.0, "stop_after_stable_frames": 0},
            "medium": {"channel": {"range_m": 5.0}},
            "mobility": {"model": "static-random", "box_m": [12.0, 12.0, 0.0]},
        }
    )  # fmt: skip
    sim = Simulation(sc, seed=1, record_trace=True)
    result = sim.run()
    totals = result["totals"]
    slots = [len(s) for s in result["schedule"].values()]
    assert max(slots) >= 4 * min(slots)  # unequal rates: the case SRv2 cannot fully use
    possible = srv2_possible_distances(sim.trace_records())
    assert totals["reception_rate"] >= 0.98
    assert possible <= 0.8 * totals["frames_sent_to_peers"]  # the bound caps the rate
    assert 0.95 * possible <= totals["distances"]["total"] <= possible
