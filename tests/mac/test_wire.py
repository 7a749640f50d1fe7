"""swarmd's native wire format: layout, sizes, round trips, strict decoding, fuzzing."""

from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.mac import wire
from swarmd.mac.message import (
    BodyUnit,
    Extension,
    RangingMessage,
    SenderState,
    Stamp,
    unwrap_seq,
)
from swarmd.mac.wire import (
    IEEE_802154_PAYLOAD,
    MAX_FRAME,
    REASONS,
    DecodeError,
    decode,
    encode,
    encoded_size,
    max_units,
)

TS_MAX = (1 << 40) - 1

# --- helpers ------------------------------------------------------------------------------


def header(
    *,
    version: int = 1,
    flags: int = 0,
    src: int = 9,
    seq: int = 1000,
    n_tx: int = 0,
    n_blocks: int = 0,
    n_units: int = 0,
) -> bytes:
    """A native header built by hand from the documented layout."""
    return struct.pack("<BBBIBB", version, flags, src, seq, n_tx | n_blocks << 4, n_units)


def stamp_bytes(ts: int, back: int) -> bytes:
    return ts.to_bytes(5, "little") + bytes([back])


def unit_bytes(addr: int, seq16: int, ts: int) -> bytes:
    return bytes([addr]) + seq16.to_bytes(2, "little") + ts.to_bytes(5, "little")


def tlv(kind: int, value: bytes) -> bytes:
    return bytes([kind, len(value)]) + value


def reason_of(data: bytes) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data)
    assert info.value.reason in REASONS
    assert isinstance(info.value, ValueError)
    return info.value.reason


def full_message() -> RangingMessage:
    seq = 70_000
    return RangingMessage(
        src=42,
        seq=seq,
        tx_stamps=tuple(Stamp(TS_MAX - 1000 * i, seq - 1 - 2 * i) for i in range(5)),
        units=tuple(BodyUnit(a, (7 * a) & 0xFFFF, a * 0x12_3456_789) for a in (3, 1, 200, 17)),
        state=SenderState(vx=1.234, vy=-0.5, yaw_rate=0.125, height=1.75),
        tdma=b"\x01\x02\x03",
        extensions=(Extension(0x80, b""), Extension(0xFF, b"hello"), Extension(0x80, b"x")),
    )


# --- constants and sizes ------------------------------------------------------------------


def test_constants() -> None:
    assert wire.VERSION == 1
    assert MAX_FRAME == 1023
    # 127-byte PSDU - 9-byte MAC header (short addresses, PAN ID compression) - 2-byte FCS.
    assert IEEE_802154_PAYLOAD == 116


def test_fits_ieee_802154_frame_with_k3_seven_units_and_state() -> None:
    size = encoded_size(3, 7, state=True)
    assert size == 93
    assert size <= IEEE_802154_PAYLOAD
    assert max_units(IEEE_802154_PAYLOAD, 3, state=True) == 9
    assert max_units(IEEE_802154_PAYLOAD, 3) == 11
    assert max_units(IEEE_802154_PAYLOAD, 5, state=True) == 8
    # Room left for the future auth block, too.
    assert max_units(IEEE_802154_PAYLOAD, 3, state=True, auth=True) >= 7


def test_sizes() -> None:
    assert encoded_size(0, 0) == 9
    assert encoded_size(5, 24) == 231
    assert encoded_size(5, 24, state=True) == 241
    assert encoded_size(5, 24, state=True, tdma_len=4, auth=True) == 241 + 6 + 11
    assert encoded_size(15, 255) == 9 + 90 + 2040
    # DW3000 extended frames.
    assert max_units(MAX_FRAME, 0) == 126
    assert max_units(MAX_FRAME, 5, state=True) == 121
    assert max_units(10_000, 0) == 126  # capped by MAX_FRAME
    assert max_units(9, 0) == 0


