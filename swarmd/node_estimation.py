"""A node's own motion and its relative localization: the estimation part of the runtime.

:class:`NodeEstimation` sits between the runtime (:mod:`swarmd.node`) and the
sans-I/O :class:`~swarmd.estimation.localizer.RelativeLocalizer`. The runtime
hands it

* its backend's sensor events (:data:`~swarmd.backends.base.SensorEvent`: our
  own odometry; with a radio that ranges by itself, its distances and the
  state blocks of the neighbours' messages, which then never reach the host),
* every neighbour's decoded message (their state blocks are their odometry),
* the ranging core's events (distances are fused, expired neighbours dropped),

each with ``now`` on the runtime's monotonic clock, and asks it for the state
block of each outgoing message and, at ``publish_hz``, for the ``relpose``
payload. Without ``[estimation] enabled`` there is no localizer, and the
odometry still fills the state block (neighbours that estimate need it).

Why one ``relpose`` sample per node and period, with every neighbour in it,
rather than one per distance: a node fuses a distance per neighbour and
ranging period (tens a second in a dense swarm), and a controller wants all
neighbours at one instant; one put of a few hundred bytes at 10 Hz costs the
node, the router and every subscriber less than the distances themselves.
Each estimate is extrapolated to the sample's time with the held inputs, and
says when a distance last corrected it (``updated``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

from swarmd.api import RangePayload, RelposeEntry, RelposePayload
from swarmd.backends.base import NeighborState, Odometry, OnboardDistance, SensorEvent
from swarmd.config import EstimationSection
from swarmd.estimation.events import (
    DistanceRejected,
    EstimationEvent,
    PoseUpdated,
    StateRejected,
    TrackDropped,
    TrackStarted,
)
from swarmd.estimation.localizer import RelativeLocalizer, plausible_state
from swarmd.mac.events import DistanceMeasured, NeighborExpired, RangingEvent
from swarmd.mac.message import RangingMessage, SenderState

__all__ = ["NodeEstimation"]

#: Counter names, pre-registered so that a status reader sees zeros.
_COUNTERS: Final = (
    "odometry", "odometry_rejected", "fused", "reseeded", "onboard_distances",
    "neighbor_states", "states_rejected", "tracks_started", "tracks_dropped",
)  # fmt: skip


class NodeEstimation:
    """The estimation side of one node (loop thread only; no I/O of its own)."""

    def __init__(
        self, config: EstimationSection, address: int, *, wall_clock: Callable[[], float]
    ) -> None:
        self.config = config
        self.address = address
        self._wall = wall_clock
        self._limits = limits = config.to_config()
        #: The relative EKFs, with estimation enabled.
        self.localizer = RelativeLocalizer(limits) if config.enabled else None
        self._odometry: Odometry | None = None
        self._odometry_at = -float("inf")
        #: Wall time of the last distance fused per neighbour.
        self._updated: dict[int, float] = {}
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        #: Distances not fused, by reason.
        self.rejected: dict[str, int] = {}

    # -- inputs ------------------------------------------------------------------------------

    def sensor(self, event: SensorEvent, now: float) -> RangePayload | None:
        """A backend sensor event; a ``range`` payload to publish for a fresh onboard distance."""
        if isinstance(event, Odometry):
            state = event.sender_state()
            if not plausible_state(state, self._limits):
                # Not finite, or beyond the physical bounds of [estimation]: it would
                # poison every filter and the state block of every message.
                self.counters["odometry_rejected"] += 1
                return None
            self._odometry = event
            self._odometry_at = now
            self.counters["odometry"] += 1
            if self.localizer is not None:
                self._results(self.localizer.odometry(state, now))
            return None
        if isinstance(event, NeighborState):
            self._neighbor_state(event, now)
            return None
        return self._onboard(event, now)

    def _neighbor_state(self, event: NeighborState, now: float) -> None:
        """A neighbour's state the radio received: the same input as its message's state block."""
        if not event.fresh:
            return  # the log repeats the latest state: holding it again adds nothing
        self.counters["neighbor_states"] += 1
        if self.localizer is not None:
            self._results(self.localizer.peer_odometry(event.peer, event.state, now))

    def _onboard(self, event: OnboardDistance, now: float) -> RangePayload | None:
        if not event.fresh:
            return None  # the log repeats the latest value: not a new measurement
        self.counters["onboard_distances"] += 1
        if self.localizer is not None:
            self._result(self.localizer.distance(event.peer, event.distance_m, now))
        return RangePayload(
            node=self.address, t=self._wall(), peer=event.peer, distance_m=event.distance_m,
            kind="onboard", seq=None, tof_ticks=None,
        )  # fmt: skip

    def message(self, msg: RangingMessage, now: float) -> None:
        """A neighbour's message, after the core processed it (its distances come first)."""
        if self.localizer is not None:
            self._results(self.localizer.receive(msg, now))

    def ranging_event(self, event: RangingEvent) -> None:
        """One of the core's events: distances are fused, an expired neighbour is dropped."""
        localizer = self.localizer
        if localizer is None or not isinstance(event, DistanceMeasured | NeighborExpired):
            return
        self._results(localizer.handle_event(event))

    def _results(self, results: list[EstimationEvent]) -> None:
        for result in results:
            self._result(result)

    def _result(self, result: object) -> None:
        if isinstance(result, PoseUpdated):
            self.counters["fused"] += 1
            self._updated[result.pose.peer] = self._wall()
        elif isinstance(result, DistanceRejected):
            reason = result.reason.value
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            # A degenerate distance that moved the estimate out of the no-gradient cone.
            self.counters["reseeded"] += result.reseeded
        elif isinstance(result, TrackDropped):
            self.counters["tracks_dropped"] += 1
            self._updated.pop(result.peer, None)
        elif isinstance(result, TrackStarted):
            self.counters["tracks_started"] += 1
        elif isinstance(result, StateRejected) and result.peer is not None:
            self.counters["states_rejected"] += 1  # ours never reach the localizer
        # TrackReset: counted by the localizer (its distance() returns no events).

    def timer(self, now: float) -> None:
        """Forget neighbours silent for the hold time (call at least at ``publish_hz``)."""
        localizer = self.localizer
        if localizer is None:
            return
        due = localizer.get_timer()
        if due is not None and now >= due:
            for result in localizer.handle_timer(now):
                self._result(result)

    # -- outputs -----------------------------------------------------------------------------

    def state_block(self, now: float) -> SenderState | None:
        """The state block of our next message: odometry averaged since the last one.

        None without fresh odometry (older than ``odometry_max_age_s``): a stale
        velocity held by every neighbour would be worse than none.
        """
        odometry = self._odometry
        if odometry is None or now - self._odometry_at > self.config.odometry_max_age_s:
            return None
        if self.localizer is not None:
            return self.localizer.state_to_share()
        return odometry.sender_state()

    def relpose(self, now: float) -> RelposePayload | None:
        """Every tracked neighbour's estimate at ``now`` (None without estimation)."""
        localizer = self.localizer
        if localizer is None:
            return None
        own = localizer.own_state
        entries = []
        for pose in localizer.poses(now):
            peer = localizer.peer_state(pose.peer)
            dz = 0.0 if own is None or peer is None else peer.height - own.height
            entries.append(RelposeEntry(
                peer=pose.peer, x=pose.x, y=pose.y, z=dz, yaw=pose.yaw, cov=tuple(pose.cov),
                updated=self._updated.get(pose.peer),
            ))  # fmt: skip
        return RelposePayload(node=self.address, t=self._wall(), peers=entries)

    def status(self) -> dict[str, object]:
        """Counters for the node's ``status`` reply."""
        return {
            **self.counters,
            "enabled": self.localizer is not None,
            "tracked": list(self.localizer.peers) if self.localizer is not None else [],
            # Neighbour states not tracked: every one of [estimation] max_tracks in use.
            "tracks_full": self.localizer.refused_full if self.localizer is not None else 0,
            # Filters started over at P0 (a gap beyond max_gap_s, or non-finite), by reason.
            "tracks_reset": dict(self.localizer.resets) if self.localizer is not None else {},
            "rejected": dict(self.rejected),
        }
