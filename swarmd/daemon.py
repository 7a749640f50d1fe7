"""Process entry points: ``swarmd run`` (a node) and ``swarmd router``.

Each opens its zenoh session off the event loop (opening may wait for a
router), stops cleanly on SIGTERM/SIGINT, and tells systemd when it is ready
and that it is alive (``Type=notify`` with a watchdog pinged from the main loop,
so a stuck loop really trips it).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from swarmd.backends.base import BackendState, load_backend
from swarmd.config import NodeConfig, RouterConfig, ZenohSection, zenoh_config

if TYPE_CHECKING:
    from swarmd.node import Node

_T = TypeVar("_T")

#: A process still waiting for its router after this long says so (``open_session``), s.
WAITING_NOTE_S = 2.0

_ports_handed_out: set[int] = set()


def free_port(kind: socket.SocketKind = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 free a moment ago and never handed out before by this process.

    The port goes to a child process that binds it later; until then the kernel may
    offer it again, so without the memory two children could be given the same port
    (one of them then fails to listen, or talks to the wrong server).
    """
    held: list[socket.socket] = []
    try:
        while True:
            s = socket.socket(socket.AF_INET, kind)
            held.append(s)  # held bound until the end: the next bind gets another port
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
            if port not in _ports_handed_out:
                _ports_handed_out.add(port)
                return port
    finally:
        for s in held:
            s.close()


def stop_processes(procs: Sequence[subprocess.Popen[bytes]], timeout_s: float = 10.0) -> None:
    """SIGTERM ``procs`` together; SIGKILL (and reap) whatever still runs ``timeout_s`` later."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class SessionError(RuntimeError):
    """The zenoh session could not open (an endpoint that cannot listen, a bad certificate)."""


def _zenoh_reason(exc: BaseException) -> str:
    """zenoh's message without the Rust source locations it appends."""
    return re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(exc)).strip() or type(exc).__name__


