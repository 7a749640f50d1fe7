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
from collections.abc import Callable, Sequence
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
    return await run_nodes([config], stop)


async def run_nodes(configs: Sequence[NodeConfig], stop: asyncio.Event | None = None) -> int:
    """``swarmd run`` with one or several nodes in this process, until SIGTERM/SIGINT.

    Several nodes share one zenoh session (their configurations must agree on
    it; :func:`check_shared_process` says so): a virtual swarm on one machine
    then pays one process's wake-ups per air bundle instead of one per node,
    which is what a node's CPU mostly goes to (docs/benchmarks.md § Daemon).
    Each node keeps its own backend, liveliness token, queryable and state; a
    failure in one stops them all (the process is the unit systemd restarts).
    """
    from swarmd.node import Node, RangeOutbox
    from swarmd.sdnotify import Notifier

    if not configs:
        raise ValueError("run_nodes needs at least one node configuration")
    check_shared_process(configs)
    stop = stop or asyncio.Event()
    install_stop_handlers(stop)
    notifier = Notifier()
    session = await open_session(zenoh_config(configs[0].zenoh))
    try:
        nodes = []
        # Several nodes: their distances go out in one burst per loop turn.
        outbox = RangeOutbox() if len(configs) > 1 else None
        for config in configs:
            factory = load_backend(config.node.backend)
            backend = factory(
                config.backends.get(config.node.backend, {}),
                swarm=config.swarm,
                address=config.node.address,
                session=session,
            )
            nodes.append(Node(config, session=session, backend=backend, outbox=outbox))
        interval = notifier.watchdog_interval()
        if interval is not None:
            last = [0.0]
            loop = asyncio.get_running_loop()

            def tick() -> None:
                now = loop.time()
                if now - last[0] >= interval:
                    notifier.watchdog()
                    last[0] = now

            for node in nodes:
                node.on_tick = tick

        waiting = {node.address for node in nodes}

        def ready_for(address: int) -> Callable[[], None]:
            def ready() -> None:
                waiting.discard(address)
                if not waiting:
                    names = ", ".join(str(n.address) for n in nodes)
                    notifier.ready(f"node{'s' if len(nodes) > 1 else ''} {names} ranging")

            return ready

        async def run_one(node: Node) -> None:
            try:
                await node.run(stop, on_ready=ready_for(node.address))
            finally:
                stop.set()  # one node ending (by failing) ends the process's others

        outcomes = await asyncio.gather(*(run_one(n) for n in nodes), return_exceptions=True)
        notifier.stopping()
        for outcome in outcomes:  # every node has wound down: now the first failure, if any
            if isinstance(outcome, BaseException):
                raise outcome
    finally:
        await close_session(session)
    return 0


def check_shared_process(configs: Sequence[NodeConfig]) -> None:
    """Raise ValueError unless ``configs`` can run as nodes of one process.

    They need distinct addresses, one swarm and one zenoh configuration (one
    session), the zenoh backend (a serial port or a Crazyflie is one radio per
    process), and no frame authentication (its frame counter file is per node).
    """
    if len(configs) < 2:
        return
    addresses = [c.node.address for c in configs]
    if len(set(addresses)) != len(addresses):
        raise ValueError(f"node.address: the same address twice in one process: {addresses}")
    first = configs[0]
    for config in configs[1:]:
        if config.swarm != first.swarm:
            raise ValueError("swarm: nodes of one process must be in the same swarm")
        if config.zenoh != first.zenoh:
            raise ValueError("zenoh: nodes of one process share one session and its settings")
    for config in configs:
        if config.node.backend != "zenoh":
            raise ValueError(
                f"node.backend: several nodes per process need the zenoh backend, "
                f"not {config.node.backend!r}"
            )
        if config.auth.enabled:
            raise ValueError("auth.enabled: authenticated nodes run one per process")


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
