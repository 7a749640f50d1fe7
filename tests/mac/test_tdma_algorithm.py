"""Algorithm 1 of seed 003 on the paper's worked examples (Fig. 5, Fig. 6 / Table II).

The paper's steps are synchronous: in each step every node recomputes its cS
from the send slots taken so far, then runs Algorithm 1 against the others' cS.
The four nodes are within one hop of each other, so every slot one of them takes
leaves everyone's cS. The outer nodes of Fig. 6 only shape the initial cS.
"""

from __future__ import annotations

from swarmd.mac.tdma import Contention, allocate, contention_key, mask_of, slots_of

Sets = dict[int, frozenset[int]]


def run_steps(
    initial: Sets, contention: Contention, own: dict[int, int], steps: int = 5
) -> list[tuple[Sets, Sets]]:
    """(cS, newly taken) of every node per step, until nobody has candidates."""
    taken: dict[int, set[int]] = {node: set() for node in initial}
    trace = []
    for _ in range(steps):
        used = set().union(*taken.values())
        cs = {node: frozenset(initial[node] - used) for node in initial}
        if not any(cs.values()):
            trace.append((cs, {node: frozenset() for node in initial}))
            break
        keys = {
            node: contention_key(mask_of(cs[node]), [mask_of(cs[o]) for o in cs if o != node])
            for node in cs
        }
        new = {}
        for node in initial:
            peers = [(o, mask_of(cs[o]), 1 + len(taken[o]), keys[o]) for o in initial if o != node]
            got = allocate(
                node, mask_of(cs[node]), 1 + len(taken[node]), keys[node], peers, contention
            )
            new[node] = frozenset(slots_of(got))
        for node, slots in new.items():
            taken[node] |= slots
        trace.append((cs, new))
    # Every slot goes to one node (a conflict-free assignment) ...
    owners = [s for slots in taken.values() for s in slots]
    assert len(owners) == len(set(owners))
    assert not set(own.values()) & set(owners)
    return trace


# Table II: own slots s_i..s_p outside 1..6 (here 8, 7, 9, 10: n_j has the lowest ID).
NI, NJ, NK, NP = 8, 7, 9, 10
TABLE2 = {
    NI: frozenset({2, 3, 4, 5, 6}),
    NJ: frozenset({1, 2, 3, 4}),
    NK: frozenset({3, 4, 5, 6}),
    NP: frozenset({4, 5}),
}
OWN = {NI: NI, NJ: NJ, NK: NK, NP: NP}


def test_table2_trace_paper_rule() -> None:
    """The literal Algorithm 1 reproduces Table II step by step."""
    trace = run_steps(TABLE2, Contention.PAPER, OWN)
    (cs0, new0), (cs1, new1), (cs2, new2) = trace
    assert cs0 == TABLE2
    assert new0 == {NI: frozenset(), NJ: {1}, NK: {6}, NP: {5}}
    # Table II step 2: cS_i = cS_j = {2,3,4} (siblings), cS_k = {3,4}, cS_p = {4}.
    assert cs1 == {NI: {2, 3, 4}, NJ: {2, 3, 4}, NK: {3, 4}, NP: {4}}
    # Siblings i and j share {2}: the rank-0 slot goes to the higher ID (i).
    assert new1 == {NI: {2}, NJ: frozenset(), NK: {3}, NP: {4}}
    assert cs2 == dict.fromkeys(TABLE2, frozenset())
    assert new2 == dict.fromkeys(TABLE2, frozenset())


def test_table2_final_sets() -> None:
    """Final send sets of Table II: {s_i,2}, {s_j,1}, {s_k,6,3}, {s_p,5,4}."""
    trace = run_steps(TABLE2, Contention.PAPER, OWN)
    final = {node: set().union(*(new[node] for _, new in trace)) for node in TABLE2}
    assert final == {NI: {2}, NJ: {1}, NK: {3, 6}, NP: {4, 5}}


def test_table2_priority_rule_is_conflict_free_and_complete() -> None:
    """The default rule allocates the same six slots in one step, to other owners.

    Its key (mean overlap of each candidate slot, x16) is 29, 24, 32, 40 for
    n_i, n_j, n_k, n_p, so n_j (fewest overlaps) wins 1-4 and n_i wins 5-6: a
    conflict-free, complete assignment, but not Table II's counts (2, 2, 3, 3).
    """
    trace = run_steps(TABLE2, Contention.PRIORITY, OWN)
    (_, new0), (cs1, _) = trace
    assert new0 == {NI: {5, 6}, NJ: {1, 2, 3, 4}, NK: frozenset(), NP: frozenset()}
    assert not any(cs1.values())


