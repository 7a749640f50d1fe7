"""swarmd's native, versioned wire format for :class:`~swarmd.mac.message.RangingMessage`.

Why a format of our own: the reference firmware's layout (:mod:`swarmd.mac.firmware_wire`)
does not carry its own ``k``, spends 8 bytes per TX stamp, has only 16-bit sequence
numbers and no way to add fields without breaking every peer. This one is small
enough for a plain 127-byte IEEE 802.15.4 frame (k = 3, 7 body units and the sender
state fit in the 116-byte payload), self-describing, and extensible through
optional blocks. The byte tables are in ``docs/wire-format.md``.

Layout (little-endian)::

    header   9 B   u8 version (=1) | u8 flags (=0) | u8 src | u32 seq
                   | u8 counts (low nibble n_tx, high nibble n_blocks) | u8 n_units
    stamps   6 B each, newest first: 40-bit TX timestamp | u8 seq_back (seq = msg.seq - seq_back)
    units    8 B each: u8 addr | u16 seq (low 16 bits) | 40-bit RX timestamp
    blocks   n_blocks TLVs: u8 type | u8 length | value

Decoding is strict: anything malformed raises :class:`DecodeError` (and nothing
else) with a stable ``reason`` token, so the receive loop can count and drop bad
frames without ever crashing. Encoding is deterministic, and a local misuse (a
field the format cannot carry) raises a plain :class:`ValueError`.

On the hot path (decode) body units stay packed until a receiver asks for its
own (:class:`PackedUnits`).
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Iterator
from functools import cache
from operator import lt
from typing import Final, overload

from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.message import (
    MAX_ADDRESS,
    MAX_STAMP_AGE,
    MIN_ADDRESS,
    BodyUnit,
    Extension,
    RangingMessage,
    SenderState,
    Stamp,
    UnitIndex,
)

__all__ = [
    "AUTH_BLOCK_SIZE",
    "BLOCK_AUTH",
    "BLOCK_STATE",
    "BLOCK_TDMA",
    "HEADER_SIZE",
    "IEEE_802154_PAYLOAD",
    "MAX_BLOCKS",
    "MAX_FRAME",
    "MAX_TX_STAMPS",
    "MAX_UNITS",
    "REASONS",
    "STAMP_SIZE",
    "STATE_BLOCK_SIZE",
    "UNIT_SIZE",
    "VERSION",
    "DecodeError",
    "decode",
    "encode",
    "encoded_size",
    "max_units",
]

#: Format version carried in byte 0. A decoder rejects any other value.
VERSION: Final = 1
#: Largest frame accepted or produced: the DW3000 extended-frame PSDU bound (10-bit PHR length).
MAX_FRAME: Final = 1023
#: Application payload of a plain IEEE 802.15.4 data frame: the 127-byte PSDU minus a 9-byte
#: MAC header (frame control 2 + sequence number 1 + destination PAN ID 2 + destination short
#: address 2 + source short address 2, with PAN ID compression dropping the source PAN ID),
#: minus the 2-byte FCS.
IEEE_802154_PAYLOAD: Final = 127 - 9 - 2

HEADER_SIZE: Final = 9
STAMP_SIZE: Final = 6
UNIT_SIZE: Final = 8
#: Limits imposed by the header's field widths.
MAX_TX_STAMPS: Final = 15
MAX_UNITS: Final = 255
MAX_BLOCKS: Final = 15
MAX_SEQ: Final = 0xFFFF_FFFF
MAX_SEQ_BACK: Final = MAX_STAMP_AGE

#: Known block types. Types 0x80..0xFF are optional (kept as Extension), others are critical.
BLOCK_STATE: Final = 0x01
BLOCK_TDMA: Final = 0x02
BLOCK_AUTH: Final = 0x7F
_OPTIONAL_MIN: Final = 0x80

_TLV_SIZE: Final = 2
#: Sender state block: vx, vy (i16 mm/s), yaw rate (i16 mrad/s), height (u16 mm).
STATE_BLOCK_SIZE: Final = _TLV_SIZE + 8
#: Authentication block (:mod:`swarmd.mac.auth`): u8 key id + 8-byte truncated MAC.
AUTH_KEY_ID_SIZE: Final = 1
AUTH_MAC_SIZE: Final = 8
AUTH_BLOCK_SIZE: Final = _TLV_SIZE + AUTH_KEY_ID_SIZE + AUTH_MAC_SIZE

_SEQ16_MASK: Final = 0xFFFF

#: Sender-state quantisation: 1 mm/s, 1 mrad/s, 1 mm.
_STATE_SCALE: Final = 1000.0
_I16_MIN: Final = -0x8000
_I16_MAX: Final = 0x7FFF
_U16_MAX: Final = 0xFFFF

#: Every ``DecodeError.reason`` the native decoder can produce (for pre-registering counters).
REASONS: Final = frozenset(
    {
        "oversized",
        "truncated",
        "bad-version",
        "bad-flags",
        "bad-address",
        "bad-seq",
        "bad-count",
        "bad-stamp-seq",
        "bad-stamp-order",
        "duplicate-unit",
        "bad-block-length",
        "duplicate-block",
        "unknown-critical-block",
        "unsupported-auth",
        "trailing-bytes",
    }
)

_HEADER: Final = struct.Struct("<BBBIBB")
_STAMP: Final = struct.Struct("<IBB")  # ts low 32 bits, ts high 8 bits, seq_back
_UNIT: Final = struct.Struct("<BHIB")  # addr, seq16, ts low 32 bits, ts high 8 bits
_STATE: Final = struct.Struct("<hhhH")
_STATE_TLV: Final = struct.Struct("<BBhhhH")


class DecodeError(ValueError):
    """The peer sent bytes that are not a valid message.

    ``reason`` is a short, stable kebab-case token (see :data:`REASONS`) meant for
    counters; the message text adds detail for logs and may change.
    """

    reason: str

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# Stamps are named tuples: ``tuple.__new__`` builds one without the Python-level
# ``__new__`` of the named tuple, a third of the cost, on the receive path.
_new_tuple: Final = tuple.__new__


class PackedUnits(UnitIndex):
    """Body units left in their validated 8-byte wire form, decoded one at a time on demand.

    A receiver needs only the unit addressed to it, so decoding all 24 units of a
    dense swarm's message would be wasted work on every reception.
    """

    __slots__ = ("_addrs", "_data")

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._addrs = data[::UNIT_SIZE]

    def __len__(self) -> int:
        return len(self._addrs)

    def _unit(self, i: int) -> BodyUnit:
        addr, useq, lo, hi = _UNIT.unpack_from(self._data, i * UNIT_SIZE)
        return _new_tuple(BodyUnit, (addr, useq, lo | hi << 32))

    @overload
    def __getitem__(self, index: int) -> BodyUnit: ...
    @overload
    def __getitem__(self, index: slice) -> tuple[BodyUnit, ...]: ...
    def __getitem__(self, index: int | slice) -> BodyUnit | tuple[BodyUnit, ...]:
        if isinstance(index, slice):
            return tuple(self._unit(i) for i in range(len(self))[index])
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError("body unit index out of range")
        return self._unit(index)

    def __iter__(self) -> Iterator[BodyUnit]:
        new = _new_tuple
        for addr, useq, lo, hi in _UNIT.iter_unpack(self._data):
            yield new(BodyUnit, (addr, useq, lo | hi << 32))

    def find(self, addr: int) -> BodyUnit | None:
        i = self._addrs.find(addr)
        return None if i < 0 else self._unit(i)


@cache
def _repeated(fmt: str, n: int) -> struct.Struct:
    """A precompiled little-endian struct of ``n`` consecutive ``fmt`` records."""
    return struct.Struct("<" + fmt * n)


# --- sizes --------------------------------------------------------------------------------


def encoded_size(
    n_tx_stamps: int,
    n_units: int,
    *,
    state: bool = False,
    tdma_len: int | None = None,
    auth: bool = False,
) -> int:
    """Bytes of an encoded message with these contents (extensions not counted).

    ``auth`` reserves room for the (future) authentication block, so a sender can
    budget for it today.
    """
    if not 0 <= n_tx_stamps <= MAX_TX_STAMPS:
        raise ValueError(f"n_tx_stamps must be 0..{MAX_TX_STAMPS}, got {n_tx_stamps}")
    if not 0 <= n_units <= MAX_UNITS:
        raise ValueError(f"n_units must be 0..{MAX_UNITS}, got {n_units}")
    size = HEADER_SIZE + STAMP_SIZE * n_tx_stamps + UNIT_SIZE * n_units
    if state:
        size += STATE_BLOCK_SIZE
    if tdma_len is not None:
        if not 0 <= tdma_len <= 255:
            raise ValueError(f"tdma_len must be 0..255, got {tdma_len}")
        size += _TLV_SIZE + tdma_len
    if auth:
        size += AUTH_BLOCK_SIZE
    return size


def max_units(
    frame_payload_bytes: int,
    n_tx_stamps: int,
    *,
    state: bool = False,
    tdma_len: int | None = None,
    auth: bool = False,
) -> int:
    """How many body units fit in ``frame_payload_bytes`` (capped by MAX_FRAME and MAX_UNITS).

    Raises ValueError when not even a message without units fits.
    """
    budget = min(frame_payload_bytes, MAX_FRAME)
    fixed = encoded_size(n_tx_stamps, 0, state=state, tdma_len=tdma_len, auth=auth)
    if fixed > budget:
        raise ValueError(
            f"a message without body units needs {fixed} bytes, "
            f"more than the {frame_payload_bytes}-byte payload"
        )
    return min((budget - fixed) // UNIT_SIZE, MAX_UNITS)


# --- encode -------------------------------------------------------------------------------


def _quantize(value: float, scale: float, lo: int, hi: int, name: str) -> int:
    """``round(value * scale)`` clamped to [lo, hi]; NaN is a caller bug."""
    x = value * scale
    if math.isnan(x):
        raise ValueError(f"{name} is NaN")
    if x <= lo:
        return lo
    if x >= hi:
        return hi
    return round(x)


def _state_fields(state: SenderState, scale: float) -> tuple[int, int, int, int]:
    """The sender state as saturated (vx, vy, yaw_rate, height) integers in 1/scale units."""
    return (
        _quantize(state.vx, scale, _I16_MIN, _I16_MAX, "state.vx"),
        _quantize(state.vy, scale, _I16_MIN, _I16_MAX, "state.vy"),
        _quantize(state.yaw_rate, scale, _I16_MIN, _I16_MAX, "state.yaw_rate"),
        _quantize(state.height, scale, 0, _U16_MAX, "state.height"),
    )


def _check_ts(ts: int, what: str) -> None:
    if not 0 <= ts <= TS_MASK:
        raise ValueError(f"{what} {ts} is not a 40-bit timestamp")


def _bad_unit(unit: BodyUnit, seen: set[int]) -> ValueError:
    """The error for the first problem of ``unit`` (shared by both codecs)."""
    if not MIN_ADDRESS <= unit.addr <= MAX_ADDRESS:
        return ValueError(f"unit address {unit.addr} is not in {MIN_ADDRESS}..{MAX_ADDRESS}")
    if unit.seq < 0:
        return ValueError(f"unit seq {unit.seq} is negative")
    if not 0 <= unit.rx_ts <= TS_MASK:
        return ValueError(f"RX timestamp {unit.rx_ts} is not a 40-bit timestamp")
    if unit.addr in seen:
        return ValueError(f"two body units for address {unit.addr}")
    return ValueError(f"cannot encode {unit!r}")


def encode(msg: RangingMessage) -> bytes:
    """The native v1 encoding of ``msg`` (deterministic).

    Raises ValueError if ``msg`` cannot be carried: src outside 1..254, seq outside
    1..2^32-1, more than 15 stamps, a stamp not within the 255 messages before
    ``msg.seq`` or not newest first, a duplicate or out-of-range unit address, a
    timestamp beyond 40 bits, a NaN state, an oversized block or frame. Unit seqs
    are carried modulo 2^16. ``velocity_cms`` is not carried (it belongs to the
    firmware layout).
    """
    src, seq = msg.src, msg.seq
    if not MIN_ADDRESS <= src <= MAX_ADDRESS:
        raise ValueError(f"src {src} is not an address in {MIN_ADDRESS}..{MAX_ADDRESS}")
    if not 1 <= seq <= MAX_SEQ:
        raise ValueError(f"seq {seq} is not in 1..{MAX_SEQ}")

    stamps = msg.tx_stamps
    n_tx = len(stamps)
    if n_tx > MAX_TX_STAMPS:
        raise ValueError(f"{n_tx} TX stamps, at most {MAX_TX_STAMPS} can be carried")
    stamp_fields: list[int] = []
    prev_back = 0
    for stamp in stamps:
        back = seq - stamp.seq
        if not 1 <= back <= MAX_SEQ_BACK:
            raise ValueError(f"stamp seq {stamp.seq} is not within {seq - MAX_SEQ_BACK}..{seq - 1}")
        if back <= prev_back:
            raise ValueError("TX stamps must be newest first with distinct seqs")
        prev_back = back
        ts = stamp.ts
        _check_ts(ts, "TX timestamp")
        stamp_fields += (ts & 0xFFFF_FFFF, ts >> 32, back)

    units = msg.units
    n_units = len(units)
    if n_units > MAX_UNITS:
        raise ValueError(f"{n_units} body units, at most {MAX_UNITS} can be carried")
    # One u64 per unit: addr (byte 0) | seq mod 2^16 (bytes 1-2) | rx_ts (bytes 3-7).
    unit_words: list[int] = []
    append = unit_words.append
    seen: set[int] = set()
    for unit in units:
        addr, useq, ts = unit.addr, unit.seq, unit.rx_ts
        if not (1 <= addr <= 254 and useq >= 0 and 0 <= ts <= TS_MASK) or addr in seen:
            raise _bad_unit(unit, seen)
        seen.add(addr)
        append(addr | (useq & 0xFFFF) << 8 | ts << 24)

    blocks: list[bytes] = []
    if msg.state is not None:
        blocks.append(_STATE_TLV.pack(BLOCK_STATE, 8, *_state_fields(msg.state, _STATE_SCALE)))
    if msg.tdma is not None:
        tdma = bytes(msg.tdma)
        if len(tdma) > 255:
            raise ValueError(f"TDMA block of {len(tdma)} bytes, at most 255")
        blocks.append(bytes((BLOCK_TDMA, len(tdma))) + tdma)
    for ext in msg.extensions:
        if not _OPTIONAL_MIN <= ext.kind <= 0xFF:
            raise ValueError(f"extension kind {ext.kind:#x} is not an optional type 0x80..0xff")
        data = bytes(ext.data)
        if len(data) > 255:
            raise ValueError(f"extension of {len(data)} bytes, at most 255")
        blocks.append(bytes((ext.kind, len(data))) + data)
    n_blocks = len(blocks)
    if n_blocks > MAX_BLOCKS:
        raise ValueError(f"{n_blocks} blocks, at most {MAX_BLOCKS}")

    size = HEADER_SIZE + STAMP_SIZE * n_tx + UNIT_SIZE * n_units + sum(map(len, blocks))
    if size > MAX_FRAME:
        raise ValueError(f"message of {size} bytes exceeds MAX_FRAME ({MAX_FRAME})")
    return b"".join(
        (
            _HEADER.pack(VERSION, 0, src, seq, n_tx | n_blocks << 4, n_units),
            _repeated("IBB", n_tx).pack(*stamp_fields),
            _repeated("Q", n_units).pack(*unit_words),
            *blocks,
        )
    )


# --- decode -------------------------------------------------------------------------------


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    """``data`` as bytes (bytearray and memoryview are copied once, anything else is a bug)."""
    if type(data) is bytes:
        return data
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data)
    raise TypeError(f"expected bytes, got {type(data).__name__}")


def _decode_state(data: bytes, start: int, scale: float) -> SenderState:
    vx, vy, yaw, height = _STATE.unpack_from(data, start)
    return SenderState(vx / scale, vy / scale, yaw / scale, height / scale)


def decode(data: bytes | bytearray | memoryview) -> RangingMessage:
    """Parse one native v1 message; raises :class:`DecodeError` (only) on any malformed input.

    Messages are immutable, so the last few decoded are kept: the nodes that one
    process hosts receive the same frame (one ``bytes`` object), and a frame is
    then decoded once for all of them.
    """
    return _decode(_as_bytes(data))


@functools.lru_cache(maxsize=256)
def _decode(data: bytes) -> RangingMessage:
    size = len(data)
    if size > MAX_FRAME:
        raise DecodeError("oversized", f"{size} bytes > {MAX_FRAME}")
    if size < HEADER_SIZE:
        if size and data[0] != VERSION:
            raise DecodeError("bad-version", f"version {data[0]}")
        raise DecodeError("truncated", f"{size}-byte frame is shorter than the header")
    version, flags, src, seq, counts, n_units = _HEADER.unpack_from(data)
    if version != VERSION:
        raise DecodeError("bad-version", f"version {version}")
    if flags:
        raise DecodeError("bad-flags", f"flags {flags:#04x}")
    if not MIN_ADDRESS <= src <= MAX_ADDRESS:
        raise DecodeError("bad-address", f"src {src}")
    if not seq:
        raise DecodeError("bad-seq", "seq 0")
    n_tx = counts & 0x0F
    n_blocks = counts >> 4
    units_at = HEADER_SIZE + STAMP_SIZE * n_tx
    blocks_at = units_at + UNIT_SIZE * n_units
    if blocks_at + _TLV_SIZE * n_blocks > MAX_FRAME:
        raise DecodeError("bad-count", f"{n_tx} stamps, {n_units} units cannot fit a frame")
    if size < blocks_at + _TLV_SIZE * n_blocks:
        raise DecodeError("truncated", f"{size} bytes for {n_tx} stamps and {n_units} units")

    stamps: tuple[Stamp, ...] = ()
    if n_tx:
        backs = data[HEADER_SIZE + 5 : units_at : STAMP_SIZE]
        if not backs[0] or backs[-1] >= seq:
            raise DecodeError("bad-stamp-seq", f"seq_back {backs[0]}..{backs[-1]} for seq {seq}")
        if n_tx > 1 and not all(map(lt, backs, backs[1:])):
            raise DecodeError("bad-stamp-order", "TX stamps are not newest first")
        stamps = tuple(
            [
                _new_tuple(Stamp, (lo | hi << 32, seq - back))
                for lo, hi, back in _STAMP.iter_unpack(data[HEADER_SIZE:units_at])
            ]
        )

    units: tuple[BodyUnit, ...] | PackedUnits = ()
    if n_units:
        addrs = data[units_at:blocks_at:UNIT_SIZE]
        if 0 in addrs or 0xFF in addrs:
            raise DecodeError("bad-address", "unit address 0 or 255")
        if len(set(addrs)) != n_units:
            raise DecodeError("duplicate-unit", "two body units for one address")
        units = PackedUnits(data[units_at:blocks_at])

    state: SenderState | None = None
    tdma: bytes | None = None
    extensions: tuple[Extension, ...] = ()
    end = blocks_at
    if n_blocks:
        found: list[Extension] = []
        for _ in range(n_blocks):
            start = end + _TLV_SIZE
            if start > size:
                raise DecodeError("truncated", "block header cut off")
            kind = data[end]
            end = start + data[end + 1]
            if end > size:
                raise DecodeError("truncated", f"block {kind:#04x} cut off")
            if kind >= _OPTIONAL_MIN:
                found.append(Extension(kind, data[start:end]))
            elif kind == BLOCK_STATE:
                if end - start != _STATE.size:
                    raise DecodeError("bad-block-length", f"state block of {end - start} bytes")
                if state is not None:
                    raise DecodeError("duplicate-block", "two state blocks")
                state = _decode_state(data, start, _STATE_SCALE)
            elif kind == BLOCK_TDMA:
                if tdma is not None:
                    raise DecodeError("duplicate-block", "two TDMA blocks")
                tdma = data[start:end]
            elif kind == BLOCK_AUTH:
                # swarmd.mac.auth removes a verified block before decoding: one still here
                # reached a node without authentication (or was not the last block).
                raise DecodeError("unsupported-auth", "authentication block")
            else:
                raise DecodeError("unknown-critical-block", f"block type {kind:#04x}")
        extensions = tuple(found)
    if end != size:
        raise DecodeError("trailing-bytes", f"{size - end} bytes after the last block")

    return RangingMessage(src, seq, stamps, units, state, 0, tdma, extensions)