def test_size_argument_errors() -> None:
    with pytest.raises(ValueError):
        encoded_size(16, 0)
    with pytest.raises(ValueError):
        encoded_size(0, 256)
    with pytest.raises(ValueError):
        encoded_size(0, 0, tdma_len=256)
    with pytest.raises(ValueError):
        max_units(8, 0)
    with pytest.raises(ValueError):
        max_units(IEEE_802154_PAYLOAD, 15, state=True, tdma_len=200)


def test_encoded_size_matches_encode() -> None:
    msg = full_message()
    ext = sum(2 + len(e.data) for e in msg.extensions)
    assert len(encode(msg)) == encoded_size(5, 4, state=True, tdma_len=3) + ext
    plain = RangingMessage(src=1, seq=5, tx_stamps=(Stamp(1, 4),), units=(BodyUnit(2, 3, 4),))
    assert len(encode(plain)) == encoded_size(1, 1)


# --- byte layout --------------------------------------------------------------------------


def test_layout_is_byte_exact() -> None:
    msg = RangingMessage(
        src=9,
        seq=1000,
        tx_stamps=(Stamp(0x01_0203_0405, 999), Stamp(TS_MAX, 745)),
        units=(BodyUnit(7, 0x1234, 0xAA_BBCC_DDEE),),
        state=SenderState(vx=0.001, vy=-0.002, yaw_rate=32.767, height=65.535),
        tdma=b"\xde\xad",
        extensions=(Extension(0x99, b"z"),),
    )
    expected = (
        header(src=9, seq=1000, n_tx=2, n_blocks=3, n_units=1)
        + stamp_bytes(0x01_0203_0405, 1)
        + stamp_bytes(TS_MAX, 255)
        + unit_bytes(7, 0x1234, 0xAA_BBCC_DDEE)
        + tlv(0x01, struct.pack("<hhhH", 1, -2, 32767, 65535))
        + tlv(0x02, b"\xde\xad")
        + tlv(0x99, b"z")
    )
    assert encode(msg) == expected
    assert decode(expected) == msg


# --- round trips --------------------------------------------------------------------------


def test_round_trip_full_message() -> None:
    msg = full_message()
    out = decode(encode(msg))
    assert out == msg
    assert type(out) is RangingMessage
    assert out.report_for(200) == BodyUnit(200, 1400, 200 * 0x12_3456_789)
    assert out.report_for(4) is None


def test_round_trip_minimal_and_boundaries() -> None:
    cases = [
        RangingMessage(src=1, seq=1),
        RangingMessage(src=254, seq=2**32 - 1),
        RangingMessage(
            src=5,
            seq=256,
            tx_stamps=(Stamp(0, 255), Stamp(TS_MAX, 1)),  # seq_back 1 and 255
            units=(BodyUnit(1, 0, 0), BodyUnit(254, 0xFFFF, TS_MAX)),
        ),
        RangingMessage(
            src=5, seq=500, tx_stamps=tuple(Stamp(i, 499 - i) for i in range(15))
        ),  # 15 stamps
        RangingMessage(src=5, seq=7, tdma=b""),
        RangingMessage(src=5, seq=7, tdma=bytes(range(255))),
        RangingMessage(src=5, seq=7, extensions=(Extension(0x80, bytes(255)),)),
        RangingMessage(src=5, seq=7, state=SenderState(0.0, 0.0, 0.0, 0.0)),
        RangingMessage(
            src=5, seq=7, state=SenderState(-32.768, 32.767, -32.768, 0.0)
        ),  # i16 extremes
    ]
    for msg in cases:
        assert decode(encode(msg)) == msg, msg


def test_round_trip_most_units_in_max_frame() -> None:
    n = max_units(MAX_FRAME, 0)
    msg = RangingMessage(
        src=3, seq=9, units=tuple(BodyUnit(a, a, TS_MAX - a) for a in range(1, n + 1))
    )
    data = encode(msg)
    assert len(data) == 9 + 8 * 126 <= MAX_FRAME
    assert decode(data) == msg
    too_many = RangingMessage(src=3, seq=9, units=tuple(BodyUnit(a, a, a) for a in range(1, n + 2)))
    with pytest.raises(ValueError, match="MAX_FRAME"):
        encode(too_many)


