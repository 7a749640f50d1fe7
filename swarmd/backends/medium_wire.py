"""The virtual radio medium's own wire format: TX requests to the world, air messages back.

Why binary, and why bundles: the world answers every frame that goes on air
with one air message that carries every receiver's RX timestamp, and puts the
air messages of all frames that finish within a short window (``World.linger_s``)
in one *air bundle* on ``swarmd/<swarm>/world/medium/air``; the router fans each
bundle out to every node, and each node picks its own records out of it
(:func:`scan_bundle`). Every zenoh message costs each process on its way a
thread hand-off and a wake-up, far more than its bytes, so fewer, larger
messages are what lets one host run 25 nodes (``docs/benchmarks.md``). At 25
nodes × 16.7 Hz that is about 150 bundles a second instead of 420 messages,
each a few hundred bytes to a few kB, so the format is fixed-layout
little-endian (like the DW3000's own registers), and decoded with :mod:`struct`
only.

Both messages start with ``u8 version`` (=1) and ``u8 type``. Timestamps are
40-bit DW3000 ticks (15.65 ps, wrap every 17.2 s), each in the clock of the radio
it belongs to.

TX request (type 1), node → world, on ``swarmd/<swarm>/world/medium/tx/<node>``
(the sender's address is the key's last chunk, not repeated in the payload)::

    off  size  field
    0    1     version = 1
    1    1     type = 1
    2    1     flags: bit 0 = delayed TX (at_ts valid); bit 1 = soft (with bit 0
               only): if at_ts cannot be met, send as soon as possible instead of
               answering "late"; other bits 0
    3    4     handle (u32), echoed in the air message
    7    5     at_ts (u40): on-air time in the sender's radio clock; 0 unless delayed
    12   2     n = frame length (u16), 1..1023
    14   n     frame bytes

    size: 14 + n bytes

Air message (type 2), world → all nodes, inside an air bundle::

    off  size  field
    0    1     version = 1
    1    1     type = 2
    2    1     src (u8), 1..254, equal to the key's last chunk
    3    1     status: 0 ok, 1 late, 2 unknown-node, 3 busy, 4 too-long
    4    4     handle (u32) of the src's request
    8    5     tx_ts (u40): on-air time in the src's radio clock; 0 unless ok
    13   4     age_us (u32): µs from the on-air instant to the world publishing this
    17   2     n = frame length (u16), 0..1023; 0 unless ok
    19   1     k = number of deliveries, 0..253; 0 unless ok
    20   n     frame bytes
    20+n 10·k  deliveries, ascending strictly by addr, src excluded:
               u8 addr | u40 rx_ts (receiver's clock) | i16 rx_power | i16 fp_power
               powers in centi-dBm (-92.51 dBm = -9251); -32768 = not available

    size: 20 + n + 10·k bytes (25 nodes, 100-byte frame: 360 bytes)

Air bundle, world → all nodes, on ``swarmd/<swarm>/world/medium/air``: one or
more air messages back to back, nothing between or around them, in the order
the world decided them (each message's own ``n`` and ``k`` give its length).

Odometry bundle (type 3), world → all nodes, on ``swarmd/<swarm>/world/medium/odometry``:
what each virtual drone measures of itself (seed 001 §VI-A noise), as a node's
backend would read it from its flight controller; one put per period for the
whole swarm, each node picks its own record (:func:`find_odometry`)::

    off   size  field
    0     1     version = 1
    1     1     type = 3
    2     1     k = number of records, 1..254
    3     17·k  records, ascending strictly by addr:
                u8 addr | f32 vx | f32 vy (m/s, the drone's horizontal frame) |
                f32 yaw_rate (rad/s) | f32 height (m)

    size: 3 + 17·k bytes (25 drones: 428 bytes)

``age_us`` lets a node estimate its own radio clock: when it gets a delivery
stamped ``rx_ts`` (or its own ``tx_ts``), its radio read about
``rx_ts + (age_us + one-way network latency)`` at arrival. Statuses other than
``ok`` carry no timestamp, frame or deliveries.

Decoding is strict: any malformed input raises :class:`MediumDecodeError` (and
nothing else) with a stable ``reason`` token from :data:`REASONS`, so a backend
counts and drops it. In a bundle, the messages before a malformed one are still
good (:func:`scan_bundle` yields them first); nothing after it can be trusted.
Encoding a value the format cannot carry raises a plain :class:`ValueError` (a
local bug, not a peer's).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Collection, Iterable, Iterator
from operator import lt
from typing import Final, NamedTuple

from swarmd.mac.dstwr import TS_MASK

__all__ = [
    "AIR_HEADER_SIZE",
    "DELIVERY_SIZE",
    "MAX_DELIVERIES",
    "MAX_FRAME",
    "REASONS",
    "STATUSES",
    "TX_HEADER_SIZE",
    "TYPE_AIR",
    "TYPE_ODOMETRY",
    "TYPE_TX",
    "VERSION",
    "AirMessage",
    "AirRecord",
    "Delivery",
    "MediumDecodeError",
    "OdometryRecord",
    "TxRequest",
    "air_size",
    "decode_air",
    "decode_bundle",
    "decode_odometry",
    "decode_tx",
    "encode_air",
    "encode_odometry",
    "encode_tx",
    "find_odometry",
    "scan_bundle",
]

#: Format version in byte 0; a decoder rejects any other value.
VERSION: Final = 1
TYPE_TX: Final = 1
TYPE_AIR: Final = 2
TYPE_ODOMETRY: Final = 3
#: Largest frame: the DW3000 long-frame PSDU bound.
MAX_FRAME: Final = 1023
#: Every address but the sender's (1..254).
MAX_DELIVERIES: Final = 253
#: Status codes in wire order; index = code.
STATUSES: Final = ("ok", "late", "unknown-node", "busy", "too-long")
_STATUS_CODE: Final = {s: i for i, s in enumerate(STATUSES)}

_TX: Final = struct.Struct("<BBBIIBH")  # version, type, flags, handle, at lo32, at hi8, n
_AIR: Final = struct.Struct("<BBBBIIBIHB")  # ver, type, src, status, handle, ts lo/hi, age, n, k
_DELIVERY: Final = struct.Struct("<BIBhh")  # addr, rx_ts lo32, rx_ts hi8, rx, fp
TX_HEADER_SIZE: Final = _TX.size
AIR_HEADER_SIZE: Final = _AIR.size
DELIVERY_SIZE: Final = _DELIVERY.size
_ODO_HEADER: Final = struct.Struct("<BBB")  # version, type, k
_ODO_RECORD: Final = struct.Struct("<Bffff")  # addr, vx, vy, yaw rate, height
assert (TX_HEADER_SIZE, AIR_HEADER_SIZE, DELIVERY_SIZE) == (14, 20, 10)

_FLAG_DELAYED: Final = 0x01
_FLAG_SOFT: Final = 0x02
_U32: Final = 0xFFFF_FFFF
_NO_POWER: Final = -0x8000
_POWER_MIN: Final = -0x7FFF
_POWER_MAX: Final = 0x7FFF

#: Every ``MediumDecodeError.reason`` (for pre-registering counters).
REASONS: Final = frozenset(
    {
        "not-bytes",
        "truncated",
        "bad-version",
        "bad-type",
        "bad-flags",
        "bad-length",
        "bad-status",
        "bad-address",
        "bad-order",
        "not-ok-with-data",
        "trailing-bytes",
        "bad-value",
    }
)


class MediumDecodeError(ValueError):
    """Bytes on a medium key that are not a valid message; ``reason`` is a stable token."""

    reason: str

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class TxRequest(NamedTuple):
    """A node asks the world to put ``frame`` on air."""

    handle: int
    #: Delayed TX time in the sender's radio clock; None = as soon as possible.
    at_ts: int | None
    frame: bytes
    #: ``at_ts`` is a target: if it has passed, send as soon as possible (not "late").
    soft: bool = False


class Delivery(NamedTuple):
    """One receiver's copy of a transmission."""

    addr: int
    #: RX timestamp in the receiver's radio clock.
    rx_ts: int
    rx_power_dbm: float | None
    fp_power_dbm: float | None


