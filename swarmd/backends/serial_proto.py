"""The host–module serial protocol of a DW3000 radio module: framing and messages, sans I/O.

The byte tables and the module's side (which DW3000 driver calls each message
makes) are in ``docs/serial-protocol.md``; this module is the reference codec,
used by the host backend (:mod:`swarmd.backends.serial_dw3000`) and by the
module emulator (``swarmd emulate dw3000``).

A frame on the line is ``0x00 | COBS(header | payload | CRC-32) | 0x00``:

* header (6 bytes, little-endian): ``u8 version | u8 type | u16 seq | u16 length``,
  ``length`` = payload bytes;
* CRC-32/ISO-HDLC (zlib's ``crc32``) of header and payload, little-endian;
* COBS removes every 0x00 from the frame, so 0x00 only ever delimits: a
  receiver that loses bytes (line noise, a frame cut by a reset) resynchronises
  at the next 0x00, and the leading delimiter makes a cut frame cost only itself.

Every frame carries the sender's protocol version. HELLO and HELLO_ACK keep
their layout in every version, so the two sides can always tell a mismatch;
any other frame of a version not our own is dropped ("bad-version").

:class:`FrameDecoder` takes byte chunks of any size, returns the frames it
completed and counts what it had to drop, by reason (:data:`REASONS`); it never
raises on input and its buffer is bounded. Encoding a value the format cannot
carry raises :class:`ValueError` (a local bug, not the peer's).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Final, NamedTuple, TypeAlias

from swarmd.mac.dstwr import TS_MASK

__all__ = [
    "CAP_DELAYED_TX",
    "CAP_DIAGNOSTICS",
    "CAP_EXTENDED_FRAMES",
    "CAP_TIME",
    "CONFIG_FIELDS",
    "HB_CONFIGURED",
    "HB_RADIO_OK",
    "HB_TIME_VALID",
    "MAX_ENCODED",
    "MAX_FRAME",
    "MAX_PAYLOAD",
    "REASONS",
    "VERSION",
    "Config",
    "ConfigAck",
    "ConfigStatus",
    "Error",
    "ErrorCode",
    "Frame",
    "FrameDecoder",
    "Heartbeat",
    "Hello",
    "HelloAck",
    "HelloStatus",
    "Message",
    "MsgType",
    "Rx",
    "SerialDecodeError",
    "Time",
    "TimeReq",
    "Tx",
    "TxDoneMsg",
    "TxStatus",
    "cobs_decode",
    "cobs_encode",
    "crc32",
    "decode_frame",
    "encode",
]

#: The protocol version this codec speaks.
VERSION: Final = 1
#: Largest radio frame (MAC payload) a TX or RX carries; the module may accept fewer
#: (HELLO_ACK ``max_frame``).
MAX_FRAME: Final = 1023
_U16: Final = 0xFFFF
_U32: Final = 0xFFFF_FFFF

_HEADER: Final = struct.Struct("<BBHH")  # version, type, seq, length
HEADER_SIZE: Final = _HEADER.size
CRC_SIZE: Final = 4


class MsgType(IntEnum):
    """Message types (header byte 1)."""

    HELLO = 0x01
    HELLO_ACK = 0x02
    CONFIG = 0x03
    CONFIG_ACK = 0x04
    TX = 0x05
    TX_DONE = 0x06
    RX = 0x07
    ERROR = 0x08
    HEARTBEAT = 0x09
    TIME_REQ = 0x0A
    TIME = 0x0B


class HelloStatus(IntEnum):
    OK = 0
    #: The module does not speak the host's version (its own is in the header).
    VERSION_UNSUPPORTED = 1


class ConfigStatus(IntEnum):
    OK = 0
    #: A field has a value the module does not support (``field`` says which).
    BAD_VALUE = 1
    #: The driver refused the configuration (``dwt_configure`` returned DWT_ERROR).
    DRIVER_ERROR = 2


class TxStatus(IntEnum):
    """TX_DONE status; :attr:`label` is the status of the backend's ``TxDone``."""

    OK = 0
    #: A delayed TX whose time had already passed (``dwt_starttx`` returned DWT_ERROR).
    LATE = 1
    #: The radio was still sending an earlier frame.
    BUSY = 2
    #: Longer than the module or the PHR mode allows.
    TOO_LONG = 3
    #: TX before a successful CONFIG.
    NOT_CONFIGURED = 4
    #: The frame-sent event never came, or the driver failed.
    RADIO_ERROR = 5

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


