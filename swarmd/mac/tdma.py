"""Distributed TDMA (seed 003, Cao et al.): one sans-I/O scheduler per node.

Theory of operation
-------------------
Time is cut into **frames** of two **cycles** (A, then B) of ``n`` slots each
(§V-A, Fig. 2); ``n`` is the largest node ID and node ``i`` owns slot ``i`` in
both cycles. A node transmits in every slot of its **send set** sS, in both
cycles. Which block a transmission carries depends on the slot:

* own slot, cycle A -- :attr:`BlockKind.OWN`: the sender's candidate set cS, its
  send slots and its contention key (§V-B);
* own slot, cycle B -- :attr:`BlockKind.RELAY`: the sender's neighbour list, its
  choice of relays, and as many of its neighbours' states (2-hop information) as
  fit 255 bytes;
* as many extra slots of cycle B as the neighbours' changed states need (at most
  ``relay_slots``) -- RELAY blocks with the rest of those states. A dense
  neighbourhood's states do not fit one block, so a node relays only the states
  of the neighbours that chose it as a relay (each node picks a few neighbours
  that together reach all its 2-hop neighbours, as OLSR's multipoint relays),
  the states that changed since it last relayed them first, then the least
  recently relayed ones;
* every other extra slot -- :attr:`BlockKind.SYNC`: the synchronisation header
  only (these frames carry ranging);
* a node its neighbours have not acknowledged yet also sends its OWN block in the
  **join window** of its own slots (the second half of the slot, after another
  user's frame has ended), so that it is heard even while a neighbour still
  sends in its own slot (§V-D: "it is likely for nodes in B to receive a
  message from i").

Every block starts with the synchronisation header (§IV): the sender's offset
into its frame and the ID of the root its timing follows. Each node follows the
neighbour that leads to the lowest root ID (ties: fewer hops, then lower ID), so
that a connected component ends up on the frame of its lowest ID; the paper's
literal "follow the lowest-ID neighbour" would leave every local minimum of the
ID as a reference of its own, with unsynchronised frames between them. A root
counts its frames in ``root_seq``; a root whose count stops is forgotten after
``silent_frames`` frames.

Scheduling runs once per frame, at its start (§V-C), on what was heard during
the previous frame. The pairwise rules below compare only values both nodes
broadcast (their last cS, send-set sizes and keys), so two nodes within two hops
never both take a slot in the same step when they heard each other. A node
announces its own slot in frame 0, computes its first cS in frame 1 (a node that
heard nobody takes every slot then) and allocates from frame 2:

0. **First allocation** without every 2-hop neighbour's cS (a dense
   neighbourhood's states take a few frames to be relayed): the node takes only
   the slots for which :func:`slot_hash` ranks it above every node within two
   hops. That needs their IDs only, and no two nodes within two hops both win.
   Later allocations use the latest states heard (Eq. (1) settles the rare
   conflict that stale information causes).

1. **Eq. (1)**, conflicts: a slot held by the node and by a 2-hop neighbour is
   released by the node with more send slots, by the lower ID on a tie; a
   neighbour's own slot is always released to it.
2. **Algorithm 1**, new slots: shdS starts as the node's cS; for every 2-hop
   neighbour with the same cS (a *sibling*) nothing is removed; for every other
   neighbour with which cS overlaps, the overlap is removed when that neighbour
   has priority. In :attr:`Contention.PAPER` mode priority is line 13 of the
   algorithm: the neighbour has priority unless our cS is a subset of its cS (so
   two nodes with incomparable sets both yield, the deadlock of §V-C). In
   :attr:`Contention.PRIORITY` mode (default) the node with the smaller key
   wins, then the one with fewer send slots, then the higher ID (Eq. (1)'s
   order); the key is the mean number of 2-hop neighbours that also have each of
   the node's candidate slots (×16, rounded), so the nodes that block the fewest
   others take first, which packs the slots tighter. :attr:`Contention.FAIR`
   compares the send-set sizes first, then the keys: fewer slots in total, shared
   more evenly.
3. **Siblings** split shdS by a deterministic rule: sort cS ascending and the
   siblings (the node included) by *descending* ID; the slot at rank ``r`` of cS
   goes to sibling ``r mod m``; a node takes the slots it is given that are in
   its shdS. Siblings have the same cS, so they agree on every slot whenever
   they see the same sibling set.
4. Slots already used within two hops (heard this frame) are never taken.
5. **Deadlock breaker**: when the node's cS is non-empty, it took nothing, and
   nothing in its 2-hop view changed for ``deadlock_frames`` frames, it takes all
   of cS (Eq. (1) then resolves the conflicts).
6. **Fairness** (§V-E), checked when the 2-hop neighbourhood gains a node: a
   node holding more than 2n/card(aN2) slots keeps its own slot and its lowest
   other slots up to n/card(aN2), and releases the rest. Checked every frame it
   would, in a multi-hop network (where spatial reuse gives most nodes more than
   n/card(aN2)), release slots nobody else can use and take them back forever.
7. **Departure**: a neighbour silent for ``silent_frames`` frames is dropped; its
   slots leave the busy set and become candidates (§V-D).

Slots released by rules 1 and 6 are not candidates of their releaser for one
frame, so that every node sees them free in the same step.

Driving the core
----------------
The node is driven like :class:`~swarmd.mac.ranging.SwarmRanging`: ``now`` is
the node's own clock in seconds in every call.

* :meth:`TdmaNode.get_timer` / :meth:`TdmaNode.handle_timer` -- frame starts;
* :meth:`TdmaNode.next_transmission` (or :meth:`TdmaNode.transmissions` for a
  window) -- when to transmit next; :meth:`TdmaNode.block` -- the bytes of the
  ranging message's ``tdma`` field for that transmission;
* :meth:`TdmaNode.receive` -- a neighbour's block, with the local time at which
  its transmission began (the RX timestamp); a pre-decoded :class:`TdmaBlock`
  is accepted too, so a simulator decodes each frame once;
* :meth:`TdmaNode.events` -- :class:`ScheduleChanged`, :class:`Converged`,
  :class:`SyncAdjusted`, :class:`NeighborLost`, :class:`BlockRejected`.

Slot sets are Python ints used as bitmasks (bit ``s`` set: slot ``s``) inside the
core and in :class:`TdmaBlock`; the public properties return frozensets.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum
from operator import ge
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt

from swarmd.mac.wire import DecodeError

__all__ = [
    "BLOCK_REASONS",
    "BLOCK_VERSION",
    "BlockKind",
    "BlockRejected",
    "Contention",
    "Converged",
    "Cycle",
    "NeighborLost",
    "NodeState",
    "ScheduleChanged",
    "SyncAdjusted",
    "TdmaBlock",
    "TdmaConfig",
    "TdmaEvent",
    "TdmaNode",
    "Transmission",
    "TxKind",
    "allocate",
    "contention_key",
    "decode_block",
    "decode_slot_set",
    "encode_block",
    "encode_slot_set",
    "mask_of",
    "slot_hash",
    "slots_of",
]

#: Version carried in the high nibble of a block's first byte.
BLOCK_VERSION: Final = 1
_ONE: Final = re.compile("1")
#: Largest slot count: a bitmap of a slot set must fit 255 bytes (2040 bits).
MAX_SLOTS: Final = 2040
#: Every ``DecodeError.reason`` of :func:`decode_block` and of :meth:`TdmaNode.receive`.
BLOCK_REASONS: Final = frozenset(
    {
        "tdma-truncated",
        "tdma-bad-version",
        "tdma-bad-kind",
        "tdma-bad-set",
        "tdma-bad-flags",
        "tdma-trailing-bytes",
        "tdma-oversized",
        "tdma-src-mismatch",
        "tdma-bad-slot",
    }
)

_HEADER: Final = struct.Struct("<BHIHBB")  # ver|kind, sender, offset_us, root, hops, root_seq
_STATE: Final = struct.Struct("<HBBH")  # node, gen, flags, key
_U16: Final = struct.Struct("<H")
_RUN: Final = struct.Struct("<HH")
HEADER_SIZE: Final = _HEADER.size
_MAX_KEY: Final = 0xFFFF
#: The hop count's one byte: a path longer than this to a root is not followed.
_MAX_HOPS: Final = 0xFF
#: Frame-start differences below this are offset rounding (1 µs on air), not drift.
_SYNC_DEADBAND_S: Final = 2e-6
_KEY_SCALE: Final = 16

#: OWN / entry flag: cS was computed from a 2-hop view (before that it means nothing).
FLAG_CS_VALID: Final = 0x01
#: cS did not fit the block and was left out (the receiver treats it as unknown).
FLAG_CS_OMITTED: Final = 0x02
#: The sender's neighbours have not all acknowledged it yet.
FLAG_JOINING: Final = 0x04
_KNOWN_STATE_FLAGS: Final = FLAG_CS_VALID | FLAG_CS_OMITTED | FLAG_JOINING
#: RELAY flag: the block carries the sender's neighbour list.
RELAY_HAS_NEIGHBOURS: Final = 0x01
#: RELAY flag: the block carries the sender's relay choice (MPR set).
RELAY_HAS_RELAYS: Final = 0x02

# Slot-set forms (the first byte of an encoded set).
_SET_EMPTY: Final = 0
_SET_LIST: Final = 1
_SET_RUNS: Final = 2
_SET_BITMAP: Final = 3


class Cycle(IntEnum):
    """The two cycles of a frame."""

    A = 0
    B = 1


class BlockKind(IntEnum):
    """What a TDMA block carries."""

    #: The sender's own state (own slot in cycle A, join beacons).
    OWN = 0
    #: Neighbours' states (own slot in cycle B, relay extra slots).
    RELAY = 1
    #: Synchronisation header only (the other extra slots).
    SYNC = 2


class TxKind(StrEnum):
    """Why a transmission is planned."""

    OWN = "own"
    RELAY = "relay"
    SYNC = "sync"
    #: The OWN block again, in the join window of an own slot.
    BEACON = "beacon"


class Contention(StrEnum):
    """Who keeps a slot two non-sibling nodes both have as candidate (module docstring, rule 2)."""

    #: Algorithm 1 line 13 as printed, with the 3-frame deadlock breaker.
    PAPER = "paper"
    #: A total order: smaller key, then fewer send slots, then higher ID.
    PRIORITY = "priority"
    #: The same order with the send slots first: fewer send slots, then smaller key, then
    #: higher ID. Slots go to whoever holds the fewest: a fairer schedule with fewer in
    #: total (docs/experiments.md § tdma-fairness).
    FAIR = "fair"


# --- slot sets ------------------------------------------------------------------------------


def mask_of(slots: Iterable[int]) -> int:
    """The bitmask of an iterable of slot numbers."""
    mask = 0
    for s in slots:
        mask |= 1 << s
    return mask


def slots_of(mask: int) -> tuple[int, ...]:
    """The slot numbers of a bitmask, ascending."""
    if mask < 0:
        raise ValueError("slot masks are non-negative")
    bits = bin(mask)[:1:-1]
    return tuple(m.start() for m in _ONE.finditer(bits))


def _runs(mask: int) -> Iterator[tuple[int, int]]:
    """(first slot, length) of each run of consecutive slots, ascending."""
    while mask:
        first = (mask & -mask).bit_length() - 1
        shifted = mask >> first
        length = (~shifted & (shifted + 1)).bit_length() - 1
        yield first, length
        mask &= ~(((1 << length) - 1) << first)


def _set_sizes(mask: int) -> tuple[int, int, int]:
    """Encoded sizes of ``mask`` as list, runs and bitmap (a huge number where impossible)."""
    count = mask.bit_count()
    runs = (mask & ~(mask << 1)).bit_count()
    lo = (mask & -mask).bit_length() - 1
    nbytes = (mask.bit_length() - 1 - lo) // 8 + 1
    big = 1 << 30
    return (
        2 + 2 * count if count <= 255 else big,
        2 + 4 * runs if runs <= 255 else big,
        4 + nbytes if nbytes <= 255 else big,
    )


def encoded_set_size(mask: int) -> int:
    """Bytes :func:`encode_slot_set` produces for ``mask``."""
    return 1 if not mask else min(_set_sizes(mask))


def encode_slot_set(mask: int) -> bytes:
    """The smallest of three layouts (docs/wire-format.md, TDMA block); slot 0 is invalid.

    Raises ValueError for slot 0 or a set no layout can carry (wider than 2040 slots
    with more than 255 members and runs).
    """
    if mask < 0 or mask & 1:
        raise ValueError("slot sets hold slots >= 1")
    if not mask:
        return b"\x00"
    size_list, size_runs, size_bitmap = _set_sizes(mask)
    best = min(size_list, size_runs, size_bitmap)
    if best >= 1 << 30:
        raise ValueError("slot set cannot be encoded in 255 bytes")
    if best == size_list:
        slots = slots_of(mask)
        return bytes((_SET_LIST, len(slots))) + struct.pack(f"<{len(slots)}H", *slots)
    if best == size_runs:
        runs = list(_runs(mask))
        out = bytearray((_SET_RUNS, len(runs)))
        for first, length in runs:
            out += _RUN.pack(first, length)
        return bytes(out)
    lo = (mask & -mask).bit_length() - 1
    nbytes = size_bitmap - 4
    return (
        bytes((_SET_BITMAP,))
        + _U16.pack(lo)
        + bytes((nbytes,))
        + (mask >> lo).to_bytes(nbytes, "little")
    )


def decode_slot_set(data: bytes, pos: int) -> tuple[int, int]:
    """(mask, position after the set); raises :class:`DecodeError` ``tdma-bad-set``/``-truncated``.

    Strict: list members ascending and distinct, runs ascending, non-empty and not
    touching, a bitmap's first bit and last byte non-zero, no slot 0.
    """
    size = len(data)
    if pos >= size:
        raise DecodeError("tdma-truncated", "slot set cut off")
    form = data[pos]
    if form == _SET_EMPTY:
        return 0, pos + 1
    if form == _SET_LIST:
        if pos + 2 > size:
            raise DecodeError("tdma-truncated", "slot list cut off")
        count = data[pos + 1]
        end = pos + 2 + 2 * count
        if end > size:
            raise DecodeError("tdma-truncated", "slot list cut off")
        if not count:
            raise DecodeError("tdma-bad-set", "empty slot list")
        slots = struct.unpack_from(f"<{count}H", data, pos + 2)
        if slots[0] == 0 or any(map(ge, slots, slots[1:])):
            raise DecodeError("tdma-bad-set", "slot list not ascending or holds slot 0")
        mask = 0
        for s in slots:
            mask |= 1 << s
        return mask, end
    if form == _SET_RUNS:
        if pos + 2 > size:
            raise DecodeError("tdma-truncated", "slot runs cut off")
        count = data[pos + 1]
        end = pos + 2 + 4 * count
        if end > size:
            raise DecodeError("tdma-truncated", "slot runs cut off")
        if not count:
            raise DecodeError("tdma-bad-set", "no slot runs")
        mask = 0
        after = 0  # first slot a next run may start at (one gap required)
        for i in range(count):
            first, length = _RUN.unpack_from(data, pos + 2 + 4 * i)
            if first == 0 or length == 0 or first <= after:
                raise DecodeError("tdma-bad-set", "slot runs empty, touching or out of order")
            mask |= ((1 << length) - 1) << first
            after = first + length
        return mask, end
    if form == _SET_BITMAP:
        if pos + 4 > size:
            raise DecodeError("tdma-truncated", "slot bitmap cut off")
        (base,) = _U16.unpack_from(data, pos + 1)
        nbytes = data[pos + 3]
        end = pos + 4 + nbytes
        if end > size:
            raise DecodeError("tdma-truncated", "slot bitmap cut off")
        if base == 0 or nbytes == 0 or not data[pos + 4] & 1 or data[end - 1] == 0:
            raise DecodeError("tdma-bad-set", "slot bitmap not canonical")
        return int.from_bytes(data[pos + 4 : end], "little") << base, end
    raise DecodeError("tdma-bad-set", f"slot set form {form}")


# --- blocks ---------------------------------------------------------------------------------


class NodeState(NamedTuple):
    """One node's scheduling state as carried on air (its OWN block or a relay entry)."""

    node: int
    #: Version of the content (mod 256): it changes whenever the content does.
    gen: int
    flags: int
    #: Contention key (rule 2), smaller wins.
    key: int
    #: Candidate slots cS (bitmask); meaningful only with FLAG_CS_VALID.
    candidates: int
    #: Send slots besides the node's own slot (bitmask).
    extras: int

    @property
    def send_mask(self) -> int:
        return self.extras | 1 << self.node

    @property
    def cs_known(self) -> bool:
        return self.flags & (FLAG_CS_VALID | FLAG_CS_OMITTED) == FLAG_CS_VALID