class AirMessage(NamedTuple):
    """The outcome of one TX request, as every node sees it."""

    src: int
    handle: int
    #: One of :data:`STATUSES`.
    status: str
    #: On-air time in the src's clock; None unless ``status == "ok"``.
    tx_ts: int | None
    #: µs from the on-air instant to the world's publishing the message.
    age_us: int
    frame: bytes
    deliveries: tuple[Delivery, ...]

    def delivery_for(self, addr: int) -> Delivery | None:
        """The delivery to ``addr``, or None if it did not receive the frame."""
        for d in self.deliveries:
            if d.addr == addr:
                return d
        return None


class AirRecord(NamedTuple):
    """What one node needs of one air message: all of it but the other receivers' deliveries."""

    src: int
    handle: int
    status: str
    tx_ts: int | None
    age_us: int
    frame: bytes
    #: The delivery to the scanning node; None if it did not receive the frame (or sent it).
    delivery: Delivery | None


# --- encode ---------------------------------------------------------------------------------


def _check_handle(handle: int) -> None:
    if not 0 <= handle <= _U32:
        raise ValueError(f"handle must be a u32, got {handle!r}")


def _check_frame(frame: bytes, minimum: int) -> None:
    if not minimum <= len(frame) <= MAX_FRAME:
        raise ValueError(f"frame must be {minimum}..{MAX_FRAME} bytes, got {len(frame)}")


