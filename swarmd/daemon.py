"""Process entry points: ``swarmd run`` (a node) and ``swarmd router``.

Each opens its zenoh session off the event loop (opening may wait for a
router), stops cleanly on SIGTERM/SIGINT, and tells systemd when it is ready
and that it is alive (``Type=notify`` with a watchdog pinged from the main loop,
so a stuck loop really trips it).
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from typing import Any

from swarmd.backends.base import load_backend
from swarmd.config import NodeConfig, RouterConfig, zenoh_config


def install_stop_handlers(stop: asyncio.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (the loop then winds everything down)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)


async def open_session(config: Any) -> Any:
    import zenoh

    return await asyncio.to_thread(zenoh.open, config)


async def close_session(session: Any) -> None:
    await asyncio.to_thread(session.close)


async def run_node(config: NodeConfig, stop: asyncio.Event | None = None) -> int:
    """``swarmd run``: one node until SIGTERM/SIGINT (or ``stop``)."""
    from swarmd.node import Node
    from swarmd.sdnotify import Notifier

    stop = stop or asyncio.Event()
    install_stop_handlers(stop)
    notifier = Notifier()
    factory = load_backend(config.node.backend)
    session = await open_session(zenoh_config(config.zenoh))
    try:
        backend = factory(
            config.backends.get(config.node.backend, {}),
            swarm=config.swarm,
            address=config.node.address,
            session=session,
        )
        node = Node(config, session=session, backend=backend)
        interval = notifier.watchdog_interval()
        if interval is not None:
            last = [0.0]
            loop = asyncio.get_running_loop()

            def tick() -> None:
                now = loop.time()
                if now - last[0] >= interval:
                    notifier.watchdog()
                    last[0] = now

            node.on_tick = tick

        def ready() -> None:
            notifier.ready(f"node {config.node.address} ranging")

        await node.run(stop, on_ready=ready)
        notifier.stopping()
    finally:
        await close_session(session)
    return 0


async def run_router(config: RouterConfig, stop: asyncio.Event | None = None) -> int:
    """``swarmd router``: zenoh's own router mode, until SIGTERM/SIGINT."""
    from swarmd.sdnotify import Notifier

    stop = stop or asyncio.Event()
    install_stop_handlers(stop)
    notifier = Notifier()
    session = await open_session(zenoh_config(config.zenoh))
    try:
        notifier.ready("router listening on " + ", ".join(config.zenoh.listen))
        interval = notifier.watchdog_interval()
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=interval or 3600.0)
            notifier.watchdog()
        notifier.stopping()
    finally:
        await close_session(session)
    return 0
