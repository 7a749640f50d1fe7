"""Network maps (seed 003 §VI): exact geometry, local maps, merging, the builder, the experiment."""

from __future__ import annotations

import json
import math
import random
from collections.abc import Mapping
from pathlib import Path

import pytest

from swarmd.estimation.maps import (
    LocalMap,
    MapBuilder,
    MapConfig,
    Pair,
    Placement,
    Point,
    Range,
    alignment_error,
    build_local_map,
    fit_transform,
    merge_maps,
    multilaterate,
    pair,
    refine,
    seed_triangle,
    trilaterate,
    width,
)
from swarmd.estimation.reports import read_blocks
from swarmd.mac import wire
from swarmd.mac.message import RangingMessage
from swarmd.sim.experiments import run_experiment
from swarmd.sim.map_experiments import MULTIHOP_LAYOUT, MULTIHOP_RANGE_M, hops, layout_positions

#: Fig. 17's grid: 4 columns x 3 rows, 4 m apart.
GRID = {i + 1: ((i % 4) * 4.0, (i // 4) * 4.0) for i in range(12)}
EXACT = 1e-9


def ranges_of(
    truth: Mapping[int, Point],
    *,
    max_m: float = math.inf,
    noise_m: float = 0.0,
    t: float = 0.0,
    seed: int = 1,
) -> dict[Pair, Range]:
    """Every pair's distance within ``max_m``, with optional Gaussian noise."""
    rng = random.Random(seed)
    out = {}
    for a in truth:
        for b in truth:
            d = math.dist(truth[a], truth[b])
            if a < b and d <= max_m:
                out[(a, b)] = Range(d + rng.gauss(0.0, noise_m), t)
    return out


def transformed(
    points: Mapping[int, Point], angle: float, shift: Point, *, mirror: bool = False
) -> dict[int, Point]:
    """``points`` mirrored (y -> -y) if asked, rotated by ``angle`` and shifted."""
    c, s = math.cos(angle), math.sin(angle)
    out = {}
    for n, (x, y) in points.items():
        y = -y if mirror else y
        out[n] = (c * x - s * y + shift[0], s * x + c * y + shift[1])
    return out


# --- geometry ---------------------------------------------------------------------------------


def test_seed_triangle_is_eq_2() -> None:
    # origin (0, 0), X seed at (4, 0), Y seed truly at (1, 3)
    x, y = seed_triangle(4.0, math.hypot(1, 3), math.hypot(3, 3))
    assert math.dist((x, y), (1.0, 3.0)) < EXACT
    # a flat (noisy) triangle gives y = 0 instead of a NaN
    assert seed_triangle(4.0, 1.0, 5.2)[1] == 0.0
    with pytest.raises(ValueError):
        seed_triangle(0.0, 1.0, 1.0)


def test_trilateration_exact() -> None:
    anchors = [(0.0, 0.0), (5.0, 0.0), (1.0, 4.0)]
    target = (3.3, -2.1)
    got = trilaterate(anchors, [math.dist(a, target) for a in anchors])
    assert math.dist(got, target) < EXACT
    with pytest.raises(ValueError):
        trilaterate([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        trilaterate(anchors[:2], [1.0, 1.0])


def test_multilateration_exact_from_a_poor_start() -> None:
    anchors = [(0.0, 0.0), (6.0, 0.5), (2.0, 5.0), (7.0, 6.0), (-1.0, 3.0)]
    target = (4.2, 2.7)
    distances = [math.dist(a, target) for a in anchors]
    assert math.dist(multilaterate(anchors, distances), target) < EXACT
    assert math.dist(multilaterate(anchors, distances, initial=(-8.0, 9.0)), target) < 1e-7
    with pytest.raises(ValueError):
        multilaterate(anchors[:2], distances[:2])


def test_multilateration_is_least_squares_on_noisy_ranges() -> None:
    """Eq. 3: moving the answer in any direction does not lower the sum of squares."""
    anchors = [(0.0, 0.0), (6.0, 0.5), (2.0, 5.0), (7.0, 6.0)]
    rng = random.Random(3)
    distances = [math.dist(a, (3.0, 2.0)) + rng.gauss(0.0, 0.1) for a in anchors]
    best = multilaterate(anchors, distances)

    def cost(p: Point) -> float:
        return sum((d - math.dist(a, p)) ** 2 for a, d in zip(anchors, distances, strict=True))

    for dx, dy in ((1e-4, 0), (-1e-4, 0), (0, 1e-4), (0, -1e-4)):
        assert cost(best) <= cost((best[0] + dx, best[1] + dy))


def test_refinement_recovers_exact_positions_and_keeps_the_gauge() -> None:
    """Eq. 4 from perturbed starts: origin fixed, X seed on the x axis, exact data -> exact map."""
    truth = {1: (0.0, 0.0), 2: (5.0, 0.0), 3: (1.0, 4.0), 4: (6.0, 5.0), 5: (3.0, -3.0)}
    rng = random.Random(7)
    jitter = {n: (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)) for n in truth}
    start = {n: (x + jitter[n][0], y + jitter[n][1]) for n, (x, y) in truth.items()}
    start[1] = (0.0, 0.0)
    start[2] = (start[2][0], 0.0)
    ranges = {k: r.distance_m for k, r in ranges_of(truth).items()}
    got, residuals = refine(start, ranges, fixed={1: (True, True), 2: (False, True)})
    assert got[1] == (0.0, 0.0) and got[2][1] == 0.0
    for n, p in truth.items():
        assert math.dist(got[n], p) < 1e-7
    assert max(abs(r) for r in residuals.values()) < 1e-7


def test_width_measures_collinearity() -> None:
    assert width([(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)]) == pytest.approx(0.0, abs=EXACT)
    assert width([(0.0, 0.0), (1.0, 0.0)]) == 0.0
    assert width([(0.0, 0.0), (4.0, 0.0), (0.0, 4.0), (4.0, 4.0)]) == pytest.approx(2.0)


# --- local maps -------------------------------------------------------------------------------


def test_local_map_on_exact_data_matches_the_truth() -> None:
    """Every node's map of the grid from all ranges up to 10 m: exact, in its own frame."""
    ranges = ranges_of(GRID, max_m=10.0)
    for origin in GRID:
        m = build_local_map(origin, set(GRID) - {origin}, ranges, 0.0)
        assert m is not None
        assert set(m.positions) == set(GRID)
        assert m.positions[origin] == (0.0, 0.0)
        assert m.positions[m.x_seed][1] == 0.0 and m.positions[m.x_seed][0] > 0
        assert m.positions[m.y_seed][1] > 0
        assert alignment_error(m.positions, GRID).rms_m < 1e-7
        assert m.residual_max_m < 1e-7
        assert m.ranges_used == len(ranges)


def test_local_map_stages() -> None:
    """Nodes ranged by all three references are trilaterated, the others multilaterated."""
    ranges = ranges_of(GRID, max_m=10.0)  # node 1 has no range to 4, 8, 11, 12 (> 10 m)
    m = build_local_map(1, set(GRID) - {1}, ranges, 0.0)
    assert m is not None
    refs = (m.origin, m.x_seed, m.y_seed)
    assert [m.placement[r] for r in refs] == [Placement.ORIGIN, Placement.X_SEED, Placement.Y_SEED]
    for n in set(GRID) - set(refs):
        ranged_all = all(pair(n, r) in ranges for r in refs)
        want = Placement.TRILATERATION if ranged_all else Placement.MULTILATERATION
        assert m.placement[n] is want, n
    assert m.placement[12] is Placement.MULTILATERATION  # 14.4 m from node 1


def test_seeds_follow_the_criteria() -> None:
    """X seed: most common neighbours and farthest; Y seed: far from the origin-X axis."""
    truth = {1: (0.0, 0.0), 2: (2.0, 0.0), 3: (6.0, 0.5), 4: (3.0, 4.0), 5: (3.0, 0.4)}
    m = build_local_map(1, [2, 3, 4, 5], ranges_of(truth), 0.0)
    assert m is not None
    assert m.x_seed == 3  # everyone has 3 common neighbours: the farthest wins
    assert m.y_seed == 4  # 5 is nearly on the 1-3 axis
    # a stale range to node 3 (older than max_range_age_s) makes 3 unusable as a seed
    ranges = ranges_of(truth)
    ranges[(1, 3)] = Range(ranges[(1, 3)].distance_m, -5.0)
    m = build_local_map(1, [2, 3, 4, 5], ranges, 0.0, MapConfig(max_range_age_s=2.0))
    assert m is not None and m.x_seed != 3


def test_stale_and_foreign_ranges_are_ignored() -> None:
    ranges = ranges_of(GRID, max_m=10.0)
    ranges[(1, 2)] = Range(99.0, -10.0)  # wrong and old: must not count
    ranges[(2, 200)] = Range(1.0, 0.0)  # a node that is not a neighbour
    m = build_local_map(1, set(GRID) - {1}, ranges, 0.0)
    assert m is not None and 200 not in m.positions
    assert m.ranges_used == len(ranges_of(GRID, max_m=10.0)) - 1


def test_unplaceable_nodes_are_left_out_and_no_triangle_means_no_map() -> None:
    truth = {1: (0.0, 0.0), 2: (4.0, 0.0), 3: (1.0, 3.0), 4: (9.0, 9.0)}
    ranges = ranges_of(truth)
    del ranges[(1, 4)], ranges[(2, 4)]  # 4 has a single range: it cannot be placed
    m = build_local_map(1, [2, 3, 4], ranges, 0.0)
    assert m is not None and set(m.positions) == {1, 2, 3}
    line = {1: (0.0, 0.0), 2: (1.0, 0.0), 3: (2.0, 0.0), 4: (3.0, 0.0)}
    assert build_local_map(1, [2, 3, 4], ranges_of(line), 0.0) is None
    assert build_local_map(1, [2], ranges_of(truth), 0.0) is None


def test_noisy_local_map_error() -> None:
    """0.05 m range noise on the grid: the refined map is within a few cm of the truth."""
    ranges = ranges_of(GRID, max_m=10.0, noise_m=0.05, seed=11)
    m = build_local_map(1, set(GRID) - {1}, ranges, 0.0)
    assert m is not None
    err = alignment_error(m.positions, GRID)
    assert err.rms_m < 0.05
    assert 0.02 < m.residual_rms_m < 0.07  # the residuals reflect the noise


def test_noisy_multihop_maps_keep_every_neighbour() -> None:
    """20 cm noise, 40 draws: every local map holds every node its owner ranges with.

    A thin reference triangle plus noise can misplace a trilaterated anchor enough to make
    the anchors of a whole group look collinear; the builder refines and looks again (before
    it did, 3 of these 480 maps lost a group).
    """
    truth = dict(MULTIHOP_LAYOUT)
    for seed in range(40):
        ranges = ranges_of(truth, max_m=MULTIHOP_RANGE_M, noise_m=0.2, seed=seed)
        for origin in truth:
            around = {n for n in truth if math.dist(truth[n], truth[origin]) <= MULTIHOP_RANGE_M}
            m = build_local_map(origin, around - {origin}, ranges, 0.0)
            assert m is not None and set(m.positions) == around, (seed, origin)


# --- merging and alignment ------------------------------------------------------------------


def local_map(origin: int, positions: Mapping[int, Point]) -> LocalMap:
    nodes = sorted(positions)
    return LocalMap(
        origin, nodes[0], nodes[1], positions, {}, ranges_used=0,
        residual_rms_m=0.0, residual_max_m=0.0, t=0.0,
    )  # fmt: skip


def test_fit_transform_exact_rotation_and_reflection() -> None:
    pts = {1: (0.0, 0.0), 2: (4.0, 0.0), 3: (1.0, 3.0), 4: (5.0, 4.0)}
    moved = transformed(pts, 1.1, (3.0, -2.0))
    t = fit_transform(pts, moved)
    assert not t.reflected and t.rms_m < EXACT
    assert math.dist(t.apply(pts[4]), moved[4]) < EXACT
    mirrored = transformed(pts, -2.5, (-7.0, 1.0), mirror=True)
    t = fit_transform(pts, mirrored)
    assert t.reflected and t.rms_m < EXACT
    a, b, c, d = t.rotation
    assert a * d - b * c == pytest.approx(-1.0)
    # without reflection the mirrored map cannot be fitted
    assert fit_transform(pts, mirrored, allow_reflection=False).rms_m > 0.5
    with pytest.raises(ValueError):
        fit_transform({1: (0.0, 0.0)}, {1: (0.0, 0.0)})


def test_alignment_error_is_zero_on_exact_data() -> None:
    err = alignment_error(transformed(GRID, 0.7, (10.0, -3.0), mirror=True), GRID)
    assert err.nodes == 12 and err.reflected
    assert err.rms_m < EXACT and err.max_m < EXACT
    shifted = dict(GRID)
    shifted[5] = (GRID[5][0] + 0.3, GRID[5][1])
    assert alignment_error(shifted, GRID).max_m > 0.2


def test_merging_exact_maps_including_a_reflected_one() -> None:
    """Maps in other frames (one mirrored) merge into ours with no error; chains grow the map."""
    truth = layout_positions("multihop")
    own = local_map(1, {n: truth[n] for n in (1, 2, 3, 4, 5, 6)})
    # neighbour 5's map: groups A-C, rotated and mirrored (as a Y seed on the other side does)
    m5 = transformed({n: truth[n] for n in range(1, 10)}, 2.0, (4.0, 1.0), mirror=True)
    # node 8's map: groups B-D, shares only B with us; C comes in with 5's map
    m8 = transformed({n: truth[n] for n in range(4, 13)}, -0.6, (-3.0, 8.0))
    # a map sharing only two nodes is not merged
    m2 = transformed({1: truth[1], 2: truth[2], 50: (30.0, 30.0)}, 0.3, (0.0, 0.0))
    merged = merge_maps(own, {5: m5, 8: m8, 2: m2})
    assert set(merged.positions) == set(truth)
    assert alignment_error(merged.positions, truth).max_m < 1e-7
    for n in own.positions:
        assert merged.positions[n] == own.positions[n]  # our own nodes keep their coordinates
    steps = {m.source: m for m in merged.merges}
    assert set(steps) == {5, 8}
    assert steps[5].transform.reflected and not steps[8].transform.reflected
    assert steps[5].added == (7, 8, 9)
    assert steps[8].added == (10, 11, 12)
    # 5's map shares six nodes with ours and 8's only three, so 5 goes first; after it, 8's
    # shares six (groups B and C, C placed by 5's map)
    assert merged.merges[0].source == 5
    assert steps[8].common == 6


def test_merge_needs_spread_common_nodes() -> None:
    own = local_map(1, {1: (0.0, 0.0), 2: (1.0, 0.0), 3: (2.0, 0.0), 4: (0.0, 5.0)})
    collinear = {1: (0.0, 0.0), 2: (1.0, 0.0), 3: (2.0, 0.0), 9: (1.0, 1.0)}
    assert merge_maps(own, {7: collinear}).merges == ()
    assert merge_maps(own, {7: collinear}, min_width_m=0.0).merges != ()


# --- the builder over the wire ----------------------------------------------------------------


def exchange(
    truth: Mapping[int, Point], hear_m: float, range_m: float, rounds: int, free: int = 248
) -> tuple[dict[int, MapBuilder], float]:
    """Builders over encoded messages: heard within ``hear_m``, exact distances within ``range_m``.

    Returns the builders and the time of the last message.
    """
    builders = {a: MapBuilder(a) for a in truth}
    seq = dict.fromkeys(truth, 0)
    t = 0.0
    for _ in range(rounds):
        for a in truth:
            t += 0.005
            seq[a] += 1
            if seq[a] % 10 == 0:
                builders[a].update(t)
            frame = wire.encode(RangingMessage(a, seq[a], extensions=builders[a].outgoing(t, free)))
            for b in truth:
                d = math.dist(truth[a], truth[b])
                if b != a and d <= hear_m:
                    assert builders[b].incoming(wire.decode(frame), t) == ()
                    if d <= range_m:
                        builders[b].add_distance(a, d, t)
    return builders, t


def test_builders_map_the_grid_from_what_they_hear() -> None:
    """Everyone hears everyone but ranges only up to 10 m: every local map still has all 12."""
    builders, t = exchange(GRID, hear_m=100.0, range_m=10.0, rounds=40)
    for a, b in builders.items():
        update = b.update(t)
        assert update.local is not None and update.merged is not None
        assert set(update.local.positions) == set(GRID), a
        assert alignment_error(update.local.positions, GRID).rms_m < 0.01  # cm quantisation


def test_builders_merge_across_hops() -> None:
    """Multi-hop layout: local maps hold one hop, merged maps two; middle nodes get everyone."""
    truth = dict(MULTIHOP_LAYOUT)
    h = hops(truth, MULTIHOP_RANGE_M)
    assert max(max(v.values()) for v in h.values()) == 3
    builders, t = exchange(truth, MULTIHOP_RANGE_M, MULTIHOP_RANGE_M, rounds=40)
    sizes = {}
    for a, b in builders.items():
        update = b.update(t)
        assert update.local is not None and update.merged is not None
        assert set(update.local.positions) == {n for n, k in h[a].items() if k <= 1}
        assert set(update.merged.positions) == {n for n, k in h[a].items() if k <= 2}
        assert alignment_error(update.merged.positions, truth).rms_m < 0.01
        sizes[a] = len(update.merged.positions)
    assert sizes == {a: 9 if a in (1, 2, 3, 10, 11, 12) else 12 for a in truth}


def test_builder_forgets_what_is_old() -> None:
    builders, t = exchange(GRID, hear_m=100.0, range_m=10.0, rounds=20)
    b = builders[1]
    assert b.update(t).local is not None
    late = b.update(60.0)
    assert late.local is None and late.merged is None
    assert b.neighbours(60.0) == frozenset() and b.neighbour_maps(60.0) == {}


def test_a_builder_that_can_no_longer_map_stops_sending_its_last_map() -> None:
    """Receivers stamp a map fresh on arrival: an old one re-sent would never time out."""
    builders, t = exchange(GRID, hear_m=100.0, range_m=10.0, rounds=20)
    b = builders[1]
    assert b.update(t).local is not None
    assert read_blocks(RangingMessage(1, 1, extensions=b.outgoing(t, 248)))[1] is not None
    for late in (60.0, 600.0):
        assert b.update(late).local is None
        assert b.outgoing(late, 248) == ()
    receiver = MapBuilder(9)
    receiver.incoming(RangingMessage(1, 99, extensions=b.outgoing(600.0, 248)), 600.0)
    assert receiver.neighbour_maps(600.0) == {}
    # Once it can map again, it publishes the new map.
    for k, r in builders[2]._ranges.items():
        b._store(k, Range(r.distance_m, 700.0))
    for p in GRID:
        if p != 1 and math.dist(GRID[1], GRID[p]) <= 10.0:
            b.add_distance(p, math.dist(GRID[1], GRID[p]), 700.0)
    assert b.update(700.0).local is not None
    assert read_blocks(RangingMessage(1, 2, extensions=b.outgoing(700.0, 248)))[1] is not None


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan])
def test_a_zero_min_width_is_refused(bad: float) -> None:
    """Width 0 admits a flat reference triangle, and trilateration on it has no solution."""
    with pytest.raises(ValueError, match="min_width_m"):
        MapConfig(min_width_m=bad)


def test_a_flat_reference_triangle_is_never_used() -> None:
    """Noisy ranges violating the triangle inequality (1.9 + 2.0 < 4.0) give a flat Y seed."""
    ranges = {
        pair(1, 2): Range(4.0, 0.0), pair(1, 3): Range(1.9, 0.0), pair(2, 3): Range(2.0, 0.0),
        pair(1, 4): Range(2.5, -1.0), pair(2, 4): Range(2.5, -1.0), pair(3, 4): Range(1.5, -1.0),
        pair(3, 5): Range(1.0, 0.0),
    }  # fmt: skip
    m = build_local_map(1, [2, 3, 4, 5], ranges, 0.0, MapConfig(min_width_m=1e-9))
    assert m is not None and (m.x_seed, m.y_seed) == (2, 4)


# --- the experiment, small ---------------------------------------------------------------------


def test_network_map_experiment_quick(tmp_path: Path) -> None:
    path = run_experiment("network-map", tmp_path, runs=1, seed=1, quick=True, progress=False)
    assert (tmp_path / "network-map.png").stat().st_size > 10_000
    doc = json.loads(path.read_text())
    rows = doc["rows"]
    summary = {(r["layout"], r["noise_m"]): r for r in rows if r["node"] == "all"}
    assert set(summary) == {("grid", 0.05), ("grid", 0.1), ("multihop", 0.05), ("multihop", 0.1)}
    for (layout, noise), r in summary.items():
        assert r["rejected_blocks"] == 0
        assert r["local_built"] == 1.0
        assert abs(r["distance_std_m"] - noise) < 0.3 * noise  # the noise level is per distance
        assert r["local_rms_m"] < noise and r["merged_rms_m"] < 1.2 * noise, (layout, noise)
    for layout in ("grid", "multihop"):
        assert summary[(layout, 0.1)]["local_rms_m"] > 1.4 * summary[(layout, 0.05)]["local_rms_m"]
    for r in rows:
        if r["node"] == "all":
            continue
        # every node's maps hold what it can reach: one hop locally, two hops merged
        assert r["local_nodes"] == r["expected_local_nodes"], r
        assert r["merged_nodes"] == r["expected_merged_nodes"], r
    multihop = [r for r in rows if r["layout"] == "multihop" and r["node"] != "all"]
    assert {r["expected_merged_nodes"] for r in multihop} == {9, 12}
