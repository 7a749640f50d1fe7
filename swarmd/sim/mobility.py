"""Node motion models: where every node is, and how fast it moves, at any true time.

The simulator asks these models for positions to compute propagation delays and
true distances; a later real-time "world" process will ask the same models with
wall-clock-derived times. So every model is a pure function of its construction
arguments and of the time ``t`` passed in (seconds of true time, ``t >= 0``):
no wall clock, and randomness only from a :class:`random.Random` given at
construction.

Random models (:class:`RandomWaypoint`) build each node's path lazily, segment
by segment, from that node's own random stream, and cache the segments. Queries
usually come in non-decreasing time per node, which only ever appends, but any
time may be asked in any order and gives the same answer: the path is fixed by
the seed, not by the query history.

Conventions shared by all models: positions are ``(x, y, z)`` in metres and
velocities in m/s; at a kink (a waypoint, a turn) the velocity is the one of the
segment that starts there (right derivative); unknown addresses raise
:class:`KeyError` and invalid times (negative, NaN, infinite) :class:`ValueError`.
Node addresses are 1..254, as on the air (0 and 255 are reserved).
"""

from __future__ import annotations

import bisect
import csv
import itertools
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from random import Random
from types import MappingProxyType
from typing import Literal, Protocol

from swarmd.mac.message import MAX_ADDRESS, MIN_ADDRESS

__all__ = [
    "ApproachRetreat",
    "Mobility",
    "RandomWaypoint",
    "RotatingFormation",
    "Static",
    "Trajectory",
    "Vec3",
    "distance",
    "finite_difference_velocity",
]

#: A point or a velocity: ``(x, y, z)`` in metres or m/s.
Vec3 = tuple[float, float, float]

_ZERO: Vec3 = (0.0, 0.0, 0.0)
_CSV_FIELDS = ("t", "node", "x", "y", "z")


class Mobility(Protocol):
    """Anything that tells where each node is at a given true time."""

    @property
    def addresses(self) -> tuple[int, ...]:
        """The nodes this model moves, in ascending address order."""
        ...

    def position(self, addr: int, t: float) -> Vec3:
        """Position of node ``addr`` at true time ``t`` (s, ``t >= 0``), in metres."""
        ...

    def velocity(self, addr: int, t: float) -> Vec3:
        """Velocity of node ``addr`` at true time ``t``, in m/s (right derivative at kinks)."""
        ...


def distance(m: Mobility, a: int, b: int, t: float) -> float:
    """True distance between nodes ``a`` and ``b`` at time ``t``, in metres."""
    return math.dist(m.position(a, t), m.position(b, t))


def finite_difference_velocity(m: Mobility, addr: int, t: float, dt: float = 1e-4) -> Vec3:
    """Velocity by central difference (forward near ``t = 0``), for models without a closed form.

    Also a cross-check of the analytical velocities away from kinks.
    """
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")
    lo = max(0.0, t - dt)
    hi = t + dt
    p0 = m.position(addr, lo)
    p1 = m.position(addr, hi)
    span = hi - lo
    return ((p1[0] - p0[0]) / span, (p1[1] - p0[1]) / span, (p1[2] - p0[2]) / span)


# -- validation helpers -------------------------------------------------------------


def _check_time(t: float) -> None:
    if not (t >= 0.0 and math.isfinite(t)):
        raise ValueError(f"time must be finite and >= 0, got {t!r}")


def _check_address(addr: int, what: str = "address") -> None:
    if isinstance(addr, bool) or not isinstance(addr, int):
        raise ValueError(f"{what} must be an int, got {addr!r}")
    if not MIN_ADDRESS <= addr <= MAX_ADDRESS:
        raise ValueError(f"{what} must be {MIN_ADDRESS}..{MAX_ADDRESS}, got {addr}")


def _consecutive_addresses(n: int, first_address: int) -> tuple[int, ...]:
    if n < 1:
        raise ValueError(f"need at least one node, got n={n}")
    _check_address(first_address, "first_address")
    _check_address(first_address + n - 1, "last address (first_address + n - 1)")
    return tuple(range(first_address, first_address + n))


def _check_vec(v: Sequence[float], what: str) -> Vec3:
    if len(v) != 3:
        raise ValueError(f"{what} must have 3 coordinates, got {len(v)}")
    x, y, z = (float(c) for c in v)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} must be finite, got {tuple(v)!r}")
    return (x, y, z)