def _power(dbm: float | None) -> int:
    """centi-dBm, clamped to the i16 range; None (or NaN) is "not available"."""
    if dbm is None or dbm != dbm:  # NaN is the only value unequal to itself
        return _NO_POWER
    if dbm <= _POWER_MIN / 100.0:
        return _POWER_MIN
    if dbm >= _POWER_MAX / 100.0:
        return _POWER_MAX
    return round(dbm * 100.0)


def encode_tx(handle: int, frame: bytes, at_ts: int | None = None, *, soft: bool = False) -> bytes:
    """A TX request (14 + len(frame) bytes); ``soft`` needs an ``at_ts``."""
    _check_handle(handle)
    _check_frame(frame, 1)
    if at_ts is None:
        if soft:
            raise ValueError("a soft TX request needs an at_ts")
        flags, ts = 0, 0
    else:
        if not 0 <= at_ts <= TS_MASK:
            raise ValueError(f"at_ts must be a 40-bit value, got {at_ts!r}")
        flags, ts = _FLAG_DELAYED | (_FLAG_SOFT if soft else 0), at_ts
    return _TX.pack(VERSION, TYPE_TX, flags, handle, ts & _U32, ts >> 32, len(frame)) + frame


def air_size(frame_len: int, deliveries: int) -> int:
    """Encoded size of an air message."""
    return AIR_HEADER_SIZE + frame_len + DELIVERY_SIZE * deliveries


