"""One node's relative localization: a :class:`~swarmd.estimation.ekf.RelativeEKF` per neighbour.

:class:`RelativeLocalizer` is sans-I/O and is what the simulator and the daemon
both run. It is driven by

* :meth:`~RelativeLocalizer.odometry` -- our own velocity, yaw rate and height
  (a :class:`~swarmd.mac.message.SenderState`) from the backend, at its own rate;
* :meth:`~RelativeLocalizer.receive` -- a neighbour's ranging message: its state
  block is that neighbour's odometry (:meth:`~RelativeLocalizer.peer_odometry`, which
  also takes a state that reached us another way, e.g. from a radio that ranges
  by itself and logs its neighbours' states);
* :meth:`~RelativeLocalizer.handle_event` -- the ranging core's events
  (:class:`~swarmd.mac.events.DistanceMeasured` is fused,
  :class:`~swarmd.mac.events.NeighborExpired` drops the neighbour);
* :meth:`~RelativeLocalizer.handle_timer` -- the deadline of
  :meth:`~RelativeLocalizer.get_timer` passed (silent neighbours are dropped);

each taking ``now`` in seconds of the caller's clock, non-decreasing, and each
returning the :mod:`~swarmd.estimation.events` it caused (the
:class:`~swarmd.estimation.events.PoseUpdated` ones are what a node publishes).
:meth:`~RelativeLocalizer.state_to_share` gives the state block of our next
message; :meth:`~RelativeLocalizer.pose` reads an estimate at any time, e.g.
for a control loop, without changing it.

Inputs are held between calls (zero-order hold): every new input first predicts
the filters it affects up to ``now`` with the inputs valid until then, so the
estimates integrate exactly what was known when. A filter is created on the
neighbour's first state block; distances before it (``no-state``) or before our
own first odometry (``no-odometry``) are rejected with a reason.

A neighbour's velocity and yaw rate are held only while they are fresh: a message
without a state block from a tracked neighbour (its node stops sharing when its
odometry goes stale), an implausible state, or a held state older than
``peer_state_max_age_s`` make them zero from then on (its height is kept), so a
neighbour that stopped reporting is not integrated flying off for ever. Ours the
same: our odometry older than ``own_odometry_max_age_s`` holds us still.

Odometry, ours and the neighbours', is validated here (:func:`plausible_state`:
finite, speed at most ``max_speed_m_s``, yaw rate at most ``max_yaw_rate_rad_s``,
height within ``max_height_m``); one absurd sample would otherwise poison a
covariance for good. A filter whose state or covariance still stops being finite,
or that was not predicted for ``max_gap_s``, starts over at P0
(:class:`~swarmd.estimation.events.TrackReset`, counted in
:attr:`RelativeLocalizer.resets`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

from swarmd.estimation.ekf import EkfConfig, RelativeEKF
from swarmd.estimation.events import (
    STILL,
    Covariance3,
    DistanceRejected,
    DropReason,
    EstimationEvent,
    PoseUpdated,
    RejectReason,
    RelativeInputs,
    RelativePose,
    ResetReason,
    StateRejected,
    TrackDropped,
    TrackReset,
    TrackStarted,
)
from swarmd.mac.events import DistanceMeasured, NeighborExpired, RangingEvent
from swarmd.mac.message import RangingMessage, SenderState


@dataclass(frozen=True, slots=True)
class LocalizerConfig:
    """How many neighbours a node tracks and when it forgets them."""

    ekf: EkfConfig = field(default_factory=EkfConfig)
    #: A neighbour with neither a distance nor a state for this long is dropped, s.
    hold_time_s: float = 3.0
    #: Filters kept at most (new neighbours beyond it are not tracked).
    max_tracks: int = 32
    #: Variances of x, y (m^2) and yaw (rad^2) of a filter started from a known prior
    #: (a take-off layout measured to about 0.1 m and 0.1 rad).
    prior_variances: tuple[float, float, float] = (0.01, 0.01, 0.01)
    #: A neighbour's shared velocity and yaw rate are held this long at most, s (then
    #: zero, height kept): several message periods, so that a lost message or two is
    #: bridged, but not a neighbour that stopped sharing.
    peer_state_max_age_s: float = 1.0
    #: Our own odometry's velocity and yaw rate are held this long at most, s (then zero,
    #: height kept): a flight controller whose odometry stopped is not flying on for ever.
    #: The node's ``odometry_max_age_s``, after which it stops sharing its state too.
    own_odometry_max_age_s: float = 0.5
    #: Odometry beyond these is refused as implausible (:func:`plausible_state`): the
    #: horizontal speed, m/s; the yaw rate, rad/s (20 rad/s is about 1150 deg/s, most
    #: of a flight gyro's range); the height's magnitude, m.
    max_speed_m_s: float = 20.0
    max_yaw_rate_rad_s: float = 20.0
    max_height_m: float = 1000.0

    def __post_init__(self) -> None:
        for name in (
            "hold_time_s", "peer_state_max_age_s", "own_odometry_max_age_s", "max_speed_m_s",
            "max_yaw_rate_rad_s", "max_height_m",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if self.max_tracks < 1:
            raise ValueError(f"max_tracks must be >= 1, got {self.max_tracks!r}")
        if len(self.prior_variances) != 3 or not all(
            v > 0.0 and math.isfinite(v) for v in self.prior_variances
        ):
            raise ValueError(f"prior_variances must be three positive variances, got "
                             f"{self.prior_variances!r}")  # fmt: skip


def plausible_state(state: SenderState, config: LocalizerConfig) -> bool:
    """Finite, and within the config's speed, yaw-rate and height bounds."""
    vx, vy, r, h = state
    return (
        math.hypot(vx, vy) <= config.max_speed_m_s  # NaN compares False; inf is too fast
        and abs(r) <= config.max_yaw_rate_rad_s
        and abs(h) <= config.max_height_m
    )


