"""The Crazyflie link's sans-I/O parts: app-channel messages, fragments, log samples.

Everything swarmd says to a Crazyflie in frames mode travels on the CRTP app
channel (port 0x0D, channel 2), whose packets carry at most 30 bytes. This
module is the protocol of ``docs/crazyflie-protocol.md`` in code, with no I/O,
no clock and no threads, so the backend, the fake Crazyflie and the tests run
the same bytes:

* :func:`encode_message` / :func:`decode_message`: the app messages (HELLO,
  TX, TX_DONE, RX, HEARTBEAT, ERROR), fixed little-endian layouts;
* :class:`Fragmenter` / :class:`Reassembler`: a message cut into packets of a
  2-byte fragment header (message id, index, last flag) and up to 28 bytes, and
  put back together on the other side with bounded buffers, a timeout for
  incomplete messages and duplicate detection; every packet it cannot use is
  counted by reason;
* :class:`Odometry`, :class:`OnboardDistance`, :class:`NeighborState` and their
  decoders: what the log blocks (port 5, read with cflib) mean for the node.

Decoders are strict and raise only :class:`LinkDecodeError` (a ``ValueError``
with a stable ``reason`` token from :data:`REASONS`); encoders raise a plain
``ValueError`` for values the layout cannot carry (a local bug, not the peer's).
"""

from __future__ import annotations

import math
import struct
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Final

from swarmd.backends.base import NeighborState, Odometry, OnboardDistance
from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.message import SenderState

__all__ = [
    "APP_PROTOCOL_VERSION",
    "CHUNK_SIZE",
    "DEFAULT_DISTANCE_VARIABLE",
    "DEFAULT_NEIGHBOR_VARIABLE",
    "FRAGMENT_HEADER_SIZE",
    "MAX_FRAGMENTS",
    "MAX_MESSAGE_SIZE",
    "MAX_TX_FRAME",
    "NEIGHBORS_PER_BLOCK",
    "NEIGHBOR_FIELDS",
    "NO_VALUE",
    "ODOMETRY_VARIABLES",
    "PACKET_MTU",
    "REASONS",
    "AppMessage",
    "ErrorCode",
    "ErrorMsg",
    "Fragmenter",
    "Heartbeat",
    "Hello",
    "HelloReply",
    "HostHeartbeat",
    "LinkDecodeError",
    "MsgType",
    "NeighborState",
    "NeighborStates",
    "Odometry",
    "OnboardDistance",
    "OnboardDistances",
    "Reassembler",
    "RxMsg",
    "TxDoneMsg",
    "TxRequestMsg",
    "TxStatus",
    "decode_message",
    "encode_message",
    "encode_neighbor_state",
    "odometry_from_log",
]

#: Version of the app-channel protocol (HELLO carries it; a mismatch stops the link).
APP_PROTOCOL_VERSION: Final = 1
#: CRTP payload bytes per packet (the firmware's CRTP_MAX_DATA_SIZE).
PACKET_MTU: Final = 30
FRAGMENT_HEADER_SIZE: Final = 2
#: Message bytes per fragment; every fragment but the last carries exactly this many.
CHUNK_SIZE: Final = PACKET_MTU - FRAGMENT_HEADER_SIZE
#: Fragment index is 6 bits.
MAX_FRAGMENTS: Final = 64
MAX_MESSAGE_SIZE: Final = MAX_FRAGMENTS * CHUNK_SIZE
#: Completed messages remembered for duplicate detection (far fewer than the 256 ids).
_DEDUP_MESSAGES: Final = 32
_LAST: Final = 0x80
_RESERVED: Final = 0x40
_INDEX: Final = 0x3F

#: Centi-dBm value meaning "not measured".
_NO_POWER: Final = -32768

REASONS: Final = frozenset(
    {
        # fragments
        "short-packet",  # fewer than 3 bytes (header + at least one byte)
        "long-packet",  # more than PACKET_MTU bytes
        "bad-fragment-flags",  # reserved bit set
        "short-fragment",  # a fragment before the last that is not CHUNK_SIZE long
        "duplicate-fragment",  # this (message id, index) is already buffered
        "duplicate-message",  # a fragment of a message completed moments ago
        "inconsistent-last",  # two different last indexes, or a fragment past the last
        "incomplete-timeout",  # a message whose fragments did not all come in time
        "evicted",  # an incomplete message pushed out by newer ones (buffer full)
        # messages
        "empty",
        "unknown-type",
        "truncated",
        "trailing-bytes",
        "bad-flags",
        "bad-status",
        "bad-code",
        "empty-frame",
    }
)