class ErrorCode(IntEnum):
    #: A host frame was dropped by the module's decoder (COBS, CRC, length).
    BAD_FRAME = 1
    UNKNOWN_TYPE = 2
    #: A known type whose payload does not parse.
    BAD_PAYLOAD = 3
    #: A frame of a version the module does not speak (other than HELLO).
    BAD_VERSION = 4
    NOT_CONFIGURED = 5
    #: Received frames were lost because the link could not keep up.
    RX_OVERRUN = 6
    DRIVER_ERROR = 7


#: HELLO_ACK capability bits.
CAP_DELAYED_TX: Final = 1 << 0
CAP_DIAGNOSTICS: Final = 1 << 1
CAP_TIME: Final = 1 << 2
CAP_EXTENDED_FRAMES: Final = 1 << 3

#: HEARTBEAT flag bits.
HB_CONFIGURED: Final = 1 << 0
HB_TIME_VALID: Final = 1 << 1
HB_RADIO_OK: Final = 1 << 2

#: Every reason :class:`FrameDecoder` counts.
REASONS: Final = frozenset(
    {
        "too-long",  # no delimiter within MAX_ENCODED bytes
        "bad-cobs",  # a zero inside the COBS bytes (only if given them without the delimiters)
        "truncated",  # ends inside a COBS block, or shorter than a header + CRC or than
        #               the header's length says
        "bad-length",  # longer than the header's length says
        "bad-crc",
        "bad-version",  # a version not our own, other than HELLO / HELLO_ACK
        "unknown-type",
        "bad-payload",  # a known type whose payload does not parse
    }
)


class SerialDecodeError(ValueError):
    """Bytes that are not a valid frame; ``reason`` is one of :data:`REASONS`."""

    reason: str

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# --- COBS and CRC ------------------------------------------------------------------------------


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any 0x00, ≤ 1 byte per 254 longer."""
    out = bytearray()
    for chunk in data.split(b"\x00"):
        while len(chunk) >= 254:
            out.append(0xFF)
            out += chunk[:254]
            chunk = chunk[254:]
        out.append(len(chunk) + 1)
        out += chunk
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """The inverse of :func:`cobs_encode`; :class:`SerialDecodeError` if invalid.

    Accepts both common encodings of a run of 254 non-zero bytes that ends the data
    (with or without a final 0x01 block).
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0:
            raise SerialDecodeError("bad-cobs", f"zero code at {i}")
        if end > n:  # the frame ended inside a block: its tail was lost
            raise SerialDecodeError("truncated", f"block of {code} at {i} in {n} bytes")
        block = data[i + 1 : end]
        if 0 in block:
            raise SerialDecodeError("bad-cobs", "zero inside a block")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF; check 0xCBF43926)."""
    return zlib.crc32(data) & _U32


# --- messages ----------------------------------------------------------------------------------


def _check(name: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be {lo}..{hi}, got {value!r}")


def _check_frame(frame: bytes) -> None:
    if not 1 <= len(frame) <= MAX_FRAME:
        raise ValueError(f"frame must be 1..{MAX_FRAME} bytes, got {len(frame)}")


def _u40(buf: bytes, off: int) -> int:
    return int.from_bytes(buf[off : off + 5], "little")


def _power_cdbm(dbm: float | None) -> int:
    """centi-dBm in an i16; None (or NaN) is -32768, "not available"."""
    if dbm is None or dbm != dbm:
        return -0x8000
    return max(-0x7FFF, min(0x7FFF, round(dbm * 100)))


def _power_dbm(cdbm: int) -> float | None:
    return None if cdbm == -0x8000 else cdbm / 100


@dataclass(frozen=True, slots=True)
class Hello:
    """Host → module: start a session (always the first frame after opening the port)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    #: Echoed in HELLO_ACK, so a late answer to an earlier HELLO is not mistaken for this one.
    nonce: int
    #: How often each side sends HEARTBEAT, ms; the module stops its session after
    #: 3 intervals without a frame from the host.
    heartbeat_ms: int

    _S: ClassVar[struct.Struct] = struct.Struct("<IH")

    def payload(self) -> bytes:
        _check("nonce", self.nonce, 0, _U32)
        _check("heartbeat_ms", self.heartbeat_ms, 1, _U16)
        return self._S.pack(self.nonce, self.heartbeat_ms)

    @classmethod
    def parse(cls, p: bytes) -> Hello:
        nonce, hb = cls._S.unpack(p)
        if hb == 0:
            raise SerialDecodeError("bad-payload", "heartbeat_ms = 0")
        return cls(nonce, hb)