class _Track:
    """One neighbour: its filter, its latest shared state, when it was last heard."""

    __slots__ = ("ekf", "heard", "inputs", "state", "state_at")

    def __init__(self, ekf: RelativeEKF, state: SenderState, now: float) -> None:
        self.ekf = ekf
        #: The neighbour's state as held: its velocity and yaw rate zero once stale.
        self.state = state
        #: When the neighbour's state was last shared.
        self.state_at = now
        self.heard = now
        #: Our odometry and the neighbour's, as the filter's input vector.
        self.inputs = STILL

    def stop_own(self) -> None:
        """Hold us still from now in this filter (our odometry stopped): zero own inputs."""
        inputs = self.inputs
        if inputs.own_vx or inputs.own_vy or inputs.own_yaw_rate:
            self.inputs = inputs._replace(own_vx=0.0, own_vy=0.0, own_yaw_rate=0.0)

    def stop_peer(self) -> None:
        """Hold the neighbour still from now (no fresh state): zero velocity, same height."""
        state = self.state
        if state.vx or state.vy or state.yaw_rate:
            self.state = SenderState(0.0, 0.0, 0.0, state.height)
        inputs = self.inputs
        if inputs.peer_vx or inputs.peer_vy or inputs.peer_yaw_rate:
            self.inputs = inputs._replace(peer_vx=0.0, peer_vy=0.0, peer_yaw_rate=0.0)


