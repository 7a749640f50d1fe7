"""The TDMA node: frame timing, Eq. (1), fairness, deadlock breaker, departure, joins, sync."""

from __future__ import annotations

import pytest

from swarmd.mac.tdma import (
    FLAG_CS_VALID,
    BlockKind,
    Contention,
    Converged,
    Cycle,
    NeighborLost,
    NodeState,
    ScheduleChanged,
    SyncAdjusted,
    TdmaBlock,
    TdmaConfig,
    TdmaNode,
    TxKind,
    decode_block,
    encode_block,
    mask_of,
)


def state(node: int, extras: set[int] = frozenset(), cs: set[int] = frozenset()) -> NodeState:  # type: ignore[assignment]
    return NodeState(
        node, len(extras) + 7 * len(cs), FLAG_CS_VALID, 0, mask_of(cs), mask_of(extras)
    )


def hear(
    node: TdmaNode,
    peer: NodeState,
    *,
    neighbours: set[int] | None = None,
    root: int | None = None,
    frame_shift: float = 0.0,
) -> None:
    """Deliver ``peer``'s OWN block (and a neighbour list) in the node's current frame.

    ``frame_shift``: how much later than the node's the peer's frame starts.
    """
    t = node.frame_start + 0.02
    offset = round((t - node.frame_start - frame_shift) * 1e6)
    sync = (peer.node, offset, root or node.node_id, 0, 0)
    node.receive(t, peer.node, encode_block(TdmaBlock(BlockKind.OWN, *sync, own=peer)))
    if neighbours is not None:
        relay = TdmaBlock(
            BlockKind.RELAY, *sync, neighbours=mask_of(neighbours), relays=mask_of(neighbours)
        )
        node.receive(t, peer.node, encode_block(relay))


def next_frame(node: TdmaNode) -> None:
    node.handle_timer(node.get_timer())


def start(node_id: int, n: int, **kw: object) -> TdmaNode:
    """A node after its listening frame, at the start of frame 0."""
    node = TdmaNode(node_id, TdmaConfig(n_slots=n, **kw), 0.0)  # type: ignore[arg-type]
    next_frame(node)
    assert node.frame == 0
    return node


def test_frame_timing_and_transmissions() -> None:
    config = TdmaConfig(n_slots=4, slot_s=0.003, guard_s=0.0002)
    node = TdmaNode(2, config, 0.0)
    assert node.get_timer() == pytest.approx(0.024)  # one listening frame of 2 x 4 slots
    assert node.transmissions(0.0, 1.0) == []
    next_frame(node)
    fs = node.frame_start
    plan = node.transmissions(fs, fs + config.frame_s)
    # Own slot 2 in both cycles, plus join beacons (nobody has acknowledged us yet).
    assert [(tx.slot, tx.cycle, tx.kind) for tx in plan] == [
        (2, Cycle.A, TxKind.OWN),
        (2, Cycle.A, TxKind.BEACON),
        (2, Cycle.B, TxKind.RELAY),
        (2, Cycle.B, TxKind.BEACON),
    ]
    assert [tx.start - fs for tx in plan] == pytest.approx([0.0032, 0.0047, 0.0152, 0.0167])
    tx = node.next_transmission(fs + 0.004)
    assert tx is not None and tx.kind is TxKind.BEACON
    block = decode_block(node.block(tx.start, tx))
    assert block.kind is BlockKind.OWN and block.offset_us == 4700 and block.sender == 2


def test_alone_takes_every_slot_and_converges() -> None:
    node = start(3, 6)
    next_frame(node)  # frame 1: nobody heard during frame 0
    assert node.send_slots == frozenset(range(1, 7))
    events = node.events()
    assert any(isinstance(e, ScheduleChanged) for e in events)
    next_frame(node)
    assert node.candidate_slots == frozenset()
    assert any(isinstance(e, Converged) for e in node.events())


def test_eq1_conflicts_and_own_slots() -> None:
    """Their own slot goes back to them; otherwise more send slots releases."""
    node = start(2, 6)
    next_frame(node)
    assert node.send_slots == frozenset(range(1, 7))
    hear(node, state(5), neighbours={2})
    hear(node, state(6, extras={1}), neighbours={2})
    next_frame(node)
    assert node.send_slots == {2, 3, 4}


def test_eq1_equal_sizes_lower_id_releases() -> None:
    a = start(2, 4)
    next_frame(a)  # alone: 1..4
    hear(a, state(1), neighbours={2})
    hear(a, state(4), neighbours={2})
    next_frame(a)  # gives 1 and 4 back to their owners
    assert a.send_slots == {2, 3}
    hear(a, state(1), neighbours={2})
    hear(a, state(4, extras={3}), neighbours={2})
    next_frame(a)  # {2,3} against {4,3}: same size, 2 < 4 releases
    assert a.send_slots == {2}


def test_eq1_equal_sizes_higher_id_keeps() -> None:
    a = start(2, 3)
    next_frame(a)  # alone: 1..3
    hear(a, state(1), neighbours={2})
    next_frame(a)
    assert a.send_slots == {2, 3}
    hear(a, state(1, extras={3}), neighbours={2})
    next_frame(a)  # {2,3} against {1,3}: same size, 2 > 1 keeps
    assert a.send_slots == {2, 3}


