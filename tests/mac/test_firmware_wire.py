"""The reference firmware's ranging message (spec §3): exact layout, round trips, strictness."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.mac import firmware_wire as fw
from swarmd.mac import wire
from swarmd.mac.firmware_wire import (
    PAYLOAD_MAX,
    REASONS,
    decode,
    decode_packet_header,
    encode,
    filter_bits,
    header_size,
    max_units,
)
from swarmd.mac.message import BodyUnit, Extension, RangingMessage, SenderState, Stamp
from swarmd.mac.wire import DecodeError

TS_MAX = (1 << 40) - 1


def entry(ts: int, seq: int, unused: int = 0) -> bytes:
    """One lastTxTimestamps slot: 5-byte ts, 1 unused byte, u16 seq."""
    return ts.to_bytes(5, "little") + bytes([unused]) + struct.pack("<H", seq)


def body(ts: int, addr: int, seq: int) -> bytes:
    """One body unit: 5-byte RX ts, 1-byte address, u16 seq."""
    return ts.to_bytes(5, "little") + bytes([addr]) + struct.pack("<H", seq)


def raw(
    *,
    src: int = 3,
    seq: int = 100,
    entries: list[bytes] | None = None,
    k: int = 5,
    velocity: int = 0,
    units: list[bytes] | None = None,
    msg_length: int | None = None,
    filt: int = 0,
    loc: bytes = b"",
) -> bytes:
    """A ranging message built by hand from spec §3."""
    slots = (entries or []) + [bytes(8)] * (k - len(entries or []))
    units = units or []
    hsize = 10 + 8 * k + len(loc)
    length = hsize + 8 * len(units) if msg_length is None else msg_length
    return (
        struct.pack("<HH", src, seq)
        + b"".join(slots)
        + struct.pack("<hHH", velocity, length, filt)
        + loc
        + b"".join(units)
    )


def packet(payload: bytes, *, src: int = 3, ptype: int = 2, length: int | None = None) -> bytes:
    n = len(payload) + 8 if length is None else length
    return struct.pack("<HHHH", src, 0xFFFF, 7, ptype | n << 6) + payload


def reason_of(data: bytes, **kw: Any) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, **kw)
    assert info.value.reason in REASONS
    return info.value.reason


def sample(k: int = 5, n_units: int = 4) -> RangingMessage:
    seq = 60_000
    return RangingMessage(
        src=7,
        seq=seq,
        tx_stamps=tuple(Stamp(TS_MAX - 99 * i, seq - 1 - i) for i in range(min(k, 3))),
        units=tuple(BodyUnit(a, 1000 + a, a * 0x1_0000_0001) for a in range(1, n_units + 1)),
        velocity_cms=-321,
    )


# --- sizes --------------------------------------------------------------------------------


def test_sizes_follow_spec() -> None:
    assert header_size(5) == 50
    assert header_size(3) == 34
    assert header_size(5, localization=True) == 62
    assert (max_units(5), max_units(4), max_units(1)) == (24, 25, 28)
    assert max_units(5, localization=True) == 23
    assert PAYLOAD_MAX == 248
    for bad in (-1, fw.MAX_K + 1):
        with pytest.raises(ValueError):
            header_size(bad)


def test_filter_bits() -> None:
    assert filter_bits([]) == 0
    assert filter_bits([1, 17]) == 0b10
    assert filter_bits(range(16)) == 0xFFFF
    assert filter_bits([16, 32, 48]) == 1


# --- exact layout -------------------------------------------------------------------------


def test_layout_is_byte_exact() -> None:
    msg = RangingMessage(
        src=0x0102 & 0xFF,
        seq=0xBEEF,
        tx_stamps=(Stamp(0x11_2233_4455, 0xBEEE), Stamp(1, 0xBEED)),
        units=(BodyUnit(17, 0x4242, 0xAA_BBCC_DDEE), BodyUnit(2, 0, TS_MAX)),
        velocity_cms=-2,
    )
    expected = raw(
        src=2,
        seq=0xBEEF,
        entries=[entry(0x11_2233_4455, 0xBEEE), entry(1, 0xBEED)],
        velocity=-2,
        units=[body(0xAA_BBCC_DDEE, 17, 0x4242), body(TS_MAX, 2, 0)],
        filt=(1 << 1) | (1 << 2),
    )
    assert len(expected) == 50 + 16
    assert encode(msg) == expected
    assert decode(expected) == msg


def test_packet_header_layout() -> None:
    msg = sample(n_units=1)
    data = encode(msg, packet_header=True, packet_seq=0x1234)
    length = 8 + 50 + 8
    assert data[:8] == struct.pack("<HHHH", 7, 0xFFFF, 0x1234, 2 | length << 6)
    assert data[6:8] == bytes([(2 | length << 6) & 0xFF, length >> 2])  # type in low 6 bits
    assert data[8:] == encode(msg)
    assert decode_packet_header(data) == fw.PacketHeader(7, 0xFFFF, 0x1234, 2, length)
    assert decode(data, packet_header=True) == msg
    # Default packet seq: the low 16 bits of the message seq; dest is a parameter.
    data = encode(msg, packet_header=True, dest=5)
    assert decode_packet_header(data).seq == msg.seq & 0xFFFF
    assert decode_packet_header(data).dest == 5


def test_localization_block_layout_and_units() -> None:
    state = SenderState(vx=1.25, vy=-0.5, yaw_rate=0.75, height=1.5)
    msg = RangingMessage(src=4, seq=9, state=state, units=(BodyUnit(3, 8, 77),))
    data = encode(msg, localization=True, keep_flying=True, stage=-3)
    loc = struct.pack("<hhfHBb", 125, -50, 0.75, 150, 1, -3)
    assert data == raw(src=4, seq=9, loc=loc, units=[body(77, 3, 8)], filt=1 << 3)
    assert decode(data, localization=True) == msg


def test_localization_mapping_and_clamping() -> None:
    msg = RangingMessage(src=4, seq=9, state=SenderState(500.0, -500.0, 1e40, -1.0))
    state = decode(encode(msg, localization=True), localization=True).state
    f32_max = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
    assert state == SenderState(327.67, -327.68, f32_max, 0.0)
    # No odometry: zeros (the block is part of the header), decoded as a zero state.
    plain = RangingMessage(src=4, seq=9)
    assert decode(encode(plain, localization=True), localization=True).state == SenderState(
        0.0, 0.0, 0.0, 0.0
    )
    # Without the block the state is not carried.
    with_state = RangingMessage(src=4, seq=9, state=SenderState(1.0, 1.0, 1.0, 1.0))
    assert encode(with_state) == encode(plain)
    with pytest.raises(ValueError):
        encode(
            RangingMessage(src=4, seq=9, state=SenderState(0.0, 0.0, math.nan, 0.0)),
            localization=True,
        )
    with pytest.raises(ValueError):
        encode(plain, localization=True, stage=128)


# --- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0, 1, 3, 5, 6])
@pytest.mark.parametrize("localization", [False, True])
@pytest.mark.parametrize("packet_header", [False, True])
def test_round_trips(k: int, localization: bool, packet_header: bool) -> None:
    n = max_units(k, localization=localization)
    base = sample(k, n_units=n)
    state = SenderState(0.01, -3.27, -2.5, 0.07) if localization else None
    msg = RangingMessage(
        src=base.src,
        seq=base.seq,
        tx_stamps=base.tx_stamps,
        units=base.units,
        state=state,
        velocity_cms=base.velocity_cms,
    )
    opts: dict[str, Any] = {"k": k, "localization": localization, "packet_header": packet_header}
    data = encode(msg, **opts)
    assert (
        len(data) == (8 if packet_header else 0) + header_size(k, localization=localization) + 8 * n
    )
    assert len(data) <= (256 if packet_header else 248)
    assert decode(data, **opts) == msg
    assert encode(msg, **opts) == data


def test_boundaries_round_trip() -> None:
    msg = RangingMessage(
        src=254,
        seq=0xFFFF,
        tx_stamps=(Stamp(TS_MAX, 0xFFFF), Stamp(0, 1)),
        units=(BodyUnit(1, 0, 0), BodyUnit(254, 0xFFFF, TS_MAX)),
        velocity_cms=-0x8000,
    )
    assert decode(encode(msg)) == msg
    assert decode(encode(RangingMessage(src=1, seq=1, velocity_cms=0x7FFF))).velocity_cms == 0x7FFF


def test_empty_slots_are_absent_and_unused_byte_ignored() -> None:
    data = raw(entries=[bytes(8), entry(5, 77, unused=0xAB), bytes(8), entry(6, 78)])
    assert decode(data).tx_stamps == (Stamp(5, 77), Stamp(6, 78))
    # A slot whose seq is 0 is null even with a non-zero timestamp.
    assert decode(raw(entries=[entry(9, 0)])).tx_stamps == ()


def test_duplicates_and_filter_are_as_the_firmware_reads_them() -> None:
    data = raw(units=[body(1, 9, 5), body(2, 9, 6)], filt=0)  # filter not checked
    msg = decode(data)
    assert msg.units == (BodyUnit(9, 5, 1), BodyUnit(9, 6, 2))
    assert msg.report_for(9) == BodyUnit(9, 5, 1)  # the first one, as the firmware scans


def test_lossy_fields_are_dropped() -> None:
    msg = RangingMessage(src=2, seq=3, tdma=b"x", extensions=(Extension(0x80, b"y"),))
    assert decode(encode(msg)) == RangingMessage(src=2, seq=3)


def test_unit_seq_modulo_and_velocity_saturation() -> None:
    msg = RangingMessage(src=2, seq=3, units=(BodyUnit(5, 65536 + 9, 1),), velocity_cms=99_999)
    out = decode(encode(msg))
    assert out.units == (BodyUnit(5, 9, 1),)
    assert out.velocity_cms == 0x7FFF


@pytest.mark.parametrize(
    ("msg", "kw"),
    [
        (RangingMessage(src=0, seq=1), {}),
        (RangingMessage(src=255, seq=1), {}),
        (RangingMessage(src=1, seq=0), {}),
        (RangingMessage(src=1, seq=65536), {}),
        (RangingMessage(src=1, seq=9, tx_stamps=(Stamp(1, 0),)), {}),
        (RangingMessage(src=1, seq=9, tx_stamps=(Stamp(1, 65536),)), {}),
        (RangingMessage(src=1, seq=9, tx_stamps=(Stamp(TS_MAX + 1, 8),)), {}),
        (RangingMessage(src=1, seq=9, tx_stamps=(Stamp(1, 8), Stamp(1, 7))), {"k": 1}),
        (RangingMessage(src=1, seq=9, units=(BodyUnit(0, 1, 1),)), {}),
        (RangingMessage(src=1, seq=9, units=(BodyUnit(255, 1, 1),)), {}),
        (RangingMessage(src=1, seq=9, units=(BodyUnit(3, -1, 1),)), {}),
        (RangingMessage(src=1, seq=9, units=(BodyUnit(3, 1, -1),)), {}),
        (RangingMessage(src=1, seq=9, units=tuple(BodyUnit(a, 1, 1) for a in range(1, 26))), {}),
        (RangingMessage(src=1, seq=9), {"k": 30}),
        (RangingMessage(src=1, seq=9), {"packet_header": True, "dest": 0x10000}),
    ],
)
def test_encode_rejects_unrepresentable(msg: RangingMessage, kw: dict[str, Any]) -> None:
    with pytest.raises(ValueError) as info:
        encode(msg, **kw)
    assert not isinstance(info.value, DecodeError)


# --- strict decoding ----------------------------------------------------------------------

GOOD = raw(units=[body(1, 2, 3)])

BAD_INPUTS: dict[str, list[tuple[bytes, dict[str, Any]]]] = {
    "oversized": [(bytes(249), {}), (bytes(257), {"packet_header": True})],
    "truncated": [
        (b"", {}),
        (GOOD[:49], {}),
        (GOOD[:-1], {}),
        (raw(units=[body(1, 2, 3)], msg_length=66), {}),
        (b"\x03\x00\xff\xff", {"packet_header": True}),
        (packet(GOOD)[:-1], {"packet_header": True}),
        (raw(k=1)[:17], {"k": 1}),
    ],
    "trailing-bytes": [(GOOD + b"\x00", {}), (raw(msg_length=50) + bytes(8), {})],
    "bad-length": [
        (raw(msg_length=49), {}),
        (raw(msg_length=0), {}),
        (raw(units=[body(1, 2, 3)], msg_length=57), {}),
        (raw(msg_length=256), {}),
        (packet(GOOD, length=70), {"packet_header": True}),
        (raw(units=[body(1, 2, 3), body(1, 3, 3)]), {"localization": True}),  # 66 - 62
    ],
    "bad-type": [(packet(GOOD, ptype=3), {"packet_header": True})],
    "src-mismatch": [(packet(GOOD, src=4), {"packet_header": True})],
    "bad-address": [
        (raw(src=0), {}),
        (raw(src=255), {}),
        (raw(src=0x0103), {}),
        (raw(units=[body(1, 0, 3)]), {}),
        (raw(units=[body(1, 5, 3), body(1, 255, 3)]), {}),
    ],
    "bad-seq": [(raw(seq=0), {})],
    "bad-state": [
        (raw(loc=struct.pack("<hhfHBb", 0, 0, math.nan, 0, 0, 0)), {"localization": True}),
        (raw(loc=struct.pack("<hhfHBb", 0, 0, math.inf, 0, 0, 0)), {"localization": True}),
    ],
}


@pytest.mark.parametrize(
    ("reason", "data", "kw"),
    [(r, d, kw) for r, inputs in BAD_INPUTS.items() for d, kw in inputs],
)
def test_decode_error_reasons(reason: str, data: bytes, kw: dict[str, Any]) -> None:
    assert reason_of(data, **kw) == reason


def test_every_reason_is_exercised() -> None:
    assert set(BAD_INPUTS) == REASONS


def test_same_message_in_both_formats() -> None:
    """For what both layouts carry, the two codecs agree."""
    msg = sample()
    native = RangingMessage(src=msg.src, seq=msg.seq, tx_stamps=msg.tx_stamps, units=msg.units)
    assert wire.decode(wire.encode(native)) == decode(encode(native))


# --- fuzzing ------------------------------------------------------------------------------

LAYOUTS: list[dict[str, Any]] = [
    {"k": 5, "localization": False, "packet_header": False},
    {"k": 5, "localization": True, "packet_header": True},
    {"k": 1, "localization": False, "packet_header": True},
    {"k": 3, "localization": True, "packet_header": False},
]


def fuzz_decode(data: bytes, layout: dict[str, Any]) -> None:
    try:
        msg = decode(data, **layout)
    except DecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert 1 <= msg.src <= 254 and 1 <= msg.seq <= 0xFFFF
        assert all(1 <= u.addr <= 254 for u in msg.units)
        assert all(s.seq >= 1 for s in msg.tx_stamps)
        again = decode(encode(msg, **layout), **layout)
        assert again == msg


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(LAYOUTS), st.binary(max_size=270))
def test_fuzz_random_bytes(layout: dict[str, Any], data: bytes) -> None:
    fuzz_decode(data, layout)


def _corpus() -> list[tuple[bytes, dict[str, Any]]]:
    rng = random.Random(7)
    out: list[tuple[bytes, dict[str, Any]]] = []
    for i in range(40):
        layout = LAYOUTS[i % len(LAYOUTS)]
        k = layout["k"]
        n = rng.randint(0, max_units(k, localization=bool(layout["localization"])))
        seq = rng.randint(1, 0xFFFF)
        msg = RangingMessage(
            src=rng.randint(1, 254),
            seq=seq,
            tx_stamps=tuple(
                Stamp(rng.randint(0, TS_MAX), rng.randint(1, 0xFFFF))
                for _ in range(rng.randint(0, k))
            ),
            units=tuple(
                BodyUnit(rng.randint(1, 254), rng.randint(0, 0xFFFF), rng.randint(0, TS_MAX))
                for _ in range(n)
            ),
            state=SenderState(0.5, -1.25, 0.25, 2.0) if layout["localization"] else None,
            velocity_cms=rng.randint(-0x8000, 0x7FFF),
        )
        out.append((encode(msg, **layout), layout))
    return out


CORPUS = _corpus()


@settings(max_examples=2000, deadline=None)
@given(
    st.sampled_from(CORPUS),
    st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 300), st.binary(max_size=8)),
        min_size=1,
        max_size=3,
    ),
)
def test_fuzz_mutated_valid_encodings(
    case: tuple[bytes, dict[str, Any]], ops: list[tuple[int, int, bytes]]
) -> None:
    data, layout = case
    buf = bytearray(data)
    for op, n, arg in ops:
        i = n % (len(buf) + 1)
        if op == 0 and buf:
            buf[i % len(buf)] ^= arg[0] if arg and arg[0] else 0xFF
        elif op == 1:
            del buf[i:]
        elif op == 2:
            buf[i:i] = arg or b"\x00"
        else:
            del buf[i : i + 1 + len(arg)]
    fuzz_decode(bytes(buf), layout)
