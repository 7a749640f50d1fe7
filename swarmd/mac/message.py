"""The ranging message as a value: what a node broadcasts, independent of any byte layout.

Both codecs (:mod:`swarmd.mac.wire` for swarmd's own format and
:mod:`swarmd.mac.firmware_wire` for the reference firmware's) translate between
bytes and these objects, and the protocol cores only ever see these objects.

Sequence numbers are unbounded integers here. On the wire a body unit carries
only the low 16 bits of the reported sequence number (it always names one of the
receiver's own recent messages, so the receiver restores the full value with
:func:`unwrap_seq`).

All of these are named tuples rather than dataclasses: they are just as
immutable and typed, and several times cheaper to create, which matters on the
receive path (thousands of messages, stamps and units per second).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence
from typing import NamedTuple

#: Addresses 0 and 255 are reserved (null and broadcast).
MIN_ADDRESS = 1
MAX_ADDRESS = 254
#: How many messages back a carried TX stamp may be (swarmd's wire format carries the
#: distance in 8 bits). An older stamp is left out: after 255 messages without a TX
#: report no neighbour still holds a reception it would pair with.
MAX_STAMP_AGE = 255


class Stamp(NamedTuple):
    """A 40-bit timestamp together with the sequence number of the message it belongs to."""

    ts: int
    seq: int


class BodyUnit(NamedTuple):
    """The sender's latest reception from one neighbour: "I heard your ``seq`` at ``rx_ts``"."""

    #: Neighbour whose message was received.
    addr: int
    #: Sequence number of that neighbour's message (possibly only its low 16 bits).
    seq: int
    #: RX timestamp of that message, in the *sender's* clock.
    rx_ts: int


class UnitIndex(Sequence[BodyUnit]):
    """A sequence of body units that can find the unit of one address without a scan.

    Codecs return one (units decoded lazily); equal to any sequence of the same units.
    """

    __slots__ = ()

    @abstractmethod
    def find(self, addr: int) -> BodyUnit | None:
        """The first unit addressed to ``addr``, if any."""

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Sequence):
            return tuple(self) == tuple(other)
        return NotImplemented

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return repr(tuple(self))


class SenderState(NamedTuple):
    """Odometry of the sender, for relative localization (seed 001 Fig. 4)."""

    #: Horizontal velocity in the sender's own horizontal frame, m/s.
    vx: float
    vy: float
    #: Yaw rate, rad/s.
    yaw_rate: float
    #: Height above ground, m.
    height: float


class Extension(NamedTuple):
    """An optional block this codec version does not interpret, kept as raw bytes."""

    kind: int
    data: bytes


class RangingMessage(NamedTuple):
    """One broadcast ranging message (SRv2's only message type)."""

    #: Sender address, 1..254.
    src: int
    #: Sender's message sequence number, >= 1.
    seq: int
    #: TX timestamps of the sender's previous messages, newest first (the k carried stamps).
    tx_stamps: tuple[Stamp, ...] = ()
    #: The sender's latest reception from each neighbour it reports (a tuple, or a
    #: codec's lazily decoded :class:`UnitIndex`).
    units: tuple[BodyUnit, ...] | UnitIndex = ()
    #: Sender odometry, when the sender shares it.
    state: SenderState | None = None
    #: Sender velocity in cm/s as carried by the reference firmware's header (0 when unused).
    velocity_cms: int = 0
    #: TDMA slot information (encoded by the TDMA core), opaque here.
    tdma: bytes | None = None
    #: Optional blocks of unknown kind, preserved for forwarding.
    extensions: tuple[Extension, ...] = ()

    def report_for(self, addr: int) -> BodyUnit | None:
        """The body unit addressed to ``addr`` (the first one, as the firmware scans), if any."""
        units = self.units
        if not isinstance(units, tuple):  # a codec's UnitIndex (cheaper than an ABC check)
            return units.find(addr)
        for unit in units:
            if unit.addr == addr:
                return unit
        return None


def unwrap_seq(carried: int, reference: int, bits: int = 16) -> int:
    """Full sequence number for a value carried modulo 2^bits.

    Returns the largest value <= ``reference`` that is congruent to ``carried``.
    A value that is already a full sequence number within 2^bits of the
    reference is returned unchanged.
    """
    mask = (1 << bits) - 1
    return reference - ((reference - carried) & mask)