@dataclass(frozen=True, slots=True)
class HelloAck:
    """Module → host: the module's version (in the header), capabilities and identity."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_ACK
    nonce: int
    status: HelloStatus
    #: ``CAP_*`` bits.
    capabilities: int
    #: Largest TX frame (MAC payload) the module accepts, bytes.
    max_frame: int
    #: ``dwt_readdevid()`` (0xDECA0302 for a DW3000 C0, 0xDECA0312 with PDoA).
    device_id: int
    #: Module firmware version, major << 8 | minor.
    firmware: int

    _S: ClassVar[struct.Struct] = struct.Struct("<IBBIHIH")

    def payload(self) -> bytes:
        _check("nonce", self.nonce, 0, _U32)
        _check("capabilities", self.capabilities, 0, _U32)
        _check("max_frame", self.max_frame, 0, MAX_FRAME)
        _check("device_id", self.device_id, 0, _U32)
        _check("firmware", self.firmware, 0, _U16)
        return self._S.pack(self.nonce, int(self.status), 0, self.capabilities, self.max_frame,
                            self.device_id, self.firmware)  # fmt: skip

    @classmethod
    def parse(cls, p: bytes) -> HelloAck:
        nonce, status, _reserved, caps, max_frame, dev, fw = cls._S.unpack(p)
        if max_frame > MAX_FRAME:
            raise SerialDecodeError("bad-payload", f"max_frame {max_frame}")
        try:
            st = HelloStatus(status)
        except ValueError:
            raise SerialDecodeError("bad-payload", f"hello status {status}") from None
        return cls(nonce, st, caps, max_frame, dev, fw)


#: CONFIG fields in wire order (CONFIG_ACK ``field`` is an index into this).
CONFIG_FIELDS: Final = (
    "channel",
    "prf_mhz",
    "preamble_code",
    "sfd_type",
    "preamble_length",
    "data_rate_kbps",
    "phr_mode",
    "phr_rate",
    "tx_antenna_delay",
    "rx_antenna_delay",
    "pan_id",
    "short_address",
    "tx_power",
    "pg_delay",
)


@dataclass(frozen=True, slots=True)
class Config:
    """Host → module: the radio settings (``dwt_configure`` and friends); answered by CONFIG_ACK.

    The codec carries any value of each field's width; which values a DW3000 takes is
    the backend's configuration model's business, and the module's (CONFIG_ACK).
    """

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    channel: int
    prf_mhz: int
    preamble_code: int
    #: 0 IEEE 802.15.4a, 1 Decawave 8-symbol, 2 Decawave 16-symbol, 3 IEEE 802.15.4z.
    sfd_type: int
    preamble_length: int
    data_rate_kbps: int
    #: 0 standard (frames ≤ 127 bytes), 1 extended (≤ 1023 bytes).
    phr_mode: int
    #: 0 PHR at the standard 850 kb/s, 1 at the data rate.
    phr_rate: int
    tx_antenna_delay: int
    rx_antenna_delay: int
    pan_id: int
    short_address: int
    #: TX_POWER register value; 0 keeps the module's calibrated default.
    tx_power: int = 0
    #: Pulse generator delay; 0 keeps the module's default.
    pg_delay: int = 0

    _S: ClassVar[struct.Struct] = struct.Struct("<BBBBHHBBHHHHIB")

    def payload(self) -> bytes:
        values = [getattr(self, name) for name in CONFIG_FIELDS]
        widths = "BBBBHHBBHHHHIB"
        for name, value, width in zip(CONFIG_FIELDS, values, widths, strict=True):
            _check(name, value, 0, {"B": 0xFF, "H": _U16, "I": _U32}[width])
        return self._S.pack(*values)

    @classmethod
    def parse(cls, p: bytes) -> Config:
        return cls(*cls._S.unpack(p))


@dataclass(frozen=True, slots=True)
class ConfigAck:
    """Module → host: whether the CONFIG took effect."""

    TYPE: ClassVar[MsgType] = MsgType.CONFIG_ACK
    status: ConfigStatus
    #: Index into :data:`CONFIG_FIELDS` of the offending field; 0xFF = none.
    field: int = 0xFF

    _S: ClassVar[struct.Struct] = struct.Struct("<BB")

    def payload(self) -> bytes:
        _check("field", self.field, 0, 0xFF)
        return self._S.pack(int(self.status), self.field)

    @property
    def field_name(self) -> str | None:
        return CONFIG_FIELDS[self.field] if self.field < len(CONFIG_FIELDS) else None

    @classmethod
    def parse(cls, p: bytes) -> ConfigAck:
        status, field = cls._S.unpack(p)
        try:
            return cls(ConfigStatus(status), field)
        except ValueError:
            raise SerialDecodeError("bad-payload", f"config status {status}") from None


@dataclass(frozen=True, slots=True)
class Tx:
    """Host → module: send ``frame`` now, or with its TX timestamp at ``at_ts``; TX_DONE answers."""

    TYPE: ClassVar[MsgType] = MsgType.TX
    handle: int
    frame: bytes
    #: Wanted TX timestamp (40-bit radio clock); None = as soon as possible.
    at_ts: int | None = None

    _S: ClassVar[struct.Struct] = struct.Struct("<IBIBH")  # handle, flags, at lo32, at hi8, n

    def payload(self) -> bytes:
        _check("handle", self.handle, 0, _U32)
        _check_frame(self.frame)
        at = 0 if self.at_ts is None else self.at_ts
        _check("at_ts", at, 0, TS_MASK)
        flags = 0 if self.at_ts is None else 1
        return self._S.pack(self.handle, flags, at & _U32, at >> 32, len(self.frame)) + self.frame

    @classmethod
    def parse(cls, p: bytes) -> Tx:
        size = cls._S.size
        if len(p) < size:
            raise SerialDecodeError("bad-payload", "short TX")
        handle, flags, lo, hi, n = cls._S.unpack_from(p)
        if flags & ~1:
            raise SerialDecodeError("bad-payload", f"TX flags {flags:#x}")
        if not 1 <= n <= MAX_FRAME or len(p) != size + n:
            raise SerialDecodeError("bad-payload", f"TX frame length {n} in {len(p)} bytes")
        at = lo | hi << 32
        if not flags and at:
            raise SerialDecodeError("bad-payload", "at_ts without the delayed flag")
        return cls(handle, p[size:], at if flags else None)


@dataclass(frozen=True, slots=True)
class TxDoneMsg:
    """Module → host: the outcome of one TX, with its 40-bit TX timestamp when sent."""

    TYPE: ClassVar[MsgType] = MsgType.TX_DONE
    handle: int
    status: TxStatus
    #: ``dwt_readtxtimestamp``; None unless ``status`` is OK.
    tx_ts: int | None

    _S: ClassVar[struct.Struct] = struct.Struct("<IBIB")

    def payload(self) -> bytes:
        _check("handle", self.handle, 0, _U32)
        if (self.tx_ts is None) != (self.status is not TxStatus.OK):
            raise ValueError("tx_ts is given exactly when the status is OK")
        ts = self.tx_ts or 0
        _check("tx_ts", ts, 0, TS_MASK)
        return self._S.pack(self.handle, int(self.status), ts & _U32, ts >> 32)

    @classmethod
    def parse(cls, p: bytes) -> TxDoneMsg:
        handle, status, lo, hi = cls._S.unpack(p)
        try:
            st = TxStatus(status)
        except ValueError:
            raise SerialDecodeError("bad-payload", f"TX status {status}") from None
        ts = lo | hi << 32
        if st is not TxStatus.OK and ts:
            raise SerialDecodeError("bad-payload", "a timestamp on a failed TX")
        return cls(handle, st, ts if st is TxStatus.OK else None)


@dataclass(frozen=True, slots=True)
class Rx:
    """Module → host: a received frame (MAC payload), its RX timestamp and diagnostics."""

    TYPE: ClassVar[MsgType] = MsgType.RX
    #: ``dwt_readrxtimestamp`` (40-bit, RX antenna delay applied).
    rx_ts: int
    frame: bytes
    rx_power_dbm: float | None = None
    fp_power_dbm: float | None = None

    _S: ClassVar[struct.Struct] = struct.Struct("<IBhhH")  # ts lo32, ts hi8, rx, fp, n

    def payload(self) -> bytes:
        _check("rx_ts", self.rx_ts, 0, TS_MASK)
        _check_frame(self.frame)
        ts = self.rx_ts
        head = self._S.pack(ts & _U32, ts >> 32, _power_cdbm(self.rx_power_dbm),
                            _power_cdbm(self.fp_power_dbm), len(self.frame))  # fmt: skip
        return head + self.frame

    @classmethod
    def parse(cls, p: bytes) -> Rx:
        size = cls._S.size
        if len(p) < size:
            raise SerialDecodeError("bad-payload", "short RX")
        lo, hi, rx, fp, n = cls._S.unpack_from(p)
        if not 1 <= n <= MAX_FRAME or len(p) != size + n:
            raise SerialDecodeError("bad-payload", f"RX frame length {n} in {len(p)} bytes")
        return cls(lo | hi << 32, p[size:], _power_dbm(rx), _power_dbm(fp))


@dataclass(frozen=True, slots=True)
class Error:
    """Module → host: something went wrong that no other message reports."""

    TYPE: ClassVar[MsgType] = MsgType.ERROR
    code: int
    #: The ``seq`` of the host frame concerned; 0xFFFF = none.
    ref_seq: int = _U16
    #: Short ASCII text for logs (≤ 64 bytes).
    text: str = ""

    _S: ClassVar[struct.Struct] = struct.Struct("<BHB")

    def payload(self) -> bytes:
        _check("code", self.code, 0, 0xFF)
        _check("ref_seq", self.ref_seq, 0, _U16)
        text = self.text.encode("ascii", "replace")
        _check("text length", len(text), 0, 64)
        return self._S.pack(self.code, self.ref_seq, len(text)) + text

    @classmethod
    def parse(cls, p: bytes) -> Error:
        size = cls._S.size
        if len(p) < size:
            raise SerialDecodeError("bad-payload", "short ERROR")
        code, ref, n = cls._S.unpack_from(p)
        if n > 64 or len(p) != size + n:
            raise SerialDecodeError("bad-payload", f"ERROR text length {n}")
        return cls(code, ref, p[size:].decode("ascii", "replace"))

    @property
    def code_name(self) -> str:
        try:
            return ErrorCode(self.code).name.lower().replace("_", "-")
        except ValueError:
            return f"code-{self.code}"


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Both ways, every ``heartbeat_ms``: I am alive, and my counters since HELLO."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    #: ``HB_*`` bits (the host sends 0).
    flags: int
    uptime_ms: int
    #: The radio's clock (``dwt_readsystime`` << 8), valid with ``HB_TIME_VALID``.
    sys_time: int
    #: Frames this side sent on the link / received intact / dropped (COBS, CRC, ...).
    link_sent: int
    link_received: int
    link_errors: int
    #: Radio counters (module only): frames sent, frames received and passed on,
    #: receive errors (PHR, CRC, SFD timeout), frames lost because the link was full.
    radio_tx: int = 0
    radio_rx: int = 0
    radio_rx_errors: int = 0
    rx_overruns: int = 0

    _S: ClassVar[struct.Struct] = struct.Struct("<BIIBIIIIIII")

    def payload(self) -> bytes:
        _check("flags", self.flags, 0, 0xFF)
        _check("sys_time", self.sys_time, 0, TS_MASK)
        counters = (
            self.uptime_ms, self.link_sent, self.link_received, self.link_errors,
            self.radio_tx, self.radio_rx, self.radio_rx_errors, self.rx_overruns,
        )  # fmt: skip
        # Counters wrap (u32) rather than fail: a module up for 50 days is no error.
        c = [v & _U32 for v in counters]
        st = self.sys_time
        return self._S.pack(self.flags, c[0], st & _U32, st >> 32, *c[1:])

    @classmethod
    def parse(cls, p: bytes) -> Heartbeat:
        flags, up, lo, hi, *rest = cls._S.unpack(p)
        return cls(flags, up, lo | hi << 32, *rest)


@dataclass(frozen=True, slots=True)
class TimeReq:
    """Host → module: read the radio's clock now (TIME answers)."""

    TYPE: ClassVar[MsgType] = MsgType.TIME_REQ

    def payload(self) -> bytes:
        return b""

    @classmethod
    def parse(cls, p: bytes) -> TimeReq:
        if p:
            raise SerialDecodeError("bad-payload", "TIME_REQ has no payload")
        return cls()