def test_unit_seq_carries_low_16_bits_and_unwraps() -> None:
    own_seq = 3 * 65536 + 17
    msg = RangingMessage(src=2, seq=11, units=(BodyUnit(4, own_seq - 3, 5),))
    carried = decode(encode(msg)).units[0].seq
    assert carried == (own_seq - 3) & 0xFFFF
    assert unwrap_seq(carried, own_seq) == own_seq - 3


def test_velocity_not_carried() -> None:
    msg = RangingMessage(src=2, seq=11, velocity_cms=250)
    assert decode(encode(msg)).velocity_cms == 0
    assert encode(msg) == encode(RangingMessage(src=2, seq=11))


def test_state_quantisation_and_clamping() -> None:
    msg = RangingMessage(
        src=2, seq=3, state=SenderState(vx=100.0, vy=-math.inf, yaw_rate=1e9, height=-4.0)
    )
    assert decode(encode(msg)).state == SenderState(32.767, -32.768, 32.767, 0.0)
    msg = RangingMessage(src=2, seq=3, state=SenderState(0.0004, 0.0006, -0.0016, 70.0))
    assert decode(encode(msg)).state == SenderState(0.0, 0.001, -0.002, 65.535)
    with pytest.raises(ValueError, match="NaN"):
        encode(RangingMessage(src=2, seq=3, state=SenderState(math.nan, 0.0, 0.0, 0.0)))


def test_deterministic() -> None:
    a, b = full_message(), full_message()
    assert a is not b
    assert encode(a) == encode(b) == encode(decode(encode(a)))


def test_non_canonical_block_order_decodes() -> None:
    state = struct.pack("<hhhH", 1, 2, 3, 4)
    data = header(n_blocks=3) + tlv(0x90, b"a") + tlv(0x02, b"t") + tlv(0x01, state)
    msg = decode(data)
    assert msg.state == SenderState(0.001, 0.002, 0.003, 0.004)
    assert msg.tdma == b"t"
    assert msg.extensions == (Extension(0x90, b"a"),)
    assert decode(encode(msg)) == msg


def test_decode_accepts_buffers_rejects_other_types() -> None:
    data = encode(full_message())
    assert decode(bytearray(data)) == decode(memoryview(data)) == full_message()
    with pytest.raises(TypeError):
        decode("not bytes")  # type: ignore[arg-type]


def test_decoded_objects_are_ordinary_instances() -> None:
    """The fast construction path must give objects indistinguishable from normal ones."""
    msg = full_message()
    out = decode(encode(msg))
    for a, b in [(out, msg), (out.state, msg.state)]:
        assert type(a) is type(b)
        assert a == b
        assert hash(a) == hash(b)
        assert repr(a) == repr(b)
    assert all(type(s) is Stamp for s in out.tx_stamps)
    assert all(type(u) is BodyUnit for u in out.units)
    with pytest.raises(AttributeError):
        out.seq = 5  # type: ignore[misc]
    assert out.report_for(3) == out.units[0]