class RelativeLocalizer:
    """The relative EKFs of one node, one per neighbour that shares its state (seed 001 §V)."""

    def __init__(
        self,
        config: LocalizerConfig | None = None,
        *,
        priors: Mapping[int, tuple[float, float, float]] | None = None,
    ) -> None:
        """A localizer tracking nobody yet.

        ``priors``: known initial relative poses ``(x, y, yaw)`` by neighbour (a
        take-off layout); a neighbour's filter starts there, with the config's
        ``prior_variances``, instead of at zero with P0.
        """
        self.config = config or LocalizerConfig()
        self._priors = dict(priors or {})
        self._tracks: dict[int, _Track] = {}
        #: Neighbours' states not tracked because ``max_tracks`` filters were running.
        self.refused_full = 0
        #: Filters started over at P0, by :class:`~swarmd.estimation.events.ResetReason`.
        self.resets: dict[str, int] = {}
        self._own: SenderState | None = None
        #: When our latest odometry came.
        self._own_at: float | None = None
        #: Sums of our odometry (vx, vy, yaw rate, samples) since the last shared state.
        self._since_shared = [0.0, 0.0, 0.0, 0]

    # -- reading -----------------------------------------------------------------------------

    @property
    def peers(self) -> tuple[int, ...]:
        """Tracked neighbours, ascending."""
        return tuple(sorted(self._tracks))

    @property
    def own_state(self) -> SenderState | None:
        """Our latest odometry."""
        return self._own

    def state_to_share(self) -> SenderState | None:
        """The state block of our next message (None before any odometry).

        Our odometry averaged since the previous call, with the latest height: a
        neighbour holds the shared velocity until our next message, so the mean
        over a message period is what it should integrate, and averaging the
        samples of a period divides their noise by the square root of their count.
        """
        own = self._own
        if own is None:
            return None
        acc = self._since_shared
        n = acc[3]
        if not n:
            return own
        shared = SenderState(acc[0] / n, acc[1] / n, acc[2] / n, own.height)
        self._since_shared = [0.0, 0.0, 0.0, 0]
        return shared

    def peer_state(self, peer: int) -> SenderState | None:
        """The neighbour's latest shared state, if it is tracked."""
        track = self._tracks.get(peer)
        return None if track is None else track.state

    def pose(self, peer: int, now: float | None = None) -> RelativePose | None:
        """The neighbour's estimate, extrapolated to ``now`` with the held inputs if given.

        Reading never changes a filter; the covariance is extrapolated too.
        """
        track = self._tracks.get(peer)
        if track is None:
            return None
        if now is None or now <= track.ekf.t:
            return track.ekf.pose()
        ahead = copy.copy(track)
        ahead.ekf = copy.copy(track.ekf)
        self._advance(ahead, now)
        return ahead.ekf.pose()

    def poses(self, now: float | None = None) -> Iterator[RelativePose]:
        """Every tracked neighbour's estimate (see :meth:`pose`), by ascending address."""
        for peer in self.peers:
            pose = self.pose(peer, now)
            assert pose is not None
            yield pose

    # -- inputs ------------------------------------------------------------------------------

    def odometry(self, own: SenderState, now: float) -> list[EstimationEvent]:
        """Our own odometry at ``now``: every filter integrates up to now, then holds it.

        An implausible sample is ignored (the previous one stays held).
        """
        if not plausible_state(own, self.config):
            return [StateRejected(now, None)]
        acc = self._since_shared
        acc[0] += own.vx
        acc[1] += own.vy
        acc[2] += own.yaw_rate
        acc[3] += 1
        out: list[EstimationEvent] = []
        for track in self._tracks.values():
            self._predict(track, now, out)  # with the previous sample (stale: still)
        self._own = own
        self._own_at = now
        for track in self._tracks.values():
            peer = track.state
            track.inputs = RelativeInputs(
                own.vx, own.vy, own.yaw_rate, peer.vx, peer.vy, peer.yaw_rate
            )
        return out

    def receive(self, msg: RangingMessage, now: float) -> list[EstimationEvent]:
        """A neighbour's message: its state block (if any) is its odometry at ``now``.

        Without one, a tracked neighbour is held still from ``now``: its node shares
        no state when its odometry is stale, and its last velocity is no longer news.
        """
        if msg.state is not None:
            return self.peer_odometry(msg.src, msg.state, now)
        track = self._tracks.get(msg.src)
        out: list[EstimationEvent] = []
        if track is not None:
            self._predict(track, now, out)
            track.stop_peer()
        return out

    def peer_odometry(self, peer: int, state: SenderState, now: float) -> list[EstimationEvent]:
        """``peer``'s shared velocity, yaw rate and height at ``now``; its filter starts here.

        An implausible state is refused; a tracked neighbour is then held still.
        """
        track = self._tracks.get(peer)
        out: list[EstimationEvent] = []
        if not plausible_state(state, self.config):
            out.append(StateRejected(now, peer))
            if track is not None:
                self._predict(track, now, out)
                track.stop_peer()
            return out
        if track is None:
            if len(self._tracks) >= self.config.max_tracks:
                self.refused_full += 1
                return out
            prior = self._priors.get(peer)
            if prior is None:
                ekf = RelativeEKF(peer, now, self.config.ekf)
            else:
                vx, vy, vyaw = self.config.prior_variances
                cov = Covariance3(vx, 0.0, 0.0, vy, 0.0, vyaw)
                ekf = RelativeEKF(peer, now, self.config.ekf, x=prior[0], y=prior[1],
                                  yaw=prior[2], cov=cov)  # fmt: skip
            track = self._tracks[peer] = _Track(ekf, state, now)
            out.append(TrackStarted(now, peer))
        else:
            self._predict(track, now, out)
            track.state = state
            track.heard = now
        track.state_at = now
        own = self._own
        if own is not None:
            assert self._own_at is not None
            if now - self._own_at > self.config.own_odometry_max_age_s:
                own = own._replace(vx=0.0, vy=0.0, yaw_rate=0.0)  # stale: held still
            track.inputs = RelativeInputs(
                own.vx, own.vy, own.yaw_rate, state.vx, state.vy, state.yaw_rate
            )
        return out

    def distance(self, peer: int, distance_m: float, now: float) -> PoseUpdated | DistanceRejected:
        """Fuse a distance to ``peer`` measured at ``now`` (with both latest heights).

        A filter reset on the way is counted in :attr:`resets` (:meth:`handle_event`
        also returns it).
        """
        return self._distance(peer, distance_m, now, [])

    def _distance(
        self, peer: int, distance_m: float, now: float, out: list[EstimationEvent]
    ) -> PoseUpdated | DistanceRejected:
        track = self._tracks.get(peer)
        if track is None:
            full = len(self._tracks) >= self.config.max_tracks
            return DistanceRejected(
                now, peer, RejectReason.UNTRACKED if full else RejectReason.NO_STATE
            )
        own = self._own
        if own is None:
            return DistanceRejected(now, peer, RejectReason.NO_ODOMETRY)
        track.heard = now
        self._predict(track, now, out)
        result = track.ekf.update(distance_m, own.height, track.state.height, now)
        if not track.ekf.is_finite():  # not seen with plausible inputs; never kept
            self._reset(track, now, ResetReason.NON_FINITE, out)
            return DistanceRejected(now, peer, RejectReason.DEGENERATE)
        return result

    def handle_event(self, event: RangingEvent) -> list[EstimationEvent]:
        """Translate one of the ranging core's events (others are ignored)."""
        if isinstance(event, DistanceMeasured):
            out: list[EstimationEvent] = []
            result = self._distance(event.peer, event.distance_m, event.t, out)
            out.append(result)
            return out
        if isinstance(event, NeighborExpired):
            return self._drop(event.peer, event.t, DropReason.EXPIRED)
        return []

    # -- time --------------------------------------------------------------------------------

    def get_timer(self) -> float | None:
        """When the next silent neighbour is due to be dropped, if anyone is tracked."""
        if not self._tracks:
            return None
        return min(t.heard for t in self._tracks.values()) + self.config.hold_time_s

    def handle_timer(self, now: float) -> list[EstimationEvent]:
        """Drop every neighbour silent for the hold time."""
        limit = now - self.config.hold_time_s
        out: list[EstimationEvent] = []
        for peer in [p for p, t in self._tracks.items() if t.heard <= limit]:
            out.extend(self._drop(peer, now, DropReason.SILENT))
        return out

    # -- prediction --------------------------------------------------------------------------

    def _predict(self, track: _Track, now: float, out: list[EstimationEvent]) -> None:
        """The track's filter up to ``now`` (see :meth:`_advance`), resets counted."""
        for at in self._advance(track, now):
            self._count_reset(track, at, ResetReason.GAP, out)
        if not track.ekf.is_finite():
            self._reset(track, now, ResetReason.NON_FINITE, out)

    def _advance(self, track: _Track, now: float) -> list[float]:
        """Predict the track's filter up to ``now``, holding still whoever's input went stale.

        The neighbour's velocity and yaw rate become zero ``peer_state_max_age_s`` after
        its last shared state, ours ``own_odometry_max_age_s`` after our last odometry,
        each at its own instant. Returns the instants at which a gap beyond
        ``max_gap_s`` re-initialised the filter.
        """
        ekf = track.ekf
        gaps: list[float] = []
        if not now > ekf.t:
            return gaps
        cfg = self.config
        stops = []
        if track.inputs[3:] != STILL[3:]:
            stops.append((track.state_at + cfg.peer_state_max_age_s, track.stop_peer))
        if track.inputs[:3] != STILL[:3] and self._own_at is not None:
            stops.append((self._own_at + cfg.own_odometry_max_age_s, track.stop_own))
        for at, stop in sorted(stops, key=lambda s: s[0]):
            if now <= at:
                break
            if not ekf.predict(track.inputs, at):
                gaps.append(at)
            stop()
        if not ekf.predict(track.inputs, now):
            gaps.append(now)
        return gaps

    def _reset(
        self, track: _Track, now: float, reason: ResetReason, out: list[EstimationEvent]
    ) -> None:
        """Start the track's filter over at zero with P0 (nothing of a broken one is kept)."""
        track.ekf.reinitialise(max(now, track.ekf.t), x=0.0, y=0.0, yaw=0.0)
        self._count_reset(track, now, reason, out)

    def _count_reset(
        self, track: _Track, now: float, reason: ResetReason, out: list[EstimationEvent]
    ) -> None:
        self.resets[reason.value] = self.resets.get(reason.value, 0) + 1
        out.append(TrackReset(now, track.ekf.peer, reason))

    def _drop(self, peer: int, now: float, reason: DropReason) -> list[EstimationEvent]:
        if self._tracks.pop(peer, None) is None:
            return []
        return [TrackDropped(now, peer, reason)]
