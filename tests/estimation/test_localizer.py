"""The per-node manager: one EKF per neighbour, fed by messages, distances and odometry."""

from __future__ import annotations

import math

import pytest

from swarmd.estimation.events import (
    DistanceRejected,
    DropReason,
    PoseUpdated,
    RejectReason,
    ResetReason,
    StateRejected,
    TrackDropped,
    TrackReset,
    TrackStarted,
)
from swarmd.estimation.localizer import LocalizerConfig, RelativeLocalizer
from swarmd.mac.events import (
    DistanceMeasured,
    NeighborAdded,
    NeighborExpired,
    RangingKind,
    Timestamps,
)
from swarmd.mac.message import RangingMessage, SenderState

OWN = SenderState(0.0, 0.0, 0.0, 1.0)
STILL_AT = SenderState(0.0, 0.0, 0.0, 1.5)


def msg(src: int, seq: int, state: SenderState | None = STILL_AT) -> RangingMessage:
    return RangingMessage(src, seq, state=state)


def measured(peer: int, distance_m: float, t: float) -> DistanceMeasured:
    return DistanceMeasured(
        t, peer, 1, RangingKind.REGULAR, 0, distance_m, Timestamps(0, 0, 0, 0, 0, 0)
    )


def test_a_track_starts_on_the_first_state_block_only() -> None:
    loc = RelativeLocalizer()
    assert loc.receive(msg(3, 1, state=None), 0.0) == []
    assert loc.peers == ()
    assert loc.receive(msg(3, 2), 0.1) == [TrackStarted(0.1, 3)]
    assert loc.receive(msg(3, 3), 0.2) == []
    assert loc.peers == (3,)
    assert loc.peer_state(3) == STILL_AT
    assert loc.peer_state(4) is None and loc.pose(4) is None


def test_distances_need_a_track_and_our_own_odometry() -> None:
    loc = RelativeLocalizer()
    out = loc.handle_event(measured(3, 2.0, 0.0))
    assert out == [DistanceRejected(0.0, 3, RejectReason.NO_STATE)]  # no state block yet
    loc.receive(msg(3, 1), 0.0)
    assert loc.distance(3, 2.0, 0.1) == DistanceRejected(0.1, 3, RejectReason.NO_ODOMETRY)
    loc.odometry(OWN, 0.2)
    # The estimate starts at zero, straight below the neighbour: no gradient yet.
    assert loc.distance(3, 2.0, 0.3).reason is RejectReason.DEGENERATE  # type: ignore[union-attr]


def test_distances_are_fused_with_both_heights() -> None:
    """A neighbour 2 m ahead and 0.5 m higher measures sqrt(4.25): no innovation."""
    loc = RelativeLocalizer(priors={3: (2.0, 0.0, 0.0)})
    loc.odometry(OWN, 0.0)
    loc.receive(msg(3, 1), 0.0)
    (out,) = loc.handle_event(measured(3, math.sqrt(4.25), 0.06))
    assert isinstance(out, PoseUpdated)
    assert out.innovation_m == pytest.approx(0.0, abs=1e-12)
    assert (out.pose.peer, out.pose.t) == (3, 0.06)
    assert out.pose.x == pytest.approx(2.0) and out.pose.y == pytest.approx(0.0)
    # A prior starts with the configured variances, not P0; the update shrinks x's.
    assert out.pose.cov.yy == pytest.approx(LocalizerConfig().prior_variances[1], rel=0.05)
    assert out.pose.cov.xx < LocalizerConfig().prior_variances[0]


def test_inputs_are_held_until_the_next_one() -> None:
    """Own velocity 1 m/s for 0.5 s, then 0: the neighbour ends up 0.5 m closer."""
    loc = RelativeLocalizer(priors={3: (2.0, 0.0, 0.0)})
    loc.odometry(SenderState(1.0, 0.0, 0.0, 1.0), 0.0)
    loc.receive(msg(3, 1), 0.0)
    loc.odometry(SenderState(0.0, 0.0, 0.0, 1.0), 0.5)
    assert loc.pose(3, 2.0).x == pytest.approx(1.5)  # type: ignore[union-attr]
    # The neighbour's own velocity counts in its frame, rotated by the relative yaw.
    loc2 = RelativeLocalizer(priors={3: (2.0, 0.0, math.pi / 2)})
    loc2.odometry(OWN, 0.0)
    loc2.receive(msg(3, 1, SenderState(1.0, 0.0, 0.0, 1.0)), 0.0)
    pose = loc2.pose(3, 1.0)
    assert pose is not None
    assert (pose.x, pose.y) == pytest.approx((2.0, 1.0))