# --- encode misuse ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        RangingMessage(src=0, seq=1),
        RangingMessage(src=255, seq=1),
        RangingMessage(src=1, seq=0),
        RangingMessage(src=1, seq=2**32),
        RangingMessage(src=1, seq=10, tx_stamps=(Stamp(1, 10),)),  # seq_back 0
        RangingMessage(src=1, seq=300, tx_stamps=(Stamp(1, 44),)),  # seq_back 256
        RangingMessage(src=1, seq=10, tx_stamps=(Stamp(1, 8), Stamp(2, 9))),  # oldest first
        RangingMessage(src=1, seq=10, tx_stamps=(Stamp(1, 9), Stamp(2, 9))),  # duplicate seq
        RangingMessage(src=1, seq=99, tx_stamps=tuple(Stamp(1, 98 - i) for i in range(16))),
        RangingMessage(src=1, seq=10, tx_stamps=(Stamp(TS_MAX + 1, 9),)),
        RangingMessage(src=1, seq=10, tx_stamps=(Stamp(-1, 9),)),
        RangingMessage(src=1, seq=10, units=(BodyUnit(0, 1, 1),)),
        RangingMessage(src=1, seq=10, units=(BodyUnit(255, 1, 1),)),
        RangingMessage(src=1, seq=10, units=(BodyUnit(4, 1, 1), BodyUnit(4, 2, 2))),
        RangingMessage(src=1, seq=10, units=(BodyUnit(4, -1, 1),)),
        RangingMessage(src=1, seq=10, units=(BodyUnit(4, 1, TS_MAX + 1),)),
        RangingMessage(src=1, seq=10, tdma=bytes(256)),
        RangingMessage(src=1, seq=10, extensions=(Extension(0x7F, b""),)),
        RangingMessage(src=1, seq=10, extensions=(Extension(0x03, b""),)),
        RangingMessage(src=1, seq=10, extensions=(Extension(0x80, bytes(256)),)),
        RangingMessage(src=1, seq=10, extensions=tuple(Extension(0x80, b"") for _ in range(16))),
    ],
)
def test_encode_rejects_unrepresentable(msg: RangingMessage) -> None:
    with pytest.raises(ValueError) as info:
        encode(msg)
    assert not isinstance(info.value, DecodeError)  # a local misuse, not a peer's garbage


# --- strict decoding: handcrafted bad inputs ----------------------------------------------

STATE_VALUE = struct.pack("<hhhH", 0, 0, 0, 0)

BAD_INPUTS: dict[str, list[bytes]] = {
    "oversized": [bytes(MAX_FRAME + 1), header() + bytes(MAX_FRAME)],
    "truncated": [
        b"",
        b"\x01",
        header()[:-1],
        header(n_units=1) + unit_bytes(1, 0, 0)[:-1],
        header(n_tx=1),
        header(n_blocks=1),
        header(n_blocks=1) + b"\x80",
        header(n_blocks=1) + b"\x80\x05abcd",
        header(n_blocks=2) + tlv(0x80, b"") + b"\x80",
    ],
    "bad-version": [b"\x00", b"\x02", header(version=0), header(version=2), header(version=255)],
    "bad-flags": [header(flags=1), header(flags=0x80)],
    "bad-address": [
        header(src=0),
        header(src=255),
        header(n_units=1) + unit_bytes(0, 1, 1),
        header(n_units=2) + unit_bytes(3, 1, 1) + unit_bytes(255, 1, 1),
    ],
    "bad-seq": [header(seq=0)],
    "bad-count": [header(n_tx=15, n_units=255), header(n_units=127)],
    "bad-stamp-seq": [
        header(n_tx=1) + stamp_bytes(5, 0),
        header(seq=3, n_tx=1) + stamp_bytes(5, 3),
        header(seq=3, n_tx=2) + stamp_bytes(5, 1) + stamp_bytes(5, 4),
    ],
    "bad-stamp-order": [
        header(n_tx=2) + stamp_bytes(5, 2) + stamp_bytes(6, 1),
        header(n_tx=2) + stamp_bytes(5, 1) + stamp_bytes(6, 1),
    ],
    "duplicate-unit": [header(n_units=2) + unit_bytes(3, 1, 1) + unit_bytes(3, 2, 2)],
    "bad-block-length": [
        header(n_blocks=1) + tlv(0x01, STATE_VALUE[:-1]),
        header(n_blocks=1) + tlv(0x01, STATE_VALUE + b"\x00"),
    ],
    "duplicate-block": [
        header(n_blocks=2) + tlv(0x01, STATE_VALUE) * 2,
        header(n_blocks=2) + tlv(0x02, b"a") + tlv(0x02, b""),
    ],
    "unknown-critical-block": [
        header(n_blocks=1) + tlv(0x00, b""),
        header(n_blocks=1) + tlv(0x03, b"abc"),
        header(n_blocks=1) + tlv(0x7E, b""),
    ],
    "unsupported-auth": [header(n_blocks=1) + tlv(0x7F, bytes(9))],
    "trailing-bytes": [
        header() + b"\x00",
        header(n_blocks=1) + tlv(0x80, b"") + tlv(0x80, b""),
        encode(full_message()) + b"\x80\x00",
    ],
}


