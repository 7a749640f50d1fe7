"""Events the ranging cores return: immutable values, drained by the caller.

The two made on every ranging (:class:`DistanceMeasured`, :class:`Timestamps`) are
named tuples, which CPython builds several times faster than frozen dataclasses;
the rare ones are frozen dataclasses. Both are immutable and typed.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple


class RangingKind(StrEnum):
    """How a distance was obtained."""

    #: Send-receive-send: our A_p, the neighbour's Y_r, our A_f.
    REGULAR = "regular"
    #: Receive-send-receive: the neighbour's Y_b, our A_p, the neighbour's Y_r (SRv2 only).
    COMPENSATORY = "compensatory"


class Timestamps(NamedTuple):
    """The six timestamps of one DS-TWR computation, in the roles of spec §1.

    For a regular ranging they are (Tp, Rp, Tr, Rr, Tf, Rf); for a compensatory
    one (Tb, Rb, Tp, Rp, Tr, Rr). ``first``, ``third`` and ``fifth`` are
    transmissions, the others the matching receptions.
    """

    first_tx: int
    first_rx: int
    second_tx: int
    second_rx: int
    third_tx: int
    third_rx: int


class DistanceMeasured(NamedTuple):
    """A distance to a neighbour, computed on reception of one of its messages."""

    #: Core time at which it was computed (the ``now`` of the reception), s.
    t: float
    #: The neighbour.
    peer: int
    #: Sequence number of the neighbour's message whose reception completed it.
    seq: int
    #: Regular or compensatory.
    kind: RangingKind
    #: Time of flight in DW3000 ticks, after the antenna-delay correction.
    tof_ticks: int
    #: Distance in metres.
    distance_m: float
    #: The six timestamps used.
    timestamps: Timestamps


@dataclass(frozen=True, slots=True)
class NeighborAdded:
    """A ranging table was created for a neighbour heard for the first time."""

    t: float
    peer: int


@dataclass(frozen=True, slots=True)
class NeighborExpired:
    """A neighbour was silent for the hold time; its table was removed."""

    t: float
    peer: int


@dataclass(frozen=True, slots=True)
class NeighborReset:
    """A neighbour's sequence numbers went back past the reorder window: it restarted, new table."""

    t: float
    peer: int


@dataclass(frozen=True, slots=True)
class MessageDropped:
    """A received message was not processed, and why."""

    t: float
    src: int
    reason: str


RangingEvent = DistanceMeasured | NeighborAdded | NeighborExpired | NeighborReset | MessageDropped
