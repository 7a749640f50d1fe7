"""The central reference packings and the checker's fairness figures (docs/experiments.md)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmd.sim.tdma_check import check_schedule, fair_share_threshold, slot_shares, unit_disk_links
from swarmd.sim.tdma_experiments import FAIRNESS_RULES, SLOT_S, layout_seed, scale_positions
from swarmd.sim.tdma_packing import PackingRule, greedy_packing, most_users

# A line 1 - 2 - 3 - 4, 4 m apart, range 5 m: 1 and 4 are three hops apart.
LINE = {1: (0.0, 0.0), 2: (4.0, 0.0), 3: (8.0, 0.0), 4: (12.0, 0.0)}


def test_degree_first_gives_the_ends_of_a_line_each_others_slot() -> None:
    links = unit_disk_links(LINE, 5.0)
    schedule = greedy_packing(links, 4, PackingRule("degree"), np.random.default_rng(0))
    assert schedule == {1: (1, 4), 2: (2,), 3: (3,), 4: (1, 4)}
    report = check_schedule(LINE, 5.0, schedule, n_slots=4)
    assert report.ok and report.idle_nodes == 0 and report.multiplexed == 2


def test_the_exact_optimum_bounds_every_packing_slot_by_slot() -> None:
    assert [most_users(unit_disk_links(LINE, 5.0), s) for s in (1, 2, 3, 4)] == [2, 1, 1, 2]
    positions = scale_positions(120, 7)
    links = unit_disk_links(positions, 5.0)
    best = [most_users(links, s) for s in range(1, 121)]
    for rule in (PackingRule("dynamic"), PackingRule("degree"), PackingRule("random")):
        schedule = greedy_packing(links, 120, rule, np.random.default_rng(7))
        users = [sum(s in held for held in schedule.values()) for s in range(1, 121)]
        assert all(u <= b for u, b in zip(users, best, strict=True)), rule.name
    dynamic = greedy_packing(links, 120, PackingRule("dynamic"), np.random.default_rng(7))
    assert sum(len(h) for h in dynamic.values()) >= 0.95 * sum(best)  # near the optimum


def test_slot_shares() -> None:
    shares = slot_shares([2, 1, 1, 2])
    assert shares.mean == 1.5 and shares.median == 1.5
    assert shares.jain == pytest.approx(36 / 40)
    assert shares.top5_share == pytest.approx(2 / 6)  # the one richest node
    assert (shares.p10, shares.p90, shares.max) == (1, 2, 2)
    one_holds_all = slot_shares([0] * 99 + [100])
    assert one_holds_all.jain == pytest.approx(0.01) and one_holds_all.top5_share == 1.0
    with pytest.raises(ValueError):
        slot_shares([])


def test_the_checker_names_the_nodes_above_the_fair_share() -> None:
    # Node 2 has three nodes within two hops: §V-E lets it hold up to 2·6/3 = 4 slots.
    assert fair_share_threshold(6, 3) == 4
    fair = check_schedule(LINE, 5.0, {1: [1], 2: [2, 5, 6, 4], 3: [3], 4: [4]}, n_slots=6)
    assert fair.above_fair_share == ()
    unfair = check_schedule(LINE, 5.0, {1: [1], 2: [2, 5, 6, 4, 1], 3: [3], 4: [4]}, n_slots=6)
    assert unfair.above_fair_share == (2,)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_packing_is_conflict_free_and_the_caps_hold(seed: int) -> None:
    positions = scale_positions(150, seed)
    links = unit_disk_links(positions, 5.0)
    for rule in FAIRNESS_RULES:
        schedule = greedy_packing(links, 150, rule, np.random.default_rng(seed))
        report = check_schedule(positions, 5.0, schedule, n_slots=150)
        assert report.ok, rule.name
        if rule.capped:
            assert report.above_fair_share == (), rule.name
        else:
            assert report.idle_nodes == 0, rule.name  # a greedy packing leaves nothing free


def test_at_1000_nodes_a_central_packing_meets_the_bar_without_starving_anyone() -> None:
    """The claims of docs/experiments.md § tdma-fairness, on tdma-scalability's first layout."""
    positions = scale_positions(1000, layout_seed(1, 1000, 0))
    links = unit_disk_links(positions, 5.0)

    def figures(rule: PackingRule) -> tuple[float, float, float]:
        schedule = greedy_packing(links, 1000, rule, np.random.default_rng(0))
        report = check_schedule(positions, 5.0, schedule, n_slots=1000)
        assert report.ok and report.idle_nodes == 0
        ln_ss = (1 + report.mean_neighbors) * report.mean_send_slots / (1000 * SLOT_S)
        return ln_ss, report.shares.median, report.shares.jain

    # A fixed order, fewest 2-hop neighbours first, reaches the bar only by starving...
    ln_ss, median, _ = figures(PackingRule("degree"))
    assert ln_ss >= 0.9 / SLOT_S and median <= 2
    # ...but re-counting the competitors still free after each pick packs more, and a
    # small weight on the slots held shares them more evenly than the distributed rule.
    ln_ss, median, jain = figures(PackingRule("dynamic", held_weight=0.15))
    assert ln_ss >= 0.9 / SLOT_S and median >= 20 and jain > 0.5
    # Weighed more, the slots are shared about evenly at the paper's Avg_sS (28.28).
    ln_ss, median, jain = figures(PackingRule("dynamic", held_weight=1.0))
    assert ln_ss > 280 and median >= 25 and jain > 0.8