def encode_air(
    src: int,
    handle: int,
    status: str,
    tx_ts: int | None = None,
    frame: bytes = b"",
    deliveries: Iterable[tuple[int, int, float | None, float | None]] = (),
    age_us: int = 0,
) -> bytes:
    """An air message. Deliveries must be in ascending address order, without ``src``."""
    if not 1 <= src <= 254:
        raise ValueError(f"src must be 1..254, got {src!r}")
    _check_handle(handle)
    code = _STATUS_CODE.get(status)
    if code is None:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    age = max(0, min(_U32, int(age_us)))
    if status != "ok":
        if tx_ts is not None or frame or any(True for _ in deliveries):
            raise ValueError(f"a {status!r} air message carries no tx_ts, frame or deliveries")
        return _AIR.pack(VERSION, TYPE_AIR, src, code, handle, 0, 0, age, 0, 0)
    if tx_ts is None or not 0 <= tx_ts <= TS_MASK:
        raise ValueError(f"tx_ts must be a 40-bit value, got {tx_ts!r}")
    _check_frame(frame, 1)
    parts: list[bytes] = []
    pack = _DELIVERY.pack
    last = 0
    for addr, rx_ts, rx_power, fp_power in deliveries:
        if not last < addr <= 254 or addr == src:
            raise ValueError(f"delivery addresses must ascend within 1..254 without src: {addr}")
        if not 0 <= rx_ts <= TS_MASK:
            raise ValueError(f"rx_ts must be a 40-bit value, got {rx_ts!r}")
        last = addr
        parts.append(pack(addr, rx_ts & _U32, rx_ts >> 32, _power(rx_power), _power(fp_power)))
    header = _AIR.pack(
        VERSION, TYPE_AIR, src, code, handle, tx_ts & _U32, tx_ts >> 32, age, len(frame), len(parts)
    )
    return b"".join((header, frame, *parts))


# --- decode ---------------------------------------------------------------------------------


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    if type(data) is bytes:
        return data
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data)
    raise MediumDecodeError("not-bytes", f"expected bytes, got {type(data).__name__}")


def _check_start(data: bytes, header: int, kind: int) -> None:
    if len(data) >= 1 and data[0] != VERSION:
        raise MediumDecodeError("bad-version", f"version {data[0]}")
    if len(data) >= 2 and data[1] != kind:
        raise MediumDecodeError("bad-type", f"type {data[1]}, expected {kind}")
    if len(data) < header:
        raise MediumDecodeError("truncated", f"{len(data)} bytes < {header}-byte header")


def decode_tx(data: bytes | bytearray | memoryview) -> TxRequest:
    """Parse a TX request; raises :class:`MediumDecodeError` (only) on malformed input."""
    data = _as_bytes(data)
    _check_start(data, TX_HEADER_SIZE, TYPE_TX)
    _, _, flags, handle, lo, hi, n = _TX.unpack_from(data)
    if flags & ~(_FLAG_DELAYED | _FLAG_SOFT) or flags == _FLAG_SOFT:
        raise MediumDecodeError("bad-flags", f"flags {flags:#04x}")
    if not flags and (lo or hi):
        raise MediumDecodeError("bad-flags", "at_ts set without the delayed flag")
    if not 1 <= n <= MAX_FRAME:
        raise MediumDecodeError("bad-length", f"frame length {n}")
    end = TX_HEADER_SIZE + n
    if len(data) < end:
        raise MediumDecodeError("truncated", f"{len(data)} bytes for a {n}-byte frame")
    if len(data) > end:
        raise MediumDecodeError("trailing-bytes", f"{len(data) - end} bytes after the frame")
    at_ts = lo | hi << 32 if flags else None
    return TxRequest(handle, at_ts, data[TX_HEADER_SIZE:end], bool(flags & _FLAG_SOFT))


def _dbm(raw: int) -> float | None:
    return None if raw == _NO_POWER else raw / 100.0


