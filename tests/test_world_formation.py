"""The world's formation mode: relpose in, Eq. (13) pilots out (no processes, no zenoh)."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from swarmd.backends.medium_wire import OdometryRecord
from swarmd.config import DronesSection, WorldConfig
from swarmd.sim.drones import HOVER, DroneSwarm, Odometry
from swarmd.world import World
from swarmd.world_formation import FormationLink, take_off_places

#: Unix time of world time 0 in these tests.
EPOCH = 1_765_600_000.0


def _relpose(node: int, t: float, x: float, y: float, yaw: float, **entry: object) -> bytes:
    fields = {"peer": 1, "x": x, "y": y, "z": 0.0, "yaw": yaw,
              "cov": [0.01, 0.0, 0.0, 0.01, 0.0, 0.001], "updated": t} | entry  # fmt: skip
    return json.dumps({"node": node, "t": t, "peers": [fields]}).encode()


def _link() -> FormationLink:
    return FormationLink(1, {2: (0.0, -1.0), 3: (-1.0, 0.0)}, since_s=5.0, max_age_s=1.0)


def test_take_off_places_are_the_followers_in_the_leaders_frame() -> None:
    # The leader heads along +y: a follower 2 m further along +y is 2 m ahead of it.
    start = {1: (1.0, 1.0, 1.0, math.pi / 2), 2: (1.0, 3.0, 1.0, 0.3), 3: (0.0, 1.0, 1.0, 0.0)}
    places = take_off_places(start, 1)
    assert set(places) == {2, 3}
    assert places[2] == pytest.approx((2.0, 0.0))
    assert places[3] == pytest.approx((0.0, 1.0))  # 1 m along -x: to the leader's left


def test_configuration_errors_name_the_field() -> None:
    with pytest.raises(ValidationError, match="formation_places"):
        DronesSection(then="formation", formation_places={1: (1.0, 0.0)})  # the leader
    with pytest.raises(ValidationError, match="formation_places"):
        DronesSection.model_validate({"formation_places": {"2": [math.inf, 0.0]}})
    drones = {"enabled": True, "then": "formation"}
    config = WorldConfig.model_validate({"nodes": 4, "drones": drones | {"formation_leader": 9}})
    with pytest.raises(ValueError, match=r"drones\.formation_leader: 9 is not a drone \(1\.\.4\)"):
        World(config)
    places = {"formation_places": {"7": [1, 0]}}
    config = WorldConfig.model_validate({"nodes": 4, "drones": drones | places})
    with pytest.raises(ValueError, match=r"drones\.formation_places: 7"):
        World(config)


def test_the_default_places_hold_the_take_off_formation_and_listed_ones_override() -> None:
    drones = {"enabled": True, "then": "formation", "formation_places": {"3": [0.5, 0.5]}}
    world = World(WorldConfig.model_validate({"nodes": 3, "drones": drones,
                                              "mobility": {"model": "static-grid"}}))  # fmt: skip
    assert world.drones is not None and world.formation is not None
    link = world.formation
    assert link.leader == 1 and link.followers == (2, 3)
    assert link.places[2] == pytest.approx(world.drones.relative(1, 2, 0.0)[:2])
    assert link.places[3] == (0.5, 0.5)


def test_a_fused_estimate_is_placed_on_the_worlds_time_axis_by_its_age() -> None:
    link = _link()
    # Published at Unix EPOCH + 9.7, received at world time 10.0 = Unix EPOCH + 10.0.
    link.relpose(2, _relpose(2, EPOCH + 9.7, 1.0, 2.0, 0.1), 10.0, EPOCH + 10.0)
    assert link.counters["used"] == 1
    pose = link.source(2).pose(1, 9.0)  # asked before the estimate's time: held
    assert pose is not None and pose.t == pytest.approx(9.7)
    assert (pose.x, pose.y, pose.yaw) == pytest.approx((1.0, 2.0, 0.1))
    assert link.source(2).pose(1, 10.69) is not None  # no odometry yet: held, not extrapolated
    assert link.source(2).pose(1, 10.71) is None  # older than max_age_s: the pilot hovers
    assert link.source(3).pose(1, 10.0) is None  # another follower's node said nothing yet
    assert link.source(2).pose(3, 10.0) is None  # only the leader is tracked


def test_a_sample_from_a_clock_ahead_counts_as_new_on_arrival() -> None:
    link = _link()
    link.relpose(2, _relpose(2, EPOCH + 10.5, 1.0, 0.0, 0.0), 10.0, EPOCH + 10.0)
    pose = link.source(2).pose(1, 10.0)
    assert pose is not None and pose.t == 10.0


def test_estimates_are_extrapolated_with_both_drones_odometry() -> None:
    link = _link()
    link.relpose(2, _relpose(2, EPOCH + 10.0, 1.0, 0.0, 0.0), 10.0, EPOCH + 10.0)
    # The leader flies 0.5 m/s ahead (its frame, same heading as ours); we fly 0.2 m/s left.
    link.odometry([OdometryRecord(1, 0.5, 0.0, 0.0, 1.0), OdometryRecord(2, 0.0, 0.2, 0.0, 1.0)])
    pose = link.source(2).pose(1, 10.4)
    assert pose is not None
    assert (pose.x, pose.y, pose.yaw) == pytest.approx((1.2, -0.08, 0.0))
    assert link.source(2).peer_state(1) == (0.5, 0.0, 0.0, 1.0)  # the leader's own odometry
    assert link.source(2).peer_state(3) is None


def test_bad_payloads_are_counted_by_reason_and_never_raise() -> None:
    link = _link()
    t = EPOCH + 10.0
    good = _relpose(2, t, 1.0, 0.0, 0.0)
    for payload, follower in [
        (b"{not json", 2),
        (b'{"node": 2, "t": 1.0}', 2),  # no peers
        (good, 3),  # node 2's sample on node 3's key
        (_relpose(2, t, math.nan, 0.0, 0.0), 2),
        (_relpose(2, t, 1.0, 0.0, 0.0, updated=None), 2),  # no distance fused yet
        (_relpose(2, t, 1.0, 0.0, 0.0, peer=3), 2),  # tracks someone else only
        (good, 1),  # the leader's own relpose: not a follower's, ignored
    ]:
        link.relpose(follower, payload, 10.0, t)
    assert link.source(2).pose(1, 10.0) is None
    link.relpose(2, good, 10.0, t)
    link.relpose(2, _relpose(2, t - 0.5, 0.0, 0.0, 0.0), 10.0, t)  # older than the one kept
    expected = {"received": 8, "used": 1, "unfused": 1, "no-leader": 1, "out-of-order": 1,
                "bad-json": 1, "invalid": 1, "node-mismatch": 1, "non-finite": 1}  # fmt: skip
    assert link.counters == expected
    pose = link.source(2).pose(1, 10.0)
    assert pose is not None and pose.x == 1.0


def test_a_follower_without_a_fresh_estimate_hovers() -> None:
    link = _link()
    link.odometry([OdometryRecord(1, 0.5, 0.0, 0.0, 1.0), OdometryRecord(2, 0.0, 0.0, 0.0, 1.0)])
    pilot = link.pilot(2)
    odometry = Odometry(10.0, 0.0, 0.0, 0.0, 1.0)
    assert pilot.command(odometry) == HOVER  # nothing yet
    link.relpose(2, _relpose(2, EPOCH + 10.0, 1.0, 0.0, 0.0), 10.0, EPOCH + 10.0)
    assert pilot.command(odometry) != HOVER
    assert pilot.command(odometry._replace(t=11.5)) == HOVER  # stale


def _fly(world: World, since: float, until: float, silent: frozenset[int] = frozenset()) -> None:
    """A perfect node per follower: relpose from the truth at 10 Hz, odometry at 20 Hz."""
    drones, link = world.drones, world.formation
    assert drones is not None and link is not None
    k = round(since / 0.05)
    while (t := k * 0.05) <= until:
        link.odometry(OdometryRecord(a, o.vx, o.vy, o.yaw_rate, o.height)
                      for a in drones.addresses for o in [drones.odometry(a, t)])  # fmt: skip
        if k % 2 == 0:
            for f in link.followers:
                if f not in silent:
                    x, y, yaw = drones.relative(f, link.leader, t)
                    link.relpose(f, _relpose(f, EPOCH + t, x, y, yaw), t, EPOCH + t)
        k += 1


def _leader_path(drones: DroneSwarm, since: float, until: float) -> float:
    return max(math.dist(drones.position(1, since), drones.position(1, since + 0.5 * i))
               for i in range(int((until - since) / 0.5) + 1))  # fmt: skip


def test_followers_fly_to_their_places_and_one_whose_node_falls_silent_hovers() -> None:
    drones_section = {"enabled": True, "then": "formation", "init_s": 2.0, "init_v_max_m_s": 1.0,
                      "formation_places": {"2": [0.0, -1.5], "3": [-1.5, 0.0]}}  # fmt: skip
    config = WorldConfig.model_validate({"nodes": 3, "seed": 4, "drones": drones_section,
                                         "mobility": {"model": "static-grid"}})  # fmt: skip
    world = World(config)
    drones, link = world.drones, world.formation
    assert drones is not None and link is not None
    assert [f.state for f in link.stats(1.0, drones).followers] == ["initialization"] * 2
    _fly(world, 0.0, 20.0)
    stats = link.stats(20.0, drones)
    assert [f.state for f in stats.followers] == ["following"] * 2
    assert max(f.error_m for f in stats.followers) < 0.15
    assert _leader_path(drones, 2.0, 20.0) > 1.0  # open loop, the error would be that large
    # Node 3 goes silent: after max_age_s its drone hovers while the leader flies on.
    _fly(world, 20.05, 30.0, silent=frozenset({3}))
    stats = link.stats(30.0, drones)
    assert [f.state for f in stats.followers] == ["following", "hovering"]
    assert stats.followers[0].error_m < 0.15
    assert math.hypot(*drones.velocity(3, 30.0)[:2]) < 0.05
    assert math.dist(drones.position(3, 21.5), drones.position(3, 30.0)) < 0.05
    assert stats.followers[1].error_m > 0.3
