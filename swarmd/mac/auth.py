"""Frame authentication: a per-swarm key, a truncated MAC, and a replay window.

In the manner of IEEE 802.15.4 security (key identifier mode 1, a 4-byte frame
counter, a 64-bit MIC), adapted to swarmd's broadcast ranging frames:

* the **frame counter** is the message's own 32-bit sequence number (header
  bytes 3-6), so authentication adds no counter bytes;
* the **MIC** is keyed BLAKE2s truncated to 8 bytes (the standard library has
  no AES for CCM*; BLAKE2 in keyed mode is a MAC by design) over every byte of
  the frame before it, personalised with the swarm name so one key cannot be
  replayed across swarms;
* the authentication block (``0x7F``, key id + MIC, 11 bytes with its TLV
  header) is always the **last** block, and the header's block count includes
  it, so a sealed frame is still a well-formed native frame.

:func:`seal` appends the block to an encoded frame; :class:`Verifier` checks it,
enforces the replay window and returns the inner frame for the normal decoder.
Keys rotate with an overlap: a :class:`Keyring` holds every key with its validity
window; senders use the newest valid key (a minute after it became valid, for
receivers whose clocks are behind), receivers accept any valid one.

A MAC stops outsiders from injecting or altering frames and from replaying old
ones. It cannot stop a distance-shortening attack on the physical layer (an
attacker who advances the first path of a genuine frame); that needs the
scrambled timestamp sequence of 802.15.4z (STS), which the DW3000 provides and
the serial backend can enable (docs/security.md).

Pure and clock-driven: validity windows are checked against the ``now`` given
(Unix time, s).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Final

from swarmd.mac.wire import AUTH_BLOCK_SIZE, AUTH_MAC_SIZE, BLOCK_AUTH, HEADER_SIZE, MAX_BLOCKS

#: Byte offsets in the native header (docs/wire-format.md).
_SRC_AT: Final = 2
_SEQ_AT: Final = 3
_COUNTS_AT: Final = 7
#: Sequence numbers a receiver still accepts below the newest it has seen (out-of-order delivery).
REPLAY_WINDOW: Final = 64

#: How long after a new key becomes valid senders still use the older one, s: receivers'
#: wall clocks may be this far behind the sender's across a rotation.
ROTATION_GRACE_S: Final = 60.0

#: Every reason :class:`Verifier` rejects a frame for (for pre-registering counters).
REASONS: Final = frozenset(
    {"auth-missing", "auth-unknown-key", "auth-expired-key", "auth-bad-mac", "auth-replay"}
)


class AuthError(ValueError):
    """A frame that fails authentication; ``reason`` is a stable counter token."""

    reason: str

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Key:
    """One swarm key and the time window in which it may be used (Unix time, s)."""

    key_id: int
    secret: bytes
    not_before: float = 0.0
    not_after: float = float("inf")

    def __post_init__(self) -> None:
        if not 0 <= self.key_id <= 255:
            raise ValueError(f"key id must be 0..255, got {self.key_id}")
        if not 16 <= len(self.secret) <= 32:
            raise ValueError(f"a key has 16 to 32 bytes, got {len(self.secret)}")
        if self.not_after <= self.not_before:
            raise ValueError(f"key {self.key_id}: not_after must be later than not_before")

    def valid_at(self, now: float) -> bool:
        return self.not_before <= now < self.not_after

    def __repr__(self) -> str:  # never print the secret
        window = f"not_before={self.not_before}, not_after={self.not_after}"
        return f"Key(key_id={self.key_id}, {window})"


class Keyring:
    """The swarm's keys; rotation is a new key whose window overlaps the old one's."""

    def __init__(self, keys: Iterable[Key], swarm: str) -> None:
        self._keys = {k.key_id: k for k in keys}
        if not self._keys:
            raise ValueError("a keyring needs at least one key")
        #: BLAKE2s personalisation: at most 8 bytes, from the swarm name.
        self._person = hashlib.blake2s(swarm.encode(), digest_size=8).digest()

    def sending_key(self, now: float) -> Key:
        """The newest key valid at ``now``, once it has been for :data:`ROTATION_GRACE_S`.

        Until then the older key still sends (while it is valid): a receiver whose
        clock is behind ours does not know the new key yet.
        """
        valid = [k for k in self._keys.values() if k.valid_at(now)]
        if not valid:
            raise AuthError("auth-expired-key", "no key is valid now")
        settled = [k for k in valid if k.not_before + ROTATION_GRACE_S <= now]
        return max(settled or valid, key=lambda k: (k.not_before, k.key_id))

    def get(self, key_id: int) -> Key | None:
        return self._keys.get(key_id)

    def mac(self, key: Key, data: bytes) -> bytes:
        return hashlib.blake2s(
            data, digest_size=AUTH_MAC_SIZE, key=key.secret, person=self._person
        ).digest()


def seal(frame: bytes, keyring: Keyring, now: float) -> bytes:
    """``frame`` (a native encoding) with the authentication block appended as its last block."""
    if len(frame) < HEADER_SIZE:
        raise ValueError("not a native frame")
    counts = frame[_COUNTS_AT]
    n_blocks = counts >> 4
    if n_blocks >= MAX_BLOCKS:
        raise ValueError(f"frame already has {MAX_BLOCKS} blocks, no room for authentication")
    key = keyring.sending_key(now)
    head = bytearray(frame)
    head[_COUNTS_AT] = (n_blocks + 1) << 4 | (counts & 0x0F)
    head += bytes((BLOCK_AUTH, AUTH_BLOCK_SIZE - 2, key.key_id))
    return bytes(head) + keyring.mac(key, bytes(head))


class Verifier:
    """Checks sealed frames: key, MAC, and each sender's replay window.

    The window follows 802.15.4/IPsec practice: a frame is accepted if its
    counter is newer than any seen from that sender, or within
    :data:`REPLAY_WINDOW` below the newest and not seen yet. A sender that
    restarts must therefore continue its counter (the node persists it).

    A receiver that restarts would accept any recorded frame as a sender's
    first; ``floors`` (per sender, the newest counter heard before the restart:
    :meth:`newest` saved and loaded again) refuses every counter up to them.
    """

    def __init__(
        self, keyring: Keyring, window: int = REPLAY_WINDOW, floors: Mapping[int, int] | None = None
    ) -> None:
        self.keyring = keyring
        self.window = window
        #: Per sender: newest counter accepted, and a bitmap of the window below it.
        self._newest: dict[int, int] = {}
        self._seen: dict[int, int] = {}
        self._floors = dict(floors or {})

    def newest(self) -> dict[int, int]:
        """Per sender, the newest counter accepted (or its floor, if none since): to persist."""
        return self._floors | self._newest

    def open(self, frame: bytes, now: float) -> bytes:
        """The inner frame (authentication block removed) of a genuine, fresh frame.

        Raises :class:`AuthError`. Only a frame that passes changes the replay state.
        """
        n = len(frame)
        if n < HEADER_SIZE + AUTH_BLOCK_SIZE or frame[n - AUTH_BLOCK_SIZE] != BLOCK_AUTH:
            raise AuthError("auth-missing")
        if frame[n - AUTH_BLOCK_SIZE + 1] != AUTH_BLOCK_SIZE - 2 or frame[_COUNTS_AT] >> 4 == 0:
            raise AuthError("auth-missing", "malformed authentication block")
        key_id = frame[n - AUTH_MAC_SIZE - 1]
        key = self.keyring.get(key_id)
        if key is None:
            raise AuthError("auth-unknown-key", f"key id {key_id}")
        if not key.valid_at(now):
            raise AuthError("auth-expired-key", f"key id {key_id}")
        body = frame[: n - AUTH_MAC_SIZE]
        if not hmac.compare_digest(self.keyring.mac(key, body), frame[n - AUTH_MAC_SIZE :]):
            raise AuthError("auth-bad-mac")
        src = frame[_SRC_AT]
        seq = int.from_bytes(frame[_SEQ_AT : _SEQ_AT + 4], "little")
        self._accept(src, seq)
        inner = bytearray(frame[: n - AUTH_BLOCK_SIZE])
        counts = inner[_COUNTS_AT]
        inner[_COUNTS_AT] = ((counts >> 4) - 1) << 4 | (counts & 0x0F)
        return bytes(inner)

    def _accept(self, src: int, seq: int) -> None:
        if seq <= self._floors.get(src, 0):  # heard, or maybe heard, before a restart
            raise AuthError("auth-replay", f"seq {seq} from {src}, heard up to {self._floors[src]}")
        newest = self._newest.get(src)
        if newest is None or seq > newest:
            shift = self.window if newest is None else seq - newest
            seen = self._seen.get(src, 0) << shift if shift < self.window else 0
            self._seen[src] = (seen | 1) & ((1 << self.window) - 1)
            self._newest[src] = seq
            return
        back = newest - seq
        seen = self._seen[src]
        if back >= self.window or seen >> back & 1:
            raise AuthError("auth-replay", f"seq {seq} from {src}, newest {newest}")
        self._seen[src] = seen | 1 << back

    def forget(self, src: int) -> None:
        """Drop a sender's replay state (it left the swarm for good)."""
        self._newest.pop(src, None)
        self._seen.pop(src, None)