# Fig. 5: the regions A..G as sets of several slots each ("no matter how many slots in
# each set"). cS_i = BCDEFG, cS_j = ABCD, cS_k = CDEG, cS_p = DE.
A, B, C, D = frozenset({1, 2}), frozenset({3, 4, 5, 6}), frozenset({7, 8}), frozenset({9})
E, F, G = frozenset({10, 11}), frozenset({12}), frozenset({13, 14, 15})
FIG5 = {
    21: B | C | D | E | F | G,  # n_i
    20: A | B | C | D,  # n_j
    22: C | D | E | G,  # n_k
    23: D | E,  # n_p
}


def test_fig5_steps() -> None:
    trace = run_steps(FIG5, Contention.PAPER, {n: n for n in FIG5})
    (_, new0), (cs1, new1), (cs2, _) = trace
    # Step 0: unique shdS {F} for n_i, {A} for n_j, {G} for n_k, {E} for n_p.
    assert new0 == {21: F, 20: A, 22: G, 23: E}
    # Step 1: n_i and n_j are siblings with cS = B∪C∪D and share B evenly; n_k gets C,
    # n_p gets D.
    assert cs1[21] == cs1[20] == B | C | D
    assert new1[22] == C and new1[23] == D
    assert new1[21] | new1[20] == B and not new1[21] & new1[20]
    assert len(new1[21]) == len(new1[20]) == 2
    assert not any(cs2.values())


def test_siblings_split_evenly_by_descending_id() -> None:
    cs = mask_of(range(6, 26))  # Fig. 13 stage 1: four siblings share slots 6..25
    nodes = [1, 3, 4, 5]
    got = {
        node: slots_of(allocate(node, cs, 1, 0, [(o, cs, 1, 0) for o in nodes if o != node]))
        for node in nodes
    }
    assert got[5] == (6, 10, 14, 18, 22)
    assert got[4] == (7, 11, 15, 19, 23)
    assert got[3] == (8, 12, 16, 20, 24)
    assert got[1] == (9, 13, 17, 21, 25)


def test_paper_rule_deadlocks_on_incomparable_sets() -> None:
    """Three pairwise incomparable cS: every overlap is removed by both sides (§V-C)."""
    sets = {1: mask_of({10, 11}), 2: mask_of({11, 12}), 3: mask_of({12, 10})}
    for node, cs in sets.items():
        peers = [(o, c, 1, 0) for o, c in sets.items() if o != node]
        assert allocate(node, cs, 1, 0, peers, Contention.PAPER) == 0
        # The priority rule gives every slot to exactly one of them.
    winners = {
        node: allocate(
            node,
            cs,
            1,
            contention_key(cs, [c for o, c in sets.items() if o != node]),
            [
                (o, c, 1, contention_key(c, [x for y, x in sets.items() if y != o]))
                for o, c in sets.items()
                if o != node
            ],
        )
        for node, cs in sets.items()
    }
    slots = [s for mask in winners.values() for s in slots_of(mask)]
    assert sorted(slots) == [10, 11, 12]


def test_priority_order_ties() -> None:
    """Equal keys: fewer send slots wins, then the higher ID (Eq. (1)'s order)."""
    cs_a, cs_b = mask_of({1, 2}), mask_of({2, 3})
    assert slots_of(allocate(5, cs_a, 2, 7, [(6, cs_b, 3, 7)])) == (1, 2)
    assert slots_of(allocate(6, cs_b, 3, 7, [(5, cs_a, 2, 7)])) == (3,)
    assert slots_of(allocate(5, cs_a, 2, 7, [(6, cs_b, 2, 7)])) == (1,)
    assert slots_of(allocate(6, cs_b, 2, 7, [(5, cs_a, 2, 7)])) == (2, 3)


def test_fair_order_puts_the_send_slots_before_the_key() -> None:
    """Node 5 has the smaller key, node 6 fewer send slots: the shared slot 2 goes to 5 by
    priority and to 6 by fairness, and in each mode exactly one of them takes it."""
    cs_a, cs_b = mask_of({1, 2}), mask_of({2, 3})
    for mode, winner in ((Contention.PRIORITY, 5), (Contention.FAIR, 6)):
        a = allocate(5, cs_a, 4, 10, [(6, cs_b, 2, 30)], mode)
        b = allocate(6, cs_b, 2, 30, [(5, cs_a, 4, 10)], mode)
        assert not a & b, mode
        assert (2 in slots_of(a), 2 in slots_of(b)) == (winner == 5, winner == 6), mode
