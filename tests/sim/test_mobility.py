"""Mobility models: layouts, random waypoint, seed 000 scenarios, CSV replay."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from random import Random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.sim.mobility import (
    ApproachRetreat,
    Mobility,
    RandomWaypoint,
    RotatingFormation,
    Static,
    Trajectory,
    distance,
    finite_difference_velocity,
)


def _norm(v: tuple[float, float, float]) -> float:
    return math.hypot(*v)


def _assert_velocity_matches_difference(m: Mobility, addr: int, t: float) -> None:
    """Analytical velocity against a central difference (caller avoids kinks)."""
    fd = finite_difference_velocity(m, addr, t, dt=1e-6)
    assert m.velocity(addr, t) == pytest.approx(fd, abs=1e-5)


# -- Static ---------------------------------------------------------------------------


def test_grid_layout_and_spacing() -> None:
    g = Static.grid(10, spacing_m=2.5, height_m=1.0, first_address=3)
    assert g.addresses == tuple(range(3, 13))
    # ceil(sqrt(10)) == 4 per row: rows of 4, 4, 2.
    assert g.position(3, 0.0) == (0.0, 0.0, 1.0)
    assert g.position(6, 0.0) == (7.5, 0.0, 1.0)
    assert g.position(7, 0.0) == (0.0, 2.5, 1.0)
    assert g.position(12, 0.0) == (2.5, 5.0, 1.0)
    dists = [distance(g, a, b, 0.0) for a, b in itertools.combinations(g.addresses, 2)]
    assert min(dists) == pytest.approx(2.5)
    assert g.velocity(5, 7.0) == (0.0, 0.0, 0.0)
    assert g.position(5, 0.0) == g.position(5, 1e6)


@pytest.mark.parametrize(("n", "cols"), [(1, 1), (4, 2), (5, 3), (9, 3), (10, 4)])
def test_grid_columns_are_ceil_sqrt(n: int, cols: int) -> None:
    g = Static.grid(n, 1.0)
    xs = {g.position(a, 0.0)[0] for a in g.addresses}
    assert len(xs) == cols


def test_random_box_deterministic_and_inside() -> None:
    a = Static.random_box(20, (5.0, 4.0, 2.0), Random(7))
    b = Static.random_box(20, (5.0, 4.0, 2.0), Random(7))
    c = Static.random_box(20, (5.0, 4.0, 2.0), Random(8))
    assert a == b
    assert a != c
    for addr in a.addresses:
        x, y, z = a.position(addr, 0.0)
        assert 0.0 <= x <= 5.0 and 0.0 <= y <= 4.0 and 0.0 <= z <= 2.0


def test_random_box_min_separation() -> None:
    s = Static.random_box(15, (4.0, 4.0, 0.0), Random(3), min_separation_m=0.7)
    for a, b in itertools.combinations(s.addresses, 2):
        assert distance(s, a, b, 0.0) >= 0.7
    assert {s.position(a, 0.0)[2] for a in s.addresses} == {0.0}


def test_random_box_impossible_separation_is_refused() -> None:
    with pytest.raises(ValueError, match="impossible"):
        Static.random_box(3, (1.0, 0.0, 0.0), Random(1), min_separation_m=0.6)
    with pytest.raises(ValueError, match="impossible"):
        Static.random_box(100, (1.0, 1.0, 1.0), Random(1), min_separation_m=0.5)
    # Allowed by volume but jammed in practice: a clear give-up message.
    with pytest.raises(ValueError, match="could not place"):
        Static.random_box(
            3, (1.0, 0.0, 0.0), Random(1), min_separation_m=0.5, max_attempts_per_node=5
        )


def test_static_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        Static({0: (0.0, 0.0, 0.0)})
    with pytest.raises(ValueError):
        Static({1: (math.nan, 0.0, 0.0)})
    with pytest.raises(ValueError):
        Static.grid(254, 1.0, first_address=2)
    s = Static({1: (1.0, 2.0, 3.0)})
    with pytest.raises(KeyError):
        s.position(2, 0.0)
    with pytest.raises(ValueError):
        s.position(1, -1.0)
    with pytest.raises(ValueError):
        s.position(1, math.nan)


# -- Random waypoint ------------------------------------------------------------------

BOX = (10.0, 8.0, 3.0)


def _rwp(seed: int = 42) -> RandomWaypoint:
    return RandomWaypoint(5, BOX, Random(seed), speed_range_m_s=(0.5, 1.5), pause_s=(0.0, 2.0))


def test_random_waypoint_stays_in_box_and_speed_in_range() -> None:
    m = _rwp()
    dt = 0.05
    moving = 0
    for addr in m.addresses:
        prev = m.position(addr, 0.0)
        for k in range(1, 2001):
            t = k * dt
            p = m.position(addr, t)
            assert all(0.0 <= c <= hi for c, hi in zip(p, BOX, strict=True))
            assert math.dist(p, prev) <= 1.5 * dt + 1e-9
            speed = _norm(m.velocity(addr, t))
            assert speed == 0.0 or 0.5 - 1e-9 <= speed <= 1.5 + 1e-9
            moving += speed > 0.0
            prev = p
    assert moving > 1000  # it does move, not only pause


def test_random_waypoint_velocity_is_derivative() -> None:
    m = _rwp()
    for t in (0.7, 3.3, 12.1, 40.0, 77.7):
        for addr in m.addresses:
            _assert_velocity_matches_difference(m, addr, t)


def test_random_waypoint_deterministic() -> None:
    times = [0.0, 0.5, 3.0, 17.0, 120.0]
    a, b, c = _rwp(1), _rwp(1), _rwp(2)
    pa = [a.position(n, t) for n in a.addresses for t in times]
    assert pa == [b.position(n, t) for n in b.addresses for t in times]
    assert pa != [c.position(n, t) for n in c.addresses for t in times]


def test_random_waypoint_query_order_and_other_nodes_do_not_matter() -> None:
    times = [k * 0.37 for k in range(400)]
    ref = _rwp()
    expected = {(n, t): ref.position(n, t) for n in ref.addresses for t in times}

    # Other nodes queried far ahead first, then random access in shuffled order.
    m = _rwp()
    m.position(1, 500.0)
    m.position(4, 300.0)
    shuffled = [(n, t) for n in m.addresses for t in times]
    Random(5).shuffle(shuffled)
    assert {(n, t): m.position(n, t) for n, t in shuffled} == expected

    # The same addresses listed in another order: seeds go by ascending address.
    listed = RandomWaypoint([5, 3, 1, 2, 4], BOX, rng=Random(42))
    assert all(listed.position(n, t) == p for (n, t), p in expected.items())


def test_random_waypoint_starts_with_pause_and_uniform_start() -> None:
    m = RandomWaypoint(200, (4.0, 4.0, 0.0), rng=Random(9), pause_s=(1.0, 1.0))
    starts = [m.position(a, 0.0) for a in m.addresses]
    assert all(m.velocity(a, 0.5) == (0.0, 0.0, 0.0) for a in m.addresses)
    assert all(m.position(a, 0.99) == starts[i] for i, a in enumerate(m.addresses))
    mean_x = sum(p[0] for p in starts) / len(starts)
    assert mean_x == pytest.approx(2.0, abs=0.3)


def test_random_waypoint_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        RandomWaypoint(3, BOX, rng=Random(1), speed_range_m_s=(0.0, 1.0))
    with pytest.raises(ValueError):
        RandomWaypoint(3, BOX, rng=Random(1), pause_s=(2.0, 1.0))
    with pytest.raises(ValueError):
        RandomWaypoint([1, 1], BOX, rng=Random(1))
    with pytest.raises(ValueError):
        RandomWaypoint(3, (0.0, 0.0, 0.0), rng=Random(1), pause_s=(0.0, 0.0))
    with pytest.raises(KeyError):
        _rwp().position(9, 1.0)


# -- Approach / retreat (seed 000 Fig. 11-12) -----------------------------------------


def test_approach_retreat_triangle_wave() -> None:
    m = ApproachRetreat(near_m=1.0, far_m=3.0, speed_m_s=0.5)
    assert m.period_s == pytest.approx(8.0)
    assert distance(m, 1, 2, 0.0) == pytest.approx(3.0)
    assert distance(m, 1, 2, 4.0) == pytest.approx(1.0)
    assert distance(m, 1, 2, 8.0) == pytest.approx(3.0)
    assert distance(m, 1, 2, 2.0) == pytest.approx(2.0)
    assert distance(m, 1, 2, 6.0) == pytest.approx(2.0)
    assert m.position(1, 5.0) == (0.0, 0.0, 1.0)
    dt = 0.01
    for k in range(3000):
        t = k * dt
        d = distance(m, 1, 2, t)
        assert 1.0 - 1e-9 <= d <= 3.0 + 1e-9
        slope = (distance(m, 1, 2, t + dt) - d) / dt
        turning = min(t % 4.0, 4.0 - t % 4.0) < 2 * dt
        if not turning:
            assert abs(slope) == pytest.approx(0.5, abs=1e-6)
            assert m.closing(t) == (slope < 0)
            assert m.radial_speed(t) == pytest.approx(slope, abs=1e-6)
            _assert_velocity_matches_difference(m, 2, t)


def test_approach_retreat_start_near() -> None:
    m = ApproachRetreat(a=7, b=3, start="near", near_m=0.5, far_m=2.5)
    assert m.addresses == (3, 7)
    assert distance(m, 7, 3, 0.0) == pytest.approx(0.5)
    assert not m.closing(0.0)
    assert m.closing(2.0)  # reached far at t = 2 and turns back
    assert m.velocity(3, 1.0) == (1.0, 0.0, 0.0)
    assert m.velocity(7, 1.0) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        ApproachRetreat(near_m=3.0, far_m=1.0)
    with pytest.raises(KeyError):
        m.position(1, 0.0)


# -- Rotating formation (seed 000 Fig. 14) --------------------------------------------


@pytest.mark.parametrize("n", [2, 5, 8, 9, 14])
def test_rotating_formation_is_rigid(n: int) -> None:
    m = RotatingFormation(n=n, side_m=2.0, angular_speed_rad_s=0.3, height_m=1.0)
    assert m.addresses == tuple(range(1, n + 1))
    pairs = list(itertools.combinations(m.addresses, 2))
    d0 = [distance(m, a, b, 0.0) for a, b in pairs]
    assert min(d0) > 0.1  # no two drones on the same spot
    for t in (0.0, 1.0, 3.7, 10.0, 100.0):
        assert m.position(1, t) == (0.0, 0.0, 1.0)
        assert m.velocity(1, t) == (0.0, 0.0, 0.0)
        assert [distance(m, a, b, t) for a, b in pairs] == pytest.approx(d0, abs=1e-12)
        for addr in m.addresses[1:]:
            x, y, z = m.position(addr, t)
            assert z == 1.0
            # Speed is omega * radius, tangential.
            vx, vy, _ = m.velocity(addr, t)
            assert math.hypot(vx, vy) == pytest.approx(0.3 * math.hypot(x, y))
            assert vx * x + vy * y == pytest.approx(0.0, abs=1e-12)
            _assert_velocity_matches_difference(m, addr, t + 0.5)


def test_rotating_formation_layout_and_rotation() -> None:
    m = RotatingFormation(n=9, side_m=2.0, angular_speed_rad_s=math.pi / 2)
    ring = [m.position(a, 0.0)[:2] for a in m.addresses[1:]]
    corners = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
    mids = [(0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 0.0)]
    assert ring == corners + mids
    # A quarter turn after one second: the corner at (1, 1) is at (-1, 1).
    assert m.position(2, 1.0)[:2] == pytest.approx((-1.0, 1.0))
    # Beyond 8 perimeter drones: all on the square's perimeter, evenly spread.
    big = RotatingFormation(n=13, side_m=2.0)
    for a in big.addresses[1:]:
        x, y, _ = big.position(a, 0.0)
        assert max(abs(x), abs(y)) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        RotatingFormation(n=1)


# -- Trajectory replay ----------------------------------------------------------------


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "traj.csv"
    path.write_text(text, encoding="utf-8")
    return path


def test_trajectory_interpolation_and_clamping() -> None:
    tr = Trajectory({2: [(3.0, 2.0, 0.0, 1.0), (1.0, 0.0, 0.0, 1.0)], 1: [(0.0, 5.0, 5.0, 5.0)]})
    assert tr.addresses == (1, 2)
    assert tr.position(2, 2.0) == pytest.approx((1.0, 0.0, 1.0))
    assert tr.position(2, 1.5) == pytest.approx((0.5, 0.0, 1.0))
    assert tr.position(2, 0.0) == (0.0, 0.0, 1.0)  # held before the first sample
    assert tr.position(2, 9.0) == (2.0, 0.0, 1.0)  # held after the last one
    assert tr.velocity(2, 2.0) == pytest.approx((1.0, 0.0, 0.0))
    assert tr.velocity(2, 0.5) == (0.0, 0.0, 0.0)
    assert tr.velocity(2, 3.0) == (0.0, 0.0, 0.0)
    assert tr.position(1, 100.0) == (5.0, 5.0, 5.0)
    with pytest.raises(ValueError, match="duplicate"):
        Trajectory({1: [(1.0, 0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)]})
    with pytest.raises(ValueError):
        Trajectory({255: [(1.0, 0.0, 0.0, 0.0)]})


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0, 100, allow_nan=False),
            st.floats(-10, 10, allow_nan=False),
            st.floats(-10, 10, allow_nan=False),
            st.floats(-10, 10, allow_nan=False),
        ),
        min_size=1,
        max_size=10,
        unique_by=lambda s: s[0],
    ),
    st.floats(0, 120, allow_nan=False),
)
def test_trajectory_hits_samples_and_stays_in_their_hull(
    samples: list[tuple[float, float, float, float]], t: float
) -> None:
    tr = Trajectory({1: samples})
    for ts, *p in samples:
        assert tr.position(1, ts) == pytest.approx(tuple(p))
    x, y, z = tr.position(1, t)
    for c, k in ((x, 1), (y, 2), (z, 3)):
        assert min(s[k] for s in samples) - 1e-9 <= c <= max(s[k] for s in samples) + 1e-9


def test_trajectory_csv_round_trip(tmp_path: Path) -> None:
    src = RandomWaypoint(3, BOX, rng=Random(11))
    rec = Trajectory.record(src, [k * 0.1 for k in range(101)])
    path = tmp_path / "rec.csv"
    rec.to_csv(path)
    assert path.read_text().splitlines()[0] == "t,node,x,y,z"
    back = Trajectory.from_csv(path)
    assert back.addresses == (1, 2, 3)
    for addr in back.addresses:
        assert back.samples(addr) == rec.samples(addr)
        assert back.position(addr, 5.0) == src.position(addr, 5.0)
        assert back.position(addr, 5.05) == pytest.approx(src.position(addr, 5.05), abs=0.1)


def test_trajectory_csv_rows_in_any_order(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "t,node,x,y,z\n2.0,1,2,0,0\n\n0,2, 1, 1, 1\n0.0,1,0,0,0\n1.0,2,3,1,1\n",
    )
    tr = Trajectory.from_csv(path)
    assert tr.position(1, 1.0) == pytest.approx((1.0, 0.0, 0.0))
    assert tr.position(2, 0.5) == pytest.approx((2.0, 1.0, 1.0))


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("0.0,1,abc,0,0\n", r"line 2: field 'x': not a number"),
        ("0.0,1,0,0,nan\n", r"line 2: field 'z': not a finite number"),
        ("zero,1,0,0,0\n", r"line 2: field 't': not a number"),
        ("0.0,1,0,0\n", r"line 2: field 'z': missing column"),
        ("0.0,1\n", r"line 2: field 'x': missing column"),
        ("0.0,1,0,0,0,9\n", r"line 2: 6 columns"),
        ("0.0,1.5,0,0,0\n", r"line 2: field 'node': not an integer"),
        ("0.0,0,0,0,0\n", r"line 2: field 'node': address 0 outside 1..254"),
        ("0.0,255,0,0,0\n", r"line 2: field 'node': address 255 outside 1..254"),
        ("-1.0,1,0,0,0\n", r"line 2: field 't': time must be >= 0"),
        ("0.0,1,0,0,0\n1.0,1,1,0,0\n0,1,2,0,0\n", r"line 4: .*duplicate.*node 1.*line 2"),
    ],
)
def test_trajectory_csv_malformed_rows(tmp_path: Path, body: str, match: str) -> None:
    path = _write(tmp_path, "t,node,x,y,z\n" + body)
    with pytest.raises(ValueError, match=match):
        Trajectory.from_csv(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [("", "empty file"), ("t,node,x,y\n0,1,0,0\n", "header"), ("t,node,x,y,z\n", "no data")],
)
def test_trajectory_csv_bad_file(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Trajectory.from_csv(_write(tmp_path, text))


def test_models_satisfy_protocol() -> None:
    models: list[Mobility] = [
        Static.grid(4, 1.0),
        _rwp(),
        ApproachRetreat(),
        RotatingFormation(),
        Trajectory({1: [(0.0, 0.0, 0.0, 0.0)]}),
    ]
    for m in models:
        for addr in m.addresses:
            assert len(m.position(addr, 1.0)) == 3
            assert len(m.velocity(addr, 1.0)) == 3
