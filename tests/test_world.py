"""The world process: ground truth, request handling, shutdown, the example config, the CLI."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from swarmd.api import TruthPayload, key, world_key
from swarmd.backends.base import BackendState, RxFrame, StateChanged, TxDone
from swarmd.backends.medium_wire import AirMessage, decode_bundle, encode_tx
from swarmd.backends.zenoh_medium import ZenohMediumBackend
from swarmd.config import WorldConfig, load
from swarmd.mac.dstwr import TS_MASK, TS_WRAP
from swarmd.sim.clock import TICKS_PER_S
from swarmd.world import MAX_PENDING_TX, World, run_world
from tests.backends import (
    clients,
    free_port,
    next_event,
    router,
    virtual_swarm,
    wait_for,
    world_config,
)

ROOT = Path(__file__).resolve().parent.parent


class _Probe:
    """A raw session's view of the medium: sends TX requests, collects air messages."""

    def __init__(self, session: Any, swarm: str = "t") -> None:
        self.session = session
        self.swarm = swarm
        self.air: list[AirMessage] = []
        loop = asyncio.get_running_loop()
        self.sub = session.declare_subscriber(
            world_key(swarm, "medium/air"),
            lambda s: loop.call_soon_threadsafe(
                self.air.extend, decode_bundle(s.payload.to_bytes())
            ),
        )

    def send(self, leaf: str, payload: bytes) -> None:
        self.session.put(world_key(self.swarm, f"medium/tx/{leaf}"), payload)

    def close(self) -> None:
        self.sub.undeclare()


