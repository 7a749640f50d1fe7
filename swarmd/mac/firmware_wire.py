"""Codec for the reference firmware's ranging message (spec §3), for interoperation.

The layout is the packed little-endian C struct of the adhocuwb SRv2 firmware; byte
tables are in ``docs/wire-format.md``. It is fixed at compile time on the firmware
side, so two things are parameters here rather than on the air:

* ``k``, the number of TX-stamp slots (RANGING_MAX_Tr_UNIT: 5 for SRv2, 1 for the
  SRv1/IEEE modes, 3 in pre-SRv2 builds), and
* ``localization``, whether the 12-byte block of CONFIG_UWB_LOCALIZATION_ENABLE
  sits at the end of the header.

Optionally the 8-byte UWB packet header that precedes every adhocuwb payload is
handled too (``packet_header=True``). Its last u16 packs the message type in the low
6 bits and the packet length in the high 10 bits: the C bitfield
``type : 6; length : 10`` as GCC allocates it on little-endian targets (first
member in the least significant bits).

What the layout cannot carry is dropped by :func:`encode`: ``tdma``, ``extensions``,
and ``state`` unless ``localization`` is set. Sequence numbers are 16-bit here, as
in the firmware; sending a longer-running counter is the caller's job (spec D10).
Decode errors are the native codec's :class:`~swarmd.mac.wire.DecodeError`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from typing import Final

from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.message import BodyUnit, RangingMessage, SenderState, Stamp
from swarmd.mac.wire import (
    DecodeError,
    _as_bytes,
    _bad_unit,
    _check_ts,
    _new_tuple,
    _quantize,
)

__all__ = [
    "BROADCAST",
    "DEFAULT_K",
    "FRAME_MAX",
    "LOCALIZATION_SIZE",
    "PACKET_HEADER_SIZE",
    "PAYLOAD_MAX",
    "RANGING_MESSAGE_TYPE",
    "REASONS",
    "PacketHeader",
    "decode",
    "decode_packet_header",
    "encode",
    "filter_bits",
    "header_size",
    "max_units",
]

#: RANGING_MAX_Tr_UNIT of the SRv2 firmware.
DEFAULT_K: Final = 5
#: The UWB packet header: src u16, dest u16, packet seq u16, type:6 | length:10.
PACKET_HEADER_SIZE: Final = 8
#: UWB_RANGING_MESSAGE, the packet type of ranging messages.
RANGING_MESSAGE_TYPE: Final = 2
#: UWB_DEST_ANY.
BROADCAST: Final = 0xFFFF
#: The firmware's frames: 256 bytes (extended PHR), of which 248 after the packet header.
FRAME_MAX: Final = 256
PAYLOAD_MAX: Final = FRAME_MAX - PACKET_HEADER_SIZE
#: vx, vy i16 (cm/s); gyroZ f32 (rad/s); posZ u16 (cm); keep_flying u8; stage i8.
LOCALIZATION_SIZE: Final = 12
#: Bytes of one TX-stamp slot and of one body unit.
ENTRY_SIZE: Final = 8
#: Largest k whose header still fits PAYLOAD_MAX.
MAX_K: Final = (PAYLOAD_MAX - 10) // ENTRY_SIZE

#: Every ``DecodeError.reason`` this decoder can produce.
REASONS: Final = frozenset(
    {
        "oversized",
        "truncated",
        "trailing-bytes",
        "bad-type",
        "bad-length",
        "src-mismatch",
        "bad-address",
        "bad-seq",
        "bad-state",
    }
)

_F32_MAX: Final[float] = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
_PACKET: Final = struct.Struct("<HHHH")
_LENGTH_SHIFT: Final = 6
_TYPE_MASK: Final = (1 << _LENGTH_SHIFT) - 1
_LENGTH_MAX: Final = (1 << 10) - 1
_HEAD: Final = struct.Struct("<HH")  # srcAddress, msgSequence
_TAIL: Final = struct.Struct("<hHH")  # velocity, msgLength, filter
_LOCALIZATION: Final = struct.Struct("<hhfHBb")
_ENTRY: Final = struct.Struct("<IBxH")  # ts low 32, ts high 8, unused byte, seq
_UNIT: Final = struct.Struct("<IBBH")  # ts low 32, ts high 8, address, seq


@dataclass(frozen=True, slots=True)
class PacketHeader:
    """The adhocuwb UWB packet header, for callers that dispatch on it."""

    src: int
    dest: int
    seq: int
    type: int
    #: Packet length including this header.
    length: int


def header_size(k: int = DEFAULT_K, *, localization: bool = False) -> int:
    """``sizeof(Ranging_Message_Header_t)``: 10 + 8k (+ 12 with the localization block)."""
    if not 0 <= k <= MAX_K:
        raise ValueError(f"k must be 0..{MAX_K}, got {k}")
    return 10 + ENTRY_SIZE * k + (LOCALIZATION_SIZE if localization else 0)


def max_units(k: int = DEFAULT_K, *, localization: bool = False) -> int:
    """Body units that fit the firmware's 248-byte payload: floor((248 - header) / 8)."""
    return (PAYLOAD_MAX - header_size(k, localization=localization)) // ENTRY_SIZE


