"""The zenoh medium backend against a real world on loopback (and a fake session for edge cases)."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
import zenoh

from swarmd.api import key, world_key
from swarmd.backends.base import (
    BackendState,
    RxFrame,
    StateChanged,
    TxDone,
    load_backend,
)
from swarmd.backends.medium_wire import encode_air, encode_tx
from swarmd.backends.zenoh_medium import ZenohMediumBackend, _AirTap
from swarmd.config import WorldConfig, ZenohSection, zenoh_config
from swarmd.mac import wire
from swarmd.mac.dstwr import SPEED_OF_LIGHT, TS_MASK
from swarmd.mac.events import DistanceMeasured
from swarmd.mac.ranging import SwarmRanging
from swarmd.sim.clock import TICKS_PER_S
from swarmd.world import World
from tests.backends import (
    VirtualSwarm,
    clients,
    drain,
    free_port,
    next_event,
    router,
    virtual_swarm,
    wait_for,
)

MS = TICKS_PER_S // 1000


def signed(delta: int) -> int:
    return ((delta + (1 << 39)) & TS_MASK) - (1 << 39)


# --- configuration and edge cases without a network --------------------------------------------


class _Entity:
    def __init__(self) -> None:
        self.puts: list[bytes] = []
        self.undeclared = 0

    def put(self, payload: bytes) -> None:
        self.puts.append(payload)

    def undeclare(self) -> None:
        self.undeclared += 1


class _FakeSession:
    """Just enough of a zenoh session to declare things; nothing ever arrives."""

    def __init__(self) -> None:
        self.entities: list[_Entity] = []

    def _new(self, *args: Any, **kwargs: Any) -> _Entity:
        entity = _Entity()
        self.entities.append(entity)
        return entity

    declare_publisher = declare_subscriber = declare_token = _new

    def liveliness(self) -> _FakeSession:
        return self


def test_registry_and_options() -> None:
    assert load_backend("zenoh") is ZenohMediumBackend
    with pytest.raises(ValueError, match="'colour'"):
        ZenohMediumBackend({"colour": 1}, swarm="t", address=1, session=None)
    for bad in ({"latency_s": -1}, {"latency_s": "1"}, {"max_queue": 1.5}, {"tx_timeout_s": 0}):
        with pytest.raises(ValueError, match=r"backends\.zenoh"):
            ZenohMediumBackend(bad, swarm="t", address=1, session=None)
    with pytest.raises(ValueError, match="address"):
        ZenohMediumBackend({}, swarm="t", address=255, session=None)
    b = ZenohMediumBackend({"latency_s": 0, "max_queue": 5}, swarm="t", address=1, session=None)
    assert b.name == "zenoh" and b.health.state is BackendState.CONNECTING
    assert b.radio_time() is None


async def test_down_timeout_overflow_and_close_with_a_fake_session() -> None:
    session = _FakeSession()
    b = ZenohMediumBackend({"tx_timeout_s": 0.01, "max_queue": 3}, swarm="t", address=1,
                           session=session)  # fmt: skip
    with pytest.raises(RuntimeError):
        b.transmit(b"x")  # not started
    await b.start()
    assert b.transmit(b"x") == 1  # the world was never seen
    assert b.events.get_nowait() == TxDone(1, None, "backend-down")
    b._on_world(True)
    assert b.events.get_nowait() == StateChanged(BackendState.UP, "world alive")
    with pytest.raises(ValueError):
        b.transmit(b"")  # a local misuse raises; no handle is used up
    assert b.transmit(b"y") == 2
    assert session.entities[0].puts  # the TX request went out
    assert await next_event(b, TxDone) == TxDone(2, None, "timeout")  # nobody answered
    assert b.health.tx_failed == {"backend-down": 1, "timeout": 1}
    # Past max_queue, received frames are dropped and counted; TX outcomes never are.
    for i in range(5):
        b._emit(RxFrame(bytes([i]), i))
    for handle in range(10, 15):
        b._fail(handle, "busy")
    events = drain(b)
    assert [e.data for e in events if isinstance(e, RxFrame)] == [b"\x00", b"\x01", b"\x02"]
    assert [e.handle for e in events if isinstance(e, TxDone)] == [10, 11, 12, 13, 14]
    assert b.health.dropped["queue-overflow"] == 2
    await b.close()
    await b.close()  # idempotent
    assert all(e.undeclared == 1 for e in session.entities)
    assert id(session) not in _AirTap._by_session  # the last backend of the session took it
    assert b.health.dropped == {"queue-overflow": 2}


# --- against a world -------------------------------------------------------------------------


async def test_each_tx_is_one_air_message_txdone_and_rx_everywhere_else() -> None:
    async with virtual_swarm((1, 2, 3)) as sw:
        seen: list[str] = []
        probe = sw.sessions[1].declare_subscriber(
            world_key("t", "medium/air/**"), lambda s: seen.append(str(s.key_expr))
        )
        try:
            world, b = sw.world, sw.backends
            handle = b[1].transmit(b"hello")
            done = await next_event(b[1], TxDone)
            assert done.handle == handle and done.status == "ok" and done.tx_ts is not None
            start = world.clock(1).true_time_of(done.tx_ts, near_true_time=world.now())
            for addr in (2, 3):
                rx = await next_event(b[addr], RxFrame)
                assert rx.data == b"hello"
                d = math.dist(world.position(1), world.position(addr))
                ideal = world.clock(addr).ticks_at(start + d / SPEED_OF_LIGHT)
                assert abs(signed(rx.rx_ts - ideal)) < 0.5 / (SPEED_OF_LIGHT / TICKS_PER_S)
                power = world.medium.channel.rx_power_dbm(d)
                assert rx.quality.rx_power_dbm == pytest.approx(power, abs=0.006)
                assert rx.quality.fp_power_dbm == rx.quality.rx_power_dbm
                assert b[addr].health.rx_frames == 1
            await asyncio.sleep(0.05)
            assert seen == ["swarmd/t/world/medium/air"]  # one bundle
            assert drain(b[1]) == []  # no RxFrame of our own frame
            assert b[1].health.tx_done == b[1].health.tx_requested == 1
            stats = world.stats
            assert stats["requests"] == stats["transmitted"] == 1
            assert stats["deliveries"] == 2 and stats["members"] == [1, 2, 3]
            # Every node now has a radio clock estimate (precision: see the next test).
            for addr in (1, 2, 3):
                estimate = b[addr].radio_time()
                assert estimate is not None
                assert abs(signed(estimate - world.radio_time(addr))) < 20 * MS
            # Handles are distinct and each TxDone names its own.
            handles = [b[2].transmit(bytes([i])) for i in range(3)]
            got = [(await next_event(b[2], TxDone)).handle for _ in handles]
            assert sorted(got) == handles
        finally:
            probe.undeclare()


async def test_radio_time_tracks_the_worlds_clock() -> None:
    """The estimate keeps the least-delayed of recent samples, so a few frames suffice.

    On an idle host it is good to a millisecond; the bound here leaves room for a
    loaded one (zenoh's delivery delays every sample then), while still catching a
    wrong clock, which would be off by far more.
    """
    async with virtual_swarm((1, 2)) as sw:
        for _ in range(15):
            for a in (1, 2):
                sw.backends[a].transmit(b"tick")
                await next_event(sw.backends[a], TxDone)
            await asyncio.sleep(0.005)
        for a in (1, 2):
            errors = []
            for _ in range(5):
                estimate = sw.backends[a].radio_time()
                assert estimate is not None
                errors.append(signed(estimate - sw.world.radio_time(a)) / MS)
                await asyncio.sleep(0.01)
            assert max(abs(e) for e in errors) < 25.0, errors


async def _exchange(sw: VirtualSwarm, cores: dict[int, SwarmRanging], sender: int) -> None:
    """One ranging message of ``sender`` through the world to every other core."""
    loop = asyncio.get_running_loop()
    msg = cores[sender].build_message(loop.time())
    sw.backends[sender].transmit(wire.encode(msg))
    done = await next_event(sw.backends[sender], TxDone)
    assert done.status == "ok" and done.tx_ts is not None
    cores[sender].tx_done(msg.seq, done.tx_ts, loop.time())
    for addr, core in cores.items():
        if addr != sender:
            rx = await next_event(sw.backends[addr], RxFrame)
            core.receive_frame(rx.data, rx.rx_ts, loop.time())


async def test_ranging_through_the_world_matches_the_truth() -> None:
    async with virtual_swarm((1, 2, 3)) as sw:
        cores = {a: SwarmRanging(a) for a in sw.backends}
        distances: list[tuple[int, DistanceMeasured]] = []
        for _ in range(6):
            for sender in cores:
                await _exchange(sw, cores, sender)
                await asyncio.sleep(0.003)
            for addr, core in cores.items():
                distances += [(addr, e) for e in core.events() if isinstance(e, DistanceMeasured)]
        pairs = {(a, e.peer) for a, e in distances}
        assert pairs == {(a, p) for a in cores for p in cores if a != p}
        for addr, e in distances:
            truth = math.dist(sw.world.position(addr), sw.world.position(e.peer))
            assert abs(e.distance_m - truth) < 0.3, (addr, e.peer, e.distance_m, truth)


async def test_delayed_tx_lands_at_the_requested_time_and_a_past_one_is_late() -> None:
    async with virtual_swarm((1, 2)) as sw:
        world, b = sw.world, sw.backends
        b[1].transmit(b"sync")  # one immediate frame gives the clock estimate
        await next_event(b[1], TxDone)
        await next_event(b[2], RxFrame)
        now = b[1].radio_time()
        assert now is not None
        at = (now + 20 * MS) & TS_MASK
        handle = b[1].transmit(b"on time", at_ts=at)
        done = await next_event(b[1], TxDone)
        assert done == TxDone(handle, at, "ok")
        rx = await next_event(b[2], RxFrame)
        start = world.clock(1).true_time_of(at, near_true_time=world.now())
        d = math.dist(world.position(1), world.position(2))
        ideal = world.clock(2).ticks_at(start + d / SPEED_OF_LIGHT)
        assert rx.data == b"on time" and abs(signed(rx.rx_ts - ideal)) < 200
        late = b[1].transmit(b"too late", at_ts=(now - 50 * MS) & TS_MASK)
        assert await next_event(b[1], TxDone) == TxDone(late, None, "late")
        await asyncio.sleep(0.03)
        assert drain(b[2]) == []
        assert world.stats["late"] == 1 and b[1].health.tx_failed == {"late": 1}


async def test_an_immediate_tx_goes_on_air_a_lead_after_it_was_asked_for() -> None:
    """Soft delayed TX: on air ``tx_lead_s`` after ``transmit`` in the node's clock; a soft
    instant that has passed (a request stuck on the way) is sent at once, not refused."""
    async with virtual_swarm((1, 2)) as sw:
        b = sw.backends
        b[1].transmit(b"sync")
        await next_event(b[1], TxDone)
        await next_event(b[2], RxFrame)
        for _ in range(3):
            asked = b[1].radio_time()
            assert asked is not None
            b[1].transmit(b"immediate")
            done = await next_event(b[1], TxDone)
            assert done.status == "ok" and done.tx_ts is not None
            lead_ms = signed(done.tx_ts - asked) / MS
            # tx_lead_s = 5 ms, plus the estimate's error (1 ms idle, more on a loaded host).
            assert 1.0 < lead_ms < 30.0, lead_ms
            await next_event(b[2], RxFrame)
        assert sw.world.stats["soft_moved"] == 0
        # A soft request whose instant passed long ago: sent anyway.
        now = b[1].radio_time()
        assert now is not None
        sw.sessions[1].put(
            world_key("t", "medium/tx/1"), encode_tx(99, b"stuck", (now - 50 * MS) & TS_MASK,
                                                     soft=True)
        )  # fmt: skip
        assert (await next_event(b[2], RxFrame)).data == b"stuck"
        assert sw.world.stats["soft_moved"] == 1 and sw.world.stats["late"] == 0


async def test_a_node_that_leaves_stops_receiving_and_one_that_sends_joins() -> None:
    async with virtual_swarm((1, 2, 3)) as sw:
        world, b = sw.world, sw.backends
        sw.undeclare_token(3)
        await wait_for(lambda: world.members == (1, 2), what="node 3 gone")
        b[1].transmit(b"without 3")
        await next_event(b[2], RxFrame)
        await asyncio.sleep(0.03)
        assert drain(b[3]) == []
        # A node without a token that transmits is accepted, and then receives again.
        b[3].transmit(b"me again")
        assert (await next_event(b[3], TxDone)).status == "ok"
        assert (await next_event(b[1], RxFrame)).data == b"me again"
        assert world.members == (1, 2, 3)
        b[2].transmit(b"to all")
        assert (await next_event(b[3], RxFrame)).data == b"to all"
        assert world.stats["left"] == 1


async def test_world_restart_is_down_then_up_and_the_clock_runs_on() -> None:
    async with virtual_swarm((1, 2)) as sw:
        b = sw.backends
        b[1].transmit(b"before")
        before = await next_event(b[1], TxDone)
        assert before.tx_ts is not None
        drift = sw.world.clock(1).drift_ppm
        await sw.world.close()
        assert await next_event(b[1], StateChanged) == StateChanged(BackendState.DOWN, "world gone")
        handle = b[1].transmit(b"nobody there")
        assert b[1].events.get_nowait() == TxDone(handle, None, "backend-down")
        sw.world = World(sw.config)
        await sw.world.start()
        # Node 1 has seen its DOWN already; node 2 sees both now.
        for addr, expected in ((1, ["up"]), (2, ["down", "up"])):
            states = [(await next_event(b[addr], StateChanged)).state for _ in expected]
            assert states == expected
            assert b[addr].health.reconnects == 1
        b[1].transmit(b"after")
        after = await next_event(b[1], TxDone)
        assert after.status == "ok" and after.tx_ts is not None
        assert (await next_event(b[2], RxFrame)).data == b"after"
        # Same seed, same radio clocks, and they kept running through the restart.
        assert sw.world.clock(1).drift_ppm == drift
        estimate = b[1].radio_time()
        assert estimate is not None  # a jump would be anything in the 17 s wrap
        assert abs(signed(estimate - sw.world.radio_time(1))) < 20 * MS
        assert b[1].health.tx_failed == {"backend-down": 1}


async def test_malformed_and_stray_medium_messages_are_counted_not_raised() -> None:
    async with virtual_swarm((1,)) as sw:
        b = sw.backends[1]
        session = sw.sessions[1]

        def put(payload: bytes) -> None:
            session.put(world_key("t", "medium/air"), payload)

        for_us = encode_air(9, 1, "ok", 5, b"for 1", [(1, 5, None, None)])
        put(b"")
        put(b"\x01\x01" + bytes(30))  # a TX request on the air key
        put(encode_air(9, 1, "ok", 5, b"x")[:-1] + b"")  # truncated frame
        put(encode_air(1, 4242, "ok", 5, b"x"))  # our address, a handle we never used
        put(encode_air(9, 1, "ok", 5, b"for 2", [(2, 5, None, None)]))  # not for us
        put(for_us + b"\x01")  # a good message, then garbage: the good one still counts
        await wait_for(lambda: sum(b.health.dropped.values()) >= 5, what="drops")
        await asyncio.sleep(0.02)
        assert b.health.dropped == {
            "malformed:truncated": 3,
            "malformed:bad-type": 1,
            "unknown-handle": 1,
        }
        assert [e.data for e in drain(b) if isinstance(e, RxFrame)] == [b"for 1"]
        # Still working.
        b.transmit(b"ok")
        assert (await next_event(b, TxDone)).status == "ok"


async def test_many_frames_from_many_nodes() -> None:
    """A burst from six nodes: every request answered once; losses only by the medium's rules."""
    addrs = (1, 2, 3, 4, 5, 6)
    async with virtual_swarm(addrs) as sw:
        for _ in range(10):
            for a in addrs:
                sw.backends[a].transmit(b"burst %d" % a)
            await asyncio.sleep(0.01)
        dones = {a: [await next_event(sw.backends[a], TxDone) for _ in range(10)] for a in addrs}
        assert all(len({d.handle for d in ds}) == 10 for ds in dones.values())
        await asyncio.sleep(0.05)
        stats = sw.world.stats
        assert stats["requests"] == 60
        assert stats["transmitted"] + stats["busy"] + stats["late"] == 60
        lost = sum(stats["losses"].values())
        assert stats["deliveries"] + lost == 5 * stats["transmitted"]
        received = sum(sw.backends[a].health.rx_frames for a in addrs)
        assert received == stats["deliveries"]


async def test_peer_mode_without_a_router() -> None:
    """Nodes and the world as zenoh peers: the nodes connect to the world's endpoint directly."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = WorldConfig.model_validate(
        {"swarm": "t", "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []}}
    )
    world = World(config)
    await world.start()
    sessions: list[Any] = []
    backends: dict[int, ZenohMediumBackend] = {}
    tokens: list[Any] = []
    try:
        for addr in (1, 2):
            section = ZenohSection(mode="peer", connect=[endpoint])
            session = await asyncio.to_thread(zenoh.open, zenoh_config(section))
            sessions.append(session)
            backends[addr] = ZenohMediumBackend({}, swarm="t", address=addr, session=session)
            await backends[addr].start()
            tokens.append(session.liveliness().declare_token(key("t", addr, "alive")))
        await wait_for(lambda: world.members == (1, 2), what="members")
        for b in backends.values():
            assert (await next_event(b, StateChanged)).state is BackendState.UP
        handle = backends[1].transmit(b"peer to peer")
        done = await next_event(backends[1], TxDone)
        assert done.handle == handle and done.status == "ok"
        assert (await next_event(backends[2], RxFrame)).data == b"peer to peer"
        assert world.stats["deliveries"] == 1
    finally:
        for token in tokens:
            token.undeclare()
        for b in backends.values():
            await b.close()
        for session in sessions:
            await asyncio.to_thread(session.close)
        await world.close()


async def test_backends_of_one_session_share_one_air_subscription_and_take_turns() -> None:
    """Nodes hosted in one process: one subscription, one scan, taking turns at going first."""
    order: list[int] = []

    class Recording(ZenohMediumBackend):
        def _on_air(self, records: Any, arrival: float, error: Any) -> None:
            order.append(self.address)
            super()._on_air(records, arrival, error)

    async with router() as endpoint, clients(endpoint, 2) as (host, world):
        hosted = [Recording({}, swarm="t", address=a, session=host) for a in (1, 2, 3)]
        for b in hosted:
            await b.start()
        tap = _AirTap._by_session[id(host)]
        assert tap._backends == hosted
        await asyncio.sleep(0.3)  # the subscription reaches the router

        def put(payload: bytes) -> None:
            world.put(world_key("t", "medium/air"), payload)

        # 9's frame reached 1 and 3, 8's reached 2 only; then a bundle with a bad tail.
        bundle = encode_air(9, 1, "ok", 5, b"from 9", [(1, 5, None, None), (3, 6, None, None)])
        bundle += encode_air(8, 1, "ok", 7, b"from 8", [(2, 7, None, None)])
        put(bundle)
        put(encode_air(9, 2, "ok", 8, b"again", [(1, 8, None, None)]) + b"\x01")
        await wait_for(lambda: len(order) == 6, what="two bundles for three nodes")
        frames = {b.address: [e.data for e in drain(b) if isinstance(e, RxFrame)] for b in hosted}
        assert frames == {1: [b"from 9", b"again"], 2: [b"from 8"], 3: [b"from 9"]}
        # Every node of the session counts the malformed bundle once, after its good records.
        assert all(b.health.dropped == {"malformed:truncated": 1} for b in hosted)
        # The node that handles a bundle first changes from bundle to bundle.
        assert order[0] != order[3] and sorted(order[:3]) == sorted(order[3:]) == [1, 2, 3]
        # Leaving: the subscription stays while a node of the session is left.
        await hosted[0].close()
        put(encode_air(9, 3, "ok", 9, b"late", [(1, 9, None, None), (2, 9, None, None)]))
        await wait_for(lambda: hosted[1].health.rx_frames == 2, what="a bundle after a close")
        assert hosted[0].health.rx_frames == 2  # closed: nothing more
        for b in hosted[1:]:
            await b.close()
        assert id(host) not in _AirTap._by_session