def test_reading_a_pose_ahead_never_changes_the_filter() -> None:
    loc = RelativeLocalizer(priors={3: (2.0, 0.0, 0.0)})
    loc.odometry(SenderState(0.5, 0.0, 0.0, 1.0), 0.0)
    loc.receive(msg(3, 1), 0.0)
    now = loc.pose(3)
    ahead = loc.pose(3, 0.4)  # within the odometry's max age (0.5 s): it is held
    assert now is not None and ahead is not None
    assert ahead.x == pytest.approx(1.8) and ahead.t == 0.4
    assert ahead.cov.xx > now.cov.xx
    assert loc.pose(3) == now
    assert list(loc.poses()) == [now]


def test_neighbours_expire_by_the_ranging_core_or_by_silence() -> None:
    loc = RelativeLocalizer(LocalizerConfig(hold_time_s=2.0))
    assert loc.get_timer() is None
    loc.odometry(OWN, 0.0)
    loc.receive(msg(3, 1), 0.0)
    loc.receive(msg(4, 1), 0.5)
    loc.distance(3, 2.0, 1.0)  # a distance counts as hearing from it
    assert loc.get_timer() == pytest.approx(2.5)
    assert loc.handle_timer(2.4) == []
    assert loc.handle_timer(2.5) == [TrackDropped(2.5, 4, DropReason.SILENT)]
    assert loc.peers == (3,)
    assert loc.get_timer() == pytest.approx(3.0)
    assert loc.handle_event(NeighborAdded(2.6, 5)) == []
    assert loc.handle_event(NeighborExpired(2.7, 3)) == [TrackDropped(2.7, 3, DropReason.EXPIRED)]
    assert loc.handle_event(NeighborExpired(2.8, 3)) == []
    assert loc.peers == () and loc.get_timer() is None
    # A neighbour that comes back starts afresh.
    assert loc.receive(msg(3, 9), 3.0) == [TrackStarted(3.0, 3)]


def test_no_more_tracks_than_the_limit() -> None:
    loc = RelativeLocalizer(LocalizerConfig(max_tracks=2))
    loc.odometry(OWN, 0.0)
    for peer in (3, 4, 5):
        loc.receive(msg(peer, 1), 0.0)
    assert loc.peers == (3, 4)
    assert loc.distance(5, 1.0, 0.1) == DistanceRejected(0.1, 5, RejectReason.UNTRACKED)
    # Once a filter is free again, 5 is only waiting for its next state block.
    loc.handle_event(NeighborExpired(0.2, 3))
    assert loc.distance(5, 1.0, 0.3) == DistanceRejected(0.3, 5, RejectReason.NO_STATE)
    assert loc.receive(msg(5, 2), 0.4) == [TrackStarted(0.4, 5)]


def test_the_shared_state_is_the_mean_odometry_since_the_last_message() -> None:
    loc = RelativeLocalizer()
    assert loc.state_to_share() is None
    for k, vx in enumerate((0.1, 0.2, 0.6)):
        loc.odometry(SenderState(vx, -vx, 0.01 * k, 1.0 + 0.1 * k), 0.01 * k)
    shared = loc.state_to_share()
    assert shared is not None
    assert shared.vx == pytest.approx(0.3) and shared.vy == pytest.approx(-0.3)
    assert shared.yaw_rate == pytest.approx(0.01)
    assert shared.height == pytest.approx(1.2)  # the latest, not a mean
    # Nothing new since: the latest odometry again.
    assert loc.state_to_share() == loc.own_state


@pytest.mark.parametrize(
    "kwargs", [{"hold_time_s": 0.0}, {"max_tracks": 0}, {"prior_variances": (1.0, 0.0, 1.0)}]
)
def test_bad_config_is_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        LocalizerConfig(**kwargs)  # type: ignore[arg-type]