@pytest.mark.parametrize(
    ("reason", "data"), [(r, d) for r, inputs in BAD_INPUTS.items() for d in inputs]
)
def test_decode_error_reasons(reason: str, data: bytes) -> None:
    assert reason_of(data) == reason


def test_every_reason_is_exercised() -> None:
    assert set(BAD_INPUTS) == REASONS


def test_header_only_is_valid() -> None:
    assert decode(header(src=9, seq=1000)) == RangingMessage(src=9, seq=1000)


# --- hypothesis: valid messages and fuzzing -----------------------------------------------

timestamps = st.integers(0, TS_MAX)


def milli(lo: int, hi: int) -> st.SearchStrategy[float]:
    return st.integers(lo, hi).map(lambda v: v / 1000)


@st.composite
def messages(draw: st.DrawFn, max_units: int = 40) -> RangingMessage:
    seq = draw(st.one_of(st.integers(1, 300), st.integers(1, 2**32 - 1)))
    window = min(255, seq - 1)
    backs = sorted(draw(st.sets(st.integers(1, max(window, 1)), max_size=min(15, window))))
    stamps = tuple(Stamp(draw(timestamps), seq - b) for b in backs)
    addrs = draw(st.lists(st.integers(1, 254), unique=True, max_size=max_units))
    units = tuple(
        BodyUnit(a, s, t)
        for a, (s, t) in zip(
            addrs,
            draw(
                st.lists(
                    st.tuples(st.integers(0, 0xFFFF), timestamps),
                    min_size=len(addrs),
                    max_size=len(addrs),
                )
            ),
            strict=True,
        )
    )
    state = draw(
        st.none()
        | st.builds(
            SenderState,
            vx=milli(-32768, 32767),
            vy=milli(-32768, 32767),
            yaw_rate=milli(-32768, 32767),
            height=milli(0, 65535),
        )
    )
    tdma = draw(st.none() | st.binary(max_size=40))
    extensions = tuple(
        draw(
            st.lists(
                st.builds(Extension, st.integers(0x80, 0xFF), st.binary(max_size=24)), max_size=4
            )
        )
    )
    return RangingMessage(
        src=draw(st.integers(1, 254)),
        seq=seq,
        tx_stamps=stamps,
        units=units,
        state=state,
        tdma=tdma,
        extensions=extensions,
    )


def check_decoded(msg: RangingMessage) -> None:
    """Invariants of anything decode returns, plus canonical re-encoding."""
    assert 1 <= msg.src <= 254
    assert msg.seq >= 1
    assert all(s.seq >= 1 and 0 <= s.ts <= TS_MAX for s in msg.tx_stamps)
    assert all(1 <= u.addr <= 254 and 0 <= u.seq <= 0xFFFF for u in msg.units)
    assert decode(encode(msg)) == msg


@settings(max_examples=300, deadline=None)
@given(messages())
def test_round_trip_property(msg: RangingMessage) -> None:
    data = encode(msg)
    assert len(data) <= MAX_FRAME
    assert decode(data) == msg
    assert encode(msg) == data


def fuzz_decode(data: bytes) -> None:
    """Decode must return a valid message or raise DecodeError with a known reason, only."""
    try:
        msg = decode(data)
    except DecodeError as exc:
        assert exc.reason in REASONS
    else:
        check_decoded(msg)


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=MAX_FRAME + 8))
def test_fuzz_random_bytes(data: bytes) -> None:
    fuzz_decode(data)


