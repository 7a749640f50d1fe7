"""Anchor-free network maps from ranges alone (seed 003 §VI, Algorithm 2, Eq. 2-7).

Theory of operation
-------------------
Every node builds a *local map* of itself and the neighbours it hears, in a
frame of its own (:func:`build_local_map`):

1. **Reference nodes** (Alg. 2 lines 1-5). The node is the origin. The X seed is
   the neighbour it ranges with that has the most common neighbours, is
   farthest away and has the freshest range (the three criteria are combined by
   summing each candidate's rank under each). The Y seed is chosen the same way
   among the nodes ranged by both, with "far" meaning far from the origin-X axis
   (the triangle's height, which is what makes the frame well conditioned), and
   a triangle thinner than ``min_width_m`` is refused. Their coordinates follow
   from Eq. 2 with the positive root for Y.
2. **Trilateration** (lines 6-14) of every neighbour with ranges to all three
   references.
3. **Least-squares multilateration** (Eq. 3, lines 15-18) of the others, from
   the nodes already located, repeated while it places someone (a node placed
   here can anchor the next), most-constrained first. When nobody can be placed,
   the located nodes are refined (step 4) and the rest tried once more: a noisy
   trilateration can misplace an anchor enough to hide a usable one.
4. **Global refinement** (Eq. 4, line 19): Levenberg-Marquardt over every range
   among the located nodes, with the origin and the X seed's y held at 0; the
   earlier stages are its starting point.

*Merging* (§VI-B, Eq. 5-7, :func:`merge_maps`): a neighbour's local map that
shares at least ``min_common`` well-spread nodes with ours is placed in our
frame by the rotation, translation and reflection that best fit the common
nodes (orthogonal Procrustes, :func:`fit_transform`); the nodes only it has
are added. Maps are merged largest overlap first and each merge grows the map
the next one is fitted to.

Ranges are the node's own and those its neighbours report over UWB
(:mod:`swarmd.estimation.reports`); only the latest range of each pair counts,
and only if it is at most ``max_range_age_s`` old (the paper's "latest
measurements"). :class:`MapBuilder` holds that state for one node: it is fed
``now``, its own distances and the messages it receives, and gives the blocks
to send and the maps.

Everything here is pure: no clock, no I/O, plain numpy for the least squares.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from types import MappingProxyType
from typing import NamedTuple, TypeVar

import numpy as np
import numpy.typing as npt

from swarmd.estimation.reports import (
    MAX_AGE_S,
    DistanceReport,
    MapChunk,
    MapEntry,
    ReportEntry,
    Rotation,
    encode_map,
    encode_report,
    map_capacity,
    read_blocks,
    report_capacity,
)
from swarmd.mac.message import Extension, RangingMessage
from swarmd.mac.wire import DecodeError

__all__ = [
    "AlignmentError",
    "BlockRejected",
    "LocalMap",
    "MapBuilder",
    "MapConfig",
    "MapUpdate",
    "Merge",
    "MergedMap",
    "Pair",
    "Placement",
    "Point",
    "Range",
    "RigidTransform",
    "alignment_error",
    "build_local_map",
    "fit_transform",
    "merge_maps",
    "multilaterate",
    "pair",
    "refine",
    "seed_triangle",
    "trilaterate",
    "width",
]

#: A position in a map's frame, m.
Point = tuple[float, float]
#: An unordered pair of nodes, smaller address first.
Pair = tuple[int, int]

_Array = npt.NDArray[np.float64]
_C = TypeVar("_C")

#: Coordinates a map block can carry (i16 cm); a node beyond is left out of the block.
_MAX_COORD_M = 327.67


def pair(a: int, b: int) -> Pair:
    """The key of the range between ``a`` and ``b``."""
    return (a, b) if a < b else (b, a)


class Range(NamedTuple):
    """The latest distance between two nodes and when it was measured."""

    distance_m: float
    t: float


class Placement(StrEnum):
    """How a node got its place in a local map (Alg. 2's stages)."""

    ORIGIN = "origin"
    X_SEED = "x-seed"
    Y_SEED = "y-seed"
    TRILATERATION = "trilateration"
    MULTILATERATION = "multilateration"


@dataclass(frozen=True, slots=True)
class MapConfig:
    """Map construction settings of one node."""

    #: Ranges older than this are left out, s.
    max_range_age_s: float = 2.0
    #: A neighbour not heard for this long is no longer in the local map, s.
    neighbour_timeout_s: float = 2.0
    #: A neighbour's map older than this is not merged, s.
    map_timeout_s: float = 3.0
    #: Common nodes needed to merge a map; 3 non-collinear ones fix rotation and reflection.
    min_common: int = 3
    #: Thinnest node set accepted to fix a frame (RMS distance to its best-fit line), m;
    #: must be > 0 (a collinear set fixes no frame and cannot be trilaterated from).
    min_width_m: float = 0.3

    def __post_init__(self) -> None:
        for name in ("max_range_age_s", "neighbour_timeout_s", "map_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.min_common < 3:
            raise ValueError(f"min_common must be >= 3, got {self.min_common}")
        # Width 0 would admit a flat (collinear) reference triangle: no trilateration on it.
        if not self.min_width_m > 0:
            raise ValueError(f"min_width_m must be > 0, got {self.min_width_m!r}")


@dataclass(frozen=True, slots=True)
class LocalMap:
    """One node's map of itself and its neighbours, in its own frame (Alg. 2 lines 1-19)."""

    origin: int
    x_seed: int
    y_seed: int
    #: Node -> (x, y), m; the origin is (0, 0), the X seed on the positive x axis.
    positions: Mapping[int, Point]
    placement: Mapping[int, Placement]
    #: Ranges among the located nodes used by the refinement.
    ranges_used: int
    #: RMS and largest |range - map distance| after the refinement, m.
    residual_rms_m: float
    residual_max_m: float
    t: float


@dataclass(frozen=True, slots=True)
class RigidTransform:
    """``p -> R p + t`` with R orthogonal (Eq. 5's rotation times reflection)."""

    #: Row-major 2x2 R; its determinant is -1 when ``reflected``.
    rotation: tuple[float, float, float, float]
    translation: Point
    reflected: bool
    #: Nodes fitted and the RMS distance left between them after the fit, m.
    nodes: int
    rms_m: float

    def apply(self, p: Point) -> Point:
        a, b, c, d = self.rotation
        tx, ty = self.translation
        return (a * p[0] + b * p[1] + tx, c * p[0] + d * p[1] + ty)


@dataclass(frozen=True, slots=True)
class Merge:
    """One neighbour map placed into ours (Eq. 6-7)."""

    source: int
    common: int
    added: tuple[int, ...]
    transform: RigidTransform


@dataclass(frozen=True, slots=True)
class MergedMap:
    """A local map grown by its neighbours' maps, in the local map's frame (Alg. 2 lines 20-24)."""

    origin: int
    positions: Mapping[int, Point]
    merges: tuple[Merge, ...]
    t: float


@dataclass(frozen=True, slots=True)
class AlignmentError:
    """How far a map is from the truth after the best rigid alignment (reflection allowed)."""

    nodes: int
    rms_m: float
    max_m: float
    reflected: bool


class BlockRejected(NamedTuple):
    """A malformed estimation block from ``src`` (the message's other contents still count)."""

    src: int
    reason: str
    t: float


@dataclass(frozen=True, slots=True)
class MapUpdate:
    """The result of :meth:`MapBuilder.update`: None where there is not enough to build on."""

    t: float
    local: LocalMap | None
    merged: MergedMap | None


# --- geometry -------------------------------------------------------------------------------


def width(points: Sequence[Point]) -> float:
    """RMS distance of ``points`` to their best-fit line: 0 when collinear.

    How well a set of nodes pins down a 2-D frame, reflection included.
    """
    if len(points) < 3:
        return 0.0
    a = np.asarray(points, dtype=np.float64)
    a = a - a.mean(axis=0)
    smallest = np.linalg.svd(a, compute_uv=False)[-1]
    return float(smallest) / math.sqrt(len(points))


def seed_triangle(d_ox: float, d_oy: float, d_xy: float) -> Point:
    """Eq. 2: the Y seed, with the origin at (0, 0) and the X seed at (d_ox, 0); y >= 0.

    Noisy ranges that violate the triangle inequality give y = 0 (a flat triangle).
    """
    if not d_ox > 0:
        raise ValueError(f"the X seed must be away from the origin, got d_ox={d_ox!r}")
    x = (d_oy * d_oy + d_ox * d_ox - d_xy * d_xy) / (2.0 * d_ox)
    return (x, math.sqrt(max(d_oy * d_oy - x * x, 0.0)))


def _linear_position(anchors: Sequence[Point], distances: Sequence[float]) -> Point | None:
    """The position from the linearised range equations (each minus the first); None if singular.

    ``2 (a_k - a_0) . p = |a_k|^2 - |a_0|^2 - d_k^2 + d_0^2``: exact on exact data,
    the usual starting point of the nonlinear fit.
    """
    a = np.asarray(anchors, dtype=np.float64)
    d = np.asarray(distances, dtype=np.float64)
    m = 2.0 * (a[1:] - a[0])
    rhs = (a[1:] ** 2).sum(axis=1) - (a[0] ** 2).sum() - d[1:] ** 2 + d[0] ** 2
    sol, _, rank, _ = np.linalg.lstsq(m, rhs, rcond=None)
    if rank < 2:
        return None
    return (float(sol[0]), float(sol[1]))


def trilaterate(anchors: Sequence[Point], distances: Sequence[float]) -> Point:
    """The position at ``distances`` from three non-collinear ``anchors`` (Alg. 2 line 9)."""
    if len(anchors) != 3 or len(distances) != 3:
        raise ValueError("trilateration needs exactly three anchors and three distances")
    p = _linear_position(anchors, distances)
    if p is None:
        raise ValueError("trilateration anchors are collinear")
    return p


def multilaterate(
    anchors: Sequence[Point], distances: Sequence[float], initial: Point | None = None
) -> Point:
    """Eq. 3: the point minimising sum (d_k - |p - a_k|)^2 over three or more anchors.

    Starts from ``initial`` or the linearised solution, then Levenberg-Marquardt.
    """
    n = len(anchors)
    if n < 3 or len(distances) != n:
        raise ValueError("multilateration needs at least three anchors, one distance each")
    start = initial if initial is not None else _linear_position(anchors, distances)
    if start is None:
        raise ValueError("multilateration anchors are collinear")
    pts = np.array([*anchors, start], dtype=np.float64)
    free = np.zeros_like(pts, dtype=bool)
    free[n] = True
    ia = np.full(n, n)
    ib = np.arange(n)
    solved, _ = _least_squares(pts, free, ia, ib, np.asarray(distances, dtype=np.float64))
    return (float(solved[n, 0]), float(solved[n, 1]))


def _residuals(p: _Array, ia: npt.NDArray[np.intp], ib: npt.NDArray[np.intp], d: _Array) -> _Array:
    return np.asarray(np.hypot(*(p[ia] - p[ib]).T) - d, dtype=np.float64)


def _least_squares(
    p0: _Array,
    free: npt.NDArray[np.bool_],
    ia: npt.NDArray[np.intp],
    ib: npt.NDArray[np.intp],
    d: _Array,
    *,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> tuple[_Array, _Array]:
    """Levenberg-Marquardt on sum (|p_a - p_b| - d)^2 over the ``free`` coordinates.

    Returns the positions and the final residuals. Small problems (tens of
    nodes), so dense normal equations are the simplest thing that works.
    """
    p = p0.copy()
    cols = np.flatnonzero(free.ravel())
    if cols.size == 0 or d.size == 0:
        return p, _residuals(p, ia, ib, d)
    rows = np.arange(d.size)
    r = _residuals(p, ia, ib, d)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        diff = p[ia] - p[ib]
        dist = np.maximum(np.hypot(*diff.T), 1e-9)
        u = diff / dist[:, None]
        jac = np.zeros((d.size, p.size))
        jac[rows, 2 * ia] = u[:, 0]
        jac[rows, 2 * ia + 1] = u[:, 1]
        jac[rows, 2 * ib] -= u[:, 0]
        jac[rows, 2 * ib + 1] -= u[:, 1]
        j = jac[:, cols]
        a = j.T @ j
        g = j.T @ r
        improved = converged = False
        step = np.zeros(cols.size)
        while lam < 1e12:
            damped = a + lam * np.diag(np.diag(a) + 1e-12)
            step = np.asarray(np.linalg.solve(damped, -g), dtype=np.float64)
            trial = p.copy()
            trial.ravel()[cols] += step
            r_trial = _residuals(trial, ia, ib, d)
            cost_trial = float(r_trial @ r_trial)
            if cost_trial < cost:
                improved = True
                p, r = trial, r_trial
                converged = cost - cost_trial <= tol * max(cost, 1e-12)
                cost = cost_trial
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved or converged or float(np.abs(step).max()) < 1e-9:
            break
    return p, r


def refine(
    positions: Mapping[int, Point],
    ranges: Mapping[Pair, float],
    *,
    fixed: Mapping[int, tuple[bool, bool]],
) -> tuple[dict[int, Point], dict[Pair, float]]:
    """Eq. 4: every position moved to best fit every range between located nodes.

    ``fixed[node]`` holds (x, y) of that node where True. Returns the positions
    and each range's residual (map distance - range).
    """
    nodes = sorted(positions)
    index = {n: i for i, n in enumerate(nodes)}
    used = sorted(k for k in ranges if k[0] in index and k[1] in index and k[0] != k[1])
    p0 = np.array([positions[n] for n in nodes], dtype=np.float64).reshape(-1, 2)
    free = np.ones_like(p0, dtype=bool)
    for node, (fx, fy) in fixed.items():
        if node in index:
            free[index[node]] = (not fx, not fy)
    ia = np.array([index[a] for a, _ in used], dtype=np.intp)
    ib = np.array([index[b] for _, b in used], dtype=np.intp)
    d = np.array([ranges[k] for k in used], dtype=np.float64)
    p, r = _least_squares(p0, free, ia, ib, d)
    out = {n: (float(p[i, 0]), float(p[i, 1])) for n, i in index.items()}
    return out, {k: float(v) for k, v in zip(used, r, strict=True)}


def _best_first(candidates: Sequence[_C], criteria: Sequence[Callable[[_C], float]]) -> list[_C]:
    """Candidates by the sum of their ranks under every criterion (smaller values rank first).

    Ties go to the first criterion's order, then the next, then the input order.
    """
    n = len(candidates)
    values = [[crit(c) for crit in criteria] for c in candidates]
    score = [0] * n
    for k in range(len(criteria)):
        column = [v[k] for v in values]
        for i in range(n):
            score[i] += sum(1 for w in column if w < column[i])
    order = sorted(range(n), key=lambda i: (score[i], *values[i], i))
    return [candidates[i] for i in order]


def build_local_map(
    origin: int,
    neighbours: Iterable[int],
    ranges: Mapping[Pair, Range],
    now: float,
    config: MapConfig = MapConfig(),
) -> LocalMap | None:
    """Alg. 2 lines 1-19: the map of ``origin`` and its ``neighbours`` from the fresh ``ranges``.

    Only ranges between members (origin and neighbours) and at most
    ``config.max_range_age_s`` old are used. Neighbours that cannot be placed
    (fewer than three located nodes ranged, or those nearly collinear) are left
    out. None when no reference triangle exists.
    """
    members = {origin, *neighbours}
    horizon = now - config.max_range_age_s
    fresh: dict[Pair, Range] = {}
    adj: dict[int, set[int]] = {m: set() for m in members}
    for key, rng in ranges.items():
        a, b = key
        if a != b and a in members and b in members and rng.t >= horizon:
            fresh[key] = rng
            adj[a].add(b)
            adj[b].add(a)
    others = sorted(members - {origin})
    around = set(others)

    def dist(a: int, b: int) -> float:
        return fresh[pair(a, b)].distance_m

    def age(a: int, b: int) -> float:
        return now - fresh[pair(a, b)].t

    def common(j: int) -> float:
        return float(len(adj[j] & around))

    ranged = [j for j in others if j in adj[origin] and dist(origin, j) > 0]
    x_order = _best_first(
        ranged, [lambda j: -common(j), lambda j: -dist(origin, j), lambda j: age(origin, j)]
    )
    seeds: tuple[int, int, Point] | None = None
    for xs in x_order:
        d_ox = dist(origin, xs)
        # (node, its Eq. 2 position, the older of its two ranges' ages)
        triangles: list[tuple[int, Point, float]] = []
        for k in ranged:
            if k == xs or k not in adj[xs]:
                continue
            pk = seed_triangle(d_ox, dist(origin, k), dist(xs, k))
            if width([(0.0, 0.0), (d_ox, 0.0), pk]) >= config.min_width_m:
                triangles.append((k, pk, max(age(origin, k), age(xs, k))))
        if triangles:
            ys, pk, _ = _best_first(
                triangles, [lambda c: -common(c[0]), lambda c: -c[1][1], lambda c: c[2]]
            )[0]
            seeds = (xs, ys, pk)
            break
    if seeds is None:
        return None
    xs, ys, pk = seeds
    positions: dict[int, Point] = {origin: (0.0, 0.0), xs: (dist(origin, xs), 0.0), ys: pk}
    placement = {origin: Placement.ORIGIN, xs: Placement.X_SEED, ys: Placement.Y_SEED}
    refs = (origin, xs, ys)
    ref_points = [positions[r] for r in refs]
    suspended: list[int] = []
    for node in others:
        if node in positions:
            continue
        if all(r in adj[node] for r in refs):
            positions[node] = trilaterate(ref_points, [dist(node, r) for r in refs])
            placement[node] = Placement.TRILATERATION
        else:
            suspended.append(node)
    fixed = {origin: (True, True), xs: (False, True)}
    distances = {k: r.distance_m for k, r in fresh.items()}
    refined_since_placed = False
    while suspended:
        best: tuple[int, list[int]] | None = None
        for node in suspended:
            known = sorted(k for k in adj[node] if k in positions)
            if len(known) < 3 or width([positions[k] for k in known]) < config.min_width_m:
                continue
            if best is None or len(known) > len(best[1]):
                best = (node, known)
        if best is None:
            if refined_since_placed:
                break
            # Noisy trilateration from a thin reference triangle can misplace an anchor
            # enough to make good anchors look collinear: refine, then look again.
            positions = refine(positions, distances, fixed=fixed)[0]
            refined_since_placed = True
            continue
        node, known = best
        positions[node] = multilaterate(
            [positions[k] for k in known], [dist(node, k) for k in known]
        )
        placement[node] = Placement.MULTILATERATION
        suspended.remove(node)
        refined_since_placed = False
    refined, residuals = refine(positions, distances, fixed=fixed)
    res = [abs(v) for v in residuals.values()]
    return LocalMap(
        origin=origin,
        x_seed=xs,
        y_seed=ys,
        positions=MappingProxyType(refined),
        placement=MappingProxyType(placement),
        ranges_used=len(res),
        residual_rms_m=math.sqrt(sum(v * v for v in res) / len(res)) if res else 0.0,
        residual_max_m=max(res, default=0.0),
        t=now,
    )


def fit_transform(
    source: Mapping[int, Point], target: Mapping[int, Point], *, allow_reflection: bool = True
) -> RigidTransform:
    """Eq. 6: the R (orthogonal) and t minimising sum |target - (R source + t)|^2 over common nodes.

    Orthogonal Procrustes: with H = sum (s - s̄)(q - q̄)^T = U S V^T, R = V U^T is the
    best orthogonal matrix, a reflection when det R = -1 (Eq. 5's F with γ = -1).
    Needs two common nodes at least (three non-collinear ones to decide reflection).
    """
    common = sorted(source.keys() & target.keys())
    if len(common) < 2:
        raise ValueError(f"need at least 2 common nodes, got {len(common)}")
    s = np.array([source[n] for n in common], dtype=np.float64)
    q = np.array([target[n] for n in common], dtype=np.float64)
    s_mean, q_mean = s.mean(axis=0), q.mean(axis=0)
    h = (s - s_mean).T @ (q - q_mean)
    u, _, vt = np.linalg.svd(h)
    r = vt.T @ u.T
    if not allow_reflection and np.linalg.det(r) < 0:
        vt[-1] *= -1.0
        r = vt.T @ u.T
    t = q_mean - r @ s_mean
    err = np.hypot(*(q - (s @ r.T + t)).T)
    return RigidTransform(
        rotation=(float(r[0, 0]), float(r[0, 1]), float(r[1, 0]), float(r[1, 1])),
        translation=(float(t[0]), float(t[1])),
        reflected=bool(np.linalg.det(r) < 0),
        nodes=len(common),
        rms_m=float(math.sqrt(float((err**2).mean()))),
    )


def merge_maps(
    own: LocalMap,
    received: Mapping[int, Mapping[int, Point]],
    *,
    min_common: int = 3,
    min_width_m: float = 0.3,
) -> MergedMap:
    """Eq. 5-7, Alg. 2 lines 20-24: ``own`` grown by the neighbours' maps in ``received``.

    A map is merged when it has at least ``min_common`` nodes in the merged map
    so far and they are at least ``min_width_m`` wide; the one with the most
    common nodes goes first (ties: lowest address). Nodes already placed keep
    their coordinates; maps that would add nothing are skipped.
    """
    merged: dict[int, Point] = dict(own.positions)
    pending = {src: m for src, m in received.items() if src != own.origin}
    merges: list[Merge] = []
    while pending:
        best: tuple[int, int] | None = None
        for src in sorted(pending):
            m = pending[src]
            shared = [n for n in m if n in merged]
            if len(shared) < min_common or len(shared) == len(m):
                continue
            if width([merged[n] for n in shared]) < min_width_m:
                continue
            if best is None or len(shared) > best[1]:
                best = (src, len(shared))
        if best is None:
            break
        src = best[0]
        m = pending.pop(src)
        transform = fit_transform(m, merged)
        added = tuple(sorted(n for n in m if n not in merged))
        for n in added:
            merged[n] = transform.apply(m[n])
        merges.append(Merge(src, best[1], added, transform))
    return MergedMap(own.origin, MappingProxyType(merged), tuple(merges), own.t)


def alignment_error(estimate: Mapping[int, Point], truth: Mapping[int, Point]) -> AlignmentError:
    """Error of ``estimate`` after its best rigid alignment (rotation, translation, reflection)."""
    transform = fit_transform(estimate, truth)
    common = sorted(estimate.keys() & truth.keys())
    errors = [math.dist(transform.apply(estimate[n]), truth[n]) for n in common]
    return AlignmentError(
        nodes=len(common),
        rms_m=math.sqrt(sum(e * e for e in errors) / len(errors)),
        max_m=max(errors),
        reflected=transform.reflected,
    )


# --- per-node state ---------------------------------------------------------------------------


@dataclass(slots=True)
class _Assembly:
    """Chunks of one neighbour map received so far."""

    epoch: int
    total: int
    entries: dict[int, Point] = field(default_factory=dict)


@dataclass(slots=True)
class _Published:
    """The local map this node is sending, until every entry has gone out once."""

    epoch: int
    entries: dict[int, MapEntry]
    unsent: set[int]
    source: LocalMap


class MapBuilder:
    """One node's map construction, fed with ``now`` like every core.

    Inputs: :meth:`incoming` for every ranging message the node processed (its
    distance-report and map blocks), :meth:`add_distance` for every distance
    the node measured. Outputs: :meth:`outgoing` gives the blocks for the next
    message within a byte budget, :meth:`update` rebuilds the local map and
    merges the neighbours' maps. State is bounded: ranges, neighbours and maps
    older than their timeouts are dropped at each update.
    """

    def __init__(self, addr: int, config: MapConfig = MapConfig()) -> None:
        self.addr = addr
        self.config = config
        self._ranges: dict[Pair, Range] = {}
        self._own: dict[int, Range] = {}
        self._heard: dict[int, float] = {}
        self._assembling: dict[int, _Assembly] = {}
        self._maps: dict[int, tuple[Mapping[int, Point], float]] = {}
        self._report_rotation = Rotation()
        self._map_rotation = Rotation()
        self._published: _Published | None = None
        self._latest: LocalMap | None = None
        self._epoch = -1

    # -- inputs --------------------------------------------------------------------------------

    def _store(self, key: Pair, rng: Range) -> None:
        if key[0] == key[1]:
            return
        old = self._ranges.get(key)
        if old is None or rng.t >= old.t:
            self._ranges[key] = rng

    def add_distance(self, peer: int, distance_m: float, now: float) -> None:
        """The node measured ``distance_m`` to ``peer`` at ``now``."""
        rng = Range(distance_m, now)
        self._own[peer] = rng
        self._store(pair(self.addr, peer), rng)

    def add_report(self, src: int, report: DistanceReport, now: float) -> None:
        """``src``'s distances, each measured its age before ``now``."""
        for e in report.entries:
            self._store(pair(src, e.peer), Range(e.distance_m, now - e.age_s))

    def add_map(self, src: int, chunk: MapChunk, now: float) -> None:
        """A chunk of ``src``'s local map; the map counts once all its chunks are in."""
        asm = self._assembling.get(src)
        if asm is None or asm.epoch != chunk.epoch or asm.total != chunk.total:
            asm = self._assembling[src] = _Assembly(chunk.epoch, chunk.total)
        for e in chunk.entries:
            asm.entries[e.node] = (e.x, e.y)
        if len(asm.entries) >= asm.total:
            self._maps[src] = (MappingProxyType({src: (0.0, 0.0), **asm.entries}), now)
            del self._assembling[src]

    def incoming(self, msg: RangingMessage, now: float) -> tuple[BlockRejected, ...]:
        """A received message: its sender is a neighbour, its blocks are read.

        A malformed block drops this message's estimation blocks (never raises).
        """
        self._heard[msg.src] = now
        try:
            report, chunk = read_blocks(msg)
        except DecodeError as exc:
            return (BlockRejected(msg.src, exc.reason, now),)
        if report is not None:
            self.add_report(msg.src, report, now)
        if chunk is not None:
            self.add_map(msg.src, chunk, now)
        return ()

    # -- outputs -------------------------------------------------------------------------------

    def neighbours(self, now: float) -> frozenset[int]:
        """Nodes heard, or ranged, within the neighbour timeout."""
        horizon = now - self.config.neighbour_timeout_s
        heard = {a for a, t in self._heard.items() if t >= horizon}
        ranged = {a for a, r in self._own.items() if r.t >= horizon}
        return frozenset(heard | ranged)

    def neighbour_maps(self, now: float) -> dict[int, Mapping[int, Point]]:
        """The neighbours' complete local maps received within the map timeout (sender at 0, 0)."""
        horizon = now - self.config.map_timeout_s
        return {s: m for s, (m, t) in sorted(self._maps.items()) if t >= horizon}

    def _publish_if_due(self) -> None:
        latest = self._latest
        pub = self._published
        if latest is None or (pub is not None and (pub.unsent or pub.source is latest)):
            return
        self._epoch = (self._epoch + 1) % 256
        entries = {
            n: MapEntry(n, x, y)
            for n, (x, y) in latest.positions.items()
            if n != self.addr and abs(x) <= _MAX_COORD_M and abs(y) <= _MAX_COORD_M
        }
        self._published = _Published(self._epoch, entries, set(entries), latest)

    def outgoing(self, now: float, free_bytes: int) -> tuple[Extension, ...]:
        """The report and map blocks for a message built at ``now``, in ``free_bytes`` at most.

        Fresh own distances (at most 2.55 s old) and the local map of the last
        update (no map block when that update built none); when both do not fit,
        each gets half the budget (or what the other leaves), and each rotates
        through its entries.
        """
        max_age = min(self.config.max_range_age_s, MAX_AGE_S)
        peers = [p for p, r in self._own.items() if now - r.t <= max_age]
        self._publish_if_due()
        pub = self._published
        nodes = list(pub.entries) if pub is not None else []
        need_r = 2 + 4 * len(peers) if peers else 0
        need_m = 4 + 5 * len(nodes) if nodes else 0
        budget_r, budget_m = need_r, need_m
        if need_r + need_m > free_bytes:
            half = free_bytes // 2
            if need_r <= half:
                budget_m = free_bytes - need_r
            elif need_m <= half:
                budget_r = free_bytes - need_m
            else:
                budget_r, budget_m = half, free_bytes - half
        blocks: list[Extension] = []
        chosen = self._report_rotation.pick(peers, report_capacity(budget_r))
        if chosen:
            entries = tuple(
                ReportEntry(p, self._own[p].distance_m, max(0.0, now - self._own[p].t))
                for p in chosen
            )
            blocks.append(encode_report(DistanceReport(entries)))
        if pub is not None:
            picked = self._map_rotation.pick(nodes, map_capacity(budget_m))
            if picked:
                chunk = MapChunk(pub.epoch, len(nodes), tuple(pub.entries[n] for n in picked))
                blocks.append(encode_map(chunk))
                pub.unsent.difference_update(picked)
        return tuple(blocks)

    def update(self, now: float) -> MapUpdate:
        """Rebuild the local map from the fresh ranges and merge the neighbours' fresh maps."""
        cfg = self.config
        horizon = now - cfg.max_range_age_s
        self._ranges = {k: r for k, r in self._ranges.items() if r.t >= horizon}
        self._own = {p: r for p, r in self._own.items() if r.t >= horizon}
        heard_horizon = now - cfg.neighbour_timeout_s
        self._heard = {a: t for a, t in self._heard.items() if t >= heard_horizon}
        maps = self.neighbour_maps(now)
        self._maps = {s: self._maps[s] for s in maps}
        self._assembling = {s: a for s, a in self._assembling.items() if s in self._heard}
        neighbours = self.neighbours(now)
        local = build_local_map(self.addr, neighbours, self._ranges, now, cfg)
        self._latest = local
        if local is None:
            # Receivers take a map as fresh when it arrives: the last one, re-sent, would
            # outlive what it was built from. The next map is published under a new epoch.
            self._published = None
        merged = None
        if local is not None:
            received = {s: m for s, m in maps.items() if s in neighbours}
            merged = merge_maps(
                local, received, min_common=cfg.min_common, min_width_m=cfg.min_width_m
            )
        return MapUpdate(now, local, merged)