@dataclass(frozen=True, slots=True)
class Time:
    """Module → host: the radio's 40-bit clock (``dwt_readsystime`` << 8), None if unknown."""

    TYPE: ClassVar[MsgType] = MsgType.TIME
    sys_time: int | None

    _S: ClassVar[struct.Struct] = struct.Struct("<BIB")

    def payload(self) -> bytes:
        st = self.sys_time or 0
        _check("sys_time", st, 0, TS_MASK)
        return self._S.pack(0 if self.sys_time is None else 1, st & _U32, st >> 32)

    @classmethod
    def parse(cls, p: bytes) -> Time:
        flags, lo, hi = cls._S.unpack(p)
        if flags & ~1:
            raise SerialDecodeError("bad-payload", f"TIME flags {flags:#x}")
        return cls(lo | hi << 32 if flags else None)


Message: TypeAlias = (
    Hello | HelloAck | Config | ConfigAck | Tx | TxDoneMsg | Rx | Error | Heartbeat | TimeReq | Time
)

_MESSAGE_CLASSES: Final = (
    Hello, HelloAck, Config, ConfigAck, Tx, TxDoneMsg, Rx, Error, Heartbeat, TimeReq, Time,
)  # fmt: skip
_PARSERS: Final[dict[int, Callable[[bytes], Message]]] = {
    cls.TYPE: cls.parse for cls in _MESSAGE_CLASSES
}
#: Frozen in every version, so a mismatch can always be told.
_ANY_VERSION: Final = frozenset({MsgType.HELLO, MsgType.HELLO_ACK})