def filter_bits(addrs: Iterable[int]) -> int:
    """The header's 16-bit "Bloom" filter: bit (addr mod 16) for every reported address."""
    bits = 0
    for addr in addrs:
        bits |= 1 << (addr & 15)
    return bits


@cache
def _repeated(fmt: str, n: int) -> struct.Struct:
    return struct.Struct("<" + fmt * n)


def decode_packet_header(data: bytes | bytearray | memoryview) -> PacketHeader:
    """The packet header at the start of ``data`` (no check of type or length)."""
    if len(data) < PACKET_HEADER_SIZE:
        raise DecodeError("truncated", "shorter than the packet header")
    src, dest, seq, word = _PACKET.unpack_from(data)
    return PacketHeader(src, dest, seq, word & _TYPE_MASK, word >> _LENGTH_SHIFT)


# --- encode -------------------------------------------------------------------------------


def _check_u16_seq(seq: int, what: str) -> None:
    if not 1 <= seq <= 0xFFFF:
        raise ValueError(f"{what} {seq} is not a 16-bit sequence number 1..65535")


def _localization_block(state: SenderState | None, keep_flying: bool, stage: int) -> bytes:
    """The 12-byte block; zeros for a sender without odometry (as before the estimator runs)."""
    if not -128 <= stage <= 127:
        raise ValueError(f"stage {stage} is not an int8")
    if state is None:
        return _LOCALIZATION.pack(0, 0, 0.0, 0, int(keep_flying), stage)
    if math.isnan(state.yaw_rate):
        raise ValueError("state.yaw_rate is NaN")
    gyro = min(max(state.yaw_rate, -_F32_MAX), _F32_MAX)
    return _LOCALIZATION.pack(
        _quantize(state.vx, 100.0, -0x8000, 0x7FFF, "state.vx"),
        _quantize(state.vy, 100.0, -0x8000, 0x7FFF, "state.vy"),
        gyro,
        _quantize(state.height, 100.0, 0, 0xFFFF, "state.height"),
        int(keep_flying),
        stage,
    )


def encode(
    msg: RangingMessage,
    *,
    k: int = DEFAULT_K,
    localization: bool = False,
    packet_header: bool = False,
    packet_seq: int | None = None,
    dest: int = BROADCAST,
    keep_flying: bool = False,
    stage: int = 0,
) -> bytes:
    """The firmware's bytes for ``msg`` (deterministic).

    Unused TX-stamp slots are zero; the filter is computed from the units;
    ``velocity_cms`` saturates to int16. With ``packet_header`` the 8-byte packet
    header is prepended (``packet_seq`` defaults to the low 16 bits of ``msg.seq``).
    ``keep_flying`` and ``stage`` fill the localization block's flight fields, which
    the message model does not have. Raises ValueError for anything the layout
    cannot represent: src outside 1..254, seq or a stamp seq outside 1..65535, more
    than ``k`` stamps or :func:`max_units` units, a timestamp beyond 40 bits, a
    unit address outside 1..254. Unit seqs are carried modulo 2^16.
    """
    hsize = header_size(k, localization=localization)
    src, seq = msg.src, msg.seq
    if not 1 <= src <= 254:
        raise ValueError(f"src {src} is not an address in 1..254")
    _check_u16_seq(seq, "seq")
    stamps = msg.tx_stamps
    if len(stamps) > k:
        raise ValueError(f"{len(stamps)} TX stamps, the layout has {k} slots")
    entries: list[int] = []
    for stamp in stamps:
        _check_u16_seq(stamp.seq, "stamp seq")
        _check_ts(stamp.ts, "TX timestamp")
        entries += (stamp.ts & 0xFFFF_FFFF, stamp.ts >> 32, stamp.seq)
    entries += (0, 0, 0) * (k - len(stamps))

    units = msg.units
    limit = (PAYLOAD_MAX - hsize) // ENTRY_SIZE
    if len(units) > limit:
        raise ValueError(f"{len(units)} body units, at most {limit} fit (k={k})")
    # One u64 per unit: rx_ts (bytes 0-4) | address (byte 5) | seq mod 2^16 (bytes 6-7).
    words: list[int] = []
    append = words.append
    bits = 0
    for unit in units:
        addr, useq, ts = unit.addr, unit.seq, unit.rx_ts
        if not (1 <= addr <= 254 and useq >= 0 and 0 <= ts <= TS_MASK):
            raise _bad_unit(unit, set())
        bits |= 1 << (addr & 15)
        append(ts | addr << 40 | (useq & 0xFFFF) << 48)

    msg_length = hsize + ENTRY_SIZE * len(units)
    velocity = min(max(msg.velocity_cms, -0x8000), 0x7FFF)
    parts = [
        _HEAD.pack(src, seq),
        _repeated("IBxH", k).pack(*entries),
        _TAIL.pack(velocity, msg_length, bits),
    ]
    if localization:
        parts.append(_localization_block(msg.state, keep_flying, stage))
    parts.append(_repeated("Q", len(units)).pack(*words))
    if packet_header:
        pseq = seq & 0xFFFF if packet_seq is None else packet_seq
        if not 0 <= pseq <= 0xFFFF or not 0 <= dest <= 0xFFFF:
            raise ValueError("packet_seq and dest must be u16")
        length = PACKET_HEADER_SIZE + msg_length
        word = RANGING_MESSAGE_TYPE | length << _LENGTH_SHIFT
        parts.insert(0, _PACKET.pack(src, dest, pseq, word))
    return b"".join(parts)


