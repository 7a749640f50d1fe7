"""DW3000 clock model: wrap, drift, inverse, monotonicity."""

from __future__ import annotations

from fractions import Fraction
from random import Random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmd.mac.dstwr import TICK_S, TS_MASK, TS_WRAP
from swarmd.sim.clock import TICKS_PER_S, NodeClock

WRAP_S = TS_WRAP * TICK_S  # ~17.207 s


def _exact_ticks(clock: NodeClock, t: float) -> int:
    """Reference: the same formula in exact rational arithmetic (round half up)."""
    rate = 1 + Fraction(clock.drift_ppm) / 1_000_000
    value = Fraction(t) * TICKS_PER_S * rate + clock.offset_ticks
    return int((value + Fraction(1, 2)).__floor__()) & TS_MASK


def test_tick_constants() -> None:
    assert TICKS_PER_S == 63_897_600_000
    assert pytest.approx(17.2074, abs=1e-4) == WRAP_S


def test_ideal_clock_reads_true_ticks() -> None:
    clock = NodeClock()
    assert clock.ticks_at(0.0) == 0
    assert clock.ticks_at(1.0) == TICKS_PER_S
    assert clock.ticks_at(1e-9) == 64  # 63.8976 ticks per ns


def test_offset_is_reduced_mod_2_40() -> None:
    assert NodeClock(offset_ticks=TS_WRAP + 5).ticks_at(0.0) == 5
    assert NodeClock(offset_ticks=-1).ticks_at(0.0) == TS_MASK


def test_wraps_every_2_40_ticks() -> None:
    clock = NodeClock(offset_ticks=TS_MASK - 1000)
    before, after = clock.ticks_at(0.0), clock.ticks_at(1000 * TICK_S * 2)
    assert before == TS_MASK - 1000
    assert after == 999  # wrapped past 2^40 - 1
    assert (after - before) % TS_WRAP == 2000
    ideal = NodeClock(offset_ticks=123)
    assert ideal.ticks_at(3.0) == ideal.ticks_at(3.0 + WRAP_S)  # one full wrap later
    assert all(0 <= ideal.ticks_at(t / 7) <= TS_MASK for t in range(0, 400))


def test_drift_over_one_wrap_period() -> None:
    # Over 17.2 s a 10 ppm fast clock gains 10e-6 * 17.2 s = 172 us = ~11 million ticks.
    t = 17.2
    fast, ideal = NodeClock(drift_ppm=10.0), NodeClock()
    gained = fast.ticks_at(t) - ideal.ticks_at(t)
    assert gained == round(10e-6 * t * TICKS_PER_S)
    assert gained == pytest.approx(10e-6 * 17.2 / TICK_S, abs=1)
    slow = NodeClock(offset_ticks=7, drift_ppm=-3.0)
    elapsed = (slow.ticks_at(t) - slow.ticks_at(0.0)) % TS_WRAP
    assert elapsed == round((1 - 3e-6) * t * TICKS_PER_S)


@given(
    offset=st.integers(min_value=-(2**45), max_value=2**45),
    drift=st.floats(min_value=-50.0, max_value=50.0),
    t=st.floats(min_value=-100.0, max_value=36_000.0),
)
def test_matches_exact_arithmetic(offset: int, drift: float, t: float) -> None:
    clock = NodeClock(offset_ticks=offset, drift_ppm=drift)
    assert abs(((clock.ticks_at(t) - _exact_ticks(clock, t) + 1) % TS_WRAP) - 1) <= 1


@given(
    drift=st.floats(min_value=-50.0, max_value=50.0),
    t=st.floats(min_value=0.0, max_value=3.2e7),  # up to a year of a world's uptime
    flight=st.floats(min_value=0.0, max_value=1e-7),  # up to 30 m
)
def test_a_time_of_flight_keeps_tick_precision_at_any_uptime(
    drift: float, t: float, flight: float
) -> None:
    """``after_s`` is added in ticks: added to a float of a year's seconds it would be
    rounded to whole 4 ns steps (about 1 m of flight)."""
    clock = NodeClock(offset_ticks=12345, drift_ppm=drift)
    rate = 1 + Fraction(drift) / 1_000_000
    exact = Fraction(t) + Fraction(flight)
    value = exact * TICKS_PER_S * rate + clock.offset_ticks
    expected = int((value + Fraction(1, 2)).__floor__()) & TS_MASK
    assert abs(((clock.ticks_at(t, flight) - expected + 1) % TS_WRAP) - 1) <= 1


