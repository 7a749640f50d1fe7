"""Radio medium: airtime, half-duplex, turnaround, collisions, capture, loss, noise, RX queue."""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping
from heapq import heappop, heappush
from itertools import pairwise
from random import Random
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.sim.medium import (
    CHIP_RATE_HZ,
    LOSS_REASONS,
    ChannelConfig,
    Medium,
    PhyConfig,
    RangingErrorConfig,
    ReceiveQueue,
    Reception,
    RxProcessingConfig,
    Transmission,
)

Pos = Mapping[int, tuple[float, float, float]]
US = 1e-6


def medium(seed: int = 0, **channel: Any) -> Medium:
    """A noise-free medium with the given channel overrides."""
    return Medium(
        PhyConfig(), ChannelConfig(**channel), RangingErrorConfig(sigma_m=0.0), Random(seed)
    )


def line(*xs: float) -> dict[int, tuple[float, float, float]]:
    """Nodes 0, 1, 2, ... on the x axis at the given coordinates."""
    return {i: (x, 0.0, 0.0) for i, x in enumerate(xs)}


def by_rx(recs: list[Reception]) -> dict[int, Reception]:
    return {r.receiver: r for r in recs}


# --------------------------------------------------------------------------- airtime


def test_airtime_hand_value_50_bytes() -> None:
    # SHR (128 + 8) x 508 chips, PHR 21 x 512 chips, data (400 + 2 x 48) x 64 chips.
    phy = PhyConfig()
    assert phy.airtime_chips(50) == 136 * 508 + 21 * 512 + 496 * 64 == 111_584
    assert phy.airtime_s(50) == pytest.approx(223.5256e-6, abs=1e-10)
    # Same value from the data sheet's rounded symbol times (1017.63, 1025.64, 128.21 ns).
    datasheet = 136 * 1017.63e-9 + 21 * 1025.64e-9 + 496 * 128.21e-9
    assert phy.airtime_s(50) == pytest.approx(datasheet, abs=5e-9)


def test_airtime_other_values() -> None:
    phy = PhyConfig()
    assert phy.airtime_s(80) == pytest.approx(254.2949e-6, abs=1e-10)
    assert phy.airtime_s(120) == pytest.approx(301.4744e-6, abs=1e-10)
    assert phy.airtime_s(250) == pytest.approx(459.4231e-6, abs=1e-10)
    assert phy.shr_s() == pytest.approx(136 * 508 / CHIP_RATE_HZ)


def test_airtime_range_for_ranging_frames() -> None:
    # "About 0.2-0.3 ms" for 50-120 B at 6.8 Mb/s, PLEN 128 (120 B is 301.5 us).
    phy = PhyConfig()
    for n in range(50, 121):
        assert 0.2e-3 <= phy.airtime_s(n) <= 0.31e-3


def test_airtime_strictly_increasing_and_rs_blocks() -> None:
    phy = PhyConfig()
    times = [phy.airtime_chips(n) for n in range(1, 1024)]
    assert all(b > a for a, b in pairwise(times))
    # 41 B = 328 bits fits one RS block; 42 B = 336 bits starts a second (+48 parity bits).
    assert phy.airtime_chips(42) - phy.airtime_chips(41) == (8 + 48) * 64


def test_airtime_options() -> None:
    base = PhyConfig()
    assert PhyConfig(data_rate_bps=6.8e6).airtime_s(60) == base.airtime_s(60)
    assert PhyConfig(prf_mhz=16).airtime_s(60) < base.airtime_s(60)
    # PHR at data rate: 21 x 64 chips instead of 21 x 512.
    fast_phr = PhyConfig(phr_rate_bps=6.81e6)
    assert base.airtime_chips(60) - fast_phr.airtime_chips(60) == 21 * (512 - 64)
    slow = PhyConfig(data_rate_bps=850e3, sfd_symbols=16)
    assert slow.airtime_chips(10) == 144 * 508 + 21 * 512 + (80 + 48) * 512


