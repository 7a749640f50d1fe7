"""The dashboard's server: Starlette on uvicorn, one page and one WebSocket.

``GET /`` is the page, ``/static/*`` its script and style sheet, and ``/ws`` the
live feed: on connect a full state, then ``update_hz`` times a second the node
table, the estimates and the distances that arrived since the client's last
update, as one JSON object (:meth:`Hub.message`)::

    {"swarm": "demo", "t": 1765600000.2, "zenoh": "connected", "world_alive": true,
     "nodes": [NodeRow, ...], "estimates": [{"node", "peer", "x", "y", "yaw", "world"}, ...],
     "ranges": [[t, node, peer, distance_m, truth_m or null], ...], "history_s": 30.0}

The state is a :class:`~swarmd.observe.LiveState` that lives on the event loop:
zenoh callbacks hand samples to it with ``call_soon_threadsafe``. The zenoh session
opens in the background, so the page is up (saying "waiting for the router") before
the router is.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import sys
import threading
import time
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from typing import Any, TextIO

from swarmd.observe import LiveState, Sample, open_client, subscribe, undeclare_all

STATIC = Path(__file__).with_name("static")
#: Longest a client may take to accept one update before it is dropped, s.
SEND_TIMEOUT_S = 2.0


def parse_http(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) -> (host, port); ValueError if malformed."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    port = int(port_text)
    if port > 65535:
        raise ValueError(f"port {port} outside 0..65535")
    return host.removeprefix("[").removesuffix("]"), port


class Hub:
    """The live state and the connected pages; every method on the event loop."""

    def __init__(self, swarm: str, *, history_s: float = 30.0) -> None:
        self.state = LiveState(swarm, history_s=history_s)
        self.zenoh = "waiting for the router"
        #: Each client's cursor: the number of the last distance it was sent.
        self.clients: dict[Any, int] = {}

    def apply(self, sample: Sample) -> None:
        self.state.apply(sample)

    def message(self, cursor: int, now: float) -> tuple[str, int]:
        """The JSON update for a client at ``cursor``, and its new cursor."""
        state = self.state
        rows = state.ranges_since(cursor)
        estimates = []
        for address, view in sorted(state.nodes.items()):
            for e in sorted(view.estimates.values(), key=lambda e: e.peer):
                placed = state.estimate_in_world(address, e)
                world = None if placed is None else [placed[0], placed[1]]
                estimates.append(
                    {"node": address, "peer": e.peer, "x": e.x, "y": e.y, "yaw": e.yaw,
                     "world": world}
                )  # fmt: skip
        body = {
            "swarm": state.swarm,
            "t": now,
            "zenoh": self.zenoh,
            "world_alive": state.world_alive,
            "history_s": state.history_s,
            "nodes": [row.model_dump(mode="json") for row in state.node_rows(now)],
            "estimates": estimates,
            "ranges": [[r.t, r.node, r.peer, r.distance_m, r.truth_m] for r in rows],
        }
        return json.dumps(body, separators=(",", ":")), rows[-1].n if rows else cursor

    async def send(self, ws: Any, now: float) -> None:
        text, self.clients[ws] = self.message(self.clients.get(ws, 0), now)
        await asyncio.wait_for(ws.send_text(text), SEND_TIMEOUT_S)

    async def broadcast(self, period_s: float) -> None:
        """Send every client its update every ``period_s``; drop the ones that cannot keep up."""
        while True:
            await asyncio.sleep(period_s)
            await self.send_all(time.time())

    async def send_all(self, now: float) -> None:
        """One update to every client, all at once: a stalled page delays no other."""
        clients = list(self.clients)
        results = await asyncio.gather(
            *(self.send(ws, now) for ws in clients), return_exceptions=True
        )
        for ws, result in zip(clients, results, strict=True):
            if isinstance(result, Exception):  # closed, or too slow: it reconnects afresh
                self.clients.pop(ws, None)
                with contextlib.suppress(Exception):
                    await ws.close()


def make_app(hub: Hub) -> Any:
    """The ASGI application: the page, its static files and the feed."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocket, WebSocketDisconnect

    async def index(request: Request) -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def feed(ws: WebSocket) -> None:
        await ws.accept()
        try:
            await hub.send(ws, time.time())
            async for _ in ws.iter_text():  # the page sends nothing; this waits for the close
                pass
        except (WebSocketDisconnect, TimeoutError, RuntimeError):
            pass
        finally:
            hub.clients.pop(ws, None)

    return Starlette(routes=[
        Route("/", index),
        WebSocketRoute("/ws", feed),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ])  # fmt: skip


