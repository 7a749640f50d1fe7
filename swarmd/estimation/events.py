"""Events of the relative localization cores: immutable values, returned to the caller.

The ones made on every fused distance (:class:`Covariance3`, :class:`RelativePose`,
:class:`PoseUpdated`) are named tuples, which CPython builds several times faster
than frozen dataclasses (the same trade as :mod:`swarmd.mac.events`); the rare
ones are frozen dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple


class Covariance3(NamedTuple):
    """A symmetric 3×3 covariance of ``(x, y, yaw)``, as its six distinct entries."""

    xx: float
    xy: float
    xyaw: float
    yy: float
    yyaw: float
    yawyaw: float

    def matrix(self) -> tuple[tuple[float, float, float], ...]:
        """The full matrix, row by row."""
        return (
            (self.xx, self.xy, self.xyaw),
            (self.xy, self.yy, self.yyaw),
            (self.xyaw, self.yyaw, self.yawyaw),
        )


class RelativeInputs(NamedTuple):
    """The EKF's input vector U_ij of seed 001 Eq. (2), each robot in its own horizontal frame."""

    #: Own horizontal velocity, m/s.
    own_vx: float
    own_vy: float
    #: Own yaw rate, rad/s.
    own_yaw_rate: float
    #: The neighbour's horizontal velocity (in *its* horizontal frame), m/s.
    peer_vx: float
    peer_vy: float
    #: The neighbour's yaw rate, rad/s.
    peer_yaw_rate: float


#: No motion at all: what a filter integrates before anyone has reported odometry.
STILL = RelativeInputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class RelativePose(NamedTuple):
    """Where a neighbour is, in the ego horizontal frame (seed 001 X_ij), and how sure we are."""

    #: Time of the estimate, s (the caller's clock).
    t: float
    #: The neighbour.
    peer: int
    #: Relative position of the neighbour, m.
    x: float
    y: float
    #: Relative yaw (neighbour's heading minus ours), rad, in (-pi, pi].
    yaw: float
    #: Covariance of ``(x, y, yaw)``.
    cov: Covariance3


class PoseUpdated(NamedTuple):
    """A distance was fused: the estimate right after the update."""

    pose: RelativePose
    #: Measured minus predicted distance, m.
    innovation_m: float


class RejectReason(StrEnum):
    """Why a distance was not fused."""

    #: Not a finite, non-negative distance below the configured maximum.
    IMPLAUSIBLE = "implausible"
    #: The innovation was beyond the gate (an outlier, seed 001 §VII-A's median-filter job).
    GATED = "gated"
    #: The predicted neighbour is (almost) straight above or below: no usable gradient.
    DEGENERATE = "degenerate"
    #: Our own odometry is not known yet.
    NO_ODOMETRY = "no-odometry"
    #: No filter for this neighbour yet: it has not shared its state (velocity, yaw rate,
    #: height) since it was last tracked, if ever.
    NO_STATE = "no-state"
    #: No filter for this neighbour, and none can start: the track table is full.
    UNTRACKED = "untracked"


@dataclass(frozen=True, slots=True)
class DistanceRejected:
    """A distance was not fused, and why (the estimate is unchanged unless ``reseeded``)."""

    t: float
    peer: int
    reason: RejectReason
    #: Measured minus predicted distance, when one was computed, m.
    innovation_m: float | None = None
    #: DEGENERATE only: the distance put the neighbour clearly outside the no-gradient
    #: cone, so the estimate was moved to that range along its bearing, with P0 again.
    reseeded: bool = False


@dataclass(frozen=True, slots=True)
class TrackStarted:
    """A filter was created for a neighbour (on its first shared state)."""

    t: float
    peer: int


class ResetReason(StrEnum):
    """Why a neighbour's filter started over (at P0) without being dropped."""

    #: Longer than ``max_gap_s`` since the filter was last predicted: not integrated.
    GAP = "gap"
    #: Its state or covariance stopped being finite numbers.
    NON_FINITE = "non-finite"


@dataclass(frozen=True, slots=True)
class TrackReset:
    """A neighbour's filter started over at P0 (the track and its neighbour stay)."""

    t: float
    peer: int
    reason: ResetReason


@dataclass(frozen=True, slots=True)
class StateRejected:
    """Odometry, ours or a neighbour's shared state, was not finite or physically plausible.

    It is ignored; a tracked neighbour's held velocity and yaw rate become zero.
    """

    t: float
    #: The neighbour whose state it was; None for our own odometry.
    peer: int | None


class DropReason(StrEnum):
    """Why a neighbour's filter was removed."""

    #: Neither a distance nor a state from it for the hold time.
    SILENT = "silent"
    #: The ranging core expired the neighbour.
    EXPIRED = "expired"


@dataclass(frozen=True, slots=True)
class TrackDropped:
    """A neighbour's filter was removed, and why."""

    t: float
    peer: int
    reason: DropReason


EstimationEvent = (
    PoseUpdated | DistanceRejected | TrackStarted | TrackDropped | TrackReset | StateRejected
)