#: Largest payload (a TX of MAX_FRAME bytes) and largest COBS-encoded frame.
MAX_PAYLOAD: Final = Tx._S.size + MAX_FRAME
_MAX_RAW: Final = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
MAX_ENCODED: Final = _MAX_RAW + (_MAX_RAW + 253) // 254


class Frame(NamedTuple):
    """One decoded frame."""

    #: The sender's protocol version (ours, except for HELLO / HELLO_ACK).
    version: int
    #: The sender's frame counter (u16, from 0 at HELLO / HELLO_ACK).
    seq: int
    msg: Message


def encode(msg: Message, seq: int, *, version: int = VERSION) -> bytes:
    """``msg`` as it goes on the line: ``0x00 | COBS(header | payload | CRC) | 0x00``."""
    _check("seq", seq, 0, _U16)
    _check("version", version, 0, 0xFF)
    payload = msg.payload()
    raw = _HEADER.pack(version, int(msg.TYPE), seq, len(payload)) + payload
    raw += crc32(raw).to_bytes(4, "little")
    return b"\x00" + cobs_encode(raw) + b"\x00"


def decode_frame(encoded: bytes, *, version: int = VERSION) -> Frame:
    """One frame from its COBS bytes (no delimiters); :class:`SerialDecodeError` if invalid."""
    raw = cobs_decode(encoded)
    if len(raw) < HEADER_SIZE + CRC_SIZE:
        raise SerialDecodeError("truncated", f"{len(raw)} bytes")
    ver, mtype, seq, length = _HEADER.unpack_from(raw)
    have = len(raw) - HEADER_SIZE - CRC_SIZE
    if have < length:
        raise SerialDecodeError("truncated", f"payload {have} of {length} bytes")
    if have > length:
        raise SerialDecodeError("bad-length", f"payload {have} bytes, header says {length}")
    if crc32(raw[:-CRC_SIZE]) != int.from_bytes(raw[-CRC_SIZE:], "little"):
        raise SerialDecodeError("bad-crc")
    if ver != version and mtype not in _ANY_VERSION:  # another version may have other types
        raise SerialDecodeError("bad-version", f"version {ver}")
    parse = _PARSERS.get(mtype)
    if parse is None:
        raise SerialDecodeError("unknown-type", f"type {mtype:#04x}")
    payload = raw[HEADER_SIZE:-CRC_SIZE]
    try:
        msg = parse(payload)
    except struct.error:
        raise SerialDecodeError("bad-payload", f"{len(payload)} bytes for {mtype:#04x}") from None
    return Frame(ver, seq, msg)