async def test_truth_is_published_at_10_hz_with_the_right_positions() -> None:
    async with virtual_swarm((1, 40), world_fields={"nodes": 3, "truth_hz": 10.0}) as sw:
        got: list[TruthPayload] = []
        loop = asyncio.get_running_loop()
        sub = sw.sessions[1].declare_subscriber(
            world_key("t", "truth"),
            lambda s: loop.call_soon_threadsafe(
                got.append, TruthPayload.model_validate_json(s.payload.to_bytes())
            ),
        )
        try:
            await asyncio.sleep(0.55)
        finally:
            sub.undeclare()
        assert 4 <= len(got) <= 7
        gaps = sorted(b.t - a.t for a, b in itertools.pairwise(got))
        assert 0.08 < gaps[len(gaps) // 2] < 0.12, gaps  # a drift-free schedule: jitter only
        last = got[-1]
        assert last.node == "world"
        # The three mobility nodes and the joined node 40 (outside the model: a fixed spot).
        assert sorted(last.positions, key=int) == ["1", "2", "3", "40"]
        for addr in (1, 2, 3, 40):
            assert last.positions[str(addr)] == pytest.approx(sw.world.position(addr))
        x, y, z = last.positions["40"]
        assert 0 <= x <= 5 and 0 <= y <= 5 and z == 0
        assert sw.world.stats["truth_published"] >= len(got)


async def test_moving_nodes_move_in_the_truth() -> None:
    fields = {"nodes": 2, "mobility": {"model": "random-waypoint", "pause_max_s": 0.0}}
    async with virtual_swarm((1, 2), world_fields=fields) as sw:
        world = sw.world
        p0 = world.position(1)
        await asyncio.sleep(0.1)
        assert world.position(1) != p0
        # Distances the medium sees follow the motion: RX stamps stay consistent.
        sw.backends[1].transmit(b"moving")
        done = await next_event(sw.backends[1], TxDone)
        assert done.tx_ts is not None
        rx = await next_event(sw.backends[2], RxFrame)
        start = world.clock(1).true_time_of(done.tx_ts, near_true_time=world.now())
        d = math.dist(world.position(1, start), world.position(2, start))
        ideal = world.clock(2).ticks_at(start + d / 299_792_458.0)
        assert abs(((rx.rx_ts - ideal + (1 << 39)) & ((1 << 40) - 1)) - (1 << 39)) < 200


async def test_bad_requests_are_counted_and_refusals_answered() -> None:
    async with virtual_swarm((1,), require_token=True) as sw:
        probe = _Probe(sw.sessions[1])
        try:
            probe.send("1", b"\x01\x01garbage")
            probe.send("abc", encode_tx(1, b"x"))
            probe.send("007", encode_tx(1, b"x"))
            probe.send("255", encode_tx(1, b"x"))
            probe.send("7", encode_tx(5, b"no token"))  # require_token: unknown-node
            probe.send("1", encode_tx(6, b"x" * 1013))  # 1013 + 11 > 1023
            probe.send("1", encode_tx(7, b"a" * 1000))
            probe.send("1", encode_tx(8, b"b" * 1000))  # overlaps 7 on the same radio
            await wait_for(lambda: len(probe.air) >= 4, what="air messages")
            await asyncio.sleep(0.02)
            fates = sorted((m.src, m.handle, m.status) for m in probe.air)
            assert fates == [(1, 6, "too-long"), (1, 7, "ok"), (1, 8, "busy"),
                             (7, 5, "unknown-node")]  # fmt: skip
            stats = sw.world.stats
            assert stats["malformed"] == {"truncated": 1, "bad-key": 3}
            assert stats["requests"] == 8
            assert (stats["too-long"], stats["busy"], stats["unknown-node"]) == (1, 1, 1)
            assert stats["transmitted"] == 1 and 7 not in sw.world.members
        finally:
            probe.close()


async def test_a_node_flooding_delayed_transmissions_is_refused_beyond_the_pending_limit() -> None:
    """Scheduled and not yet on air: at most MAX_PENDING_TX per node, then "busy"."""
    async with virtual_swarm((1,)) as sw:
        probe = _Probe(sw.sessions[1])
        try:
            world = sw.world
            first = world.now() + 1.0
            extra = 4
            for i in range(MAX_PENDING_TX + extra):  # 1 ms apart: no overlap on the radio
                at_ts = world.clock(1).ticks_at(first + 0.001 * i) & TS_MASK
                probe.send("1", encode_tx(i + 1, b"x" * 20, at_ts))
            await wait_for(lambda: len(probe.air) >= extra, what="the refusals")
            refused = sorted(m.handle for m in probe.air if m.status == "busy")
            assert refused == list(range(MAX_PENDING_TX + 1, MAX_PENDING_TX + extra + 1))
            assert world.stats["busy"] == extra
        finally:
            probe.close()


async def test_run_world_serves_until_stopped() -> None:
    async with router() as endpoint, clients(endpoint, 1) as (session,):
        stop = asyncio.Event()
        task = asyncio.create_task(run_world(world_config(endpoint), stop=stop))
        backend = ZenohMediumBackend({}, swarm="t", address=1, session=session)
        await backend.start()
        try:
            assert await next_event(backend, StateChanged) == StateChanged(
                BackendState.UP, "world alive"
            )
            stop.set()
            assert await asyncio.wait_for(task, 3.0) == 0
            event = await next_event(backend, StateChanged)
            assert event.state is BackendState.DOWN
        finally:
            stop.set()
            await backend.close()


async def test_run_world_refuses_a_configuration_it_cannot_build() -> None:
    config = WorldConfig.model_validate(
        {"mobility": {"model": "trajectory", "file": "/nonexistent/trajectory.csv"}}
    )
    assert await run_world(config, stop=asyncio.Event()) == 2


async def test_run_world_can_stop_while_the_router_is_missing() -> None:
    # A client waits for its router forever; stop must still end run_world at once.
    config = world_config(f"tcp/127.0.0.1:{free_port()}")  # nobody listens there
    stop = asyncio.Event()
    task = asyncio.create_task(run_world(config, stop=stop))
    await asyncio.sleep(0.1)
    stop.set()
    assert await asyncio.wait_for(task, 2.0) == 0


def test_example_config_loads() -> None:
    config = load(WorldConfig, ROOT / "configs" / "world.example.toml", environ={})
    assert config.mobility.model == "static-random"
    assert config.mobility.box_m == (4.0, 4.0, 0.0)
    assert config.zenoh.connect == ["tcp/127.0.0.1:7447"]
    World(config)  # builds


def test_world_rejects_a_negative_tolerance() -> None:
    with pytest.raises(ValueError, match="late_tolerance_s"):
        World(WorldConfig(), late_tolerance_s=-1.0)


async def test_cli_world_subprocess(tmp_path: Path) -> None:
    """``python -m swarmd world --config X``: a real process; SIGTERM ends it cleanly."""
    async with router() as endpoint, clients(endpoint, 1) as (session,):
        cfg = tmp_path / "world.toml"
        cfg.write_text(
            f'swarm = "cli"\nnodes = 2\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
        )
        backend = ZenohMediumBackend({}, swarm="cli", address=1, session=session)
        await backend.start()
        token = session.liveliness().declare_token(key("cli", 1, "alive"))
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(
            [sys.executable, "-m", "swarmd", "world", "--config", str(cfg)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            event = await next_event(backend, StateChanged, timeout=10.0)
            assert event.state is BackendState.UP
            backend.transmit(b"via the cli world")
            assert (await next_event(backend, TxDone)).status == "ok"
            proc.send_signal(signal.SIGTERM)
            code = await asyncio.to_thread(proc.wait, 10)
            assert code == 0, proc.stderr.read() if proc.stderr else ""
            assert (await next_event(backend, StateChanged)).state is BackendState.DOWN
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            token.undeclare()
            await backend.close()


async def test_stats_queryable_answers_with_the_counters() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    async with virtual_swarm((1, 2, 3)) as sw:
        for _ in range(3):
            sw.backends[1].transmit(b"counted")
            await next_event(sw.backends[1], TxDone)
        replies = await asyncio.to_thread(
            lambda: list(sw.sessions[2].get(world_key("t", "stats"), timeout=3.0))
        )
        assert len(replies) == 1 and replies[0].ok is not None
        payload = json.loads(replies[0].ok.payload.to_bytes())
        schema = json.loads((ROOT / "docs" / "schemas" / "world_stats.json").read_text())
        jsonschema.validate(payload, schema)
        assert payload["node"] == "world" and payload["members"] == [1, 2, 3]
        counters = payload["counters"]
        assert counters["transmitted"] == 3 and counters["joined"] == 3
        assert counters["deliveries"] + sum(payload["losses"].values()) == 2 * 3
        assert counters["air_published"] == 3 >= counters["bundles_published"] >= 1
        assert set(payload["losses"]) == {"half-duplex", "collision", "per", "random-loss"}


def _control(session: Any, payload: object, timeout: float = 3.0) -> list[Any]:
    """A ``world/control/clock`` query; its replies (blocking: run it in a thread)."""
    body = payload if isinstance(payload, bytes) else json.dumps(payload)
    return list(session.get(world_key("t", "control/clock"), payload=body, timeout=timeout))


async def test_clock_control_is_off_by_default() -> None:
    async with virtual_swarm((1,)) as sw:
        request = {"node": 1, "jump_ticks": 5}
        replies = await asyncio.to_thread(_control, sw.sessions[1], request, 1.0)
        assert replies == []


async def test_clock_control_jumps_and_sets_a_clock_and_refuses_bad_requests() -> None:
    async with virtual_swarm((1, 2), world_fields={"faults": {"control": True}}) as sw:
        world, session = sw.world, sw.sessions[2]
        (reply,) = await asyncio.to_thread(_control, session, {"node": 1, "jump_ticks": -2_000})
        assert reply.ok is not None
        jump = json.loads(reply.ok.payload.to_bytes())
        assert jump["node"] == 1 and jump["jump_ticks"] == -2_000 and jump["retimed"] == 0
        assert jump["after_ticks"] == (jump["before_ticks"] - 2_000) & TS_MASK
        # Set half a second before the wrap: the clock reads that, and the next TX says so.
        target = TS_WRAP - TICKS_PER_S // 2
        (reply,) = await asyncio.to_thread(_control, session, {"node": 1, "set_ticks": target})
        assert reply.ok is not None
        assert json.loads(reply.ok.payload.to_bytes())["after_ticks"] == target
        sw.backends[1].transmit(b"after the set")
        done = await next_event(sw.backends[1], TxDone)
        assert done.tx_ts is not None and 0 < done.tx_ts - target < TICKS_PER_S // 5
        await asyncio.sleep(0.6)  # past the wrap: the reading starts again near 0
        assert world.radio_time(1) < TICKS_PER_S // 5
        for bad, reason in [
            (b"{not json", "not JSON"),
            (b"[" * 100_000, "not JSON"),  # nested past the parser's recursion limit
            ([1, 2], "JSON object"),
            ({"node": 1, "jump": 5}, "unknown field"),
            ({"node": 0, "jump_ticks": 5}, "node must be"),
            ({"node": 1}, "exactly one"),
            ({"node": 1, "jump_ticks": 5, "set_ticks": 5}, "exactly one"),
            ({"node": 1, "jump_ticks": True}, "integer"),
            ({"node": 1, "set_ticks": TS_WRAP}, "set_ticks must be"),
        ]:
            (reply,) = await asyncio.to_thread(_control, session, bad)
            assert reply.err is not None, bad
            assert reason in json.loads(reply.err.payload.to_bytes())["error"]
        # The world serves on.
        sw.backends[2].transmit(b"still here")
        assert (await next_event(sw.backends[2], TxDone)).tx_ts is not None


async def test_a_delayed_tx_accepted_before_a_jump_is_stamped_by_the_new_clock() -> None:
    async with virtual_swarm((1, 2)) as sw:
        world = sw.world
        at_ts = (world.radio_time(1) + TICKS_PER_S // 20) & TS_MASK  # 50 ms ahead
        sw.backends[1].transmit(b"delayed", at_ts)
        await wait_for(lambda: bool(world._scheduled.get(1)), what="request accepted")
        assert world.jump_clock(1, world.clock(1).shifted(3_000)) == 1
        done = await next_event(sw.backends[1], TxDone)
        assert done.tx_ts == (at_ts + 3_000) & TS_MASK
        rx = await next_event(sw.backends[2], RxFrame)
        assert rx.data == b"delayed"