def _check_box(box_m: Sequence[float]) -> Vec3:
    box = _check_vec(box_m, "box_m")
    if min(box) < 0.0:
        raise ValueError(f"box_m dimensions must be >= 0, got {box!r}")
    return box


def _uniform_in_box(rng: Random, box: Vec3) -> Vec3:
    return (rng.uniform(0.0, box[0]), rng.uniform(0.0, box[1]), rng.uniform(0.0, box[2]))


def _lerp(p0: Vec3, p1: Vec3, f: float) -> Vec3:
    return (
        p0[0] + (p1[0] - p0[0]) * f,
        p0[1] + (p1[1] - p0[1]) * f,
        p0[2] + (p1[2] - p0[2]) * f,
    )


# -- Static -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Static:
    """Nodes that never move: the fixed-anchor and bench-test layouts.

    The baseline of every ranging paper (e.g. seed 000's static accuracy runs):
    with no motion the only error sources left are the radio and the clocks.
    """

    #: Fixed position of each node (copied and frozen at construction).
    positions: Mapping[int, Vec3]

    def __post_init__(self) -> None:
        if not self.positions:
            raise ValueError("Static needs at least one node")
        frozen: dict[int, Vec3] = {}
        for addr in sorted(self.positions):
            _check_address(addr)
            frozen[addr] = _check_vec(self.positions[addr], f"position of node {addr}")
        object.__setattr__(self, "positions", MappingProxyType(frozen))

    @property
    def addresses(self) -> tuple[int, ...]:
        """Node addresses, ascending."""
        return tuple(self.positions)

    def position(self, addr: int, t: float) -> Vec3:
        """The node's fixed position (``t`` is only validated)."""
        _check_time(t)
        try:
            return self.positions[addr]
        except KeyError:
            raise KeyError(f"unknown node address {addr}") from None

    def velocity(self, addr: int, t: float) -> Vec3:
        """Always zero."""
        self.position(addr, t)
        return _ZERO

    @classmethod
    def grid(
        cls, n: int, spacing_m: float, height_m: float = 0.0, first_address: int = 1
    ) -> Static:
        """``n`` nodes on a square grid, row by row, ``ceil(sqrt(n))`` per row.

        Node ``first_address + i`` sits at ``(col * spacing, row * spacing, height)``
        with ``col, row = i % cols, i // cols``.
        """
        addrs = _consecutive_addresses(n, first_address)
        if not (spacing_m > 0.0 and math.isfinite(spacing_m)):
            raise ValueError(f"spacing_m must be positive and finite, got {spacing_m!r}")
        cols = math.isqrt(n - 1) + 1  # == ceil(sqrt(n)) exactly, for n >= 1
        return cls(
            {
                addr: ((i % cols) * spacing_m, (i // cols) * spacing_m, float(height_m))
                for i, addr in enumerate(addrs)
            }
        )

    @classmethod
    def random_box(
        cls,
        n: int,
        box_m: Sequence[float],
        rng: Random,
        min_separation_m: float = 0.0,
        first_address: int = 1,
        max_attempts_per_node: int = 10_000,
    ) -> Static:
        """``n`` nodes uniform in ``[0, x] × [0, y] × [0, z]``, at least ``min_separation_m`` apart.

        Sequential rejection sampling (a random sequential adsorption): each node is
        redrawn until it clears every node already placed. A layout that cannot
        exist (the nodes' exclusion balls do not fit in the box, by volume) is
        refused up front; otherwise sampling gives up after
        ``max_attempts_per_node`` draws for one node, as dense packings jam.
        """
        addrs = _consecutive_addresses(n, first_address)
        box = _check_box(box_m)
        sep = float(min_separation_m)
        if not (sep >= 0.0 and math.isfinite(sep)):
            raise ValueError(f"min_separation_m must be finite and >= 0, got {min_separation_m!r}")
        if sep > 0.0 and n > _max_packable(box, sep):
            raise ValueError(
                f"impossible: {n} nodes cannot be {sep} m apart in a box of {box} m "
                f"(at most {_max_packable(box, sep):.0f} fit by volume)"
            )
        placed: list[Vec3] = []
        for k in range(n):
            for _ in range(max_attempts_per_node):
                p = _uniform_in_box(rng, box)
                if all(math.dist(p, q) >= sep for q in placed):
                    placed.append(p)
                    break
            else:
                raise ValueError(
                    f"could not place node {k + 1} of {n} at least {sep} m from the others in a "
                    f"box of {box} m after {max_attempts_per_node} attempts; "
                    "use a larger box or a smaller min_separation_m"
                )
        return cls(dict(zip(addrs, placed, strict=True)))


def _max_packable(box: Vec3, sep: float) -> float:
    """Upper bound on how many points fit ``sep`` apart in ``box`` (exclusion-ball volume).

    Balls of radius ``sep / 2`` around the points are disjoint and lie in the box
    grown by ``sep / 2`` on every side; only the box's non-zero dimensions count.
    """
    dims = [d for d in box if d > 0.0]
    k = len(dims)
    ball = math.pow(math.pi, k / 2) / math.gamma(k / 2 + 1) * math.pow(sep / 2, k)
    return math.prod(d + sep for d in dims) / ball


# -- Random waypoint ----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Segment:
    """A straight piece of path: ``p0`` at ``t0`` to ``p1`` at ``t1`` (a pause if equal)."""

    t0: float
    t1: float
    p0: Vec3
    p1: Vec3


class _WaypointPath:
    """One node's random-waypoint path, extended on demand from its own random stream."""

    __slots__ = ("_pause", "_rng", "_segments", "_speed", "_starts", "box")

    def __init__(
        self, seed: int, box: Vec3, speed: tuple[float, float], pause: tuple[float, float]
    ) -> None:
        self._rng = Random(seed)
        self.box = box
        self._speed = speed
        self._pause = pause
        start = _uniform_in_box(self._rng, box)
        self._segments: list[_Segment] = []
        self._starts: list[float] = []
        self._append_pause(0.0, start)

    def _append(self, seg: _Segment) -> None:
        self._segments.append(seg)
        self._starts.append(seg.t0)

    def _append_pause(self, t0: float, p: Vec3) -> None:
        self._append(_Segment(t0, t0 + self._rng.uniform(*self._pause), p, p))

    def _append_leg(self, t0: float, p0: Vec3) -> None:
        dest = _uniform_in_box(self._rng, self.box)
        speed = self._rng.uniform(*self._speed)
        self._append(_Segment(t0, t0 + math.dist(p0, dest) / speed, p0, dest))

    def segment_at(self, t: float) -> _Segment:
        """The segment with ``t0 <= t < t1`` (zero-length segments are never returned)."""
        while self._segments[-1].t1 <= t:
            last = self._segments[-1]
            # Segments alternate: pause (even index), leg (odd index).
            if len(self._segments) % 2 == 1:
                self._append_leg(last.t1, last.p1)
            else:
                self._append_pause(last.t1, last.p1)
        return self._segments[bisect.bisect_right(self._starts, t) - 1]


class RandomWaypoint:
    """The random waypoint model (Johnson & Maltz 1996; as specified by Broch et al. 1998).

    Each node starts uniform in the box ``[0, x] × [0, y] × [0, z]``, pauses for a
    time uniform in ``pause_s``, then flies in a straight line to a destination
    uniform in the box at a speed uniform in ``speed_range_m_s``, pauses again,
    and so on. The minimum speed must be positive: with a zero minimum the mean
    speed decays towards zero over time (Yoon, Liu & Noble, "Random waypoint
    considered harmful", 2003).

    Node paths are independent: construction draws one 64-bit seed per node (in
    ascending address order) from ``rng`` and each node's path comes only from its
    own seed, so querying one node never changes another's trajectory.
    """

    __slots__ = ("_addresses", "_paths", "box_m", "pause_s", "speed_range_m_s")

    def __init__(
        self,
        nodes: int | Sequence[int],
        box_m: Sequence[float],
        rng: Random,
        speed_range_m_s: tuple[float, float] = (0.5, 1.5),
        pause_s: tuple[float, float] = (0.0, 2.0),
        first_address: int = 1,
    ) -> None:
        if isinstance(nodes, int):
            addrs = _consecutive_addresses(nodes, first_address)
        else:
            addrs = tuple(sorted(nodes))
            if not addrs:
                raise ValueError("RandomWaypoint needs at least one node")
            if len(set(addrs)) != len(addrs):
                raise ValueError(f"duplicate node addresses in {list(nodes)!r}")
            for a in addrs:
                _check_address(a)
        box = _check_box(box_m)
        vmin, vmax = (float(v) for v in speed_range_m_s)
        if not (0.0 < vmin <= vmax and math.isfinite(vmax)):
            raise ValueError(
                f"speed_range_m_s must satisfy 0 < min <= max, got {speed_range_m_s!r}"
            )
        pmin, pmax = (float(p) for p in pause_s)
        if not (0.0 <= pmin <= pmax and math.isfinite(pmax)):
            raise ValueError(f"pause_s must satisfy 0 <= min <= max, got {pause_s!r}")
        if max(box) == 0.0 and pmax == 0.0:
            raise ValueError("a point box with zero pauses never advances time")
        self._addresses = addrs
        #: Box dimensions (m), speed range (m/s) and pause range (s).
        self.box_m = box
        self.speed_range_m_s = (vmin, vmax)
        self.pause_s = (pmin, pmax)
        self._paths = {
            a: _WaypointPath(rng.getrandbits(64), box, self.speed_range_m_s, self.pause_s)
            for a in addrs
        }

    @property
    def addresses(self) -> tuple[int, ...]:
        """Node addresses, ascending."""
        return self._addresses

    def _segment(self, addr: int, t: float) -> _Segment:
        _check_time(t)
        try:
            path = self._paths[addr]
        except KeyError:
            raise KeyError(f"unknown node address {addr}") from None
        return path.segment_at(t)

    def position(self, addr: int, t: float) -> Vec3:
        """Position on the current pause or leg (linear in time along a leg)."""
        seg = self._segment(addr, t)
        if seg.p0 == seg.p1:
            return seg.p0
        f = min(1.0, max(0.0, (t - seg.t0) / (seg.t1 - seg.t0)))
        return _lerp(seg.p0, seg.p1, f)

    def velocity(self, addr: int, t: float) -> Vec3:
        """Zero while pausing, the leg's constant velocity while flying."""
        seg = self._segment(addr, t)
        if seg.p0 == seg.p1:
            return _ZERO
        dt = seg.t1 - seg.t0
        return (
            (seg.p1[0] - seg.p0[0]) / dt,
            (seg.p1[1] - seg.p0[1]) / dt,
            (seg.p1[2] - seg.p0[2]) / dt,
        )


# -- Approach / retreat -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ApproachRetreat:
    """Seed 000 Fig. 11–12: one drone flies to and from a hovering one along a line.

    Drone ``a`` hovers at ``(0, 0, height)``; drone ``b`` flies along the x axis at
    constant ``speed`` between ``x = far`` and ``x = near``, reversing instantly at
    each end, so the distance is a triangle wave of period ``2 (far - near) / speed``.
    ``start="far"`` begins at ``far`` closing in; ``start="near"`` at ``near`` moving away.
    """

    a: int = 1
    b: int = 2
    near_m: float = 1.0
    far_m: float = 3.0
    speed_m_s: float = 1.0
    height_m: float = 1.0
    start: Literal["far", "near"] = "far"

    def __post_init__(self) -> None:
        _check_address(self.a, "a")
        _check_address(self.b, "b")
        if self.a == self.b:
            raise ValueError(f"a and b must differ, both are {self.a}")
        if not (0.0 <= self.near_m < self.far_m and math.isfinite(self.far_m)):
            raise ValueError(f"need 0 <= near_m < far_m, got {self.near_m!r}, {self.far_m!r}")
        if not (self.speed_m_s > 0.0 and math.isfinite(self.speed_m_s)):
            raise ValueError(f"speed_m_s must be positive and finite, got {self.speed_m_s!r}")
        if not math.isfinite(self.height_m):
            raise ValueError(f"height_m must be finite, got {self.height_m!r}")
        if self.start not in ("far", "near"):
            raise ValueError(f"start must be 'far' or 'near', got {self.start!r}")

    @property
    def addresses(self) -> tuple[int, ...]:
        """The two drones, ascending."""
        return tuple(sorted((self.a, self.b)))

    @property
    def period_s(self) -> float:
        """Time for one approach plus one retreat."""
        return 2.0 * (self.far_m - self.near_m) / self.speed_m_s

    def _phase_m(self, t: float) -> float:
        """Path length travelled since the last time at ``far``, in ``[0, 2 (far - near))``."""
        _check_time(t)
        span = self.far_m - self.near_m
        offset = 0.0 if self.start == "far" else span
        return (t * self.speed_m_s + offset) % (2.0 * span)

    def closing(self, t: float) -> bool:
        """True while ``b`` approaches ``a`` (from leaving ``far`` until reaching ``near``)."""
        return self._phase_m(t) < self.far_m - self.near_m

    def radial_speed(self, t: float) -> float:
        """Rate of change of the a–b distance (m/s): ``-speed`` closing, ``+speed`` retreating."""
        return -self.speed_m_s if self.closing(t) else self.speed_m_s

    def separation(self, t: float) -> float:
        """The a–b distance at ``t`` (the triangle wave itself), in metres."""
        s = self._phase_m(t)
        span = self.far_m - self.near_m
        if s < span:
            return self.far_m - s
        return min(self.far_m, self.near_m + (s - span))

    def position(self, addr: int, t: float) -> Vec3:
        """``a`` at the origin, ``b`` at ``(separation(t), 0)``, both at ``height``."""
        if addr == self.a:
            _check_time(t)
            return (0.0, 0.0, self.height_m)
        if addr == self.b:
            return (self.separation(t), 0.0, self.height_m)
        raise KeyError(f"unknown node address {addr}")

    def velocity(self, addr: int, t: float) -> Vec3:
        """Zero for ``a``; ``(radial_speed(t), 0, 0)`` for ``b``."""
        if addr == self.a:
            _check_time(t)
            return _ZERO
        if addr == self.b:
            return (self.radial_speed(t), 0.0, 0.0)
        raise KeyError(f"unknown node address {addr}")


# -- Rotating formation -------------------------------------------------------------


def _square_perimeter(k: int, side: float) -> tuple[tuple[float, float], ...]:
    """``k`` points on a ``side``-wide square centred on the origin.

    Up to 8: the four corners (counter-clockwise from ``(+h, +h)``), then the four
    edge midpoints (counter-clockwise from ``(0, +h)``). Beyond 8: evenly spaced
    by arc length, counter-clockwise from the corner ``(+h, +h)``.
    """
    h = side / 2.0
    if k <= 8:
        fixed = ((h, h), (-h, h), (-h, -h), (h, -h), (0.0, h), (-h, 0.0), (0.0, -h), (h, 0.0))
        return fixed[:k]
    corners = ((h, h), (-h, h), (-h, -h), (h, -h))
    points: list[tuple[float, float]] = []
    for i in range(k):
        s = 4.0 * i / k  # position along the perimeter, in side lengths
        edge = int(s)
        f = s - edge
        (x0, y0), (x1, y1) = corners[edge], corners[(edge + 1) % 4]
        points.append((x0 + (x1 - x0) * f, y0 + (y1 - y0) * f))
    return tuple(points)


@dataclass(frozen=True, slots=True)
class RotatingFormation:
    """Seed 000 Fig. 14: a rigid square formation spinning about a hovering centre drone.

    Drone ``first_address`` hovers at ``(0, 0, height)``; the other ``n - 1`` sit on
    the perimeter of a ``side_m`` square centred on it (corners first, then edge
    midpoints; evenly spread beyond 8) and the whole formation rotates rigidly at
    ``angular_speed_rad_s`` (positive is counter-clockwise seen from above), so
    every pairwise distance is constant while every bearing changes.
    """

    n: int = 8
    side_m: float = 2.0
    angular_speed_rad_s: float = 0.3
    height_m: float = 1.0
    first_address: int = 1
    _offsets: Mapping[int, tuple[float, float]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"a formation needs n >= 2, got {self.n}")
        addrs = _consecutive_addresses(self.n, self.first_address)
        if not (self.side_m > 0.0 and math.isfinite(self.side_m)):
            raise ValueError(f"side_m must be positive and finite, got {self.side_m!r}")
        if not (math.isfinite(self.angular_speed_rad_s) and math.isfinite(self.height_m)):
            raise ValueError("angular_speed_rad_s and height_m must be finite")
        ring = _square_perimeter(self.n - 1, self.side_m)
        offsets = {addrs[0]: (0.0, 0.0), **dict(zip(addrs[1:], ring, strict=True))}
        object.__setattr__(self, "_offsets", MappingProxyType(offsets))

    @property
    def addresses(self) -> tuple[int, ...]:
        """Centre drone first, then the perimeter drones (consecutive addresses)."""
        return tuple(self._offsets)

    def _offset(self, addr: int, t: float) -> tuple[float, float, float, float]:
        """Initial offset of ``addr`` from the centre, and ``cos, sin`` of the angle at ``t``."""
        _check_time(t)
        try:
            x, y = self._offsets[addr]
        except KeyError:
            raise KeyError(f"unknown node address {addr}") from None
        theta = self.angular_speed_rad_s * t
        return x, y, math.cos(theta), math.sin(theta)

    def position(self, addr: int, t: float) -> Vec3:
        """The node's initial offset rotated by ``angular_speed * t`` about the centre."""
        x, y, c, s = self._offset(addr, t)
        return (c * x - s * y, s * x + c * y, self.height_m)

    def velocity(self, addr: int, t: float) -> Vec3:
        """``omega × r``: tangential, of magnitude ``|omega| * radius``."""
        x, y, c, s = self._offset(addr, t)
        w = self.angular_speed_rad_s
        return (-w * (s * x + c * y), w * (c * x - s * y), 0.0)


# -- Recorded trajectories ----------------------------------------------------------

#: One recorded sample: ``(t, x, y, z)`` in seconds and metres.
Sample = tuple[float, float, float, float]


class Trajectory:
    """Replay of recorded motion (motion capture, flight logs), linearly interpolated.

    Each node's samples are sorted by time; between two samples the node moves
    in a straight line at constant velocity, and before its first (after its
    last) sample it holds the first (last) position with zero velocity.
    """

    __slots__ = ("_points", "_times")

    def __init__(self, samples: Mapping[int, Sequence[Sequence[float]]]) -> None:
        """``samples[node]`` is a sequence of ``(t, x, y, z)``, in any order, distinct times."""
        if not samples:
            raise ValueError("Trajectory needs at least one node")
        self._times: dict[int, list[float]] = {}
        self._points: dict[int, list[Vec3]] = {}
        for addr in sorted(samples):
            _check_address(addr, "node")
            rows: list[Sample] = []
            for i, row in enumerate(samples[addr]):
                if len(row) != 4:
                    raise ValueError(f"node {addr} sample {i}: expected (t, x, y, z), got {row!r}")
                t, x, y, z = (float(v) for v in row)
                if not all(math.isfinite(v) for v in (t, x, y, z)):
                    raise ValueError(f"node {addr} sample {i}: values must be finite, got {row!r}")
                if t < 0.0:
                    raise ValueError(f"node {addr} sample {i}: time must be >= 0, got {t!r}")
                rows.append((t, x, y, z))
            if not rows:
                raise ValueError(f"node {addr} has no samples")
            rows.sort(key=lambda r: r[0])
            for prev, cur in itertools.pairwise(rows):
                if prev[0] == cur[0]:
                    raise ValueError(f"node {addr}: duplicate sample time t={cur[0]!r}")
            self._times[addr] = [r[0] for r in rows]
            self._points[addr] = [(r[1], r[2], r[3]) for r in rows]

    @property
    def addresses(self) -> tuple[int, ...]:
        """Node addresses, ascending."""
        return tuple(self._times)

    def samples(self, addr: int) -> tuple[Sample, ...]:
        """The node's samples ``(t, x, y, z)``, sorted by time."""
        times, points = self._lookup(addr)
        return tuple((t, *p) for t, p in zip(times, points, strict=True))

    def _lookup(self, addr: int) -> tuple[list[float], list[Vec3]]:
        try:
            return self._times[addr], self._points[addr]
        except KeyError:
            raise KeyError(f"unknown node address {addr}") from None

    def _bracket(self, addr: int, t: float) -> tuple[list[float], list[Vec3], int]:
        """Index ``i`` with ``times[i] <= t < times[i + 1]``; -1 before, last index after."""
        _check_time(t)
        times, points = self._lookup(addr)
        return times, points, bisect.bisect_right(times, t) - 1

    def position(self, addr: int, t: float) -> Vec3:
        """Linear interpolation between the samples around ``t``; clamped at both ends."""
        times, points, i = self._bracket(addr, t)
        if i < 0:
            return points[0]
        if i >= len(times) - 1:
            return points[-1]
        f = (t - times[i]) / (times[i + 1] - times[i])
        return _lerp(points[i], points[i + 1], f)

    def velocity(self, addr: int, t: float) -> Vec3:
        """Slope of the segment containing ``t``; zero outside the recorded span."""
        times, points, i = self._bracket(addr, t)
        if i < 0 or i >= len(times) - 1:
            return _ZERO
        dt = times[i + 1] - times[i]
        p0, p1 = points[i], points[i + 1]
        return ((p1[0] - p0[0]) / dt, (p1[1] - p0[1]) / dt, (p1[2] - p0[2]) / dt)

    @classmethod
    def record(cls, mobility: Mobility, times: Iterable[float]) -> Trajectory:
        """Sample any model at ``times`` (every node), e.g. to save it with :meth:`to_csv`."""
        ts = sorted(set(times))
        return cls({a: [(t, *mobility.position(a, t)) for t in ts] for a in mobility.addresses})

    def to_csv(self, path: str | os.PathLike[str]) -> None:
        """Write all samples as CSV with header ``t,node,x,y,z`` (exact float round trip)."""
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(_CSV_FIELDS)
            for addr in self.addresses:
                for t, x, y, z in self.samples(addr):
                    w.writerow((repr(t), addr, repr(x), repr(y), repr(z)))

    @classmethod
    def from_csv(cls, path: str | os.PathLike[str]) -> Trajectory:
        """Read a CSV with header ``t,node,x,y,z`` (rows in any order, blank lines ignored).

        Strict: a malformed row raises :class:`ValueError` naming its line and field
        (non-numeric or non-finite value, missing or extra column, node outside
        1..254, a second sample for the same node and time).
        """
        samples: dict[int, list[Sample]] = {}
        first_seen: dict[tuple[int, float], int] = {}
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise ValueError(f"{path}: empty file, expected header {','.join(_CSV_FIELDS)}")
            if tuple(h.strip() for h in header) != _CSV_FIELDS:
                raise ValueError(
                    f"{path}: line {reader.line_num}: header must be "
                    f"{','.join(_CSV_FIELDS)}, got {','.join(header)}"
                )
            for row in reader:
                line = reader.line_num
                if not row or (len(row) == 1 and not row[0].strip()):
                    continue
                where = f"{path}: line {line}"
                if len(row) < len(_CSV_FIELDS):
                    missing = _CSV_FIELDS[len(row)]
                    raise ValueError(f"{where}: field '{missing}': missing column")
                if len(row) > len(_CSV_FIELDS):
                    raise ValueError(f"{where}: {len(row)} columns, expected {len(_CSV_FIELDS)}")
                t = _parse_float(row[0], where, "t")
                if t < 0.0:
                    raise ValueError(f"{where}: field 't': time must be >= 0, got {row[0]!r}")
                node = _parse_node(row[1], where)
                x = _parse_float(row[2], where, "x")
                y = _parse_float(row[3], where, "y")
                z = _parse_float(row[4], where, "z")
                key = (node, t)
                if key in first_seen:
                    raise ValueError(
                        f"{where}: field 't': duplicate sample for node {node} at t={t!r} "
                        f"(first on line {first_seen[key]})"
                    )
                first_seen[key] = line
                samples.setdefault(node, []).append((t, x, y, z))
        if not samples:
            raise ValueError(f"{path}: no data rows")
        return cls(samples)


def _parse_float(text: str, where: str, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}: field '{name}': not a number: {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: field '{name}': not a finite number: {text!r}")
    return value


def _parse_node(text: str, where: str) -> int:
    try:
        node = int(text)
    except ValueError:
        raise ValueError(f"{where}: field 'node': not an integer: {text!r}") from None
    if not MIN_ADDRESS <= node <= MAX_ADDRESS:
        raise ValueError(
            f"{where}: field 'node': address {node} outside {MIN_ADDRESS}..{MAX_ADDRESS}"
        )
    return node