@dataclass(frozen=True, slots=True)
class TdmaBlock:
    """A decoded TDMA block (the ``tdma`` field of a ranging message)."""

    kind: BlockKind
    sender: int
    #: TX time minus the sender's frame start, µs.
    offset_us: int
    #: The node the sender's frame timing follows (itself when it is the root).
    root: int
    hops: int
    #: The root's frame count mod 256 (stops when the root is gone).
    root_seq: int
    #: OWN: the sender's state.
    own: NodeState | None = None
    #: RELAY with the list: the sender's neighbours (bitmask of IDs).
    neighbours: int | None = None
    #: RELAY with the list: the neighbours the sender asks to relay its state (bitmask).
    relays: int | None = None
    #: RELAY: neighbours' states.
    entries: tuple[NodeState, ...] = ()
    #: The largest node ID or slot the block mentions (0: not computed yet); lets a
    #: receiver check a block shared by many receivers against its frame size once.
    top: int = 0


def _top_of(block: TdmaBlock) -> int:
    """The largest node ID or slot mentioned in ``block``."""
    mask = 1 << block.sender | 1 << block.root
    if block.own is not None:
        mask |= block.own.candidates | block.own.extras
    if block.neighbours is not None:
        mask |= block.neighbours
    if block.relays is not None:
        mask |= block.relays
    for entry in block.entries:
        mask |= 1 << entry.node | entry.candidates | entry.extras
    return mask.bit_length() - 1


