"""The Crazyflie app-channel codec: messages, fragmentation, reassembly, log samples."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.backends import crtp_frames as crtp
from swarmd.backends.crtp_frames import (
    CHUNK_SIZE,
    MAX_MESSAGE_SIZE,
    NEIGHBORS_PER_BLOCK,
    NO_VALUE,
    PACKET_MTU,
    REASONS,
    ErrorCode,
    ErrorMsg,
    Fragmenter,
    Heartbeat,
    Hello,
    HelloReply,
    HostHeartbeat,
    LinkDecodeError,
    NeighborStates,
    OnboardDistances,
    Reassembler,
    RxMsg,
    TxDoneMsg,
    TxRequestMsg,
    TxStatus,
    decode_message,
    encode_message,
    encode_neighbor_state,
    odometry_from_log,
)
from swarmd.mac.message import SenderState

TS = st.integers(0, (1 << 40) - 1)
U16 = st.integers(0, 0xFFFF)
FRAMES = st.binary(min_size=1, max_size=crtp.MAX_TX_FRAME)
POWER = st.one_of(st.none(), st.integers(-12000, 0).map(lambda c: c / 100))

MESSAGES = st.one_of(
    st.builds(Hello, st.integers(0, 255)),
    st.builds(TxRequestMsg, U16, FRAMES, st.one_of(st.none(), TS)),
    st.builds(HostHeartbeat, U16),
    st.builds(HelloReply, st.integers(0, 255), U16, TS),
    st.builds(TxDoneMsg, U16, st.just(TxStatus.OK), TS),
    st.builds(TxDoneMsg, U16, st.sampled_from(list(TxStatus)[1:]), st.none()),
    st.builds(RxMsg, TS, st.binary(min_size=1, max_size=600), POWER, POWER),
    st.builds(Heartbeat, U16, TS, U16, U16, U16),
    st.builds(ErrorMsg, st.sampled_from(list(ErrorCode)), U16),
)


# --- messages -------------------------------------------------------------------------------


@given(MESSAGES)
def test_every_message_round_trips(msg: crtp.AppMessage) -> None:
    assert decode_message(encode_message(msg)) == msg


def test_byte_layouts_are_the_documented_ones() -> None:
    # docs/crazyflie-protocol.md, section "Messages": little-endian, fixed offsets.
    assert encode_message(Hello()) == bytes([0x01, 1, 0])
    assert encode_message(TxRequestMsg(0x0102, b"\xaa\xbb")) == bytes(
        [0x02, 0x02, 0x01, 0x00, 0xAA, 0xBB]
    )
    assert encode_message(TxRequestMsg(7, b"\xaa", at_ts=0x0102030405)) == bytes(
        [0x02, 7, 0, 0x01, 0x05, 0x04, 0x03, 0x02, 0x01, 0xAA]
    )
    assert encode_message(TxDoneMsg(0x0201, TxStatus.OK, 0x0A0B0C0D0E)) == bytes(
        [0x82, 0x01, 0x02, 0, 0x0E, 0x0D, 0x0C, 0x0B, 0x0A]
    )
    late = encode_message(TxDoneMsg(5, TxStatus.LATE, None))
    assert late == bytes([0x82, 5, 0, 1, 0, 0, 0, 0, 0])
    rx = encode_message(RxMsg(0x0102030405, b"\x11", -92.51, None))
    assert rx == bytes([0x84, 5, 4, 3, 2, 1]) + (-9251).to_bytes(2, "little", signed=True) + bytes(
        [0x00, 0x80, 0x11]
    )
    hb = encode_message(Heartbeat(3, 0x0102030405, 1, 2, 3))
    assert hb == bytes([0x83, 3, 0, 5, 4, 3, 2, 1, 1, 0, 2, 0, 3, 0])
    assert encode_message(HelloReply(1, 1012, 0)) == bytes([0x81, 1, 0, 0xF4, 0x03, 0, 0, 0, 0, 0])
    assert encode_message(ErrorMsg(ErrorCode.MALFORMED, 0x84)) == bytes([0x85, 2, 0x84, 0])


def test_small_messages_fit_one_packet() -> None:
    # TX_DONE and HEARTBEAT go as one packet each: the link's cost of a frame is its size.
    for msg in (TxDoneMsg(1, TxStatus.OK, 1), Heartbeat(1, 1), HelloReply(1, 1012, 1)):
        assert len(Fragmenter().fragment(encode_message(msg))) == 1


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "empty"),
        (b"\x7f", "unknown-type"),
        (b"\x02\x01\x00", "truncated"),
        (b"\x02\x01\x00\x02\xaa", "bad-flags"),
        (b"\x02\x01\x00\x01\x00\x00", "truncated"),
        (b"\x02\x01\x00\x00", "empty-frame"),
        (b"\x84\x00\x00\x00\x00\x00\x00\x00\x00\x00", "empty-frame"),
        (b"\x84\x00", "truncated"),
        (b"\x82\x01\x00\x09\x00\x00\x00\x00\x00", "bad-status"),
        (b"\x82\x01\x00\x00\x00\x00\x00\x00\x00\x00", "trailing-bytes"),
        (b"\x83\x01", "truncated"),
        (b"\x81\x01\x01\x00\x00\x00\x00\x00\x00\x00", "bad-flags"),
        (b"\x01\x01\x01", "bad-flags"),
        (b"\x03\x01", "truncated"),
        (b"\x85\x09\x00\x00", "bad-code"),
    ],
)
def test_malformed_messages_are_rejected_with_a_reason(data: bytes, reason: str) -> None:
    with pytest.raises(LinkDecodeError) as info:
        decode_message(data)
    assert info.value.reason == reason
    assert reason in REASONS


@given(st.binary(max_size=80))
def test_random_bytes_raise_only_link_decode_errors(data: bytes) -> None:
    try:
        msg = decode_message(data)
    except LinkDecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert decode_message(encode_message(msg)) == msg


def test_encoders_refuse_what_the_layout_cannot_carry() -> None:
    with pytest.raises(ValueError, match="handle"):
        encode_message(TxRequestMsg(70_000, b"x"))
    with pytest.raises(ValueError, match="at_ts"):
        encode_message(TxRequestMsg(1, b"x", at_ts=1 << 40))
    with pytest.raises(ValueError, match="frame"):
        encode_message(TxRequestMsg(1, b""))
    with pytest.raises(ValueError, match="tx_ts"):
        encode_message(TxDoneMsg(1, TxStatus.LATE, 5))
    with pytest.raises(ValueError, match="exceeds"):
        encode_message(TxRequestMsg(1, bytes(MAX_MESSAGE_SIZE)))


# --- fragmentation --------------------------------------------------------------------------


@given(st.binary(min_size=1, max_size=MAX_MESSAGE_SIZE))
def test_fragments_are_at_most_30_bytes_and_reassemble(message: bytes) -> None:
    packets = Fragmenter(first_id=250).fragment(message)
    assert len(packets) == math.ceil(len(message) / CHUNK_SIZE)
    assert all(3 <= len(p) <= PACKET_MTU for p in packets)
    assert all(p[0] == 250 for p in packets)
    assert [p[1] & 0x3F for p in packets] == list(range(len(packets)))
    assert [bool(p[1] & 0x80) for p in packets] == [False] * (len(packets) - 1) + [True]
    r = Reassembler()
    out = [r.feed(p, 0.0) for p in packets]
    assert out[-1] == message and out[:-1] == [None] * (len(packets) - 1)
    assert r.dropped == {}


def test_message_ids_increment_and_wrap() -> None:
    f = Fragmenter(first_id=254)
    assert [f.fragment(b"x")[0][0] for _ in range(4)] == [254, 255, 0, 1]


@settings(max_examples=60, deadline=None)
@given(
    messages=st.lists(st.binary(min_size=1, max_size=200), min_size=1, max_size=12),
    seed=st.integers(0, 2**32),
    loss=st.floats(0.0, 0.3),
    dup=st.floats(0.0, 0.3),
)
def test_reassembly_under_loss_reorder_and_duplicates(
    messages: list[bytes], seed: int, loss: float, dup: float
) -> None:
    """Every message whose fragments all arrive comes out once, intact; the rest are counted."""
    rng = random.Random(seed)
    f = Fragmenter()
    sent = [(m, f.fragment(m)) for m in messages]
    # The wire: fragments of all messages, some lost, some duplicated, then shuffled
    # within a window of 6 packets (the radio reorders little).
    wire: list[tuple[int, bytes]] = []
    complete: set[int] = set()
    for i, (_, packets) in enumerate(sent):
        kept = [p for p in packets if rng.random() >= loss]
        if len(kept) == len(packets):
            complete.add(i)
        for p in kept:
            wire.append((i, p))
            if rng.random() < dup:
                wire.append((i, p))
    for start in range(0, len(wire), 6):
        window = wire[start : start + 6]
        rng.shuffle(window)
        wire[start : start + 6] = window
    r = Reassembler(timeout_s=1.0, max_partial=len(messages) + 1)
    got = [m for _, p in wire if (m := r.feed(p, 0.0)) is not None]
    assert sorted(got) == sorted(messages[i] for i in complete)
    r.expire(2.0)  # everything still incomplete times out
    started = {i for i, _ in wire}
    incomplete = len(started - complete)
    assert r.dropped.get("incomplete-timeout", 0) == incomplete
    duplicates = len(wire) - len({(i, p) for i, p in wire})
    assert r.dropped.get("duplicate-fragment", 0) + r.dropped.get("duplicate-message", 0) == (
        duplicates
    )
    assert r.get_timer() is None


def test_incomplete_message_times_out_and_the_next_one_gets_through() -> None:
    f = Fragmenter()
    first, second = f.fragment(bytes(60)), f.fragment(b"second")
    r = Reassembler(timeout_s=0.05)
    assert r.feed(first[0], 0.0) is None  # its other two fragments are lost
    assert r.get_timer() == pytest.approx(0.05)
    assert r.feed(second[0], 0.06) == b"second"
    assert r.dropped == {"incomplete-timeout": 1}


def test_buffers_are_bounded() -> None:
    f = Fragmenter()
    r = Reassembler(timeout_s=10.0, max_partial=4)
    starts = [f.fragment(bytes([i]) * 40)[0] for i in range(10)]
    for p in starts:
        assert r.feed(p, 0.0) is None
    assert r.dropped == {"evicted": 6}
    r.expire(20.0)
    assert r.dropped == {"evicted": 6, "incomplete-timeout": 4}


def test_duplicate_of_a_completed_message_is_not_delivered_twice() -> None:
    (packet,) = Fragmenter().fragment(encode_message(TxDoneMsg(9, TxStatus.OK, 1)))
    r = Reassembler(timeout_s=0.05)
    assert r.feed(packet, 0.0) is not None
    assert r.feed(packet, 0.01) is None
    assert r.dropped == {"duplicate-message": 1}
    assert r.feed(packet, 0.2) is not None  # long after: the id has wrapped, a new message


def test_malformed_fragments_are_counted_by_reason() -> None:
    r = Reassembler()
    r.feed(b"\x00\x80", 0.0)  # header only
    r.feed(bytes(31), 0.0)
    r.feed(b"\x00\xc0x", 0.0)  # reserved bit
    r.feed(b"\x00\x00" + bytes(10), 0.0)  # a short fragment that is not the last
    f = Fragmenter()
    a = f.fragment(bytes(80))  # 3 fragments, last index 2
    r.feed(a[2], 0.0)
    r.feed(bytes([a[0][0], 0x80 | 1]) + b"x", 0.0)  # a second "last" at index 1
    assert r.dropped == {
        "short-packet": 1, "long-packet": 1, "bad-fragment-flags": 1, "short-fragment": 1,
        "inconsistent-last": 1,
    }  # fmt: skip


# --- log samples ----------------------------------------------------------------------------


def test_odometry_rotates_world_velocity_into_the_horizontal_frame() -> None:
    values = {
        "stateEstimateZ.vx": 1000, "stateEstimateZ.vy": 0, "stateEstimateZ.z": 1500,
        "stateEstimateZ.rateYaw": -250, "stateEstimate.yaw": 90.0,
    }  # fmt: skip
    od = odometry_from_log(values, t=3.0, cf_time_ms=1234)
    # Facing world +y, moving world +x is moving to the right: horizontal vy = -1 m/s.
    assert od.vx == pytest.approx(0.0, abs=1e-12) and od.vy == pytest.approx(-1.0)
    assert od.yaw_rate == -0.25 and od.height == 1.5 and od.cf_time_ms == 1234
    state = od.sender_state()
    assert (state.height, state.yaw_rate) == (1.5, -0.25)
    with pytest.raises(KeyError):
        odometry_from_log({"stateEstimateZ.vx": 1}, t=0.0, cf_time_ms=0)
    # A diverged estimator's yaw: cos(nan) raises nothing, so the decoder must refuse it.
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="yaw"):
            odometry_from_log({**values, "stateEstimate.yaw": bad}, t=0.0, cf_time_ms=0)


def test_onboard_distances_skip_missing_values_and_flag_new_ones() -> None:
    d = OnboardDistances([1, 2, 3])
    assert d.variables == ["Ranging.distTo1", "Ranging.distTo2", "Ranging.distTo3"]
    first = d.feed({"Ranging.distTo1": 123, "Ranging.distTo2": -1}, t=1.0, cf_time_ms=10)
    assert [(e.peer, e.distance_m, e.fresh) for e in first] == [(1, 1.23, True)]
    again = d.feed({"Ranging.distTo1": 123, "Ranging.distTo3": 250}, t=1.1, cf_time_ms=20)
    assert [(e.peer, e.distance_m, e.fresh) for e in again] == [(1, 1.23, False), (3, 2.5, True)]
    assert d.feed({"Other.var": 5}, t=1.2, cf_time_ms=30) == []


def _sample(peer: int, raw: tuple[int, int, int, int]) -> dict[str, float]:
    return {f"neighbor.{f}{peer}": v for f, v in zip(("vx", "vy", "gz", "h"), raw, strict=True)}


def test_neighbor_state_variables_fill_blocks_of_three_whole_peers() -> None:
    n = NeighborStates(list(range(1, 11)))
    blocks = n.blocks()
    assert NEIGHBORS_PER_BLOCK == 3 and [len(b) for b in blocks] == [12, 12, 12, 4]
    assert blocks[0][:4] == ["neighbor.vx1", "neighbor.vy1", "neighbor.gz1", "neighbor.h1"]
    assert all(2 * len(b) <= 26 for b in blocks)  # int16 each, the firmware's 26-byte limit
    assert n.variables == [name for b in blocks for name in b]
    other = NeighborStates([7], "swarm.{field}_{peer}")
    assert other.variables == ["swarm.vx_7", "swarm.vy_7", "swarm.gz_7", "swarm.h_7"]


def test_neighbor_state_units_none_and_saturation() -> None:
    # mm/s, mm/s, mrad/s, mm; the firmware app stores these from the message's state block.
    assert encode_neighbor_state(SenderState(0.5, -0.25, 0.3, 1.2)) == (500, -250, 300, 1200)
    assert encode_neighbor_state(None) == (NO_VALUE,) * 4
    # -32768 means "none", so saturation stops one short of it.
    assert encode_neighbor_state(SenderState(-40.0, 40.0, -50.0, 0.0)) == (-32767, 32767,
                                                                          -32767, 0)  # fmt: skip
    with pytest.raises(ValueError):
        encode_neighbor_state(SenderState(math.nan, 0.0, 0.0, 0.0))


def test_neighbor_states_skip_none_flag_repeats_and_reject_partial_ones() -> None:
    n = NeighborStates([1, 2, 3])
    values = _sample(1, (500, -250, 300, 1200)) | _sample(2, (NO_VALUE,) * 4)
    first = n.feed(values, t=1.0, cf_time_ms=10)
    assert [(e.peer, e.state, e.fresh, e.cf_time_ms) for e in first] == [
        (1, SenderState(0.5, -0.25, 0.3, 1.2), True, 10)
    ]
    again = n.feed(values | _sample(3, (1, 2, 3, 4)), t=1.1, cf_time_ms=20)
    assert [(e.peer, e.fresh) for e in again] == [(1, False), (3, True)]  # 1 is a repeat
    changed = n.feed(_sample(1, (501, -250, 300, 1200)), t=1.2, cf_time_ms=30)
    assert [(e.peer, e.fresh) for e in changed] == [(1, True)]
    # Peer 1 expires on the Crazyflie (none), then the same state again is news.
    assert n.feed(_sample(1, (NO_VALUE,) * 4), t=1.3, cf_time_ms=40) == []
    back = n.feed(_sample(1, (501, -250, 300, 1200)), t=1.4, cf_time_ms=50)
    assert [(e.peer, e.fresh) for e in back] == [(1, True)]
    assert n.rejected == {}
    partial = _sample(2, (100, NO_VALUE, 0, 1000))
    incomplete = {"neighbor.vx3": 1.0, "neighbor.vy3": 2.0}
    not_int = _sample(1, (1, 2, 3, 4)) | {"neighbor.h1": 0.5}
    assert n.feed(partial | incomplete | not_int, t=1.5, cf_time_ms=60) == []
    assert n.rejected == {"neighbor-state-partial": 1, "neighbor-state-incomplete": 1,
                          "neighbor-state-value": 1}  # fmt: skip


I16 = st.integers(-32768, 32767)


@given(st.dictionaries(
    st.sampled_from([f"neighbor.{f}{p}" for p in (1, 2) for f in ("vx", "vy", "gz", "h")]
                    + ["Ranging.distTo1"]),
    st.one_of(I16, st.floats(allow_nan=True), st.booleans()),
))  # fmt: skip
@settings(max_examples=300)
def test_neighbor_state_decoder_never_raises_and_emits_only_whole_states(
    values: dict[str, float],
) -> None:
    n = NeighborStates([1, 2])
    events = n.feed(values, t=0.0, cf_time_ms=0)
    for e in events:
        raw = [values[f"neighbor.{f}{e.peer}"] for f in ("vx", "vy", "gz", "h")]
        assert NO_VALUE not in raw and encode_neighbor_state(e.state) == tuple(raw)
    assert len(events) + sum(n.rejected.values()) <= 2


@given(st.tuples(I16, I16, I16, I16).filter(lambda raw: NO_VALUE not in raw))
def test_neighbor_state_log_values_round_trip(raw: tuple[int, int, int, int]) -> None:
    (event,) = NeighborStates([4]).feed(_sample(4, raw), t=0.0, cf_time_ms=0)
    assert encode_neighbor_state(event.state) == raw


def test_a_fast_link_reusing_ids_is_not_taken_for_duplicates() -> None:
    # 600 one-packet messages at one instant: ids wrap twice within the timeout.
    f = Fragmenter()
    r = Reassembler(timeout_s=0.05)
    got = [r.feed(f.fragment(bytes([i % 250 + 1]))[0], 0.0) for i in range(600)]
    assert all(m is not None for m in got) and r.dropped == {}
