"""The slot-level simulator and the independent checker, on random and chosen topologies."""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmd.mac.tdma import Contention, TdmaConfig
from swarmd.sim.tdma_check import check_schedule, unit_disk_links, within_two_hops
from swarmd.sim.tdma_slots import SlotSimulation, settled_frame


def test_checker_finds_one_and_two_hop_conflicts() -> None:
    # A line 1 - 2 - 3 - 4, 4 m apart, range 5 m.
    positions = {1: (0.0, 0.0), 2: (4.0, 0.0), 3: (8.0, 0.0), 4: (12.0, 0.0)}
    links = unit_disk_links(positions, 5.0)
    assert links == {1: {2}, 2: {1, 3}, 3: {2, 4}, 4: {3}}
    assert within_two_hops(links)[1] == {2, 3}
    schedule = {1: [1, 5], 2: [2], 3: [3, 5], 4: [4, 1]}
    report = check_schedule(positions, 5.0, schedule, n_slots=5)
    assert [(c.a, c.b, c.hops, c.slots) for c in report.conflicts] == [(1, 3, 2, (5,))]
    assert not report.ok
    # 1 and 4 are three hops apart: sharing slot 1 is spatial reuse, not a conflict.
    assert report.multiplexed == 2
    clean = check_schedule(positions, 5.0, {1: [1, 5], 2: [2], 3: [3], 4: [4, 1, 5]}, n_slots=5)
    assert clean.ok
    assert clean.idle[3] == ()  # slot 5 is used within two hops of 3 (by 1)
    assert check_schedule(positions, 5.0, {1: [2], 2: [2]}).missing_own == (1,)


def run(
    positions: dict[int, tuple[float, float]],
    frames: int = 30,
    contention: Contention = Contention.PRIORITY,
    **kw: object,
) -> None:
    n = max(positions)
    config = TdmaConfig(n_slots=n, contention=contention)
    sim = SlotSimulation(config, positions, 5.0, **kw)  # type: ignore[arg-type]
    result = sim.run(frames)
    settled = settled_frame(result.frames)
    assert settled is not None and settled < frames - 2
    report = check_schedule(result.positions, 5.0, result.schedule(), n_slots=n)
    assert report.ok, report.conflicts[:3]
    assert report.idle_nodes == 0  # every slot free within two hops was taken
    for node, slots in result.schedule().items():
        assert node in slots


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 24),
    size=st.floats(4.0, 25.0),
    seed=st.integers(0, 10_000),
    contention=st.sampled_from([Contention.PRIORITY, Contention.FAIR]),
)
def test_random_graphs_converge_conflict_free(
    n: int, size: float, seed: int, contention: Contention
) -> None:
    """Random positions in a square of ``size`` m with 5 m range: sparse to multi-hop."""
    rng = random.Random(seed)
    positions = {i: (rng.uniform(0, size), rng.uniform(0, size)) for i in range(1, n + 1)}
    run(positions, contention=contention)


def test_drifting_clocks_stay_in_their_slots() -> None:
    """±20 ppm clocks (40 ppm between two nodes): the guard keeps every frame in its slot."""
    rng = random.Random(4)
    positions = {i: (rng.uniform(0, 12), rng.uniform(0, 12)) for i in range(1, 21)}
    run(positions, frames=40, drift_ppm=20.0, seed=4)


def test_joins_and_leaves_reconverge() -> None:
    rng = random.Random(2)
    positions = {i: (rng.uniform(0, 2), rng.uniform(0, 2)) for i in range(1, 13)}
    config = TdmaConfig(n_slots=12)
    sim = SlotSimulation(
        config, positions, 5.0, joins={9: 10, 10: 10, 11: 10, 12: 10}, leaves={1: 25, 2: 25}
    )
    result = sim.run(40)
    report = check_schedule(result.positions, 5.0, result.schedule(), n_slots=12)
    assert report.ok and report.idle_nodes == 0
    assert set(result.schedule()) == set(range(3, 13))
    # The joiners' own slots were used by the others before they came: they were
    # heard in their join windows and given their slots back.
    assert all(node in result.schedule()[node] for node in (9, 10, 11, 12))
    assert settled_frame(result.frames) is not None


def test_bad_setup() -> None:
    with pytest.raises(ValueError):
        SlotSimulation(TdmaConfig(n_slots=3), {4: (0.0, 0.0)}, 5.0)
    with pytest.raises(ValueError):
        SlotSimulation(TdmaConfig(n_slots=3), {1: (0.0, 0.0)}, 5.0, airtime_s=0.002)