class LinkDecodeError(ValueError):
    """Bytes from the other end that are not a valid packet or message (``reason``: a token)."""

    reason: str

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# ---------------------------------------------------------------------------------- messages


class MsgType(IntEnum):
    """Byte 0 of every app message: host → Crazyflie below 0x80, Crazyflie → host above."""

    HELLO = 0x01
    TX = 0x02
    HOST_HEARTBEAT = 0x03
    HELLO_REPLY = 0x81
    TX_DONE = 0x82
    HEARTBEAT = 0x83
    RX = 0x84
    ERROR = 0x85


class TxStatus(IntEnum):
    """Outcome of a TX request, as the Crazyflie app reports it in TX_DONE."""

    OK = 0
    #: A delayed TX whose time had already passed on the DW3000.
    LATE = 1
    #: The radio was still sending (or receiving into) an earlier frame.
    BUSY = 2
    #: The frame does not fit the DW3000's frame length.
    TOO_LONG = 3
    #: The DW3000 reported an error (SPI, TX underrun).
    RADIO_ERROR = 4

    @property
    def label(self) -> str:
        """The backend's TxDone status string."""
        return self.name.lower().replace("_", "-")


class ErrorCode(IntEnum):
    """Why the Crazyflie app refused a host message (ERROR message)."""

    UNKNOWN_TYPE = 1
    MALFORMED = 2
    VERSION = 3
    NOT_READY = 4
    REASSEMBLY = 5


@dataclass(frozen=True, slots=True)
class Hello:
    """Host → Crazyflie: start (or restart) a session; the app answers HELLO_REPLY."""

    version: int = APP_PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class TxRequestMsg:
    """Host → Crazyflie: send ``frame`` on UWB now, or when the DW3000 clock reads ``at_ts``."""

    handle: int
    frame: bytes
    at_ts: int | None = None


@dataclass(frozen=True, slots=True)
class HostHeartbeat:
    """Host → Crazyflie: the host is alive (sent every ``heartbeat_s``)."""

    seq: int


@dataclass(frozen=True, slots=True)
class HelloReply:
    """Crazyflie → host: the app's protocol version and what its radio can do."""

    version: int
    #: Longest UWB frame the app accepts in a TX request, bytes.
    max_frame: int
    #: The DW3000 clock when the reply was written (40-bit ticks).
    radio_ts: int


@dataclass(frozen=True, slots=True)
class TxDoneMsg:
    """Crazyflie → host: the outcome of TX request ``handle``."""

    handle: int
    status: TxStatus
    #: 40-bit TX timestamp (None unless status is OK).
    tx_ts: int | None