@given(
    offset=st.integers(min_value=0, max_value=TS_MASK),
    drift=st.floats(min_value=-20.0, max_value=20.0),
    near=st.floats(min_value=0.0, max_value=3600.0),
    ahead_ticks=st.integers(min_value=-(2**39) + 10, max_value=2**39 - 10),
)
def test_inverse_round_trip(offset: int, drift: float, near: float, ahead_ticks: int) -> None:
    clock = NodeClock(offset_ticks=offset, drift_ppm=drift)
    target = (clock.ticks_at(near) + ahead_ticks) & TS_MASK
    t = clock.true_time_of(target, near)
    got = clock.ticks_at(t)
    assert abs(((got - target + TS_WRAP // 2) % TS_WRAP) - TS_WRAP // 2) <= 1
    # It picks the wrap nearest `near`: within half a wrap of local time.
    assert abs(t - near) <= WRAP_S / 2 / clock.rate + 1e-6


def test_inverse_for_delayed_tx() -> None:
    clock = NodeClock(offset_ticks=TS_MASK - 10_000, drift_ppm=4.0)
    now = 2.0
    delay = round(0.003 * TICKS_PER_S)  # schedule 3 ms (local) ahead, across the wrap
    target = (clock.ticks_at(now) + delay) & TS_MASK
    t = clock.true_time_of(target, now)
    assert clock.ticks_at(t) == target
    assert t - now == pytest.approx(0.003 / clock.rate, abs=TICK_S)


def test_monotonic_local_elapsed_time() -> None:
    rng = Random(7)
    for _ in range(20):
        clock = NodeClock.random(rng, max_drift_ppm=20.0)
        t, prev = rng.uniform(0, 100), None
        for _ in range(200):
            t += rng.uniform(0.0, 0.05)
            now = clock.ticks_at(t)
            if prev is not None:
                step = (now - prev) % TS_WRAP
                assert step < TICKS_PER_S  # never runs backwards (would be ~2^40)
            prev = now


def test_random_ranges_and_determinism() -> None:
    clocks = [NodeClock.random(Random(s), max_drift_ppm=5.0) for s in range(200)]
    assert all(0 <= c.offset_ticks < TS_WRAP for c in clocks)
    assert all(-5.0 <= c.drift_ppm <= 5.0 for c in clocks)
    assert len({c.offset_ticks for c in clocks}) == 200
    assert NodeClock.random(Random(3)) == NodeClock.random(Random(3))


@pytest.mark.parametrize("drift", [float("nan"), float("inf"), -1e6])
def test_rejects_bad_drift(drift: float) -> None:
    with pytest.raises(ValueError, match="drift_ppm"):
        NodeClock(drift_ppm=drift)


@given(
    offset=st.integers(0, TS_MASK),
    drift=st.floats(-20.0, 20.0),
    t=st.floats(0.0, 1e5),
    target=st.integers(0, TS_MASK),
)
def test_set_to_reads_the_value_asked_for_and_keeps_the_crystal(
    offset: int, drift: float, t: float, target: int
) -> None:
    clock = NodeClock(offset, drift)
    set_clock = clock.set_to(target, t)
    assert set_clock.ticks_at(t) == target
    assert set_clock.drift_ppm == drift
    # From then on it runs as the old one, moved by a constant.
    later = t + 3.7
    moved = (set_clock.ticks_at(later) - clock.ticks_at(later)) & TS_MASK
    assert moved == (target - clock.ticks_at(t)) & TS_MASK


def test_shifted_moves_every_reading_by_the_jump() -> None:
    clock = NodeClock(offset_ticks=TS_MASK - 10, drift_ppm=4.0)
    for jump in (150, -2_000, 16 * TICKS_PER_S // 1000, -(2**39)):
        jumped = clock.shifted(jump)
        assert 0 <= jumped.offset_ticks < TS_WRAP
        for t in (0.0, 1.5, 17.3):
            assert jumped.ticks_at(t) == (clock.ticks_at(t) + jump) & TS_MASK