# --- decode -------------------------------------------------------------------------------


def decode(
    data: bytes | bytearray | memoryview,
    *,
    k: int = DEFAULT_K,
    localization: bool = False,
    packet_header: bool = False,
) -> RangingMessage:
    """Parse the firmware's bytes; raises :class:`~swarmd.mac.wire.DecodeError` (only) if malformed.

    A TX-stamp slot whose seq is 0 is empty (seq 0 is the firmware's null) and is
    left out of ``tx_stamps``; the slot's unused byte is ignored (the firmware
    copies junk from its 64-bit timestamp into it). The filter field is not
    checked against the units, as the firmware does not; duplicate unit addresses
    are kept (``report_for`` returns the first, like the firmware's scan).
    ``msgLength`` must be exactly header + 8 x units and match the data length;
    with ``packet_header`` the type must be 2, the length field 8 + msgLength and
    the source address that of the ranging header.
    """
    hsize = header_size(k, localization=localization)
    data = _as_bytes(data)
    size = len(data)
    base = PACKET_HEADER_SIZE if packet_header else 0
    if size > base + PAYLOAD_MAX:
        raise DecodeError("oversized", f"{size} bytes > {base + PAYLOAD_MAX}")
    if packet_header:
        if size < PACKET_HEADER_SIZE:
            raise DecodeError("truncated", f"{size} bytes, shorter than the packet header")
        psrc, _dest, _pseq, word = _PACKET.unpack_from(data)
        if word & _TYPE_MASK != RANGING_MESSAGE_TYPE:
            raise DecodeError("bad-type", f"packet type {word & _TYPE_MASK}")
    if size < base + hsize:
        raise DecodeError("truncated", f"{size} bytes, the header needs {base + hsize}")
    src, seq = _HEAD.unpack_from(data, base)
    velocity, msg_length, _filter = _TAIL.unpack_from(data, base + 4 + ENTRY_SIZE * k)
    if msg_length < hsize or (msg_length - hsize) % ENTRY_SIZE or msg_length > PAYLOAD_MAX:
        raise DecodeError("bad-length", f"msgLength {msg_length} with a {hsize}-byte header")
    if packet_header:
        if word >> _LENGTH_SHIFT != PACKET_HEADER_SIZE + msg_length:
            raise DecodeError(
                "bad-length", f"packet length {word >> _LENGTH_SHIFT}, msgLength {msg_length}"
            )
        if psrc != src:
            raise DecodeError("src-mismatch", f"packet src {psrc}, message src {src}")
    if size - base < msg_length:
        raise DecodeError("truncated", f"{size - base} bytes, msgLength {msg_length}")
    if size - base > msg_length:
        raise DecodeError("trailing-bytes", f"{size - base - msg_length} bytes past msgLength")
    if not 1 <= src <= 254:
        raise DecodeError("bad-address", f"src {src}")
    if not seq:
        raise DecodeError("bad-seq", "seq 0")

    stamps: tuple[Stamp, ...] = ()
    if k:
        stamps = tuple(
            [
                _new_tuple(Stamp, (lo | hi << 32, sseq))
                for lo, hi, sseq in _ENTRY.iter_unpack(data[base + 4 : base + 4 + ENTRY_SIZE * k])
                if sseq
            ]
        )

    state: SenderState | None = None
    if localization:
        at = base + hsize - LOCALIZATION_SIZE
        vx, vy, gyro, height, _keep_flying, _stage = _LOCALIZATION.unpack_from(data, at)
        if not math.isfinite(gyro):
            raise DecodeError("bad-state", f"gyroZ {gyro}")
        state = SenderState(vx / 100.0, vy / 100.0, gyro, height / 100.0)

    units: tuple[BodyUnit, ...] = ()
    units_at = base + hsize
    if msg_length > hsize:
        addrs = data[units_at + 5 :: ENTRY_SIZE]
        if 0 in addrs or 0xFF in addrs:
            raise DecodeError("bad-address", "unit address 0 or 255")
        units = tuple(
            [
                _new_tuple(BodyUnit, (addr, useq, lo | hi << 32))
                for lo, hi, addr, useq in _UNIT.iter_unpack(data[units_at:])
            ]
        )

    return RangingMessage(src, seq, stamps, units, state, velocity, None, ())