def _encode_state(state: NodeState, with_node: bool) -> bytes:
    head = _STATE.pack(state.node, state.gen, state.flags, state.key)
    if not with_node:
        head = head[2:]
    cs = encode_slot_set(state.candidates) if state.flags & FLAG_CS_OMITTED == 0 else b"\x00"
    return head + cs + encode_slot_set(state.extras)


def encode_block(block: TdmaBlock) -> bytes:
    """The bytes of ``block`` (layout in docs/wire-format.md); ValueError for bad fields."""
    if not 1 <= block.sender <= 0xFFFF or not 0 <= block.root <= 0xFFFF:
        raise ValueError("sender and root must be 16-bit IDs")
    if not 0 <= block.offset_us <= 0xFFFF_FFFF or not 0 <= block.hops <= _MAX_HOPS:
        raise ValueError("offset or hops out of range")
    out = bytearray(
        _HEADER.pack(
            BLOCK_VERSION << 4 | block.kind,
            block.sender,
            block.offset_us,
            block.root,
            block.hops,
            block.root_seq & 0xFF,
        )
    )
    if block.kind is BlockKind.OWN:
        if block.own is None or block.own.node != block.sender:
            raise ValueError("an OWN block carries the sender's state")
        out += _encode_state(block.own, with_node=False)
    elif block.kind is BlockKind.RELAY:
        flags = (RELAY_HAS_NEIGHBOURS if block.neighbours is not None else 0) | (
            RELAY_HAS_RELAYS if block.relays is not None else 0
        )
        out.append(flags)
        if block.neighbours is not None:
            out += encode_slot_set(block.neighbours)
        if block.relays is not None:
            out += encode_slot_set(block.relays)
        if len(block.entries) > 255:
            raise ValueError("at most 255 relay entries")
        out.append(len(block.entries))
        for entry in block.entries:
            out += _encode_state(entry, with_node=True)
    return bytes(out)