class FrameDecoder:
    """Frames from a byte stream fed in chunks of any size; counts what it drops, by reason.

    Bytes up to the first delimiter after creation (or after an overflow) may be the
    tail of a frame whose head was never seen; they are decoded and counted like any
    other, so a stream that starts mid-frame costs one error.
    """

    __slots__ = ("_buf", "_discarding", "_on_error", "_version", "errors")

    def __init__(
        self, *, version: int = VERSION, on_error: Callable[[str], None] | None = None
    ) -> None:
        self._version = version
        self._on_error = on_error
        self._buf = bytearray()
        self._discarding = False
        #: Drops so far, by reason (a subset of :data:`REASONS`).
        self.errors: dict[str, int] = {}

    def _error(self, reason: str) -> None:
        self.errors[reason] = self.errors.get(reason, 0) + 1
        if self._on_error is not None:
            self._on_error(reason)

    def feed(self, data: bytes) -> list[Frame]:
        """The frames that ``data`` completes, in order; never raises on any input."""
        frames: list[Frame] = []
        buf = self._buf
        start = 0
        while True:
            end = data.find(0, start)
            if end < 0:
                break
            if self._discarding:
                self._discarding = False
            else:
                piece = bytes(buf) + data[start:end] if buf else data[start:end]
                buf.clear()
                if len(piece) > MAX_ENCODED:
                    self._error("too-long")
                elif piece:
                    try:
                        frames.append(decode_frame(piece, version=self._version))
                    except SerialDecodeError as exc:
                        self._error(exc.reason)
            start = end + 1
        if not self._discarding and start < len(data):
            buf += data[start:]
            if len(buf) > MAX_ENCODED:
                # Bounded buffer: drop until the next delimiter.
                buf.clear()
                self._discarding = True
                self._error("too-long")
        return frames

    def reset(self) -> None:
        """Forget any partial frame (a new connection)."""
        self._buf.clear()
        self._discarding = False