@dataclass(frozen=True, slots=True)
class RxMsg:
    """Crazyflie → host: a UWB frame the DW3000 received."""

    rx_ts: int
    frame: bytes
    rx_power_dbm: float | None = None
    fp_power_dbm: float | None = None


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Crazyflie → host, every heartbeat period: alive, its clock, its loss counters."""

    seq: int
    radio_ts: int
    #: App-channel receive-queue overflows (appchannelHasOverflowOccurred) since boot.
    rx_overflows: int = 0
    #: Host messages the app dropped incomplete (fragments lost on the way up).
    reassembly_dropped: int = 0
    #: Received UWB frames the app could not forward (its TX queue to the host was full).
    uwb_rx_dropped: int = 0


@dataclass(frozen=True, slots=True)
class ErrorMsg:
    """Crazyflie → host: a host message was refused (``ref``: its type or TX handle)."""

    code: ErrorCode
    ref: int = 0


#: Any app message.
AppMessage = (
    Hello | TxRequestMsg | HostHeartbeat | HelloReply | TxDoneMsg | RxMsg | Heartbeat | ErrorMsg
)

#: TX header: type, handle u16, flags u8 [, at_ts 5 B].
_TX_HEADER: Final = 4
#: RX header: type, rx_ts 5 B, rx_power i16, fp_power i16.
_RX_HEADER: Final = 10
#: Longest frame one TX request can carry (a delayed one: 5 bytes less).
MAX_TX_FRAME: Final = MAX_MESSAGE_SIZE - _TX_HEADER - 5

_U16 = struct.Struct("<H")
_HELLO = struct.Struct("<BBB")  # type, version, flags
_HELLO_REPLY = struct.Struct("<BBBH5s")  # type, version, flags, max_frame, radio_ts
_TX_DONE = struct.Struct("<BHB5s")  # type, handle, status, tx_ts
_HEARTBEAT = struct.Struct("<BH5sHHH")
_HOST_HEARTBEAT = struct.Struct("<BH")
_ERROR = struct.Struct("<BBH")
_RX = struct.Struct("<B5shh")


def _u40(value: int) -> bytes:
    return (value & TS_MASK).to_bytes(5, "little")


def _check_ts(name: str, value: int) -> None:
    if not 0 <= value <= TS_MASK:
        raise ValueError(f"{name} must be a 40-bit value, got {value!r}")


def _check_u16(name: str, value: int) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{name} must be 0..65535, got {value!r}")


def _power(dbm: float | None) -> int:
    if dbm is None or not math.isfinite(dbm):
        return _NO_POWER
    return max(-32767, min(32767, round(dbm * 100)))


def _dbm(centi: int) -> float | None:
    return None if centi == _NO_POWER else centi / 100


def encode_message(msg: AppMessage) -> bytes:
    """The bytes of one app message (before fragmentation)."""
    if isinstance(msg, TxRequestMsg):
        _check_u16("handle", msg.handle)
        if not msg.frame:
            raise ValueError("a TX request needs a frame")
        if msg.at_ts is None:
            head = struct.pack("<BHB", MsgType.TX, msg.handle, 0)
        else:
            _check_ts("at_ts", msg.at_ts)
            head = struct.pack("<BHB", MsgType.TX, msg.handle, 1) + _u40(msg.at_ts)
        out = head + msg.frame
    elif isinstance(msg, RxMsg):
        _check_ts("rx_ts", msg.rx_ts)
        if not msg.frame:
            raise ValueError("an RX message needs a frame")
        power = (_power(msg.rx_power_dbm), _power(msg.fp_power_dbm))
        out = _RX.pack(MsgType.RX, _u40(msg.rx_ts), *power) + msg.frame
    elif isinstance(msg, TxDoneMsg):
        _check_u16("handle", msg.handle)
        if (msg.tx_ts is None) != (msg.status is not TxStatus.OK):
            raise ValueError("tx_ts is given exactly when the status is OK")
        out = _TX_DONE.pack(MsgType.TX_DONE, msg.handle, msg.status, _u40(msg.tx_ts or 0))
    elif isinstance(msg, Heartbeat):
        _check_u16("seq", msg.seq)
        _check_ts("radio_ts", msg.radio_ts)
        counters = (msg.rx_overflows, msg.reassembly_dropped, msg.uwb_rx_dropped)
        out = _HEARTBEAT.pack(
            MsgType.HEARTBEAT, msg.seq, _u40(msg.radio_ts), *(min(c, 0xFFFF) for c in counters)
        )
    elif isinstance(msg, HelloReply):
        _check_u16("max_frame", msg.max_frame)
        _check_ts("radio_ts", msg.radio_ts)
        out = _HELLO_REPLY.pack(
            MsgType.HELLO_REPLY, msg.version & 0xFF, 0, msg.max_frame, _u40(msg.radio_ts)
        )
    elif isinstance(msg, Hello):
        out = _HELLO.pack(MsgType.HELLO, msg.version & 0xFF, 0)
    elif isinstance(msg, HostHeartbeat):
        _check_u16("seq", msg.seq)
        out = _HOST_HEARTBEAT.pack(MsgType.HOST_HEARTBEAT, msg.seq)
    else:
        _check_u16("ref", msg.ref)
        out = _ERROR.pack(MsgType.ERROR, msg.code, msg.ref)
    if len(out) > MAX_MESSAGE_SIZE:
        raise ValueError(f"message of {len(out)} bytes exceeds {MAX_MESSAGE_SIZE}")
    return out


def _fixed(data: bytes, layout: struct.Struct) -> tuple[object, ...]:
    if len(data) < layout.size:
        raise LinkDecodeError("truncated", f"{len(data)} < {layout.size} bytes")
    if len(data) > layout.size:
        raise LinkDecodeError("trailing-bytes", f"{len(data)} > {layout.size} bytes")
    return layout.unpack(data)


def _ts(raw: object) -> int:
    assert isinstance(raw, bytes)
    return int.from_bytes(raw, "little")


def decode_message(data: bytes) -> AppMessage:
    """One app message from its bytes; :class:`LinkDecodeError` if malformed."""
    if not data:
        raise LinkDecodeError("empty")
    kind = data[0]
    if kind == MsgType.TX:
        if len(data) < _TX_HEADER:
            raise LinkDecodeError("truncated", "TX header")
        handle, flags = struct.unpack_from("<HB", data, 1)
        if flags & ~1:
            raise LinkDecodeError("bad-flags", f"TX flags 0x{flags:02x}")
        start = _TX_HEADER
        at_ts = None
        if flags & 1:
            if len(data) < _TX_HEADER + 5:
                raise LinkDecodeError("truncated", "TX at_ts")
            at_ts = int.from_bytes(data[_TX_HEADER : _TX_HEADER + 5], "little")
            start += 5
        frame = bytes(data[start:])
        if not frame:
            raise LinkDecodeError("empty-frame")
        return TxRequestMsg(handle, frame, at_ts)
    if kind == MsgType.RX:
        if len(data) < _RX_HEADER:
            raise LinkDecodeError("truncated", "RX header")
        _, rx_ts, rx_power, fp_power = _RX.unpack_from(data)
        frame = bytes(data[_RX_HEADER:])
        if not frame:
            raise LinkDecodeError("empty-frame")
        return RxMsg(_ts(rx_ts), frame, _dbm(rx_power), _dbm(fp_power))
    if kind == MsgType.TX_DONE:
        _, handle, status, tx_ts = _fixed(data, _TX_DONE)
        assert isinstance(handle, int) and isinstance(status, int)
        try:
            tx_status = TxStatus(status)
        except ValueError:
            raise LinkDecodeError("bad-status", f"TX_DONE status {status}") from None
        return TxDoneMsg(handle, tx_status, _ts(tx_ts) if tx_status is TxStatus.OK else None)
    if kind == MsgType.HEARTBEAT:
        _, seq, radio_ts, overflows, reassembly, uwb_rx = _fixed(data, _HEARTBEAT)
        assert isinstance(seq, int) and isinstance(overflows, int)
        assert isinstance(reassembly, int) and isinstance(uwb_rx, int)
        return Heartbeat(seq, _ts(radio_ts), overflows, reassembly, uwb_rx)
    if kind == MsgType.HELLO_REPLY:
        _, version, flags, max_frame, radio_ts = _fixed(data, _HELLO_REPLY)
        assert isinstance(version, int) and isinstance(max_frame, int)
        if flags:
            raise LinkDecodeError("bad-flags", f"HELLO_REPLY flags {flags!r}")
        return HelloReply(version, max_frame, _ts(radio_ts))
    if kind == MsgType.HELLO:
        _, version, flags = _fixed(data, _HELLO)
        assert isinstance(version, int)
        if flags:
            raise LinkDecodeError("bad-flags", f"HELLO flags {flags!r}")
        return Hello(version)
    if kind == MsgType.HOST_HEARTBEAT:
        _, seq = _fixed(data, _HOST_HEARTBEAT)
        assert isinstance(seq, int)
        return HostHeartbeat(seq)
    if kind == MsgType.ERROR:
        _, code, ref = _fixed(data, _ERROR)
        assert isinstance(code, int) and isinstance(ref, int)
        try:
            return ErrorMsg(ErrorCode(code), ref)
        except ValueError:
            raise LinkDecodeError("bad-code", f"ERROR code {code}") from None
    raise LinkDecodeError("unknown-type", f"0x{kind:02x}")


# --------------------------------------------------------------------------------- fragments


class Fragmenter:
    """Cuts messages into app-channel packets; one per direction, numbering its messages."""

    __slots__ = ("_next_id",)

    def __init__(self, first_id: int = 0) -> None:
        self._next_id = first_id & 0xFF

    def fragment(self, message: bytes) -> list[bytes]:
        """The packets of ``message``, in order (each at most :data:`PACKET_MTU` bytes)."""
        if not message:
            raise ValueError("cannot fragment an empty message")
        if len(message) > MAX_MESSAGE_SIZE:
            raise ValueError(f"message of {len(message)} bytes exceeds {MAX_MESSAGE_SIZE}")
        msg_id = self._next_id
        self._next_id = (msg_id + 1) & 0xFF
        count = -(-len(message) // CHUNK_SIZE)
        out = []
        for index in range(count):
            flags = index | (_LAST if index == count - 1 else 0)
            chunk = message[index * CHUNK_SIZE : (index + 1) * CHUNK_SIZE]
            out.append(bytes((msg_id, flags)) + chunk)
        return out


class _Partial:
    __slots__ = ("chunks", "deadline", "last")

    def __init__(self, deadline: float) -> None:
        self.chunks: dict[int, bytes] = {}
        self.deadline = deadline
        self.last: int | None = None


class Reassembler:
    """Puts fragments back into messages (one per direction; see the module docstring).

    :meth:`feed` takes one packet and returns a message when it completes one.
    Fragments may come in any order and interleaved between messages; an
    incomplete message is dropped ``timeout_s`` after its first fragment
    (:meth:`expire`, or on the next :meth:`feed`), at most ``max_partial`` are
    held at once (the oldest is evicted), and a fragment of one of the last 32
    messages completed, if that was within ``timeout_s``, is a duplicate (so an id
    that comes round again after 256 messages is a new message, however fast the
    link). Every dropped packet or message is counted in :attr:`dropped` by
    reason; :meth:`feed` never raises.
    """

    __slots__ = ("_done", "_partials", "dropped", "max_partial", "messages", "timeout_s")

    def __init__(self, *, timeout_s: float = 0.05, max_partial: int = 8) -> None:
        if not timeout_s > 0 or max_partial < 1:
            raise ValueError("timeout_s must be > 0 and max_partial >= 1")
        self.timeout_s = timeout_s
        self.max_partial = max_partial
        self._partials: OrderedDict[int, _Partial] = OrderedDict()
        #: Recently completed message ids -> when they stop counting as duplicates (in order).
        self._done: dict[int, float] = {}
        self.dropped: dict[str, int] = {}
        #: Messages completed.
        self.messages = 0

    def _drop(self, reason: str, n: int = 1) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + n

    def get_timer(self) -> float | None:
        """When the oldest incomplete message times out (None: nothing buffered)."""
        return min((p.deadline for p in self._partials.values()), default=None)

    def expire(self, now: float) -> None:
        """Drop incomplete messages whose time is up."""
        partials = self._partials
        for msg_id in [m for m, p in partials.items() if p.deadline <= now]:
            del partials[msg_id]
            self._drop("incomplete-timeout")
        done = self._done
        while done:
            msg_id, until = next(iter(done.items()))
            if until > now:
                break
            del done[msg_id]

    def feed(self, packet: bytes, now: float) -> bytes | None:
        """One app-channel packet; the message it completes, or None."""
        self.expire(now)
        if len(packet) < FRAGMENT_HEADER_SIZE + 1:
            self._drop("short-packet")
            return None
        if len(packet) > PACKET_MTU:
            self._drop("long-packet")
            return None
        msg_id, flags = packet[0], packet[1]
        if flags & _RESERVED:
            self._drop("bad-fragment-flags")
            return None
        index = flags & _INDEX
        is_last = bool(flags & _LAST)
        chunk = bytes(packet[FRAGMENT_HEADER_SIZE:])
        if not is_last and len(chunk) != CHUNK_SIZE:
            self._drop("short-fragment")
            return None
        if msg_id in self._done:
            self._drop("duplicate-message")
            return None
        partial = self._partials.get(msg_id)
        if partial is None:
            if len(self._partials) >= self.max_partial:
                self._partials.popitem(last=False)
                self._drop("evicted")
            partial = self._partials[msg_id] = _Partial(now + self.timeout_s)
        if index in partial.chunks:
            self._drop("duplicate-fragment")
            return None
        last = partial.last
        if is_last:
            consistent = (last is None or last == index) and all(i < index for i in partial.chunks)
        else:
            consistent = last is None or index < last
        if not consistent:
            # Fragments that cannot belong to one message: give the whole message up.
            del self._partials[msg_id]
            self._drop("inconsistent-last")
            return None
        partial.chunks[index] = chunk
        if is_last:
            partial.last = index
        if partial.last is None or len(partial.chunks) != partial.last + 1:
            return None
        del self._partials[msg_id]
        done = self._done
        done.pop(msg_id, None)
        done[msg_id] = now + self.timeout_s
        if len(done) > _DEDUP_MESSAGES:
            del done[next(iter(done))]
        self.messages += 1
        chunks = partial.chunks
        return b"".join(chunks[i] for i in range(len(chunks)))


# ------------------------------------------------------------------------------- log samples


#: Odometry log block: (variable, stored type); 12 bytes, one block (limit 26).
#: ``stateEstimateZ`` holds the estimator's output compressed to int16 (mm, mm/s,
#: mrad/s; velocities in the world frame); ``stateEstimate.yaw`` (float, deg)
#: rotates the velocity into the Crazyflie's horizontal frame.
ODOMETRY_VARIABLES: Final = (
    ("stateEstimateZ.vx", "int16_t"),
    ("stateEstimateZ.vy", "int16_t"),
    ("stateEstimateZ.z", "int16_t"),
    ("stateEstimateZ.rateYaw", "int16_t"),
    ("stateEstimate.yaw", "float"),
)


def odometry_from_log(values: Mapping[str, float], *, t: float, cf_time_ms: int) -> Odometry:
    """An :class:`Odometry` from one sample of the odometry block (raw firmware units).

    The world-frame velocity is rotated by −yaw into the horizontal frame the
    relative EKF expects (seed 001, Fig. 2). The yaw rate is the body z rate,
    equal to the horizontal-frame yaw rate up to the cosine of the tilt (1.5 %
    at 10°). Raises ``KeyError`` if a variable is missing and ``ValueError`` if the
    float yaw is not finite (a diverged estimator), which the int16 values cannot be.
    """
    yaw_deg = values["stateEstimate.yaw"]
    if not math.isfinite(yaw_deg):
        raise ValueError(f"stateEstimate.yaw is {yaw_deg}")
    yaw = math.radians(yaw_deg)
    vx_w = values["stateEstimateZ.vx"] / 1000
    vy_w = values["stateEstimateZ.vy"] / 1000
    c, s = math.cos(yaw), math.sin(yaw)
    return Odometry(
        t=t,
        vx=c * vx_w + s * vy_w,
        vy=-s * vx_w + c * vy_w,
        yaw_rate=values["stateEstimateZ.rateYaw"] / 1000,
        height=values["stateEstimateZ.z"] / 1000,
        cf_time_ms=cf_time_ms,
    )


#: The reference firmware's distance variables: ``Ranging.distTo<peer>``, int16 cm,
#: -1 before the first distance; it only stores values in 0..1000 cm.
DEFAULT_DISTANCE_VARIABLE: Final = "Ranging.distTo{peer}"


class OnboardDistances:
    """Turns samples of the distance log variables into :class:`OnboardDistance` events."""

    __slots__ = ("_last", "_names")

    def __init__(self, peers: list[int], template: str = DEFAULT_DISTANCE_VARIABLE) -> None:
        self._names = {template.format(peer=p): p for p in peers}
        self._last: dict[int, int] = {}

    @property
    def variables(self) -> list[str]:
        return list(self._names)

    def feed(
        self, values: Mapping[str, float], *, t: float, cf_time_ms: int
    ) -> list[OnboardDistance]:
        """Events for the valid values of one sample (negative values mean "none yet")."""
        out: list[OnboardDistance] = []
        last = self._last
        for name, raw in values.items():
            peer = self._names.get(name)
            if peer is None or not raw >= 0:
                continue
            cm = int(raw)
            fresh = last.get(peer) != cm
            last[peer] = cm
            out.append(OnboardDistance(t, peer, cm / 100, fresh, cf_time_ms))
        return out


#: The neighbours' shared states in onboard mode: ``neighbor.<field><peer>``, int16 each
#: (see :data:`NEIGHBOR_FIELDS`), :data:`NO_VALUE` before the peer's first state block.
DEFAULT_NEIGHBOR_VARIABLE: Final = "neighbor.{field}{peer}"
#: Per peer, in log-block order: vx, vy (mm/s), yaw rate (mrad/s), height (mm).
NEIGHBOR_FIELDS: Final = ("vx", "vy", "gz", "h")
#: The int16 meaning "no state from this peer" (never heard, or expired).
NO_VALUE: Final = -32768
#: Peers per log block: 4 int16 are 8 bytes, 3 peers are 24 of a block's 26. A peer's four
#: values always share a block, so that one sample holds one message's state.
NEIGHBORS_PER_BLOCK: Final = 3
_NEIGHBOR_SCALE: Final = 1000


def encode_neighbor_state(state: SenderState | None) -> tuple[int, int, int, int]:
    """The four log values of a neighbour's state (saturated to ±32767); NO_VALUE if None.

    What the firmware app stores when a ranging message with a state block arrives.
    """
    if state is None:
        return (NO_VALUE, NO_VALUE, NO_VALUE, NO_VALUE)
    values = (state.vx, state.vy, state.yaw_rate, state.height)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"a neighbour state must be finite, got {state!r}")
    vx, vy, gz, h = (max(-32767, min(32767, round(v * _NEIGHBOR_SCALE))) for v in values)
    return (vx, vy, gz, h)


class NeighborStates:
    """Turns samples of the neighbour state log variables into :class:`NeighborState` events.

    Strict: a peer whose four values are all :data:`NO_VALUE` has no state (nothing is
    emitted); one with only some of them, a value that is not an int16, or some of
    its variables missing from a sample is malformed and counted in :attr:`rejected`
    by reason (``neighbor-state-partial``, ``neighbor-state-value``,
    ``neighbor-state-incomplete``); :meth:`feed` never raises.
    """

    __slots__ = ("_last", "_names", "_peers", "rejected")

    def __init__(self, peers: list[int], template: str = DEFAULT_NEIGHBOR_VARIABLE) -> None:
        self._peers = list(peers)
        #: Peer -> its variable names, in NEIGHBOR_FIELDS order.
        self._names = {
            p: tuple(template.format(field=f, peer=p) for f in NEIGHBOR_FIELDS) for p in peers
        }
        self._last: dict[int, tuple[int, ...]] = {}
        self.rejected: dict[str, int] = {}

    @property
    def variables(self) -> list[str]:
        """Every variable, peer by peer."""
        return [name for p in self._peers for name in self._names[p]]

    def blocks(self) -> list[list[str]]:
        """The variables cut into log blocks of :data:`NEIGHBORS_PER_BLOCK` whole peers."""
        per = NEIGHBORS_PER_BLOCK
        peers = self._peers
        return [
            [name for p in peers[i : i + per] for name in self._names[p]]
            for i in range(0, len(peers), per)
        ]

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def feed(
        self, values: Mapping[str, float], *, t: float, cf_time_ms: int
    ) -> list[NeighborState]:
        """Events for the peers with a state in one sample (``fresh``: changed since the last)."""
        out: list[NeighborState] = []
        for peer, names in self._names.items():
            present = [values[n] for n in names if n in values]
            if not present:
                continue
            if len(present) != len(names):
                self._reject("neighbor-state-incomplete")
                continue
            if not all(_is_i16(v) for v in present):
                self._reject("neighbor-state-value")
                continue
            raw = tuple(int(v) for v in present)
            missing = raw.count(NO_VALUE)
            if missing:
                if missing != len(raw):
                    self._reject("neighbor-state-partial")
                self._last.pop(peer, None)  # none (again): the next state is news
                continue
            fresh = self._last.get(peer) != raw
            self._last[peer] = raw
            vx, vy, gz, h = (v / _NEIGHBOR_SCALE for v in raw)
            out.append(NeighborState(t, peer, SenderState(vx, vy, gz, h), fresh, cf_time_ms))
        return out


def _is_i16(value: object) -> bool:
    """An integral value in int16 range (bool is not a value)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return (isinstance(value, int) or value.is_integer()) and -32768 <= value <= 32767
