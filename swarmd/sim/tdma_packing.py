"""Central reference schedules for seed 003's layouts: what a scheduler that sees everything packs.

The distributed scheduler (:mod:`swarmd.mac.tdma`) is judged against these. Each
is a greedy packing over the 2-hop conflict graph of the unit disk: for every
slot, its owner first (every node keeps its own slot), then the other nodes in
a given order, each taking the slot when nobody within two hops holds it yet.
The order decides both how many slots are used and who gets them:

* ``random`` -- a fresh random order per slot, as a random sequential packing;
* ``degree`` -- fewest 2-hop neighbours first (ties at random per slot): the
  classic static heuristic for large independent sets, the most slots of the
  fixed orders (what Eq. (9)'s LN_sS and Total_N_sS count);
* ``degree`` with ``noise`` -- the 2-hop degree plus Gaussian noise of that
  standard deviation, drawn per slot: between the two;
* ``dynamic`` -- fewest 2-hop neighbours *still able to take the slot* first,
  re-counted after every pick (the minimum-degree greedy for independent sets,
  near the optimum on unit-disk graphs: 32 users a slot on tdma-scalability's
  first 1000-node layout, where the static ``degree`` order gets 29.5 and an
  exact solver 34); with ``held_weight`` w, the key is those competitors plus
  w times the slots the node holds already, which spreads the slots;
* ``capped`` -- no node takes more than §V-E's fair share, 2n/card(aN²)
  (:func:`~swarmd.sim.tdma_check.fair_share_threshold`).

Pure: the layout's links and a seeded generator in, a schedule out, to be
checked by :func:`~swarmd.sim.tdma_check.check_schedule` like any other.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from swarmd.sim.tdma_check import fair_share_threshold, within_two_hops

__all__ = ["PackingRule", "greedy_packing", "most_users"]


@dataclass(frozen=True)
class PackingRule:
    """How :func:`greedy_packing` orders the nodes competing for a slot."""

    order: Literal["random", "degree", "dynamic"]
    #: Standard deviation of the noise added to the 2-hop degree (``degree`` only).
    noise: float = 0.0
    #: Weight of the slots already held against the competitors (``dynamic`` only).
    held_weight: float = 0.0
    #: Hold every node to §V-E's fair share.
    capped: bool = False

    @property
    def name(self) -> str:
        noise = f" + noise {self.noise:g}" if self.noise else ""
        held = f" + {self.held_weight:g} x held" if self.held_weight else ""
        return self.order + noise + held + (", capped" if self.capped else "")


def greedy_packing(
    links: Mapping[int, frozenset[int]],
    n_slots: int,
    rule: PackingRule,
    rng: np.random.Generator,
) -> dict[int, tuple[int, ...]]:
    """Send slots per node (IDs and slots 1..``n_slots``; node ``i`` owns slot ``i``)."""
    ids = sorted(links)
    index = {node: k for k, node in enumerate(ids)}
    count = len(ids)
    two = within_two_hops(links)
    conflict = np.zeros((count, count), dtype=bool)
    for node, near in two.items():
        conflict[index[node], [index[q] for q in near]] = True
    conflict[np.arange(count), np.arange(count)] = True
    degree = conflict.sum(axis=1) - 1
    caps = np.array(
        [fair_share_threshold(n_slots, int(d)) if rule.capped else math.inf for d in degree]
    )
    # Every node's own slot counts from the start, so that a cap leaves room for it.
    held = np.array([1 if 1 <= node <= n_slots else 0 for node in ids], dtype=np.int64)
    taken: list[list[int]] = [[] for _ in ids]
    weights = conflict.astype(np.int32) if rule.order == "dynamic" else conflict
    for slot in range(1, n_slots + 1):
        blocked = np.zeros(count, dtype=bool)
        owner = index.get(slot)
        if owner is not None:
            taken[owner].append(slot)
            blocked |= conflict[owner]
        if rule.order == "dynamic":
            free = ~blocked & (held + 1 <= caps)
            for k in _dynamic_picks(free, weights, held, rule.held_weight, rng):
                taken[k].append(slot)
                held[k] += 1
            continue
        for k in _order(rule, degree, rng).tolist():
            if not blocked[k] and held[k] + 1 <= caps[k]:
                taken[k].append(slot)
                held[k] += 1
                blocked |= conflict[k]
    return {node: tuple(taken[index[node]]) for node in ids}


def _dynamic_picks(
    free: npt.NDArray[np.bool_],
    conflict: npt.NDArray[np.int32],
    held: npt.NDArray[np.int64],
    held_weight: float,
    rng: np.random.Generator,
) -> list[int]:
    """The nodes that take one slot: fewest free competitors (+ w x held) first, recounted."""
    free = free.copy()
    # Free nodes within two hops of each node (the diagonal counts the node itself).
    competitors = conflict[:, free].sum(axis=1) - 1
    tie = rng.random(len(free)) * 1e-6
    picks = []
    while free.any():
        candidates = np.flatnonzero(free)
        key = competitors[candidates] + held_weight * held[candidates] + tie[candidates]
        k = int(candidates[np.argmin(key)])
        picks.append(k)
        gone = free & (conflict[k] > 0)  # k and every free node within two hops of it
        free &= ~gone
        competitors -= conflict[:, gone].sum(axis=1)
    return picks


def _order(
    rule: PackingRule, degree: npt.NDArray[np.int64], rng: np.random.Generator
) -> npt.NDArray[np.intp]:
    if rule.order == "random":
        return rng.permutation(len(degree))
    if rule.noise:
        return np.argsort(degree + rng.normal(0.0, rule.noise, len(degree)), kind="stable")
    return np.lexsort((rng.random(len(degree)), degree))


def most_users(links: Mapping[int, frozenset[int]], owner: int, time_limit_s: float = 60.0) -> int:
    """The most nodes that can share the slot ``owner`` owns: an exact optimum, for reference.

    A maximum independent set of the 2-hop conflict graph containing the owner, as an
    integer program solved by HiGHS (``scipy.optimize.milp``): one constraint per node,
    at most one user in its closed neighbourhood (two users within two hops share a
    neighbour or are neighbours). A few seconds per slot at 1000 nodes; ``ValueError``
    if the solver stops at ``time_limit_s`` without a proven optimum.
    """
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import csr_matrix

    ids = sorted(links)
    index = {node: k for k, node in enumerate(ids)}
    rows = [index[v] for v in ids for _ in range(len(links[v]) + 1)]
    cols = [index[u] for v in ids for u in (v, *links[v])]
    neighbourhoods = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    lower = np.zeros(len(ids))
    lower[index[owner]] = 1.0
    result = milp(
        -np.ones(len(ids)),
        constraints=LinearConstraint(neighbourhoods, -np.inf, 1.0),
        integrality=np.ones(len(ids)),
        bounds=Bounds(lower, np.ones(len(ids))),
        options={"time_limit": time_limit_s},
    )
    if result.status != 0:
        raise ValueError(f"no proven optimum for slot {owner}: {result.message}")
    return round(-float(result.fun))