def test_siblings_with_one_shared_slot() -> None:
    b = TdmaNode(2, TdmaConfig(n_slots=4), 0.0)
    next_frame(b)
    hear(b, state(4, extras={1}, cs={3}), neighbours={2})
    next_frame(b)  # frame 1: cS = {3}
    assert b.candidate_slots == {3}
    hear(b, state(4, extras={1}, cs={3}), neighbours={2})
    next_frame(b)  # frame 2: siblings; the rank-0 slot goes to the higher ID (4)
    assert b.send_slots == {2}


def test_fairness_on_a_growing_neighbourhood() -> None:
    node = start(2, 12)
    next_frame(node)
    assert len(node.send_slots) == 12
    for q in (5, 7, 9):
        hear(node, state(q), neighbours={2})
    next_frame(node)
    # 9 slots left after giving back 5, 7, 9 > 2 * 12 / 3: keep own + lowest, 4 in all.
    assert node.send_slots == {1, 2, 3, 4}
    # The released slots are not our candidates in the frame they were released.
    assert not node.candidate_slots & {6, 8, 10, 11, 12}


def test_deadlock_breaker_paper_mode() -> None:
    """cS {1,2} against incomparable {2,4} and {1,3}: nothing to take until the breaker."""
    node = start(5, 5, contention=Contention.PAPER)
    took_at = None
    for frame in range(1, 9):
        hear(node, state(3, cs={2, 4}), neighbours={5})
        hear(node, state(4, cs={1, 3}), neighbours={5})
        next_frame(node)
        assert node.frame == frame
        if frame >= 1 and took_at is None and node.send_slots != {5}:
            took_at = frame
    # Frame 1 computes cS, frames 2-4 see the same view with nothing to take, frame 5
    # (the third unchanged frame after the first try) takes all of cS.
    assert took_at == 5
    assert node.send_slots == {1, 2, 5}


def test_departed_neighbour_slots_are_released() -> None:
    node = start(2, 6)
    peer = state(3, extras={4, 5})
    hear(node, peer, neighbours={2})
    next_frame(node)  # frame 1
    hear(node, peer, neighbours={2})
    next_frame(node)  # frame 2: takes 1 and 6
    assert node.send_slots == {1, 2, 6}
    lost = []
    for _ in range(6):
        next_frame(node)
        lost += [e for e in node.events() if isinstance(e, NeighborLost)]
    assert [(e.node, e.released) for e in lost] == [(3, {3, 4, 5})]
    assert lost[0].t == pytest.approx(node.frame_start - 2 * node.config.frame_s, abs=0.2)
    assert node.send_slots == frozenset(range(1, 7))


def test_joining_node_beacons_while_its_slot_is_used() -> None:
    node = start(7, 8)
    hear(node, state(2, extras={7}), neighbours={7})
    next_frame(node)
    fs = node.frame_start
    kinds = [(tx.slot, tx.kind) for tx in node.transmissions(fs, fs + node.config.frame_s)]
    assert (7, TxKind.BEACON) in kinds
    # Once the slot is free and the neighbour lists us, the beacons stop.
    hear(node, state(2), neighbours={7})
    next_frame(node)
    fs = node.frame_start
    kinds = [tx.kind for tx in node.transmissions(fs, fs + node.config.frame_s)]
    assert TxKind.BEACON not in kinds


def test_sync_follows_the_lowest_root() -> None:
    node = start(5, 10)
    hear(node, state(2), neighbours={5}, root=2, frame_shift=0.0123)
    before = node.frame_start
    next_frame(node)
    adjusted = [e for e in node.events() if isinstance(e, SyncAdjusted)]
    assert len(adjusted) == 1
    assert adjusted[0].shift_s == pytest.approx(0.0123, abs=2e-6)
    assert (adjusted[0].parent, adjusted[0].root) == (2, 2)
    assert node.frame_start - before == pytest.approx(node.config.frame_s + 0.0123, abs=2e-6)
    assert (node.root, node.parent) == (2, 2)
    # A neighbour advertising a higher root is not followed.
    other = start(3, 10)
    hear(other, state(8), neighbours={3}, root=8, frame_shift=0.01)
    next_frame(other)
    assert other.root == 3 and other.parent is None
    assert not [e for e in other.events() if isinstance(e, SyncAdjusted)]


def test_a_root_255_hops_away_is_not_followed() -> None:
    """Following it would count 256 hops, which no block can carry: every later TX would fail."""
    node = start(5, 8)
    for _ in range(4):
        t = node.frame_start + 0.001
        node.receive(t, 3, encode_block(TdmaBlock(BlockKind.SYNC, 3, 0, 1, 255, 7)))
        next_frame(node)
    assert (node.root, node.parent) == (5, None)
    fs = node.frame_start
    for tx in node.transmissions(fs, fs + node.config.frame_s):
        assert decode_block(node.block(tx.start, tx)).hops == 0
    # One hop less fits, and is followed.
    closer = TdmaBlock(BlockKind.SYNC, 3, 0, 1, 254, 8)
    node.receive(node.frame_start + 0.001, 3, encode_block(closer))
    next_frame(node)
    assert (node.root, node.parent) == (1, 3)
    fs = node.frame_start
    assert {decode_block(node.block(tx.start, tx)).hops
            for tx in node.transmissions(fs, fs + node.config.frame_s)} == {255}  # fmt: skip


def test_bad_config() -> None:
    with pytest.raises(ValueError):
        TdmaConfig(n_slots=0)
    with pytest.raises(ValueError):
        TdmaConfig(n_slots=10, guard_s=0.001)  # a quarter of 3 ms is the limit
    with pytest.raises(ValueError):
        TdmaNode(11, TdmaConfig(n_slots=10), 0.0)