async def _daemon_thread(fn: Callable[[], Any]) -> Any:
    """``fn()`` on a daemon thread: opening a session may wait for a router forever, and a
    daemon thread does not hold up the process's exit the way ``asyncio.to_thread`` would."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[Any] = loop.create_future()

    def settle(result: Any, error: BaseException | None) -> None:
        if done.cancelled():
            return
        if error is None:
            done.set_result(result)
        else:
            done.set_exception(error)

    def work() -> None:
        try:
            result, error = fn(), None
        except Exception as exc:
            result, error = None, exc
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits any more
            loop.call_soon_threadsafe(settle, result, error)

    threading.Thread(target=work, name="swarmd-open", daemon=True).start()
    return await done


def _server_class() -> Any:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn without its own signal handling: :func:`serve` stops it (exit code 0)."""

        @contextlib.contextmanager
        def capture_signals(self) -> Generator[None, None, None]:
            yield

    return Server


async def serve(
    connect: Sequence[str],
    *,
    swarm: str,
    sock: socket.socket,
    stop: asyncio.Event,
    update_hz: float = 4.0,
    extra: dict[str, Any] | None = None,
    on_ready: Any = None,
) -> None:
    """Serve the dashboard on ``sock`` and follow the swarm until ``stop`` is set."""
    import uvicorn

    loop = asyncio.get_running_loop()
    hub = Hub(swarm)

    def sink(sample: Sample) -> None:
        with contextlib.suppress(RuntimeError):  # the loop closed while zenoh still delivered
            loop.call_soon_threadsafe(hub.apply, sample)

    config = uvicorn.Config(make_app(hub), log_level="warning", lifespan="off",
                            ws="websockets-sansio")  # fmt: skip
    server = _server_class()(config)
    session: Any = None
    subs: list[Any] = []

    async def follow() -> None:
        nonlocal session, subs
        session = await _daemon_thread(lambda: open_client(connect, extra))
        subs = await asyncio.to_thread(subscribe, session, swarm, sink)
        hub.zenoh = "connected"

    tasks = [
        asyncio.create_task(server.serve(sockets=[sock])),
        asyncio.create_task(hub.broadcast(1.0 / update_hz)),
        asyncio.create_task(follow()),
    ]
    if on_ready is not None:
        on_ready()
    try:
        stopping = asyncio.create_task(stop.wait())
        await asyncio.wait([stopping, tasks[0]], return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
    finally:
        server.should_exit = True
        for ws in list(hub.clients):
            with contextlib.suppress(Exception):
                await ws.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(tasks[0], 5.0)
        for task in tasks[1:]:
            task.cancel()
        await asyncio.to_thread(undeclare_all, subs)
        if session is not None:
            await asyncio.to_thread(session.close)
    if tasks[2].done() and not tasks[2].cancelled() and tasks[2].exception() is not None:
        raise tasks[2].exception()  # type: ignore[misc]


def run_dashboard(
    connect: Sequence[str],
    *,
    swarm: str,
    host: str,
    port: int,
    duration_s: float | None,
    out: TextIO,
    extra: dict[str, Any] | None = None,
) -> int:
    """``swarmd dashboard``: serve on ``host:port`` until SIGINT/SIGTERM or ``duration_s``."""
    from swarmd.daemon import install_stop_handlers

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        print(f"swarmd dashboard: error: cannot serve on {host}:{port}: {exc.strerror or exc}",
              file=sys.stderr)  # fmt: skip
        return 1
    bound = sock.getsockname()[1]
    shown = f"[{host}]" if family == socket.AF_INET6 else host

    async def main() -> None:
        stop = asyncio.Event()
        install_stop_handlers(stop)
        if duration_s is not None:
            asyncio.get_running_loop().call_later(duration_s, stop.set)

        def ready() -> None:
            out.write(f"swarmd dashboard: swarm {swarm!r} from {', '.join(connect)} on "
                      f"http://{shown}:{bound}/ (Ctrl-C stops)\n")  # fmt: skip
            out.flush()

        await serve(connect, swarm=swarm, sock=sock, stop=stop, extra=extra, on_ready=ready)

    try:
        asyncio.run(main())
    finally:
        sock.close()
    return 0