def _decode_state(data: bytes, pos: int, node: int | None) -> tuple[NodeState, int]:
    if node is None:
        if pos + _STATE.size > len(data):
            raise DecodeError("tdma-truncated", "relay entry cut off")
        node, gen, flags, key = _STATE.unpack_from(data, pos)
        pos += _STATE.size
        if node == 0:
            raise DecodeError("tdma-bad-slot", "node 0")
    else:
        if pos + 4 > len(data):
            raise DecodeError("tdma-truncated", "state cut off")
        gen, flags, key = struct.unpack_from("<BBH", data, pos)
        pos += 4
    if flags & ~_KNOWN_STATE_FLAGS:
        raise DecodeError("tdma-bad-flags", f"state flags {flags:#04x}")
    candidates, pos = decode_slot_set(data, pos)
    extras, pos = decode_slot_set(data, pos)
    if flags & FLAG_CS_OMITTED and candidates:
        raise DecodeError("tdma-bad-flags", "omitted cS with slots")
    if extras >> node & 1 or candidates >> node & 1 or candidates & extras:
        raise DecodeError("tdma-bad-set", "own slot listed, or a slot both sent and candidate")
    return NodeState(node, gen, flags, key, candidates, extras), pos


def decode_block(data: bytes | bytearray | memoryview) -> TdmaBlock:
    """Parse a TDMA block; raises :class:`~swarmd.mac.wire.DecodeError` (only) on bad input."""
    data = bytes(data)
    if len(data) > 255:
        raise DecodeError("tdma-oversized", f"{len(data)} bytes")
    if len(data) < HEADER_SIZE:
        raise DecodeError("tdma-truncated", f"{len(data)}-byte block")
    head, sender, offset_us, root, hops, root_seq = _HEADER.unpack_from(data)
    if head >> 4 != BLOCK_VERSION:
        raise DecodeError("tdma-bad-version", f"version {head >> 4}")
    if sender == 0 or root == 0:
        raise DecodeError("tdma-bad-slot", "node 0")
    kind_code = head & 0x0F
    pos = HEADER_SIZE
    own: NodeState | None = None
    neighbours: int | None = None
    relays: int | None = None
    entries: tuple[NodeState, ...] = ()
    if kind_code == BlockKind.OWN:
        own, pos = _decode_state(data, pos, sender)
    elif kind_code == BlockKind.RELAY:
        if pos >= len(data):
            raise DecodeError("tdma-truncated", "relay flags cut off")
        flags = data[pos]
        pos += 1
        if flags & ~(RELAY_HAS_NEIGHBOURS | RELAY_HAS_RELAYS):
            raise DecodeError("tdma-bad-flags", f"relay flags {flags:#04x}")
        if flags & RELAY_HAS_NEIGHBOURS:
            neighbours, pos = decode_slot_set(data, pos)
        if flags & RELAY_HAS_RELAYS:
            relays, pos = decode_slot_set(data, pos)
        if pos >= len(data):
            raise DecodeError("tdma-truncated", "relay count cut off")
        count = data[pos]
        pos += 1
        found = []
        for _ in range(count):
            entry, pos = _decode_state(data, pos, None)
            found.append(entry)
        entries = tuple(found)
    elif kind_code != BlockKind.SYNC:
        raise DecodeError("tdma-bad-kind", f"kind {kind_code}")
    if pos != len(data):
        raise DecodeError("tdma-trailing-bytes", f"{len(data) - pos} bytes after the block")
    block = TdmaBlock(
        BlockKind(kind_code),
        sender,
        offset_us,
        root,
        hops,
        root_seq,
        own,
        neighbours,
        relays,
        entries,
    )
    return replace(block, top=_top_of(block))


# --- Algorithm 1 -----------------------------------------------------------------------------

#: A 2-hop neighbour as Algorithm 1 sees it: (node, cS mask, send-set size, key).
Peer = tuple[int, int, int, int]


def allocate(
    node: int,
    candidates: int,
    card: int,
    key: int,
    peers: Iterable[Peer],
    contention: Contention = Contention.PRIORITY,
) -> int:
    """Algorithm 1 (module docstring, rules 2-3): the slots of ``candidates`` ``node`` takes.

    ``candidates`` is the node's cS, ``card`` its send-set size and ``key`` its
    contention key, all as broadcast; ``peers`` are its 2-hop neighbours with a
    known cS. Pure: the same inputs give the same slots on every node.
    """
    if not candidates:
        return 0
    paper = contention is Contention.PAPER
    fair = contention is Contention.FAIR
    shd = candidates
    siblings = [node]
    mine = (card, key, -node) if fair else (key, card, -node)
    for q, cq, card_q, key_q in peers:
        if cq == candidates:
            siblings.append(q)
            continue
        overlap = candidates & cq
        if not overlap:
            continue
        if paper:
            if candidates & ~cq:  # our cS is not a subset of theirs (line 13)
                shd &= ~overlap
        elif ((card_q, key_q, -q) if fair else (key_q, card_q, -q)) < mine:
            shd &= ~overlap
    if len(siblings) == 1:
        return shd
    # Siblings: cS ascending, siblings by descending ID, slot of rank r to sibling r mod m.
    siblings.sort(reverse=True)
    m = len(siblings)
    rank = siblings.index(node)
    ranked = slots_of(candidates)
    take = 0
    for s in ranked[rank::m]:
        take |= 1 << s
    return take & shd