def install_stop_handlers(stop: asyncio.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (the loop then winds everything down).

    The first SIGTERM also has SIGTERM ignored from then on: the stop is under way, and
    one repeated during the wind-down (systemd, a supervisor) must not turn a clean exit
    into death by signal. asyncio would put back the default, death, when its loop
    closes, before ``cli.main`` ignores it for the interpreter's teardown.
    """
    loop = asyncio.get_running_loop()

    def on_term() -> None:
        stop.set()
        loop.remove_signal_handler(signal.SIGTERM)  # its reset to the default happens now
        signal.signal(signal.SIGTERM, signal.SIG_IGN)

    for sig, handler in ((signal.SIGTERM, on_term), (signal.SIGINT, stop.set)):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, handler)


def enter_realtime(priority: int) -> None:
    """Put this process in the SCHED_RR real-time class at ``priority`` (1..99).

    Call it before the zenoh session opens: the threads already running (a
    numeric library's pool) are moved too, and those started afterwards (zenoh's,
    asyncio's executor) inherit the class. On a host whose cores are
    shared by many processes (a virtual swarm, a companion computer running
    other work), it takes the scheduler's preemption out of the RX-to-publish
    latency (docs/benchmarks.md § Daemon). Raises ValueError with the reason
    when the system refuses (it needs root or CAP_SYS_NICE).
    """
    import os

    if not 1 <= priority <= 99:
        raise ValueError(f"--realtime: priority must be 1..99, got {priority}")
    param = os.sched_param(priority)
    try:
        threads = [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:  # no procfs: this thread, and those it starts
        threads = [0]
    try:
        for tid in threads:
            with contextlib.suppress(ProcessLookupError):  # a thread that just ended
                os.sched_setscheduler(tid, os.SCHED_RR, param)
    except PermissionError as exc:
        raise ValueError(
            "--realtime: the system refused SCHED_RR (it needs root or CAP_SYS_NICE; "
            "under systemd use CPUSchedulingPolicy=rr instead)"
        ) from exc


def in_daemon_thread(fn: Callable[..., _T], *args: Any) -> asyncio.Future[_T]:
    """Run a blocking call (``zenoh.open`` may wait forever for a router) in a daemon thread.

    Unlike ``asyncio.to_thread``, a call still blocked at exit does not hold up the
    interpreter's shutdown (``asyncio.run`` joins the default executor's threads).
    """
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[_T] = loop.create_future()

    def settle(ok: bool, value: Any) -> None:
        if fut.cancelled():
            if ok and hasattr(value, "close"):  # nobody will use the session: close it
                threading.Thread(target=value.close, daemon=True).start()
            return
        if ok:
            fut.set_result(value)
        else:
            fut.set_exception(value)

    def run() -> None:
        try:
            result: Any = fn(*args)
            ok = True
        except BaseException as exc:  # handed to the awaiting task, re-raised there
            result, ok = exc, False
        with contextlib.suppress(RuntimeError):  # the loop is gone
            loop.call_soon_threadsafe(settle, ok, result)

    threading.Thread(target=run, name="swarmd-zenoh-open", daemon=True).start()
    return fut


def waiting_line(program: str, endpoints: Sequence[str]) -> str:
    """What a process still waiting for its router after :data:`WAITING_NOTE_S` says."""
    return f"{program}: waiting for a zenoh router at {', '.join(endpoints)}"


async def open_session(
    section: ZenohSection, stop: asyncio.Event | None = None, *, announce: str | None = None
) -> Any:
    """A zenoh session, opened off the loop; None if ``stop`` is set before it opens.

    Opening waits for the configured routers, forever in client mode: a process
    waiting for its router must still stop at SIGTERM (a session that opens later
    is closed by its thread). With ``announce`` (the program's name), a wait of
    more than :data:`WAITING_NOTE_S` is said on stderr, so that a terminal does
    not just stay blank. Raises :class:`SessionError` when zenoh refuses to open
    (an endpoint taken by another process, unreadable TLS files).
    """
    import zenoh

    opening: asyncio.Future[Any] = in_daemon_thread(zenoh.open, zenoh_config(section))
    note = None
    if announce is not None and section.mode == "client" and section.connect:
        line = waiting_line(announce, section.connect)

        def say() -> None:  # on stderr, and in systemctl status under systemd
            from swarmd.sdnotify import Notifier

            print(line, file=sys.stderr, flush=True)
            Notifier().status(line)

        note = asyncio.get_running_loop().call_later(WAITING_NOTE_S, say)
    try:
        if stop is not None:
            stopping: asyncio.Future[Any] = asyncio.ensure_future(stop.wait())
            try:
                await asyncio.wait({opening, stopping}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopping.cancel()
            if not opening.done():
                opening.cancel()
                return None
        try:
            return await opening
        except zenoh.ZError as exc:
            raise SessionError(f"cannot open the zenoh session: {_zenoh_reason(exc)}") from None
    finally:
        if note is not None:
            note.cancel()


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
    session = await open_session(configs[0].zenoh, stop, announce="swarmd run")
    if session is None:  # stopped while waiting for a router
        notifier.stopping()
        return 0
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
        waiting = {node.address for node in nodes}
        shown = [""]  # the STATUS= line systemd shows
        if notifier.enabled:
            interval = notifier.watchdog_interval()
            loop = asyncio.get_running_loop()
            pinged = [0.0]
            shown_at = [0.0]

            def tick() -> None:
                """Every deadline served: the watchdog, and STATUS= when the radios change."""
                now = loop.time()
                if interval is not None and now - pinged[0] >= interval:
                    notifier.watchdog()
                    pinged[0] = now
                if not waiting and now - shown_at[0] >= _STATUS_S:
                    shown_at[0] = now
                    line = status_line(nodes)
                    if line != shown[0]:
                        notifier.status(line)
                        shown[0] = line

            for node in nodes:
                node.on_tick = tick

        def ready_for(address: int) -> Callable[[], None]:
            def ready() -> None:
                waiting.discard(address)
                if not waiting:
                    line = status_line(nodes)
                    notifier.ready(line)
                    shown[0] = line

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


#: STATUS= is brought up to date at most this often, s.
_STATUS_S = 1.0


def status_line(nodes: Sequence[Node]) -> str:
    """The one line ``systemctl status`` shows: which nodes range, which radios are not up."""
    ranging = [n for n in nodes if n.backend.health.state is BackendState.UP]
    parts = []
    if ranging:
        names = ", ".join(str(n.address) for n in ranging)
        parts.append(f"node{'s' if len(ranging) > 1 else ''} {names} ranging")
    for n in nodes:
        health = n.backend.health
        if health.state is not BackendState.UP:
            detail = f": {health.detail}" if health.detail else ""
            parts.append(f"node {n.address}: radio {health.state.value}{detail}")
    return "; ".join(parts)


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
    session = await open_session(config.zenoh, stop)
    if session is None:
        notifier.stopping()
        return 0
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
