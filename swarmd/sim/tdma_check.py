"""An independent check of a TDMA schedule: from positions and send slots only.

It knows nothing of the scheduler: it builds the unit-disk graph of the
communication range itself and reports every pair of nodes within two hops
that share a send slot (a receiver between them, or one of them, would lose
frames), the slots each node could still take (free within two hops), whether
every node holds its own slot, how much of the channel each node's
neighbourhood uses, and how evenly the slots are shared (:func:`slot_shares`;
the nodes above the fair share of seed 003 §V-E). ``swarmd sim``-style results
(``positions``, ``range_m``, ``schedule``) can be checked by anyone with the
same function.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Conflict",
    "ScheduleReport",
    "SlotShares",
    "check_schedule",
    "fair_share_threshold",
    "slot_shares",
    "unit_disk_links",
    "within_two_hops",
]


def unit_disk_links(
    positions: Mapping[int, Sequence[float]], range_m: float
) -> dict[int, frozenset[int]]:
    """Each node's neighbours: the others within ``range_m`` (inclusive)."""
    ids = sorted(positions)
    if not ids:
        return {}
    xyz = np.array([list(positions[i]) for i in ids], dtype=float)
    d2 = ((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(axis=2)
    near = d2 <= range_m * range_m
    np.fill_diagonal(near, False)
    return {
        ids[a]: frozenset(ids[b] for b in np.flatnonzero(near[a]).tolist()) for a in range(len(ids))
    }


def within_two_hops(links: Mapping[int, frozenset[int]]) -> dict[int, frozenset[int]]:
    """Each node's 1- and 2-hop neighbours (itself excluded)."""
    out = {}
    for node, first in links.items():
        reach = set(first)
        for other in first:
            reach |= links[other]
        reach.discard(node)
        out[node] = frozenset(reach)
    return out


@dataclass(frozen=True, slots=True)
class Conflict:
    """Two nodes within two hops that send in the same slots."""

    a: int
    b: int
    #: 1: neighbours; 2: a common neighbour hears both.
    hops: int
    slots: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class ScheduleReport:
    nodes: int
    n_slots: int
    conflicts: tuple[Conflict, ...]
    #: Nodes not holding their own slot.
    missing_own: tuple[int, ...]
    #: Per node, slots free within two hops (it could still take them); empty = maximal.
    idle: Mapping[int, tuple[int, ...]]
    mean_neighbors: float
    mean_send_slots: float
    #: Mean over nodes of the slots used in the node's closed neighbourhood, / n_slots.
    neighborhood_usage: float
    #: Slots used by more than one node (spatial reuse).
    multiplexed: int
    #: Nodes holding more than :func:`fair_share_threshold` slots (§V-E would make them release).
    above_fair_share: tuple[int, ...]
    #: How evenly the send slots are spread over the nodes.
    shares: SlotShares

    @property
    def ok(self) -> bool:
        """No conflict and every node keeps its own slot."""
        return not self.conflicts and not self.missing_own

    @property
    def idle_nodes(self) -> int:
        return sum(1 for slots in self.idle.values() if slots)


def fair_share_threshold(n_slots: int, two_hop: int) -> float:
    """Seed 003 §V-E: a node with more than 2n/card(aN²) send slots must release some."""
    return 2 * n_slots / two_hop if two_hop else math.inf


@dataclass(frozen=True, slots=True)
class SlotShares:
    """The spread of send-slot counts over the nodes of one schedule."""

    mean: float
    median: float
    #: 10th and 90th percentiles (nearest rank).
    p10: int
    p90: int
    max: int
    #: Jain's index (Σx)² / (N·Σx²): 1 when every node holds as many, 1/N when one holds all.
    jain: float
    #: The share of all send slots held by the 5 % of nodes that hold the most.
    top5_share: float


def slot_shares(counts: Sequence[int]) -> SlotShares:
    """:class:`SlotShares` of the per-node send-slot ``counts`` (at least one node)."""
    if not counts:
        raise ValueError("no nodes")
    ranked = sorted(counts)
    total = sum(ranked)
    squares = sum(c * c for c in ranked)
    top = max(1, round(len(ranked) * 0.05))

    def rank(q: float) -> int:
        return ranked[min(len(ranked) - 1, max(0, math.ceil(q * len(ranked)) - 1))]

    return SlotShares(
        mean=total / len(ranked),
        median=statistics.median(ranked),
        p10=rank(0.10),
        p90=rank(0.90),
        max=ranked[-1],
        jain=total * total / (len(ranked) * squares) if squares else 1.0,
        top5_share=sum(ranked[-top:]) / total if total else 0.0,
    )


def check_schedule(
    positions: Mapping[int, Sequence[float]],
    range_m: float,
    schedule: Mapping[int, Iterable[int]],
    *,
    n_slots: int | None = None,
) -> ScheduleReport:
    """Check ``schedule`` (node -> send slots) on the unit-disk graph of ``positions``.

    ``n_slots`` defaults to the largest node ID (the frame of seed 003).
    Raises ValueError when a scheduled node has no position.
    """
    missing = set(schedule) - set(positions)
    if missing:
        raise ValueError(f"nodes without a position: {sorted(missing)}")
    pos = {node: positions[node] for node in schedule}
    links = unit_disk_links(pos, range_m)
    two = within_two_hops(links)
    slots = {node: frozenset(int(s) for s in schedule[node]) for node in schedule}
    n = n_slots if n_slots is not None else max(schedule, default=0)
    everything = frozenset(range(1, n + 1))
    conflicts = []
    for a in sorted(slots):
        for b in sorted(two[a]):
            if b <= a:
                continue
            shared = slots[a] & slots[b]
            if shared:
                hops = 1 if b in links[a] else 2
                conflicts.append(Conflict(a, b, hops, tuple(sorted(shared))))
    idle = {}
    usage = []
    for node in sorted(slots):
        used_near: set[int] = set(slots[node])
        for other in two[node]:
            used_near |= slots[other]
        idle[node] = tuple(sorted(everything - used_near))
        closed: set[int] = set(slots[node])
        for other in links[node]:
            closed |= slots[other]
        usage.append(len(closed & everything) / n if n else 0.0)
    users: dict[int, int] = {}
    for node_slots in slots.values():
        for s in node_slots:
            users[s] = users.get(s, 0) + 1
    return ScheduleReport(
        nodes=len(slots),
        n_slots=n,
        conflicts=tuple(conflicts),
        missing_own=tuple(node for node in sorted(slots) if node not in slots[node]),
        idle=idle,
        mean_neighbors=statistics.fmean(len(v) for v in links.values()) if links else 0.0,
        mean_send_slots=statistics.fmean(len(v) for v in slots.values()) if slots else 0.0,
        neighborhood_usage=statistics.fmean(usage) if usage else 0.0,
        multiplexed=sum(1 for count in users.values() if count > 1),
        above_fair_share=tuple(
            node
            for node in sorted(slots)
            if len(slots[node]) > fair_share_threshold(n, len(two[node]))
        ),
        shares=slot_shares([len(v) for v in slots.values()] or [0]),
    )
