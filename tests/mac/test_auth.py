"""Frame authentication: sealed frames decode, forged/altered/replayed ones never do."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmd.mac import wire
from swarmd.mac.auth import (
    REPLAY_WINDOW,
    ROTATION_GRACE_S,
    AuthError,
    Key,
    Keyring,
    Verifier,
    seal,
)
from swarmd.mac.message import BodyUnit, RangingMessage, SenderState, Stamp

SECRET = bytes(range(16))
NOW = 1_800_000_000.0


def frame(src: int = 3, seq: int = 10) -> bytes:
    msg = RangingMessage(
        src,
        seq,
        (Stamp(123_456, seq - 1),),
        (BodyUnit(7, 99, 654_321),),
        SenderState(0.5, -0.25, 0.1, 1.2),
    )
    return wire.encode(msg)


def ring(*keys: Key, swarm: str = "alpha") -> Keyring:
    return Keyring(keys or (Key(1, SECRET),), swarm)


def test_sealed_frame_round_trips_and_adds_eleven_bytes() -> None:
    plain = frame()
    sealed = seal(plain, ring(), NOW)
    assert len(sealed) == len(plain) + wire.AUTH_BLOCK_SIZE == len(plain) + 11
    inner = Verifier(ring()).open(sealed, NOW)
    assert inner == plain
    assert wire.decode(inner) == wire.decode(plain)


def test_a_node_without_the_key_refuses_sealed_frames_by_reason() -> None:
    with pytest.raises(wire.DecodeError) as err:
        wire.decode(seal(frame(), ring(), NOW))
    assert err.value.reason == "unsupported-auth"


def test_unsealed_frame_is_refused_when_authentication_is_on() -> None:
    with pytest.raises(AuthError) as err:
        Verifier(ring()).open(frame(), NOW)
    assert err.value.reason == "auth-missing"


@given(st.data())
def test_any_altered_byte_is_rejected(data: st.DataObject) -> None:
    sealed = seal(frame(), ring(), NOW)
    at = data.draw(st.integers(0, len(sealed) - 1))
    flip = data.draw(st.integers(1, 255))
    altered = bytearray(sealed)
    altered[at] ^= flip
    with pytest.raises(AuthError):
        Verifier(ring()).open(bytes(altered), NOW)


@given(st.binary(min_size=wire.AUTH_MAC_SIZE, max_size=wire.AUTH_MAC_SIZE))
def test_a_forger_without_the_key_cannot_guess_a_mac(mac: bytes) -> None:
    genuine = seal(frame(), ring(), NOW)
    forged = genuine[: -wire.AUTH_MAC_SIZE] + mac
    if forged == genuine:
        return  # 2^-64: the one guess that is right
    with pytest.raises(AuthError) as err:
        Verifier(ring()).open(forged, NOW)
    assert err.value.reason == "auth-bad-mac"


def test_a_frame_sealed_for_another_swarm_is_rejected() -> None:
    sealed = seal(frame(), ring(swarm="alpha"), NOW)
    with pytest.raises(AuthError) as err:
        Verifier(ring(swarm="beta")).open(sealed, NOW)
    assert err.value.reason == "auth-bad-mac"


def test_replayed_frames_are_rejected_and_late_ones_accepted_once() -> None:
    keys = ring()
    verifier = Verifier(keys)
    seqs = (100, 101, 103, 102, 102 - REPLAY_WINDOW)
    sealed = {seq: seal(frame(seq=seq), keys, NOW) for seq in seqs}
    verifier.open(sealed[100], NOW)
    with pytest.raises(AuthError) as err:
        verifier.open(sealed[100], NOW)
    assert err.value.reason == "auth-replay"
    verifier.open(sealed[101], NOW)
    verifier.open(sealed[103], NOW)
    verifier.open(sealed[102], NOW)  # late but within the window and not seen: accepted
    for seq in (102, 101, 102 - REPLAY_WINDOW):
        with pytest.raises(AuthError) as err:
            verifier.open(sealed[seq], NOW)
        assert err.value.reason == "auth-replay"


def test_replay_state_is_per_sender_and_survives_big_jumps() -> None:
    keys = ring()
    verifier = Verifier(keys)
    verifier.open(seal(frame(src=3, seq=50), keys, NOW), NOW)
    verifier.open(seal(frame(src=4, seq=50), keys, NOW), NOW)  # another sender, same counter
    verifier.open(seal(frame(src=3, seq=3_000_000_000), keys, NOW), NOW)
    with pytest.raises(AuthError):
        verifier.open(seal(frame(src=3, seq=51), keys, NOW), NOW)


def test_a_rejected_frame_does_not_move_the_window() -> None:
    keys = ring()
    verifier = Verifier(keys)
    verifier.open(seal(frame(seq=10), keys, NOW), NOW)
    bad = bytearray(seal(frame(seq=500), keys, NOW))
    bad[-1] ^= 1
    with pytest.raises(AuthError):
        verifier.open(bytes(bad), NOW)
    verifier.open(seal(frame(seq=11), keys, NOW), NOW)  # still in sequence


def test_a_restarted_receiver_refuses_what_it_heard_before() -> None:
    """Floors (the newest counters heard before a restart) refuse a recording replayed after."""
    keys = ring()
    before = Verifier(keys)
    recording = [seal(frame(src=3, seq=seq), keys, NOW) for seq in range(100, 150)]
    for sealed in recording:
        before.open(sealed, NOW)
    before.open(seal(frame(src=4, seq=7), keys, NOW), NOW)
    assert before.newest() == {3: 149, 4: 7}
    naive = Verifier(keys)
    assert all(naive.open(sealed, NOW) for sealed in recording)  # without floors: all taken
    restarted = Verifier(keys, floors=before.newest())
    for sealed in recording:
        with pytest.raises(AuthError) as err:
            restarted.open(sealed, NOW)
        assert err.value.reason == "auth-replay"
    restarted.open(seal(frame(src=3, seq=150), keys, NOW), NOW)  # the sender's next frame
    with pytest.raises(AuthError):  # within the window of 150, but heard before the restart
        restarted.open(recording[-1], NOW)
    assert restarted.newest() == {3: 150, 4: 7}  # 4 not heard since: its floor is kept


def test_key_rotation_with_an_overlap() -> None:
    old = Key(1, SECRET, not_before=0, not_after=NOW + 60)
    new = Key(2, bytes(range(100, 132)), not_before=NOW, not_after=NOW + 3600)
    keys = ring(old, new)
    assert keys.sending_key(NOW - 1).key_id == 1
    # A receiver whose clock is behind ours does not take key 2 yet: the old key sends on.
    assert keys.sending_key(NOW + ROTATION_GRACE_S - 1).key_id == 1
    assert keys.sending_key(NOW + ROTATION_GRACE_S).key_id == 2  # newest valid key sends
    behind = Verifier(keys)
    behind.open(seal(frame(seq=1), keys, NOW + 30), NOW - 20)  # its clock 50 s behind ours
    alone = Key(3, SECRET, not_before=NOW)
    assert ring(alone).sending_key(NOW).key_id == 3  # nothing older: the new key at once
    from_old = seal(frame(seq=1), ring(old), NOW - 1)
    verifier = Verifier(keys)
    verifier.open(from_old, NOW + 30)  # overlap: a node still on the old key is heard
    late_old = seal(frame(seq=2), ring(old), NOW - 1)
    with pytest.raises(AuthError) as err:
        verifier.open(late_old, NOW + 61)
    assert err.value.reason == "auth-expired-key"
    with pytest.raises(AuthError) as err:
        Verifier(ring(new)).open(seal(frame(seq=3), ring(Key(9, SECRET)), NOW), NOW)
    assert err.value.reason == "auth-unknown-key"


def test_keys_are_validated_and_never_printed() -> None:
    with pytest.raises(ValueError, match="16 to 32 bytes"):
        Key(1, b"short")
    with pytest.raises(ValueError, match=r"0\.\.255"):
        Key(300, SECRET)
    assert SECRET.hex() not in repr(Key(1, SECRET))
    with pytest.raises(AuthError):
        ring(Key(1, SECRET, not_before=0, not_after=10)).sending_key(NOW)