def _air_at(data: bytes, off: int) -> tuple[int, int, int, int | None, int, int, bytes, int]:
    """Check the air message at ``off``: (src, code, handle, tx_ts, age, frame_end, addrs, end).

    ``addrs`` holds the receivers' addresses, one byte per delivery.
    """
    size = len(data) - off
    if size >= 1 and data[off] != VERSION:
        raise MediumDecodeError("bad-version", f"version {data[off]}")
    if size >= 2 and data[off + 1] != TYPE_AIR:
        raise MediumDecodeError("bad-type", f"type {data[off + 1]}, expected {TYPE_AIR}")
    if size < AIR_HEADER_SIZE:
        raise MediumDecodeError("truncated", f"{size} bytes < {AIR_HEADER_SIZE}-byte header")
    _, _, src, code, handle, lo, hi, age, n, k = _AIR.unpack_from(data, off)
    if not 1 <= src <= 254:
        raise MediumDecodeError("bad-address", f"src {src}")
    if code >= len(STATUSES):
        raise MediumDecodeError("bad-status", f"status {code}")
    if n > MAX_FRAME:
        raise MediumDecodeError("bad-length", f"frame length {n}")
    if k > MAX_DELIVERIES:
        raise MediumDecodeError("bad-length", f"{k} deliveries")
    frame_end = off + AIR_HEADER_SIZE + n
    end = frame_end + DELIVERY_SIZE * k
    if len(data) < end:
        raise MediumDecodeError("truncated", f"{size} bytes, {end - off} announced")
    if code:
        if lo or hi or n or k:
            raise MediumDecodeError("not-ok-with-data", f"status {STATUSES[code]!r} with data")
        return src, code, handle, None, age, frame_end, b"", end
    if not n:
        raise MediumDecodeError("bad-length", "an ok air message with an empty frame")
    addrs = data[frame_end:end:DELIVERY_SIZE]
    if k:
        if 0 in addrs or 255 in addrs or src in addrs:
            raise MediumDecodeError("bad-address", "delivery to 0, 255 or the sender")
        if k > 1 and not all(map(lt, addrs, addrs[1:])):
            raise MediumDecodeError("bad-order", "deliveries not in ascending address order")
    return src, code, handle, lo | hi << 32, age, frame_end, addrs, end


def _deliveries(data: bytes, start: int, end: int) -> tuple[Delivery, ...]:
    return tuple(
        [
            Delivery(a, rlo | rhi << 32, _dbm(rx), _dbm(fp))
            for a, rlo, rhi, rx, fp in _DELIVERY.iter_unpack(data[start:end])
        ]
    )


def _message_at(data: bytes, off: int) -> tuple[AirMessage, int]:
    src, code, handle, tx_ts, age, frame_end, _, end = _air_at(data, off)
    frame = data[off + AIR_HEADER_SIZE : frame_end]
    message = AirMessage(src, handle, STATUSES[code], tx_ts, age, frame,
                         _deliveries(data, frame_end, end))  # fmt: skip
    return message, end


def decode_air(data: bytes | bytearray | memoryview) -> AirMessage:
    """Parse one air message; raises :class:`MediumDecodeError` (only) on malformed input."""
    data = _as_bytes(data)
    message, end = _message_at(data, 0)
    if len(data) > end:
        raise MediumDecodeError("trailing-bytes", f"{len(data) - end} bytes after the message")
    return message


def decode_bundle(data: bytes | bytearray | memoryview) -> tuple[AirMessage, ...]:
    """Parse a whole air bundle (tools and tests; a node uses :func:`scan_bundle`)."""
    data = _as_bytes(data)
    messages: list[AirMessage] = []
    off = 0
    while True:
        message, off = _message_at(data, off)
        messages.append(message)
        if off == len(data):
            return tuple(messages)


def scan_bundle(data: bytes | bytearray | memoryview, addr: int) -> Iterator[AirRecord]:
    """The records of an air bundle that concern node ``addr``, in bundle order.

    Those are its own transmissions' outcomes (``src == addr``) and the frames it
    received (``delivery`` set); every message is checked as strictly as
    :func:`decode_air` does, but only ``addr``'s delivery is unpacked. A malformed
    message raises :class:`MediumDecodeError` after the good ones before it were
    yielded.
    """
    for _, record in scan_bundle_for(data, (addr,)):
        yield record


