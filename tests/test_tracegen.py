"""Synthetic delivery-trace generator."""

from __future__ import annotations

import io
import itertools
import math
import statistics
from dataclasses import replace

import pytest

from swarmd.mac.dstwr import SPEED_OF_LIGHT, TICK_S, TS_WRAP
from swarmd.trace import TraceRecord, read_jsonl, write_jsonl
from swarmd.tracegen import TraceGenConfig, generate, generate_detailed, true_tof_ticks

HALF = TS_WRAP // 2


def _centered(x: int) -> int:
    """A 40-bit difference as a signed value in [-2^39, 2^39)."""
    return ((x + HALF) % TS_WRAP) - HALF


def _jsonl(records: list[TraceRecord]) -> str:
    out = io.StringIO()
    write_jsonl(records, out)
    return out.getvalue()


def test_true_tof_ticks() -> None:
    assert true_tof_ticks(0.0) == 0.0
    assert true_tof_ticks(1.0) == pytest.approx(213.14, abs=0.01)
    assert true_tof_ticks(3.0) == pytest.approx(3.0 / SPEED_OF_LIGHT / TICK_S)


def test_deterministic_for_a_seed() -> None:
    cfg = TraceGenConfig(seed=42, tof_noise_m=0.05)
    a, b = generate(cfg), generate(cfg)
    assert a == b
    assert _jsonl(a) == _jsonl(b)
    assert generate(replace(cfg, seed=43)) != a


def test_valid_sorted_and_well_scheduled() -> None:
    cfg = TraceGenConfig(nodes=5, duration_s=5.0, seed=1)
    recs = generate(cfg)
    assert list(read_jsonl(io.StringIO(_jsonl(recs)))) == recs  # passes strict validation
    assert [r.t for r in recs] == sorted(r.t for r in recs)
    assert {r.src for r in recs} == {1, 2, 3, 4, 5}
    for node in range(1, 6):
        mine = [r for r in recs if r.src == node]
        assert [r.seq for r in mine] == list(range(1, len(mine) + 1))
        times = [r.t for r in mine]
        assert 0.0 <= times[0] < cfg.period_max_s
        assert times[-1] < cfg.duration_s
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert min(gaps) >= cfg.period_min_s
        assert max(gaps) <= cfg.period_max_s + 1e-12
        assert len(mine) == pytest.approx(cfg.duration_s / 0.06, rel=0.15)


def test_positions_and_truth() -> None:
    cfg = TraceGenConfig(nodes=6, seed=5, duration_s=1.0)
    gen = generate_detailed(cfg)
    pos = gen.positions
    assert sorted(pos) == [1, 2, 3, 4, 5, 6]
    for a in pos:
        x, y, z = pos[a]
        assert 0 <= x <= 8 and 0 <= y <= 8 and z == 0
        for b in pos:
            if a < b:
                assert 0.5 <= math.dist(pos[a], pos[b]) < 10.0
    for r in gen.records:
        assert r.truth is not None and set(r.truth) == set(pos) - {r.src}
        for dst, d in r.truth.items():
            assert d == math.dist(pos[r.src], pos[dst])


def test_given_positions_are_used() -> None:
    positions = ((0.0, 0.0, 0.0), (3.0, 4.0, 0.0))
    recs = generate(TraceGenConfig(nodes=2, positions=positions, duration_s=0.5))
    assert all(r.truth is not None and r.truth == {3 - r.src: 5.0} for r in recs)


@pytest.mark.parametrize("cap", [0, 1, 3])
def test_loss_run_length_is_capped(cap: int) -> None:
    cfg = TraceGenConfig(nodes=3, duration_s=5.0, loss_prob=0.8, max_consecutive_losses=cap)
    recs = generate(cfg)
    run: dict[tuple[int, int], int] = {}
    longest = 0
    for r in recs:
        for dst in (1, 2, 3):
            if dst == r.src:
                continue
            key = (r.src, dst)
            run[key] = 0 if dst in r.rx else run.get(key, 0) + 1
            longest = max(longest, run[key])
    assert longest == cap  # reached (loss is likely) but never exceeded


def test_loss_probability() -> None:
    recs = generate(TraceGenConfig(nodes=4, duration_s=20.0, loss_prob=0.1, seed=3))
    slots = 3 * len(recs)
    lost = slots - sum(len(r.rx) for r in recs)
    assert lost / slots == pytest.approx(0.1, abs=0.02)
    assert all(not r.rx for r in generate(TraceGenConfig(loss_prob=1.0, duration_s=1.0)))
    assert all(len(r.rx) == 3 for r in generate(TraceGenConfig(loss_prob=0.0, duration_s=1.0)))


def test_rx_tx_consistency_without_drift() -> None:
    # With ideal-rate clocks, rx - tx = (offset_rx - offset_tx) + ToF, up to rounding.
    gen = generate_detailed(TraceGenConfig(max_drift_ppm=0.0, seed=9))
    offsets = {a: c.offset_ticks for a, c in gen.clocks.items()}
    assert all(c.drift_ppm == 0.0 for c in gen.clocks.values())
    checked = 0
    for r in gen.records:
        assert r.tx_ts is not None and r.truth is not None
        for dst, rx in r.rx.items():
            residual = _centered(rx - r.tx_ts - (offsets[dst] - offsets[r.src]))
            assert abs(residual - true_tof_ticks(r.truth[dst])) <= 1.0
            checked += 1
    assert checked > 1000


def test_rx_tx_consistency_with_drift() -> None:
    gen = generate_detailed(TraceGenConfig(seed=11, duration_s=3.0))
    assert len({c.drift_ppm for c in gen.clocks.values()}) == 4
    assert all(abs(c.drift_ppm) <= 10.0 for c in gen.clocks.values())
    for r in gen.records:
        assert r.tx_ts == gen.clocks[r.src].ticks_at(r.t)
        assert r.truth is not None
        for dst, rx in r.rx.items():
            assert rx == gen.clocks[dst].ticks_at(r.t + r.truth[dst] / SPEED_OF_LIGHT)


def test_noise_and_bias_enter_the_rx_stamp() -> None:
    cfg = TraceGenConfig(max_drift_ppm=0.0, tof_noise_m=0.1, range_bias_m=-0.15, seed=2)
    gen = generate_detailed(cfg)
    offsets = {a: c.offset_ticks for a, c in gen.clocks.items()}
    errors_m = []
    for r in gen.records:
        assert r.tx_ts is not None and r.truth is not None
        for dst, rx in r.rx.items():
            tof = _centered(rx - r.tx_ts - (offsets[dst] - offsets[r.src]))
            errors_m.append((tof - true_tof_ticks(r.truth[dst])) * SPEED_OF_LIGHT * TICK_S)
    assert statistics.fmean(errors_m) == pytest.approx(-0.15, abs=0.01)
    assert statistics.stdev(errors_m) == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"nodes": 0},
        {"nodes": 255},
        {"nodes": 2, "positions": ((0.0, 0.0, 0.0),)},
        {"period_min_s": 0.0},
        {"period_min_s": 0.1, "period_max_s": 0.05},
        {"loss_prob": 1.5},
        {"max_consecutive_losses": -1},
        {"tof_noise_m": -0.1},
        {"duration_s": -1.0},
        {"min_separation_m": 10.0},
    ],
)
def test_rejects_bad_config(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        TraceGenConfig(**kwargs)  # type: ignore[arg-type]


def test_impossible_placement_is_reported() -> None:
    with pytest.raises(ValueError, match="cannot place"):
        generate(TraceGenConfig(nodes=10, box_m=(1.0, 1.0, 0.0), min_separation_m=0.9))
