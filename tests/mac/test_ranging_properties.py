"""Properties of the ranging core on ideal static swarms (issue: exactness within 1 tick)."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.mac.dstwr import METRES_PER_TICK
from swarmd.mac.events import RangingKind
from swarmd.mac.message import RangingMessage
from swarmd.mac.ranging import ProtocolName, RangingConfig, Selection, SwarmRanging
from tests.mac.harness import Swarm


def _random_swarm(rng: random.Random, n: int, config: RangingConfig, drift: float) -> Swarm:
    positions = {
        a: (rng.uniform(0, 6), rng.uniform(0, 6), rng.uniform(0, 2)) for a in range(1, n + 1)
    }
    offsets = {a: rng.randrange(1 << 40) for a in positions}
    drifts = {a: rng.uniform(-drift, drift) for a in positions}
    return Swarm(positions, config, offsets=offsets, drift_ppm=drifts)


def _run(swarm: Swarm, rng: random.Random, k: int, duration: float, loss: float) -> None:
    """Random periods 40..80 ms; each receiver loses at most k-1 consecutive frames of a sender."""
    nxt = {a: rng.uniform(0, 0.08) for a in swarm.nodes}
    streak = {(a, b): 0 for a in swarm.nodes for b in swarm.nodes if a != b}
    while True:
        sender = min(nxt, key=nxt.__getitem__)
        t = nxt[sender]
        if t > duration:
            break
        lost = []
        for rx in swarm.nodes:
            if rx == sender:
                continue
            if streak[(sender, rx)] < k - 1 and rng.random() < loss:
                streak[(sender, rx)] += 1
                lost.append(rx)
            else:
                streak[(sender, rx)] = 0
        swarm.tx(sender, t, lost)
        nxt[sender] = t + rng.uniform(0.04, 0.08)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 6),
    k=st.integers(2, 6),
    loss=st.floats(0.0, 0.5),
    protocol=st.sampled_from([ProtocolName.SRV2, ProtocolName.SRV1, ProtocolName.IEEE]),
)
def test_distances_exact_within_one_tick(
    seed: int, n: int, k: int, loss: float, protocol: ProtocolName
) -> None:
    rng = random.Random(seed)
    config = RangingConfig(protocol=protocol, k=k)
    swarm = _random_swarm(rng, n, config, drift=0.0)
    _run(swarm, rng, k, duration=3.0, loss=loss)
    assert swarm.distances, "an ideal swarm must range"
    for node, d in swarm.distances:
        true_tof = swarm.distance(node, d.peer) / METRES_PER_TICK
        assert abs(d.tof_ticks - true_tof) <= 1.0, (node, d)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), loss=st.floats(0.0, 0.4))
def test_drift_20ppm_at_10m_within_2cm(seed: int, loss: float) -> None:
    rng = random.Random(seed)
    config = RangingConfig(k=5)
    positions = {1: (0.0, 0.0, 0.0), 2: (9.9, 0.0, 0.0), 3: (0.0, 9.9, 0.0)}
    offsets = {a: rng.randrange(1 << 40) for a in positions}
    drifts = {a: rng.choice([-20.0, 20.0]) * rng.uniform(0.5, 1.0) for a in positions}
    swarm = Swarm(positions, config, offsets=offsets, drift_ppm=drifts)
    _run(swarm, rng, 5, duration=5.0, loss=loss)
    kinds = {d.kind for _, d in swarm.distances}
    assert RangingKind.REGULAR in kinds
    for node, d in swarm.distances:
        assert abs(d.distance_m - swarm.distance(node, d.peer)) <= 0.02, (node, d)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), run_length=st.integers(3, 12), k=st.integers(3, 6))
def test_lemma1_one_compensatory_per_inconsistent_duration(
    seed: int, run_length: int, k: int
) -> None:
    """Seed 000 Lemma 1: Y sends ``run_length`` >= 3 messages, A silent: one compensatory."""
    rng = random.Random(seed)
    swarm = Swarm(
        {1: (0.0, 0.0, 0.0), 2: (rng.uniform(0.5, 9.0), 0.0, 0.0)},
        RangingConfig(k=k),
        offsets={1: rng.randrange(1 << 40), 2: rng.randrange(1 << 40)},
    )
    t = 0.0
    for _ in range(6):  # consistent alternation, ending with Y's message: regular rangings
        for sender in (1, 2):
            t += 0.05
            swarm.tx(sender, t)
    before = len(swarm.distances)
    assert swarm.distances[-1][1].kind is RangingKind.REGULAR
    for _ in range(run_length):  # the inconsistent duration: only Y transmits, no new report
        t += 0.05
        swarm.tx(2, t)
    during = [d for node, d in swarm.distances[before:] if node == 1]
    assert [d.kind for d in during] == [RangingKind.COMPENSATORY]


def test_adaptive_period_follows_seed002_eq6_and_eq8() -> None:
    """P = e0/(1-e0) * d/v per neighbour (Eq. 6), the node takes the minimum (Eq. 8)."""
    from swarmd.mac.ranging import AdaptivePeriod, SwarmRanging

    adaptive = AdaptivePeriod(e0=0.05, min_s=0.02, max_s=0.5, smoothing=1.0)
    config = RangingConfig(adaptive=adaptive)
    swarm = Swarm({1: (0.0, 0.0, 0.0), 2: (2.0, 0.0, 0.0), 3: (0.0, 4.0, 0.0)}, config)
    node = swarm.nodes[1]
    assert isinstance(node, SwarmRanging)
    assert node.period(0.1) == 0.1  # no neighbours yet: the caller's own period
    t = 0.0
    for _ in range(40):  # node 2 recedes at 1 m/s, node 3 approaches at 0.2 m/s
        swarm.positions[2] = (2.0 + t, 0.0, 0.0)
        swarm.positions[3] = (0.0, 4.0 - 0.2 * t, 0.0)
        for sender in (1, 2, 3):
            t += 0.02
            swarm.tx(sender, t)
    d2, d3 = swarm.distance(1, 2), swarm.distance(1, 3)
    factor = 0.05 / 0.95
    expected = {2: factor * d2 / 1.0, 3: factor * d3 / 0.2}
    by_peer = {n.peer: n.period_s for n in node.neighbors()}
    assert by_peer[2] == pytest.approx(expected[2], rel=0.15)
    assert by_peer[3] == pytest.approx(min(expected[3], 0.5), rel=0.15)
    assert node.period(0.1) == pytest.approx(min(by_peer.values()))


@pytest.mark.parametrize("selection", list(Selection))
def test_neighbours_beyond_the_unit_limit_are_counted_and_bus_boarding_takes_turns(
    selection: Selection,
) -> None:
    """Five neighbours, three body units: two are left out of every message."""
    core = SwarmRanging(1, RangingConfig(max_units=3, selection=selection))
    now = 0.0
    for addr in range(2, 7):
        core.receive(SwarmRanging(addr).build_message(now), rx_ts=1000 * addr, now=now)
    assert core.counters.left_out == 0  # nothing built yet
    reported: list[set[int]] = []
    for _ in range(4):
        now += 0.05
        msg = core.build_message(now)
        core.tx_done(msg.seq, round(now * 1e6), now)
        reported.append({unit.addr for unit in msg.units})
        assert len(msg.units) == 3 and core.counters.left_out == 2
    if selection is Selection.ADDRESS:  # always the lowest three: 5 and 6 never hear of us
        assert all(r == {2, 3, 4} for r in reported)
    else:
        assert set().union(*reported) == {2, 3, 4, 5, 6}


@pytest.mark.parametrize("all_tables", [False, True])
def test_bus_boarding_shares_the_units_evenly_among_peers_of_equal_period(all_tables: bool) -> None:
    """30 peers at one period, 24 units: every peer is reported in 4 of 5 messages.

    Equal periods tie every table reported together; the address used to break the
    tie (peers 2-19 were in every message, the rest took turns), and spec D3's
    option used to push the left-out tables' next delivery back as if reported.
    """
    config = RangingConfig(selection=Selection.BUS_BOARDING, tx_event_all_tables=all_tables)
    core = SwarmRanging(1, config)
    peers = range(2, 32)
    seqs = dict.fromkeys(peers, 0)
    reports = dict.fromkeys(peers, 0)
    now = 0.0
    for _ in range(50):
        for peer in peers:
            now += 0.2 / 31
            seqs[peer] += 1
            core.receive(RangingMessage(src=peer, seq=seqs[peer]), round(now * 1e9), now)
        now += 0.2 / 31
        msg = core.build_message(now)
        core.tx_done(msg.seq, round(now * 1e9), now)
        for unit in msg.units:
            reports[unit.addr] += 1
    assert sum(reports.values()) == 50 * 24
    assert min(reports.values()) >= 39 and max(reports.values()) <= 41  # fair share: 40


def test_srv1_paper_reports_a_reception_between_its_message_and_the_tx_report() -> None:
    """A message heard after ours was made, before its TX report came, is in our next one."""
    core = SwarmRanging(1, RangingConfig(protocol=ProtocolName.SRV1_PAPER))
    core.receive(RangingMessage(src=2, seq=1), 100, 0.0)
    first = core.build_message(0.010)
    assert [(u.addr, u.seq) for u in first.units] == [(2, 1)]
    core.receive(RangingMessage(src=2, seq=2), 200, 0.012)  # within the daemon's 5 ms TX lead
    core.tx_done(first.seq, 150, 0.015)
    second = core.build_message(0.060)
    assert [(u.addr, u.seq) for u in second.units] == [(2, 2)]
    assert core.build_message(0.110).units == ()  # nothing heard since: nothing reported


def test_a_swarm_chooses_bus_boarding_once_its_peers_outnumber_the_units() -> None:
    assert Selection.for_swarm(25) is Selection.ADDRESS  # 24 peers, 24 units
    assert Selection.for_swarm(26) is Selection.BUS_BOARDING
    assert Selection.for_swarm(9, max_units=7) is Selection.BUS_BOARDING