def contention_key(candidates: int, peer_candidates: Iterable[int]) -> int:
    """Rule 2's key: 16 × the mean number of peers that share each candidate slot (rounded)."""
    size = candidates.bit_count()
    if not size:
        return 0
    total = sum((candidates & cq).bit_count() for cq in peer_candidates)
    return min(_MAX_KEY, (total * _KEY_SCALE + size // 2) // size)


# --- events ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ScheduleChanged:
    """The node's send slots changed at a frame start (slot sets as bitmasks)."""

    t: float
    #: The node's frame count.
    frame: int
    send_mask: int
    candidate_mask: int
    #: Slots taken and released at this frame start.
    added_mask: int
    removed_mask: int

    @property
    def send_slots(self) -> frozenset[int]:
        return frozenset(slots_of(self.send_mask))

    @property
    def added(self) -> frozenset[int]:
        return frozenset(slots_of(self.added_mask))

    @property
    def removed(self) -> frozenset[int]:
        return frozenset(slots_of(self.removed_mask))


@dataclass(frozen=True, slots=True)
class Converged:
    """The node has no candidate slot left and its send slots did not change this frame."""

    t: float
    frame: int
    send_mask: int

    @property
    def send_slots(self) -> frozenset[int]:
        return frozenset(slots_of(self.send_mask))


@dataclass(frozen=True, slots=True)
class SyncAdjusted:
    """The frame start moved to follow ``parent`` (towards root ``root``)."""

    t: float
    shift_s: float
    parent: int
    root: int


@dataclass(frozen=True, slots=True)
class NeighborLost:
    """A neighbour was silent for ``silent_frames`` frames; its slots are free again."""

    t: float
    node: int
    #: Its send slots as we last heard them (bitmask).
    released_mask: int

    @property
    def released(self) -> frozenset[int]:
        return frozenset(slots_of(self.released_mask))


@dataclass(frozen=True, slots=True)
class BlockRejected:
    """A received block was malformed or inconsistent, and why."""

    t: float
    src: int
    reason: str


TdmaEvent = ScheduleChanged | Converged | SyncAdjusted | NeighborLost | BlockRejected


# --- configuration ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TdmaConfig:
    """Settings of one TDMA node; the defaults are the paper's simulation (3 ms slots)."""

    #: Slots per cycle = the largest node ID (§V-A).
    n_slots: int
    #: Slot duration, s (3 ms in the paper's simulation, 50 ms on its hardware).
    slot_s: float = 0.003
    #: A transmission starts this long after its slot does, so that clocks a little
    #: early or late still keep it inside the slot: at least the worst sync error.
    guard_s: float = 0.0002
    #: A neighbour silent for this many frames has left (§V-D).
    silent_frames: int = 3
    #: Frames without any change before the deadlock breaker takes all of cS (§V-C).
    deadlock_frames: int = 3
    contention: Contention = Contention.PRIORITY
    #: The fairness rule of §V-E.
    fairness: bool = True
    #: Largest block (the wire TLV carries at most 255 bytes).
    max_block: int = 255
    #: At most this many extra slots of cycle B per frame carry RELAY blocks instead of
    #: SYNC ones (how many do follows how many neighbour states changed).
    relay_slots: int = 8
    #: Frames a starting node only listens, to follow its neighbours' frame.
    listen_frames: int = 1

    def __post_init__(self) -> None:
        if not 1 <= self.n_slots <= MAX_SLOTS:
            raise ValueError(f"n_slots must be 1..{MAX_SLOTS}, got {self.n_slots}")
        if not (math.isfinite(self.slot_s) and self.slot_s > 0):
            raise ValueError(f"slot_s must be > 0, got {self.slot_s}")
        if not 0 <= self.guard_s < self.slot_s / 4:
            raise ValueError("guard_s must be >= 0 and less than a quarter of the slot")
        if self.silent_frames < 1 or self.deadlock_frames < 1 or self.listen_frames < 0:
            raise ValueError("silent_frames, deadlock_frames must be >= 1, listen_frames >= 0")
        if not 64 <= self.max_block <= 255:
            raise ValueError("max_block must be 64..255")
        if self.relay_slots < 0:
            raise ValueError("relay_slots must be >= 0")
        if 2 * self.n_slots * self.slot_s * 1e6 >= 0xFFFF_FFFF:
            raise ValueError("a frame must be shorter than 2^32 µs")

    @property
    def frame_s(self) -> float:
        """Frame duration: two cycles of n slots."""
        return 2 * self.n_slots * self.slot_s

    @property
    def join_offset_s(self) -> float:
        """Offset of a join beacon into its slot: the second half, after a guard."""
        return self.slot_s / 2 + self.guard_s


class Transmission(NamedTuple):
    """One planned transmission."""

    #: Local start time, s (the slot start plus the guard, or the join window).
    start: float
    slot: int
    cycle: Cycle
    kind: TxKind
    #: The node's frame count of the frame it belongs to.
    frame: int


# --- the node ---------------------------------------------------------------------------------


@dataclass(slots=True)
class _Neighbour:
    last_frame: int
    #: Latest (estimate of its frame start in our clock, root, hops, root_seq).
    sync: tuple[float, int, int, int] = (0.0, 0, 0, 0)
    #: Its latest neighbour list (bitmask), from its cycle-B block, and as a set.
    neighbours: int = 0
    members: frozenset[int] = frozenset()
    #: Whether its neighbour list has reached us yet.
    listed: bool = False
    #: Whether it asks us to relay its state (until its first list: yes).
    relay: bool = True
    #: Our last relayed generation of its state, and when (rotation).
    relayed_gen: int = -1
    relayed_frame: int = -1


@dataclass(slots=True)
class _Counters:
    received: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    sent: int = 0


def slot_hash(slot: int, node: int) -> int:
    """A fixed pseudo-random priority of ``node`` for ``slot``: splitmix64 of slot << 32 | node."""
    z = ((slot << 32 | node) + 0x9E3779B97F4A7C15) & 0xFFFF_FFFF_FFFF_FFFF
    z = ((z ^ z >> 30) * 0xBF58476D1CE4E5B9) & 0xFFFF_FFFF_FFFF_FFFF
    z = ((z ^ z >> 27) * 0x94D049BB133111EB) & 0xFFFF_FFFF_FFFF_FFFF
    return z ^ z >> 31


def _slot_hash_np(keys: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """:func:`slot_hash` of ``slot << 32 | node`` keys, vectorised (uint64 wraps like the mask)."""
    with np.errstate(over="ignore"):
        z = keys + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _newer(gen: int, old: int) -> bool:
    return 0 < (gen - old) & 0xFF < 128


class TdmaNode:
    """One node's TDMA scheduler (see the module docstring)."""

    def __init__(self, node_id: int, config: TdmaConfig, now: float) -> None:
        if not 1 <= node_id <= config.n_slots:
            raise ValueError(f"node_id must be 1..{config.n_slots} (own slot = ID), got {node_id}")
        self.node_id = node_id
        self.config = config
        self._n = config.n_slots
        #: Nodes within two hops (cached until a neighbour or a list changes).
        self._an2: frozenset[int] | None = None
        self._own_bit = 1 << node_id
        self._all = ((1 << (config.n_slots + 1)) - 1) & ~1
        self._frame_s = config.frame_s
        self._frame_start = now
        self._frame = -config.listen_frames
        self._sent_mask = self._own_bit  # send slots as broadcast this frame
        self._cs = 0
        self._cs_valid = False
        self._key = 0
        self._gen = 0
        self._hold = 0
        self._converged = False
        self._valid_since = 0
        self._allocated = False
        self._relay_plan = 0
        #: Neighbours we ask to relay our state: cover every 2-hop neighbour (OLSR's MPR).
        self._mpr = 0
        #: Neighbour states that changed during this frame (to size the relays).
        self._changed = 0
        self._nbrs: dict[int, _Neighbour] = {}
        self._states: dict[int, NodeState] = {}
        self._prev_an2: frozenset[int] = frozenset()
        self._still = 0
        self._signature: tuple[int, int] | None = None
        # Synchronisation: the root we follow, our hops to it, its frame count.
        self._root = node_id
        self._hops = 0
        self._root_seq = 0
        self._parent: int | None = None
        #: root -> (last seq seen, our frame when it last advanced)
        self._root_seen: dict[int, tuple[int, int]] = {}
        self._own_state = self._make_state()
        self._own_top = node_id
        self._events: list[TdmaEvent] = []
        self.counters = _Counters()

    # -- read-only views -----------------------------------------------------------------------

    @property
    def frame(self) -> int:
        """Our frame count: negative while listening, 0 for the first frame we transmit in."""
        return self._frame

    @property
    def frame_start(self) -> float:
        return self._frame_start

    @property
    def send_slots(self) -> frozenset[int]:
        """Slots we transmit in (both cycles); always holds our own slot."""
        return frozenset(slots_of(self._sent_mask))

    @property
    def send_mask(self) -> int:
        return self._sent_mask

    @property
    def candidate_slots(self) -> frozenset[int]:
        """cS: slots free within two hops that we may still take (empty before the first view)."""
        return frozenset(slots_of(self._cs)) if self._cs_valid else frozenset()

    @property
    def candidate_mask(self) -> int:
        return self._cs if self._cs_valid else 0

    @property
    def converged(self) -> bool:
        return self._converged

    @property
    def neighbours(self) -> frozenset[int]:
        return frozenset(self._nbrs)

    @property
    def root(self) -> int:
        return self._root

    @property
    def parent(self) -> int | None:
        return self._parent

    def view(self) -> dict[int, NodeState]:
        """The latest state heard of every node within two hops (ours included)."""
        out = {q: self._states[q] for q in self._two_hop() if q in self._states}
        out[self.node_id] = self._own_state
        return out

    def events(self) -> list[TdmaEvent]:
        """Take the events produced since the last call."""
        out, self._events = self._events, []
        return out

    # -- timer ---------------------------------------------------------------------------------

    def get_timer(self) -> float:
        """The next frame start (local time)."""
        return self._frame_start + self._frame_s

    def handle_timer(self, now: float) -> None:
        """Run every frame start that ``now`` has passed: sync, expiry, scheduling."""
        while now >= self._frame_start + self._frame_s:
            self._frame_start += self._frame_s
            self._frame += 1
            self._on_frame_start(self._frame_start)

    # -- transmissions -------------------------------------------------------------------------

    def transmissions(self, start: float, end: float) -> list[Transmission]:
        """Every planned transmission with a local start time in [start, end), in time order.

        Covers the current frame only (what was scheduled at its start); later frames
        are planned at their own start.
        """
        if self._frame < 0:
            return []
        cfg = self.config
        slot_s, n = cfg.slot_s, cfg.n_slots
        base = self._frame_start
        frame = self._frame
        me = self.node_id
        out: list[Transmission] = []
        beacon = self._joining()
        relays_left = self._relay_plan
        for cycle in (Cycle.A, Cycle.B):
            cycle_base = base + cycle * n * slot_s
            mask = self._sent_mask
            while mask:
                low = mask & -mask
                slot = low.bit_length() - 1
                mask ^= low
                slot_start = cycle_base + (slot - 1) * slot_s
                if slot == me:
                    kind = TxKind.OWN if cycle is Cycle.A else TxKind.RELAY
                elif cycle is Cycle.B and relays_left:
                    kind = TxKind.RELAY
                    relays_left -= 1
                else:
                    kind = TxKind.SYNC
                t = slot_start + cfg.guard_s
                if start <= t < end:
                    out.append(Transmission(t, slot, cycle, kind, frame))
                if slot == me and beacon:
                    t = slot_start + cfg.join_offset_s
                    if start <= t < end:
                        out.append(Transmission(t, slot, cycle, TxKind.BEACON, frame))
        out.sort()
        return out

    def next_transmission(self, now: float) -> Transmission | None:
        """The next planned transmission at or after ``now`` in the current frame, if any."""
        planned = self.transmissions(now, self._frame_start + self._frame_s)
        return planned[0] if planned else None

    def block(self, now: float, tx: Transmission | None = None) -> bytes:
        """The TDMA block for ``tx`` (default: the transmission planned at ``now``)."""
        return encode_block(self.block_value(now, tx))

    def block_value(self, now: float, tx: Transmission | None = None) -> TdmaBlock:
        """:meth:`block` before encoding (a simulator hands it to receivers as it is)."""
        if tx is None:
            tx = next((p for p in self.transmissions(now - 1e-9, now + 1e-9)), None)
            if tx is None:
                raise ValueError(f"no transmission planned at {now}")
        self.counters.sent += 1
        offset_us = round((tx.start - self._frame_start) * 1e6)
        head = (self.node_id, max(offset_us, 0), self._root, self._hops, self._root_seq & 0xFF)
        if tx.kind is TxKind.OWN or tx.kind is TxKind.BEACON:
            return TdmaBlock(BlockKind.OWN, *head, own=self._own_state, top=self._own_top)
        if tx.kind is TxKind.SYNC:
            return TdmaBlock(BlockKind.SYNC, *head, top=max(self.node_id, self._root))
        with_list = tx.slot == self.node_id
        return self._relay_block(head, with_list)

    # -- reception -----------------------------------------------------------------------------

    def receive(self, now: float, src: int, block: bytes | TdmaBlock) -> None:
        """A neighbour's block; ``now`` is the local time its transmission began.

        Malformed or inconsistent blocks are dropped with a :class:`BlockRejected`
        event and counted; nothing here raises on peer input. This runs once per
        reception: it only files what it heard, the work is done at the frame start.
        """
        self.counters.received += 1
        if type(block) is not TdmaBlock:
            try:
                block = decode_block(block)  # type: ignore[arg-type]
            except DecodeError as exc:
                self._reject(now, src, exc.reason)
                return
        assert isinstance(block, TdmaBlock)
        if block.sender != src or src == self.node_id:
            self._reject(now, src, "tdma-src-mismatch")
            return
        if (block.top or _top_of(block)) > self._n:
            self._reject(now, src, "tdma-bad-slot")
            return
        nb = self._nbrs.get(src)
        if nb is None:
            nb = self._nbrs[src] = _Neighbour(self._frame)
            self._an2 = None
        else:
            nb.last_frame = self._frame
        nb.sync = (now - block.offset_us * 1e-6, block.root, block.hops, block.root_seq)
        states = self._states
        own = block.own
        if own is not None:
            old = states.get(src)
            if old is None or old.gen != own.gen:
                states[src] = own
                if nb.relay:
                    self._changed += 1
            return
        listed = block.neighbours
        if listed is not None:
            nb.listed = True
            if listed != nb.neighbours:
                nb.neighbours = listed
                nb.members = frozenset(slots_of(listed))
                self._an2 = None
        if block.relays is not None:
            nb.relay = bool(block.relays >> self.node_id & 1)
        me = self.node_id
        for entry in block.entries:
            q = entry.node
            if q != me:
                old = states.get(q)
                if old is None or 0 < (entry.gen - old.gen) & 0xFF < 128:
                    states[q] = entry

    # -- internals: frame start ----------------------------------------------------------------

    def _reject(self, now: float, src: int, reason: str) -> None:
        rejected = self.counters.rejected
        rejected[reason] = rejected.get(reason, 0) + 1
        self._events.append(BlockRejected(now, src, reason))

    def _two_hop_mask(self) -> int:
        mask = 0
        for q, nb in self._nbrs.items():
            mask |= 1 << q | nb.neighbours
        return mask & ~self._own_bit

    def _two_hop(self) -> frozenset[int]:
        an2 = self._an2
        if an2 is None:
            members: set[int] = set(self._nbrs)
            for nb in self._nbrs.values():
                members |= nb.members
            members.discard(self.node_id)
            an2 = self._an2 = frozenset(members)
            self._mpr = self._select_relays()
        return an2

    def _joining(self) -> bool:
        """Whether to beacon: a neighbour uses our slot, or one has not listed us yet."""
        if not self._nbrs:
            return self._frame <= 0
        own = self._own_bit
        for q, nb in self._nbrs.items():
            if not nb.neighbours & own:
                return True
            state = self._states.get(q)
            if state is not None and state.extras & own:
                return True
        return False

    def _on_frame_start(self, now: float) -> None:
        cfg = self.config
        frame = self._frame
        self._expire(now, frame)
        self._sync(now, frame)
        if frame < 0:
            return
        me, own_bit = self.node_id, self._own_bit
        members = self._two_hop()
        states = self._states
        # Our state as broadcast last frame: every pairwise rule compares broadcast values.
        mine = self._sent_mask
        card = mine.bit_count()
        cs_prev = self._cs if self._cs_valid else None
        busy = 0
        released = 0
        sig = 0
        known: list[tuple[int, int, int, int]] = []  # (node, cS, card, key) with a known cS
        unknown = 0
        extras = mine & ~own_bit
        for q in members:
            low = 1 << q
            state = states.get(q)
            if state is None:
                sq = low
                sig ^= q * 0x9E3779B1
                unknown += 1
            else:
                sq = state.extras | low
                sig ^= (q * 0x9E3779B1) ^ (state.gen << 20)
                if state.flags & 3 == FLAG_CS_VALID:
                    known.append((q, state.candidates, sq.bit_count(), state.key))
                else:
                    unknown += 1
            busy |= sq
            clash = extras & sq
            if clash:
                # Eq. (1): their own slot always goes back to them; otherwise the node
                # with more send slots (the lower ID on a tie) releases.
                cq = sq.bit_count()
                if card > cq or (card == cq and me < q):
                    released |= clash
                elif clash & low:
                    released |= low
        mine &= ~released
        take = 0
        fresh = self._all & ~busy & ~mine & ~released & ~self._hold
        if frame == 0:
            pass  # our own slot is announced first; cS means something from frame 1
        elif cs_prev is None:
            if not members:
                take = fresh  # alone: nobody to share with
        elif unknown and not self._allocated:
            # First allocation, and some 2-hop neighbours' cS have not reached us: take
            # only the slots whose hash priority beats every node within two hops (it
            # needs their IDs only).
            take = self._hash_take(cs_prev & fresh, members)
            self._allocated = True
        else:
            self._allocated = True
            take = self._allocate(cs_prev, card, known) & fresh
            signature = (cs_prev, sig)
            if cs_prev and not take and signature == self._signature:
                self._still += 1
                if self._still >= cfg.deadlock_frames:
                    take = fresh
                    self._still = 0
            else:
                self._still = 0
            self._signature = signature
        mine |= take
        if cfg.fairness and members and not members <= self._prev_an2:
            size = len(members)
            if mine.bit_count() > 2 * cfg.n_slots / size:
                keep = max(1, cfg.n_slots // size)
                kept = own_bit
                others = mine & ~own_bit
                while others and kept.bit_count() < keep:
                    low = others & -others
                    kept |= low
                    others ^= low
                released |= others
                mine = kept
        self._prev_an2 = members
        self._hold = released
        new_cs = self._all & ~busy & ~mine & ~released
        if new_cs != self._cs or not self._cs_valid:
            self._key = self._compute_key(new_cs, known)
        self._cs = new_cs
        if frame >= 1 and not self._cs_valid:
            self._cs_valid = True
            self._valid_since = frame
        self._relay_plan = self._plan_relays()
        old = self._sent_mask
        self._sent_mask = mine
        self._refresh_state()
        if mine != old:
            self._converged = False
            self._events.append(
                ScheduleChanged(now, frame, mine, new_cs, mine & ~old, old & ~mine)
            )  # fmt: skip
        elif not new_cs and not self._converged:
            self._converged = True
            self._events.append(Converged(now, frame, mine))

    def _mpr_ready(self) -> bool:
        """Whether every neighbour's list has arrived, so that our relay choice is complete
        (until then we name no relays, and every neighbour relays our state)."""
        return bool(self._nbrs) and all(nb.listed for nb in self._nbrs.values())

    def _select_relays(self) -> int:
        """Neighbours that together reach every 2-hop neighbour (greedy, as OLSR's MPR)."""
        nbrs = self._nbrs
        first = 0
        for q in nbrs:
            first |= 1 << q
        uncovered = 0
        for nb in nbrs.values():
            uncovered |= nb.neighbours
        uncovered &= ~first & ~self._own_bit
        chosen = 0
        while uncovered:
            best, gain = 0, 0
            for q, nb in nbrs.items():
                g = (nb.neighbours & uncovered).bit_count()
                if g > gain or (g == gain and g and q < best):
                    best, gain = q, g
            if not gain:
                break
            chosen |= 1 << best
            uncovered &= ~nbrs[best].neighbours
        return chosen

    def _hash_take(self, cs: int, members: frozenset[int]) -> int:
        """The slots of ``cs`` for which our :func:`slot_hash` beats every node in ``members``."""
        if not cs:
            return 0
        slots = np.array(slots_of(cs), dtype=np.uint64)
        others = np.array(sorted(members), dtype=np.uint64)
        mine = _slot_hash_np(slots << np.uint64(32) | np.uint64(self.node_id))
        if len(others):
            best = _slot_hash_np(slots[:, None] << np.uint64(32) | others[None, :]).max(axis=1)
            won = slots[mine > best]
        else:
            won = slots
        take = 0
        for s in won.tolist():
            take |= 1 << s
        return take

    def _plan_relays(self) -> int:
        """Extra slots to carry RELAY blocks this frame: room for every state we relay that
        changed since we last sent it, and for as many again as changed last frame."""
        changed, self._changed = self._changed, 0
        cap = self.config.relay_slots
        if not cap:
            return 0
        pending = chosen = size = 0
        for q, nb in self._nbrs.items():
            state = self._states.get(q)
            if state is None or not nb.relay:
                continue
            chosen += 1
            if nb.relayed_gen != state.gen:
                pending += 1
            size += _STATE.size + encoded_set_size(state.candidates)
            size += encoded_set_size(state.extras)
        need = min(chosen, pending + changed)
        if not need:
            return 0
        per_block = self.config.max_block - HEADER_SIZE - 2
        blocks = math.ceil(need * size / chosen / per_block)
        return min(cap, blocks)

    def _allocate(self, cs: int, card: int, known: list[tuple[int, int, int, int]]) -> int:
        """Algorithm 1 on broadcast values: the slots we take this frame (before busy)."""
        return allocate(self.node_id, cs, card, self._key, known, self.config.contention)

    def _compute_key(self, cs: int, known: list[tuple[int, int, int, int]]) -> int:
        return contention_key(cs, (cq for _, cq, _, _ in known))

    def _make_state(self) -> NodeState:
        flags = FLAG_CS_VALID if self._cs_valid else 0
        if self._frame >= 0 and self._joining():
            flags |= FLAG_JOINING
        return NodeState(self.node_id, self._gen, flags, self._key,
                         self._cs if self._cs_valid else 0,
                         self._sent_mask & ~self._own_bit)  # fmt: skip

    def _refresh_state(self) -> None:
        state = self._make_state()
        old = self._own_state
        if state[2:] != old[2:]:
            self._gen = (self._gen + 1) & 0xFF
            state = state._replace(gen=self._gen)
        self._own_state = state = self._fit(state)
        self._own_top = max(self.node_id, (state.candidates | state.extras).bit_length() - 1)

    def _fit(self, state: NodeState) -> NodeState:
        """``state`` with cS left out when the OWN block would exceed max_block."""
        size = HEADER_SIZE + 4 + encoded_set_size(state.candidates) + encoded_set_size(state.extras)
        if size <= self.config.max_block:
            return state
        return state._replace(flags=state.flags | FLAG_CS_OMITTED, candidates=0)

    def _expire(self, now: float, frame: int) -> None:
        limit = self.config.silent_frames
        gone = [q for q, nb in self._nbrs.items() if frame - nb.last_frame > limit]
        for q in gone:
            del self._nbrs[q]
            state = self._states.get(q)
            released = state.send_mask if state is not None else 1 << q
            self._events.append(NeighborLost(now, q, released))
        if gone:
            self._an2 = None
        keep = self._two_hop()
        if len(self._states) > len(keep):
            for q in [q for q in self._states if q not in keep]:
                del self._states[q]

    def _sync(self, now: float, frame: int) -> None:
        """Follow the neighbour leading to the lowest fresh root (module docstring)."""
        me = self.node_id
        limit = self.config.silent_frames
        seen = self._root_seen
        best: tuple[int, int, int] = (me, 0, me)
        for q, nb in self._nbrs.items():
            if frame - nb.last_frame > 1:
                continue
            _, root, hops, seq = nb.sync
            last = seen.get(root)
            if last is None or _newer(seq, last[0]):
                seen[root] = (seq, frame)
            elif frame - last[1] > limit:
                continue  # that root stopped counting: gone
            if root == me:
                continue  # a loop back to us
            if hops >= _MAX_HOPS:
                continue  # no room to count one more hop: a loop counting up, or a lie
            candidate = (root, hops + 1, q)
            if candidate < best:
                best = candidate
        root, hops, via = best
        if via == me:
            self._root, self._hops, self._parent = me, 0, None
            self._root_seq = (self._root_seq + 1) & 0xFF
            return
        start, _, _, seq = self._nbrs[via].sync
        self._root, self._hops, self._parent, self._root_seq = root, hops, via, seq
        frame_s = self._frame_s
        shift = (start - self._frame_start) % frame_s
        if shift > frame_s / 2:
            shift -= frame_s
        if abs(shift) > _SYNC_DEADBAND_S:
            self._frame_start += shift
            self._events.append(SyncAdjusted(now, shift, via, root))

    def _relay_block(self, head: tuple[int, int, int, int, int], with_list: bool) -> TdmaBlock:
        """A RELAY block: neighbours' states, changed ones first, then the least recently sent."""
        budget = self.config.max_block - HEADER_SIZE - 2
        neighbours: int | None = None
        if with_list:
            neighbours = 0
            for q in self._nbrs:
                neighbours |= 1 << q
            self._two_hop()  # brings the relay choice up to the lists heard so far
            budget -= encoded_set_size(neighbours) + encoded_set_size(self._mpr)
        order = sorted(
            (
                (nb.relayed_gen == state.gen, nb.relayed_frame, q)
                for q, nb in self._nbrs.items()
                if nb.relay and (state := self._states.get(q)) is not None
            )
        )
        entries = []
        frame = self._frame
        room = budget  # what an entry may use in a block holding nothing else
        for _, _, q in order:
            state = self._states[q]
            extras = encoded_set_size(state.extras)
            size = (
                _STATE.size
                + extras
                + (encoded_set_size(state.candidates) if state.flags & FLAG_CS_OMITTED == 0 else 1)
            )
            if size > budget:
                if size <= room or _STATE.size + 1 + extras > budget:
                    continue
                # Too big for any block: carry it without cS.
                state = state._replace(flags=state.flags | FLAG_CS_OMITTED, candidates=0)
                size = _STATE.size + 1 + extras
            budget -= size
            entries.append(state)
            nb = self._nbrs[q]
            nb.relayed_gen, nb.relayed_frame = state.gen, frame
            if len(entries) == 255:
                break
        block = TdmaBlock(
            BlockKind.RELAY,
            *head,
            neighbours=neighbours,
            relays=self._mpr if with_list and self._mpr_ready() else None,
            entries=tuple(entries),
        )
        return replace(block, top=_top_of(block))
