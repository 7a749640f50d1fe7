"""Backend tests, and helpers for tests that need a real zenoh network on loopback.

Each test opens its own zenoh router on a free ``127.0.0.1`` port (in process)
and connects worlds, backends and probes to it as clients; everything is closed
in ``finally`` blocks, so a failing test leaks no session.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from swarmd.api import key
from swarmd.backends.base import BackendEvent, BackendState, StateChanged
from swarmd.backends.zenoh_medium import ZenohMediumBackend
from swarmd.config import WorldConfig, ZenohSection, zenoh_config
from swarmd.daemon import free_port
from swarmd.world import World

_E = TypeVar("_E")


def client_section(endpoint: str) -> ZenohSection:
    return ZenohSection(mode="client", connect=[endpoint])


def open_router(endpoint: str) -> Any:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/endpoints", "[]")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    # Without this a router's open waits 500 ms for scouted peers it will never have.
    cfg.insert_json5("scouting/delay", "0")
    return zenoh.open(cfg)


async def open_client(endpoint: str) -> Any:
    return await asyncio.to_thread(zenoh.open, zenoh_config(client_section(endpoint)))


async def close_session(session: Any) -> None:
    await asyncio.to_thread(session.close)


@asynccontextmanager
async def router() -> AsyncIterator[str]:
    """A zenoh router on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = await asyncio.to_thread(open_router, endpoint)
    try:
        yield endpoint
    finally:
        await close_session(session)


@asynccontextmanager
async def clients(endpoint: str, n: int) -> AsyncIterator[list[Any]]:
    """``n`` client sessions of the router at ``endpoint``."""
    sessions: list[Any] = []
    try:
        for _ in range(n):
            sessions.append(await open_client(endpoint))
        yield sessions
    finally:
        for s in sessions:
            await close_session(s)


async def wait_for(cond: Callable[[], bool], timeout: float = 3.0, what: str = "condition") -> None:
    """Poll ``cond`` on the loop until true; AssertionError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


@dataclass
class VirtualSwarm:
    """A router, a world and one zenoh-medium backend (own session) per node."""

    endpoint: str
    config: WorldConfig
    world: World
    backends: dict[int, ZenohMediumBackend]
    sessions: dict[int, Any]
    tokens: dict[int, Any] = field(default_factory=dict)

    def declare_token(self, addr: int) -> None:
        self.tokens[addr] = (
            self.sessions[addr].liveliness().declare_token(key(self.config.swarm, addr, "alive"))
        )

    def undeclare_token(self, addr: int) -> None:
        self.tokens.pop(addr).undeclare()


def world_config(endpoint: str, **fields: Any) -> WorldConfig:
    return WorldConfig.model_validate(
        {"swarm": "t", "zenoh": {"mode": "client", "connect": [endpoint]}, **fields}
    )


@asynccontextmanager
async def virtual_swarm(
    addresses: tuple[int, ...] = (1, 2, 3),
    *,
    tokens: bool = True,
    world_fields: dict[str, Any] | None = None,
    **world_kwargs: Any,
) -> AsyncIterator[VirtualSwarm]:
    """Everything up: backends UP and (with ``tokens``) every node a member of the world."""
    async with router() as endpoint:
        config = world_config(endpoint, **(world_fields or {}))
        swarm = VirtualSwarm(endpoint, config, World(config, **world_kwargs), {}, {})
        await swarm.world.start()
        try:
            async with clients(endpoint, len(addresses)) as sessions:
                for addr, session in zip(addresses, sessions, strict=True):
                    swarm.sessions[addr] = session
                    swarm.backends[addr] = ZenohMediumBackend(
                        {}, swarm=config.swarm, address=addr, session=session
                    )
                try:
                    for b in swarm.backends.values():
                        await b.start()
                    if tokens:
                        for addr in addresses:
                            swarm.declare_token(addr)
                        await wait_for(
                            lambda: set(swarm.world.members) == set(addresses), what="members"
                        )
                    await wait_for(
                        lambda: all(b.health.state is BackendState.UP
                                    for b in swarm.backends.values()),
                        what="backends up",
                    )  # fmt: skip
                    for b in swarm.backends.values():
                        assert isinstance(b.events.get_nowait(), StateChanged)
                    yield swarm
                finally:
                    for token in swarm.tokens.values():
                        with suppress(Exception):
                            token.undeclare()
                    for b in swarm.backends.values():
                        await b.close()
        finally:
            await swarm.world.close()


async def next_event(backend: ZenohMediumBackend, kind: type[_E], timeout: float = 2.0) -> _E:
    """The next event of type ``kind`` (others before it are discarded)."""
    async with asyncio.timeout(timeout):
        while True:
            event = await backend.events.get()
            if isinstance(event, kind):
                return event


def drain(backend: ZenohMediumBackend) -> list[BackendEvent]:
    out: list[BackendEvent] = []
    while not backend.events.empty():
        out.append(backend.events.get_nowait())
    return out