def scan_bundle_for(
    data: bytes | bytearray | memoryview, addrs: Collection[int]
) -> Iterator[tuple[int, AirRecord]]:
    """:func:`scan_bundle` for several nodes at once: ``(addr, record)`` in bundle order.

    One pass for the nodes one process hosts; the records of one message share
    its frame (one ``bytes`` object), and a malformed message raises
    :class:`MediumDecodeError` after every good record before it.
    """
    data = _as_bytes(data)
    unpack_delivery = _DELIVERY.unpack_from
    off = 0
    while True:
        src, code, handle, tx_ts, age, frame_end, addrs_of, end = _air_at(data, off)
        frame = data[off + AIR_HEADER_SIZE : frame_end]
        for addr in addrs:
            if src == addr:
                yield addr, AirRecord(src, handle, STATUSES[code], tx_ts, age, frame, None)
                continue
            i = addrs_of.find(addr)
            if i >= 0:
                a, rlo, rhi, rx, fp = unpack_delivery(data, frame_end + i * DELIVERY_SIZE)
                yield addr, AirRecord(src, handle, "ok", tx_ts, age, frame,
                                      Delivery(a, rlo | rhi << 32, _dbm(rx), _dbm(fp)))  # fmt: skip
        off = end
        if off == len(data):
            return


# --- odometry -------------------------------------------------------------------------------


class OdometryRecord(NamedTuple):
    """One drone's odometry in an odometry bundle (its own horizontal frame)."""

    addr: int
    vx: float
    vy: float
    yaw_rate: float
    height: float


def encode_odometry(records: Iterable[OdometryRecord]) -> bytes:
    """An odometry bundle; records are sorted by address (each address at most once)."""
    rows = sorted(records, key=lambda r: r.addr)
    if not 1 <= len(rows) <= 254:
        raise ValueError(f"an odometry bundle holds 1..254 records, got {len(rows)}")
    pack = _ODO_RECORD.pack
    parts = [_ODO_HEADER.pack(VERSION, TYPE_ODOMETRY, len(rows))]
    previous = 0
    for r in rows:
        if not 1 <= r.addr <= 254 or r.addr <= previous:
            raise ValueError(f"odometry addresses must be distinct, 1..254; got {r.addr!r}")
        previous = r.addr
        parts.append(pack(r.addr, r.vx, r.vy, r.yaw_rate, r.height))
    return b"".join(parts)


def _odometry_rows(data: bytes) -> int:
    """Check an odometry bundle's framing; its record count."""
    _check_start(data, _ODO_HEADER.size, TYPE_ODOMETRY)
    k = data[2]
    if k == 0 or len(data) != _ODO_HEADER.size + k * _ODO_RECORD.size:
        raise MediumDecodeError("bad-length", f"{len(data)} bytes for {k} odometry records")
    return k


def decode_odometry(data: bytes | bytearray | memoryview) -> tuple[OdometryRecord, ...]:
    """Every record of an odometry bundle; strict like the other decoders."""
    data = _as_bytes(data)
    k = _odometry_rows(data)
    out: list[OdometryRecord] = []
    previous = 0
    for i in range(k):
        off = _ODO_HEADER.size + i * _ODO_RECORD.size
        rec = OdometryRecord(*_ODO_RECORD.unpack_from(data, off))
        if not 1 <= rec.addr <= 254:
            raise MediumDecodeError("bad-address", f"odometry record for {rec.addr}")
        if rec.addr <= previous:
            raise MediumDecodeError("bad-order", f"odometry record {rec.addr} after {previous}")
        if not all(math.isfinite(v) for v in rec[1:]):
            raise MediumDecodeError("bad-value", f"non-finite odometry for {rec.addr}")
        previous = rec.addr
        out.append(rec)
    return tuple(out)


def find_odometry(data: bytes | bytearray | memoryview, addr: int) -> OdometryRecord | None:
    """Node ``addr``'s record of an odometry bundle (None if it has none)."""
    for rec in decode_odometry(data):
        if rec.addr == addr:
            return rec
    return None