def test_a_state_from_elsewhere_is_the_same_input_as_a_message_state_block() -> None:
    """A radio that ranges by itself hands over (peer, state): one path with receive()."""
    moving = SenderState(0.4, -0.2, 0.1, 1.2)
    by_message, by_state = RelativeLocalizer(), RelativeLocalizer()
    for loc in (by_message, by_state):
        loc.odometry(SenderState(0.3, 0.1, 0.0, 1.0), 0.0)
    assert by_message.receive(msg(5, 1, state=moving), 0.1) == [TrackStarted(0.1, 5)]
    assert by_state.peer_odometry(5, moving, 0.1) == [TrackStarted(0.1, 5)]
    for t, d in ((0.2, 2.0), (0.3, 2.1), (0.4, 2.05)):
        a = by_message.distance(5, d, t)
        b = by_state.distance(5, d, t)
        assert a == b
    assert by_state.peer_state(5) == moving
    assert by_state.pose(5, 1.0) == by_message.pose(5, 1.0)
    # A later state replaces the held one in both the same way.
    assert by_state.peer_odometry(5, STILL_AT, 0.5) == []
    assert by_state.peer_state(5) == STILL_AT


def test_a_neighbour_that_stops_sharing_its_state_is_held_still_not_flown_off() -> None:
    """It moved sideways at 1 m/s, then stopped and sends messages without a state block.

    The last velocity was integrated for ever: 2.44 m off after 3 s; now it holds (2, 0).
    """
    loc = RelativeLocalizer(priors={2: (2.0, 0.0, 0.0)})
    loc.odometry(OWN, 0.0)
    loc.peer_odometry(2, SenderState(0.0, 1.0, 0.0, 1.5), 0.0)
    loc.odometry(OWN, 0.0)
    assert loc.receive(msg(2, 1, state=None), 0.01) == []
    # Predicted up to the message with the held velocity, then still; height kept.
    assert loc.peer_state(2) == SenderState(0.0, 0.0, 0.0, 1.5)
    after = loc.pose(2, 0.01)
    assert after is not None and after.y == pytest.approx(0.01)
    for k in range(2, 301):
        t = k * 0.01
        loc.odometry(OWN, t)
        loc.receive(msg(2, k, state=None), t)
        if k % 5 == 0:
            loc.distance(2, math.sqrt(4.25), t)
    pose = loc.pose(2, 3.0)
    assert pose is not None and math.hypot(pose.x - 2.0, pose.y) < 0.02


def test_a_stale_peer_state_is_held_for_peer_state_max_age_only() -> None:
    """No message at all after the state: its velocity counts for 0.5 s, then zero."""
    loc = RelativeLocalizer(LocalizerConfig(peer_state_max_age_s=0.5), priors={2: (2.0, 0.0, 0.0)})
    loc.odometry(OWN, 0.0)
    loc.peer_odometry(2, SenderState(0.0, 1.0, 0.0, 1.5), 0.0)
    # Reading ahead already stops at the bound (without changing the filter)...
    assert loc.pose(2, 2.0).y == pytest.approx(0.5)  # type: ignore[union-attr]
    assert loc.peer_state(2) == SenderState(0.0, 1.0, 0.0, 1.5)
    # ...and so do the inputs, whatever the call rate.
    for k in range(1, 21):
        loc.odometry(OWN, 0.1 * k)
    pose = loc.pose(2)
    assert pose is not None and pose.y == pytest.approx(0.5) and pose.t == pytest.approx(2.0)
    assert loc.peer_state(2) == SenderState(0.0, 0.0, 0.0, 1.5)
    # A fresh state moves it again.
    loc.peer_odometry(2, SenderState(0.0, -1.0, 0.0, 1.5), 2.0)
    assert loc.pose(2, 2.25).y == pytest.approx(0.25)  # type: ignore[union-attr]