@pytest.mark.parametrize(
    "kwargs",
    [
        {"data_rate_bps": 1e6},
        {"prf_mhz": 32},
        {"preamble_symbols": 100},
        {"sfd_symbols": 12},
        {"phr_rate_bps": 110e3},
    ],
)
def test_phy_rejects_bad_settings(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        PhyConfig(**kwargs)  # type: ignore[arg-type]


def test_airtime_rejects_bad_length() -> None:
    with pytest.raises(ValueError):
        PhyConfig().airtime_s(0)
    with pytest.raises(ValueError):
        PhyConfig().airtime_s(1024)


# ------------------------------------------------------------------ collisions, duplex


def test_overlapping_transmissions_both_lost_at_common_receiver() -> None:
    m = medium()
    pos = line(0.0, 5.0, 10.0)  # 0 and 2 both heard by 1 (and by each other)
    a = m.begin(0, 0.0, 80, pos)
    c = m.begin(2, 100 * US, 80, pos)
    ra, rc = by_rx(m.complete(a)), by_rx(m.complete(c))
    assert ra[1].reason == "collision" and rc[1].reason == "collision"
    assert not ra[1].ok and math.isnan(ra[1].apparent_distance_m)
    # Each sender was itself transmitting during the other's frame.
    assert ra[2].reason == "half-duplex" and rc[0].reason == "half-duplex"


def test_non_overlapping_transmissions_both_received() -> None:
    m = medium(turnaround_s=0.0)
    pos = line(0.0, 5.0, 10.0)
    a = m.begin(0, 0.0, 80, pos)
    c = m.begin(2, a.end, 80, pos)  # touching intervals do not overlap
    ra, rc = m.complete(a), m.complete(c)
    assert all(r.ok for r in ra + rc)
    assert [r.receiver for r in ra] == [1, 2] and [r.receiver for r in rc] == [0, 1]
    assert by_rx(ra)[1].apparent_distance_m == pytest.approx(5.0)


def test_receiver_transmitting_is_half_duplex() -> None:
    m = medium()
    pos = line(0.0, 5.0, 100.0)  # node 2 far away from everybody
    b = m.begin(1, 0.0, 120, pos)
    a = m.begin(0, 50 * US, 50, pos)  # starts while 1 is on air
    assert by_rx(m.complete(b))[0].reason == "half-duplex"
    assert by_rx(m.complete(a))[1].reason == "half-duplex"
    assert m.stats["half-duplex"] == 2 and m.stats["collision"] == 0


def test_turnaround_dead_time_after_own_tx() -> None:
    ta = 20 * US
    for gap, expected in ((ta / 2, "half-duplex"), (ta * 1.01, None)):
        m = medium(turnaround_s=ta)
        pos = line(0.0, 5.0)
        own = m.begin(1, 0.0, 80, pos)
        m.complete(own)
        a = m.begin(0, own.end + gap, 80, pos)
        assert m.complete(a)[0].reason == expected


def test_turnaround_does_not_block_other_receivers() -> None:
    m = medium(turnaround_s=50 * US)
    pos = line(0.0, 5.0, 10.0)
    own = m.begin(1, 0.0, 80, pos)
    m.complete(own)
    a = m.begin(0, own.end + 10 * US, 80, pos)
    got = by_rx(m.complete(a))
    assert got[1].reason == "half-duplex" and got[2].ok


def test_hidden_terminal_and_range() -> None:
    # A=0 at 0 m, B=1 at 20 m, C=2 at 40 m, D=3 at 1 m; range 30 m: A and C cannot hear each other.
    m = medium()
    pos = line(0.0, 20.0, 40.0, 1.0)
    a = m.begin(0, 0.0, 80, pos)
    c = m.begin(2, 30 * US, 80, pos)
    assert set(a.distances) == {1, 3} and set(c.distances) == {1}
    ra, rc = by_rx(m.complete(a)), by_rx(m.complete(c))
    assert ra[1].reason == "collision" and rc[1].reason == "collision"
    assert ra[3].ok and ra[3].distance_m == pytest.approx(1.0)
    assert 2 not in ra and 0 not in rc and 3 not in rc  # out of range: not listed


def test_out_of_range_frame_does_not_interfere() -> None:
    m = medium()
    pos = line(0.0, 5.0, 60.0, 90.0)
    a = m.begin(0, 0.0, 80, pos)
    far = m.begin(3, 10 * US, 80, pos)  # heard only by 2, 30 m away
    assert all(r.ok for r in m.complete(a))
    assert [(r.receiver, r.ok) for r in m.complete(far)] == [(2, True)]


def test_capture_keeps_the_much_stronger_frame() -> None:
    pos = line(0.0, 1.0, 21.0)  # receiver 1: 1 m from node 0, 20 m from node 2 (26 dB)
    for capture, a_ok in ((10.0, True), (30.0, False)):
        m = medium(capture_db=capture)
        a = m.begin(0, 0.0, 80, pos)
        c = m.begin(2, 20 * US, 80, pos)
        assert by_rx(m.complete(a))[1].ok is a_ok
        assert by_rx(m.complete(c))[1].reason == "collision"


def test_capture_needs_margin_over_every_interferer() -> None:
    m = medium(capture_db=6.0)
    pos = line(0.0, 2.0, 30.0, 4.0)  # at 1: node 0 at 2 m, node 2 at 28 m, node 3 at 2 m
    a = m.begin(0, 0.0, 80, pos)
    m.begin(2, 10 * US, 80, pos)
    m.begin(3, 20 * US, 80, pos)
    assert by_rx(m.complete(a))[1].reason == "collision"  # node 3 is as strong as node 0


def test_rx_power_log_distance() -> None:
    ch = ChannelConfig(path_loss_exponent=2.0)
    assert ch.rx_power_dbm(1.0) - ch.rx_power_dbm(10.0) == pytest.approx(20.0)
    assert ch.rx_power_dbm(0.2) == ch.rx_power_dbm(1.0)  # clamped at the 1 m reference


# ------------------------------------------------------------------ PER, random loss


def test_per_monotonic_in_distance() -> None:
    ch = ChannelConfig(per_model="logistic", per_d50_m=20.0, per_width_m=2.0)
    values = [ch.per(d / 10) for d in range(0, 600)]
    assert all(b >= a for a, b in pairwise(values))
    assert ch.per(20.0) == pytest.approx(0.5)
    assert ch.per(0.0) < 1e-4 and ch.per(40.0) > 0.9999
    assert ChannelConfig().per(29.0) == 0.0
    assert ch.per(-1e9) == 0.0 and ch.per(1e9) == 1.0


def test_per_losses_grow_with_distance() -> None:
    m = medium(per_model="logistic", per_d50_m=10.0, per_width_m=1.0)
    pos = line(0.0, 8.0, 10.0, 12.0)
    lost = {1: 0, 2: 0, 3: 0}
    n = 2000
    for k in range(n):
        tx = m.begin(0, k * 1e-3, 50, pos)
        for r in m.complete(tx):
            if not r.ok:
                assert r.reason == "per"
                lost[r.receiver] += 1
    p = {r: lost[r] / n for r in lost}
    assert p[1] < p[2] < p[3]
    assert abs(p[2] - 0.5) < 0.05
    assert abs(p[1] - 1 / (1 + math.exp(2))) < 0.03


def test_loss_prob_statistics() -> None:
    m = medium(loss_prob=0.2)
    pos = {i: (float(i), 0.0, 0.0) for i in range(6)}
    n = 0
    for k in range(2000):
        for r in m.complete(m.begin(k % 6, k * 1e-3, 50, pos)):
            n += 1
            assert r.ok or r.reason == "random-loss"
    rate = m.stats["random-loss"] / n
    sd = math.sqrt(0.2 * 0.8 / n)
    assert abs(rate - 0.2) < 4 * sd
    assert m.stats["ok"] + m.stats["random-loss"] == n == 10_000


# ------------------------------------------------------------------ ranging error


def test_error_mean_and_std() -> None:
    rng = Random(7)
    cfg = RangingErrorConfig(sigma_m=0.05, antenna_delay_bias_m=-0.156)
    xs = [cfg.sample_m(rng) for _ in range(20_000)]
    assert statistics.fmean(xs) == pytest.approx(-0.156, abs=0.002)
    assert statistics.stdev(xs) == pytest.approx(0.05, rel=0.03)


def test_error_nlos_and_outliers() -> None:
    rng = Random(8)
    nlos = RangingErrorConfig(sigma_m=0.0, nlos_prob=0.25, nlos_bias_m=0.3, nlos_spread_m=0.2)
    xs = [nlos.sample_m(rng) for _ in range(20_000)]
    assert min(xs) == 0.0 and all(x == 0.0 or x >= 0.3 for x in xs)
    assert statistics.fmean(xs) == pytest.approx(0.25 * 0.5, abs=0.01)
    assert sum(x > 0 for x in xs) / len(xs) == pytest.approx(0.25, abs=0.015)
    out = RangingErrorConfig(sigma_m=0.0, outlier_prob=0.1, outlier_sigma_m=1.0)
    ys = [out.sample_m(rng) for _ in range(20_000)]
    assert statistics.fmean(y * y for y in ys) == pytest.approx(0.1, abs=0.01)


def test_received_frames_carry_apparent_distance() -> None:
    m = Medium(PhyConfig(), ChannelConfig(), RangingErrorConfig(sigma_m=0.1), Random(3))
    pos = line(0.0, 7.0)
    errs = [
        m.complete(m.begin(0, k * 1e-3, 50, pos))[0].apparent_distance_m - 7.0 for k in range(5000)
    ]
    assert statistics.fmean(errs) == pytest.approx(0.0, abs=0.006)
    assert statistics.stdev(errs) == pytest.approx(0.1, rel=0.05)


# ------------------------------------------------------------------ receive queue


def test_service_time_at_table_points() -> None:
    cfg = RxProcessingConfig()
    for drones, ms in zip((3, 10, 18, 26), (0.346, 0.441, 0.548, 0.662), strict=True):
        assert cfg.service_time_s(drones - 1) == pytest.approx(ms * 1e-3)
    # Between points: linear; beyond: the end segments extended.
    assert cfg.service_time_s(13) == pytest.approx((0.441 + 0.548) / 2 * 1e-3)
    assert cfg.service_time_s(35) == pytest.approx((0.662 + 10 * (0.662 - 0.548) / 8) * 1e-3)
    assert cfg.service_time_s(0) == pytest.approx((0.346 - 2 * 0.095 / 7) * 1e-3)
    assert RxProcessingConfig(cpu_scale=0.5).service_time_s(2) == pytest.approx(0.173e-3)
    assert RxProcessingConfig(table_x_is_drones=False).service_time_s(3) == pytest.approx(0.346e-3)


def test_queue_overflows_exactly_at_queue_len() -> None:
    q = ReceiveQueue(RxProcessingConfig())
    done = [q.offer(0.0, 2) for _ in range(10)]
    assert None not in done
    assert q.offer(0.0, 2) is None
    assert q.pending(0.0) == 10 and q.dropped == 1 and q.accepted == 10
    # The first frame finishes at 0.346 ms; at that instant its slot is free again.
    first = done[0]
    assert first is not None
    assert q.offer(first - 1e-9, 2) is None
    assert q.offer(first, 2) is not None
    assert q.pending(first) == 10


def test_queue_service_and_task_sleep() -> None:
    q = ReceiveQueue(RxProcessingConfig())
    s = RxProcessingConfig().service_time_s(9)  # 0.441 ms
    t0 = q.offer(0.0, 9)
    t1 = q.offer(0.0, 9)
    assert t0 == pytest.approx(s)
    assert t1 == pytest.approx(2 * s + 1e-3)
    assert t1 is not None and q.pending(t1) == 0  # finished at its completion time
    assert q.offer(5e-3, 9) == pytest.approx(5e-3 + s)  # task idle by then: served at once
    q0 = ReceiveQueue(RxProcessingConfig(task_sleep_s=0.0))
    q0.offer(0.0, 9)
    assert q0.offer(0.0, 9) == pytest.approx(2 * s)


def test_queue_small_capacity_and_time_order() -> None:
    q = ReceiveQueue(RxProcessingConfig(queue_len=1, task_sleep_s=0.0))
    done = q.offer(0.0, 2)
    assert done is not None and q.offer(0.0, 2) is None and q.offer(done, 2) is not None
    with pytest.raises(ValueError):
        q.offer(0.0, 2)


# ------------------------------------------------------------------ determinism, memory


_ALL_ERRORS = RangingErrorConfig(sigma_m=0.05, nlos_prob=0.2, outlier_prob=0.05)


def _schedule_run(
    seed: int, *, static: bool = False, errors: RangingErrorConfig = _ALL_ERRORS
) -> list[tuple[object, ...]]:
    place = Random(99)
    pos = {i: (place.uniform(0, 12), place.uniform(0, 12), 0.0) for i in range(8)}
    m = Medium(
        PhyConfig(),
        ChannelConfig(per_model="logistic", per_d50_m=8.0, loss_prob=0.1, capture_db=3.0),
        errors,
        Random(seed),
        static_positions=pos if static else None,
    )
    out: list[tuple[object, ...]] = []
    live: list[Transmission] = []
    t = 0.0
    for k in range(300):
        t += 200 * US
        for tx in [tx for tx in live if tx.end <= t]:
            out.extend(_flat(m.complete(tx)))
            live.remove(tx)
        if all(tx.src != k % 8 for tx in live):
            live.append(m.begin(k % 8, t, 60, None if static else pos))
    for tx in live:
        out.extend(_flat(m.complete(tx)))
    return out


def _flat(recs: list[Reception]) -> list[tuple[object, ...]]:
    return [(r.receiver, r.ok, r.reason, r.distance_m, repr(r.apparent_distance_m)) for r in recs]


def test_same_seed_same_results() -> None:
    a, b, c = _schedule_run(5), _schedule_run(5), _schedule_run(6)
    assert a == b
    assert a != c
    reasons = {r[2] for r in a}
    assert {"collision", "half-duplex", "per", "random-loss", None} <= reasons


@pytest.mark.parametrize(
    "errors", [_ALL_ERRORS, RangingErrorConfig(sigma_m=0.05, antenna_delay_bias_m=-0.156)]
)
def test_static_positions_give_identical_results(errors: RangingErrorConfig) -> None:
    # Per-sender neighbourhoods computed once must not change a single fate or draw.
    assert _schedule_run(5, static=True, errors=errors) == _schedule_run(5, errors=errors)


def test_gaussian_only_errors_draw_exactly_as_sample_m() -> None:
    # complete() draws Gaussian-only noise itself; it must match sample_m draw for draw.
    errors = RangingErrorConfig(sigma_m=0.05, antenna_delay_bias_m=-0.156)
    pos = {i: (0.3 * i, 0.0, 0.0) for i in range(25)}
    m = Medium(PhyConfig(), ChannelConfig(), errors, Random(3))
    reference = Random(3)
    for k in range(40):
        for rec in m.complete(m.begin(k % 25, k * 1e-3, 50, pos)):
            assert rec.ok
            assert rec.apparent_distance_m == rec.distance_m + errors.sample_m(reference)


def test_static_positions_are_copied_and_required() -> None:
    pos = line(0.0, 5.0, 9.0)
    m = Medium(
        PhyConfig(), ChannelConfig(), RangingErrorConfig(sigma_m=0.0), Random(0),
        static_positions=pos,
    )  # fmt: skip
    pos[2] = (100.0, 0.0, 0.0)  # too late: the medium keeps its own copy
    a = m.begin(0, 0.0, 50, None)
    assert dict(a.distances) == {1: 5.0, 2: 9.0}
    assert [(r.receiver, r.ok) for r in m.complete(a)] == [(1, True), (2, True)]
    b = m.begin(1, 1.0, 50, line(0.0, 5.0))  # explicit positions still win
    assert dict(b.distances) == {0: 5.0}
    m.complete(b)
    with pytest.raises(ValueError, match="no position"):
        m.begin(7, 2.0, 50)
    with pytest.raises(ValueError, match="positions are required"):
        medium().begin(0, 0.0, 50)


def test_memory_bounded_after_100k_transmissions() -> None:
    m = medium(loss_prob=0.0)
    pos = line(0.0, 3.0, 6.0)
    pending = None
    t = 0.0
    for k in range(100_000):
        tx = m.begin(k % 3, t, 30, pos)  # each frame overlaps the previous one
        if pending is not None:
            m.complete(pending)
        pending = tx
        t += tx.end - tx.start - 10 * US if k % 2 else 1e-3
        assert m.retained <= 3
    assert pending is not None
    m.complete(pending)
    assert m.in_flight == 0 and m.retained <= 2
    st_ = m.stats
    assert st_["transmissions"] == 100_000
    assert sum(st_[k] for k in ("ok", *LOSS_REASONS)) == 200_000


def test_contract_violations_raise() -> None:
    m = medium()
    pos = line(0.0, 5.0)
    a = m.begin(0, 1.0, 50, pos)
    with pytest.raises(ValueError, match="nondecreasing"):
        m.begin(1, 0.5, 50, pos)
    with pytest.raises(ValueError, match="already transmitting"):
        m.begin(0, 1.0 + 10 * US, 50, pos)
    with pytest.raises(ValueError, match="no position"):
        m.begin(7, 1.0, 50, pos)
    m.complete(a)  # too early: before a.end ...
    with pytest.raises(ValueError, match="already completed"):
        m.complete(a)
    with pytest.raises(ValueError, match="completed before its end"):
        m.begin(1, 1.0 + 10 * US, 50, pos)  # ... detected when an overlapping frame appears


def test_stats_and_transmission_fields() -> None:
    m = medium()
    pos = line(0.0, 5.0, 10.0)
    tx = m.begin(1, 2.0, 64, pos)
    assert (tx.src, tx.start, tx.psdu_bytes) == (1, 2.0, 64)
    assert tx.end == pytest.approx(2.0 + PhyConfig().airtime_s(64))
    assert dict(tx.distances) == {0: 5.0, 2: 5.0}
    with pytest.raises(TypeError):
        tx.distances[0] = 1.0  # type: ignore[index]
    m.complete(tx)
    assert m.stats == {
        "transmissions": 1, "ok": 2, "half-duplex": 0, "collision": 0, "per": 0, "random-loss": 0,
    }  # fmt: skip


# ------------------------------------------------------------------ oracle comparison


def _oracle(
    txs: list[tuple[int, float, float]], pos: Pos, ch: ChannelConfig
) -> list[dict[int, str | None]]:
    """Brute force over all pairs, no pruning: the fate of each tx at each node in range."""
    ratio = None if ch.capture_db is None else 10 ** (ch.capture_db / (10 * ch.path_loss_exponent))
    out = []
    for i, (src, s, e) in enumerate(txs):
        fate: dict[int, str | None] = {}
        for r in sorted(pos):
            d = math.dist(pos[src], pos[r])
            if r == src or d > ch.range_m:
                continue
            reason: str | None = None
            for j, (src2, s2, e2) in enumerate(txs):
                if j != i and src2 == r and s2 < e and s < e2 + ch.turnaround_s:
                    reason = "half-duplex"
            if reason is None:
                for j, (src2, s2, e2) in enumerate(txs):
                    d2 = math.dist(pos[src2], pos[r])
                    if j == i or not (s2 < e and s < e2) or d2 > ch.range_m:
                        continue
                    if ratio is None or max(d2, 1.0) < ratio * max(d, 1.0):
                        reason = "collision"
            fate[r] = reason
        out.append(fate)
    return out


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    nodes=st.integers(2, 7),
    frames=st.integers(1, 40),
    capture=st.sampled_from([None, 3.0, 10.0]),
    turnaround=st.sampled_from([0.0, 16.4e-6, 300e-6]),
)
def test_matches_brute_force_oracle(
    seed: int, nodes: int, frames: int, capture: float | None, turnaround: float
) -> None:
    rnd = Random(seed)
    pos = {i: (rnd.uniform(0, 50), rnd.uniform(0, 10), 0.0) for i in range(nodes)}
    ch = ChannelConfig(capture_db=capture, turnaround_s=turnaround, collision_model="overlap")
    m = Medium(PhyConfig(), ch, RangingErrorConfig(sigma_m=0.0), Random(0))
    # Random starts in order; a node never overlaps its own frames; completion at each end.
    t = 0.0
    busy_until = dict.fromkeys(pos, -1.0)
    plan: list[tuple[int, float, int]] = []  # (src, start, psdu)
    for _ in range(frames):
        t += rnd.choice([0.0, 20e-6, 150e-6, 400e-6, 2e-3])
        src = rnd.randrange(nodes)
        if busy_until[src] > t:
            continue
        psdu = rnd.choice([20, 80, 127])
        busy_until[src] = t + PhyConfig().airtime_s(psdu)
        plan.append((src, t, psdu))
    txs: dict[int, Transmission] = {}
    got: dict[int, dict[int, str | None]] = {}
    ends: list[tuple[float, int]] = []
    for i, (src, start, psdu) in enumerate(plan):
        while ends and ends[0][0] <= start:  # complete every frame that ended by now
            j = heappop(ends)[1]
            got[j] = {r.receiver: r.reason for r in m.complete(txs[j])}
        txs[i] = m.begin(src, start, psdu, pos)
        heappush(ends, (txs[i].end, i))
    while ends:
        i = heappop(ends)[1]
        got[i] = {r.receiver: r.reason for r in m.complete(txs[i])}
    expected = _oracle([(tx.src, tx.start, tx.end) for tx in txs.values()], pos, ch)
    assert [got[i] for i in range(len(plan))] == expected
    assert m.in_flight == 0