@settings(max_examples=2000, deadline=None)
@given(
    st.integers(1, 254),
    st.integers(0, 0xFF),
    st.integers(0, 40),
    st.binary(max_size=400),
)
def test_fuzz_random_bodies_behind_a_valid_prefix(
    src: int, counts: int, n_units: int, rest: bytes
) -> None:
    fuzz_decode(struct.pack("<BBBIBB", 1, 0, src, 1000, counts, n_units) + rest)


#: (operation, position, payload): flip / truncate / delete / insert / append / extend.
mutation = st.tuples(st.integers(0, 5), st.integers(0, 10_000), st.binary(max_size=12))


def mutate(data: bytes, ops: list[tuple[int, int, bytes]]) -> bytes:
    buf = bytearray(data)
    for op, n, arg in ops:
        i = n % (len(buf) + 1)
        if op == 0 and buf:  # flip bits of one byte
            buf[i % len(buf)] ^= arg[0] if arg and arg[0] else 0xFF
        elif op == 1:
            del buf[i:]
        elif op == 2:
            del buf[i : i + 1 + len(arg)]
        elif op == 3:
            buf[i:i] = arg or b"\x00"
        elif op == 4:
            buf += arg or b"\x00"
        elif op == 5 and len(buf) >= wire.HEADER_SIZE:
            # A well-formed extra block of type n % 256, announced in the header.
            buf[7] = (buf[7] + 0x10) & 0xFF
            buf += bytes([n & 0xFF, len(arg)]) + arg
    return bytes(buf)


def random_message(rng: random.Random) -> RangingMessage:
    """A valid message with random contents (a cheap corpus for the mutation fuzzer)."""
    seq = rng.choice([rng.randint(1, 300), rng.randint(1, 2**32 - 1)])
    window = min(255, seq - 1)
    backs = sorted(rng.sample(range(1, window + 1), rng.randint(0, min(15, window))))
    addrs = rng.sample(range(1, 255), rng.randint(0, 30))

    def milli(lo: int, hi: int) -> float:
        return rng.randint(lo, hi) / 1000

    return RangingMessage(
        src=rng.randint(1, 254),
        seq=seq,
        tx_stamps=tuple(Stamp(rng.randint(0, TS_MAX), seq - b) for b in backs),
        units=tuple(BodyUnit(a, rng.randint(0, 0xFFFF), rng.randint(0, TS_MAX)) for a in addrs),
        state=rng.choice(
            [None, SenderState(milli(-32768, 32767), milli(-32768, 32767), 0.5, milli(0, 9999))]
        ),
        tdma=rng.choice([None, b"", rng.randbytes(rng.randint(1, 30))]),
        extensions=tuple(
            Extension(rng.randint(0x80, 0xFF), rng.randbytes(rng.randint(0, 9)))
            for _ in range(rng.randint(0, 3))
        ),
    )


_rng = random.Random(20261213)
CORPUS = [encode(full_message())] + [encode(random_message(_rng)) for _ in range(60)]


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(CORPUS), st.lists(mutation, min_size=1, max_size=3))
def test_fuzz_mutated_valid_encodings(data: bytes, ops: list[tuple[int, int, bytes]]) -> None:
    fuzz_decode(mutate(data, ops))


# --- lazily decoded body units ---


def test_units_decode_lazily_and_equal_eager_units() -> None:
    msg = full_message()
    decoded = decode(encode(msg))
    assert isinstance(decoded.units, wire.PackedUnits)
    assert decoded.units == tuple(msg.units) and tuple(msg.units) == decoded.units
    assert hash(decoded) == hash(msg)
    assert list(decoded.units) == list(msg.units)
    assert decoded.units[-1] == msg.units[-1] and decoded.units[:2] == tuple(msg.units[:2])
    for unit in msg.units:
        assert decoded.report_for(unit.addr) == unit
    assert decoded.report_for(254) is None or 254 in {u.addr for u in msg.units}
    with pytest.raises(IndexError):
        decoded.units[len(msg.units)]