def test_our_own_stale_odometry_is_held_for_its_max_age_only() -> None:
    """Our odometry stops (the flight controller's link), the neighbour's states go on."""
    config = LocalizerConfig(own_odometry_max_age_s=0.5)
    loc = RelativeLocalizer(config, priors={2: (2.0, 0.0, 0.0)})
    loc.odometry(SenderState(1.0, 0.0, 0.0, 1.5), 0.0)  # flying at it at 1 m/s
    loc.peer_odometry(2, SenderState(0.0, 0.0, 0.0, 1.5), 0.0)
    assert loc.pose(2, 2.0).x == pytest.approx(1.5)  # type: ignore[union-attr]
    for k in range(1, 31):  # 3 s of the neighbour's states, none of our odometry
        loc.peer_odometry(2, SenderState(0.0, 0.0, 0.0, 1.5), 0.1 * k)
    pose = loc.pose(2)
    assert pose is not None and pose.x == pytest.approx(1.5) and pose.t == pytest.approx(3.0)
    # Fresh odometry moves us again; the gap since the last sample was held still.
    loc.odometry(SenderState(-1.0, 0.0, 0.0, 1.5), 3.0)
    assert loc.pose(2, 3.25).x == pytest.approx(1.75)  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "bad",
    [SenderState(1e200, 0.0, 0.0, 1.0), SenderState(0.0, math.nan, 0.0, 1.0),
     SenderState(15.0, 15.0, 0.0, 1.0), SenderState(0.0, 0.0, 25.0, 1.0),
     SenderState(0.0, 0.0, 0.0, math.inf), SenderState(0.0, 0.0, 0.0, -2000.0)],
)  # fmt: skip
def test_implausible_odometry_is_refused_and_never_reaches_a_filter(bad: SenderState) -> None:
    """vx = 1e200 once made P NaN for good: every later distance degenerate, cov null."""
    loc = RelativeLocalizer(priors={2: (2.0, 0.0, 0.0)})
    loc.odometry(OWN, 0.0)
    loc.peer_odometry(2, SenderState(0.1, 0.0, 0.0, 1.0), 0.0)
    assert loc.odometry(bad, 0.01) == [StateRejected(0.01, None)]
    assert loc.own_state == OWN
    # A neighbour's implausible state: refused, and it is held still from then on.
    assert loc.peer_odometry(2, bad, 0.02) == [StateRejected(0.02, 2)]
    assert loc.peer_state(2) == SenderState(0.0, 0.0, 0.0, 1.0)
    assert loc.peer_odometry(3, bad, 0.02) == [StateRejected(0.02, 3)]
    assert loc.peers == (2,)
    for k in range(1, 21):
        t = 0.02 + 0.05 * k
        loc.odometry(OWN, t)
        loc.peer_odometry(2, SenderState(0.0, 0.0, 0.0, 1.0), t)
        assert isinstance(loc.distance(2, 2.0, t), PoseUpdated)
    pose = loc.pose(2)
    assert pose is not None and all(map(math.isfinite, (pose.x, pose.y, pose.yaw, *pose.cov)))
    assert pose.x == pytest.approx(2.0, abs=0.01) and loc.resets == {}


def test_a_filter_that_goes_non_finite_or_unpredicted_too_long_starts_over() -> None:
    loc = RelativeLocalizer(priors={2: (2.0, 0.0, 0.0)})
    loc.odometry(OWN, 0.0)
    loc.peer_odometry(2, STILL_AT, 0.0)
    loc._tracks[2].ekf.p11 = math.nan  # whatever the cause
    out = loc.odometry(OWN, 0.1)
    assert out == [TrackReset(0.1, 2, ResetReason.NON_FINITE)]
    pose = loc.pose(2)
    assert pose is not None and (pose.x, pose.y, pose.yaw) == (0.0, 0.0, 0.0)
    assert pose.cov == (10.0, 0.0, 0.0, 10.0, 0.0, 0.1)
    # Distances re-seed it at the measured range (the sixth in a row), then are fused.
    stuck = [loc.distance(2, math.sqrt(4.25), 0.2) for _ in range(6)]
    assert [getattr(o, "reseeded", None) for o in stuck] == [False] * 5 + [True]
    assert isinstance(loc.distance(2, math.sqrt(4.25), 0.3), PoseUpdated)
    # Not predicted for longer than max_gap_s (5 s): started over, the estimate kept.
    (reset, fused) = loc.handle_event(measured(2, 2.0, 6.0))
    assert reset == TrackReset(6.0, 2, ResetReason.GAP) and isinstance(fused, PoseUpdated)
    assert loc.resets == {"non-finite": 1, "gap": 1}
