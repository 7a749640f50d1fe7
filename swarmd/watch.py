"""``swarmd watch``: a live terminal view of a swarm, from its public zenoh keys only.

It reads what any dashboard may read (``docs/zenoh-api.md``): per node the
liveliness token, ``health`` and ``range`` (the distance rate), ``neighbors``,
``tdma`` (a slot grid: who sends in which slot), and the world's ``truth``, from
which it shows each ordered pair's latest distance and its error. It subscribes
to those leaves rather than to ``swarmd/<swarm>/**`` so the virtual medium's
binary traffic (``world/medium/**``, the busiest keys) never reaches Python.

zenoh callbacks run on zenoh's threads: each one only copies the sample's key and
bytes and hands them to the event loop (``call_soon_threadsafe``), where all state
lives. :func:`render` is a pure function of :class:`WatchState`, so the layout is
tested without zenoh.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

from swarmd.api import (
    PREFIX,
    HealthPayload,
    NeighborsPayload,
    RangePayload,
    TdmaPayload,
    TruthPayload,
    node_address,
    parse_payload,
)

#: Window of the distance rate, s.
RATE_WINDOW_S = 5.0
CLEAR_HOME = "\x1b[2J\x1b[H"


@dataclass
class NodeView:
    """What is known of one node."""

    #: True: token present; False: token gone (node lost); None: never seen.
    alive: bool | None = None
    backend: str | None = None
    backend_state: str | None = None
    frames_sent: int | None = None
    frames_received: int | None = None
    distances: int | None = None
    uptime_s: float | None = None
    #: Arrival times (monotonic, s) of the node's recent ``range`` samples.
    range_times: deque[float] = field(default_factory=deque)
    first_range: float | None = None
    last_seen: float | None = None


@dataclass
class PairView:
    """The latest distance from ``node`` to ``peer``."""

    distance_m: float
    #: Arrival time (monotonic, s).
    received: float


@dataclass
class WatchState:
    """Everything the view shows; changed only on the event loop's thread."""

    swarm: str
    #: Time of the frame being rendered (monotonic, s); set before :func:`render`.
    now: float = 0.0
    nodes: dict[int, NodeView] = field(default_factory=dict)
    pairs: dict[tuple[int, int], PairView] = field(default_factory=dict)
    truth: dict[str, tuple[float, float, float]] | None = None
    truth_received: float | None = None
    #: The world process's liveliness token (virtual swarms only); None: never seen.
    world_alive: bool | None = None
    #: Samples that were not valid payloads.
    rejected: int = 0
    #: Latest ``tdma`` payload per node (mac = "tdma").
    tdma: dict[int, TdmaPayload] = field(default_factory=dict)

    def node(self, address: int) -> NodeView:
        return self.nodes.setdefault(address, NodeView())


def _true_distance(state: WatchState, a: int, b: int) -> float | None:
    if state.truth is None:
        return None
    pa, pb = state.truth.get(str(a)), state.truth.get(str(b))
    if pa is None or pb is None:
        return None
    return math.dist(pa, pb)


def _rate(view: NodeView, now: float) -> float | None:
    """Distances per second over the last :data:`RATE_WINDOW_S` (less while just started)."""
    if view.first_range is None:
        return None
    recent = sum(1 for t in view.range_times if t >= now - RATE_WINDOW_S)
    return recent / min(RATE_WINDOW_S, max(1.0, now - view.first_range))


def apply(state: WatchState, key: str, payload: bytes, *, deleted: bool, now: float) -> None:
    """Fold one sample (a put, or a liveliness DELETE) into ``state``."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != state.swarm:
        return
    who, leaf = parts[2], "/".join(parts[3:])
    if who == "world":
        if leaf == "alive":
            state.world_alive = not deleted
        elif leaf == "truth" and not deleted:
            try:
                truth = parse_payload(TruthPayload, payload)
            except ValueError:  # a ValidationError is one too
                state.rejected += 1
                return
            state.truth, state.truth_received = dict(truth.positions), now
        return
    address = node_address(who)
    if address is None:
        return
    if leaf == "alive":
        state.node(address).alive = not deleted
        return
    if deleted:
        return
    try:
        if leaf == "range":
            r = parse_payload(RangePayload, payload)
            view = state.node(address)
            view.range_times.append(now)
            while view.range_times[0] < now - RATE_WINDOW_S:
                view.range_times.popleft()
            if view.first_range is None:
                view.first_range = now
            state.pairs[(address, r.peer)] = PairView(r.distance_m, now)
        elif leaf == "health":
            h = parse_payload(HealthPayload, payload)
            view = state.node(address)
            view.backend, view.backend_state = h.backend.name, h.backend.state
            view.frames_sent, view.frames_received = h.frames_sent, h.frames_received
            view.distances, view.uptime_s = h.distances, h.uptime_s
        elif leaf == "tdma":
            state.tdma[address] = parse_payload(TdmaPayload, payload)
            state.node(address)
        elif leaf == "neighbors":
            n = parse_payload(NeighborsPayload, payload)
            state.node(address)
            for entry in n.neighbors:
                # Range samples are fresher; neighbours only fill pairs not seen yet.
                if entry.distance_m is not None and (address, entry.peer) not in state.pairs:
                    state.pairs[(address, entry.peer)] = PairView(entry.distance_m, now)
        else:
            return
    except ValueError:  # a ValidationError is one too
        state.rejected += 1
        return
    state.node(address).last_seen = now


def _cell(value: object, fmt: str = "") -> str:
    return "-" if value is None else format(value, fmt)


def render(state: WatchState) -> str:
    """One frame of the view, as text (no ANSI codes)."""
    now = state.now
    alive = sum(1 for v in state.nodes.values() if v.alive)
    truth = (
        "no truth"
        if state.truth_received is None
        else f"truth {now - state.truth_received:.1f} s old"
    )
    world = {True: ", world up", False: ", world LOST", None: ""}[state.world_alive]
    lines = [
        f"swarmd watch: swarm {state.swarm}: {len(state.nodes)} nodes, {alive} alive, "
        f"{truth}{world}",
        "",
        f"{'node':>4}  {'alive':<5}  {'backend':<18}  {'sent':>8}  {'recv':>8}  "
        f"{'dist/s':>7}  {'up_s':>8}",
    ]
    for address in sorted(state.nodes):
        v = state.nodes[address]
        alive_text = {True: "yes", False: "LOST", None: "?"}[v.alive]
        backend = "-" if v.backend is None else f"{v.backend} {v.backend_state}"
        lines.append(
            f"{address:>4}  {alive_text:<5}  {backend:<18}  {_cell(v.frames_sent):>8}  "
            f"{_cell(v.frames_received):>8}  {_cell(_rate(v, now), '.1f'):>7}  "
            f"{_cell(v.uptime_s, '.0f'):>8}"
        )
    if not state.nodes:
        lines.append("  (no node seen yet)")
    lines += ["", f"{'pair':>9}  {'dist_m':>8}  {'truth_m':>8}  {'error_m':>8}  {'age_s':>6}"]
    for (a, b), p in sorted(state.pairs.items()):
        true = _true_distance(state, a, b)
        error = None if true is None else p.distance_m - true
        lines.append(
            f"{a:>4}->{b:<3}  {p.distance_m:>8.3f}  {_cell(true, '.3f'):>8}  "
            f"{_cell(error, '+.3f'):>8}  {now - p.received:>6.1f}"
        )
    if not state.pairs:
        lines.append("  (no distance yet)")
    if state.tdma:
        lines += ["", *slot_grid(state.tdma)]
    if state.rejected:
        lines += ["", f"{state.rejected} invalid samples ignored"]
    return "\n".join(lines) + "\n"


def slot_grid(tdma: dict[int, TdmaPayload]) -> list[str]:
    """One row per node, one column per slot: ``#`` sends, ``+`` candidate, ``!`` shared.

    ``!``: a node within its two hops (its own view) sends in the same slot, a conflict.
    """
    n = max(p.n_slots for p in tdma.values())
    first = tdma[min(tdma)]
    lines = [
        f"TDMA: {n} slots of {first.slot_s * 1e3:g} ms, frames of {first.frame_s * 1e3:g} ms "
        f"(# send, + candidate, ! shared within 2 hops)",
        f"{'slot':>4}  " + "".join(str(s % 10) for s in range(1, n + 1)),
    ]
    for address in sorted(tdma):
        p = tdma[address]
        send, cand = set(p.send_slots), set(p.candidate_slots)
        near: set[int] = set()
        for entry in p.neighbors:
            near.update(entry.send_slots)
        cells = "".join(
            ("!" if s in near else "#") if s in send else "+" if s in cand else "."
            for s in range(1, n + 1)
        )
        status = "converged" if p.converged else f"{len(cand)} candidates"
        lines.append(f"{address:>4}  {cells}  frame {p.frame}, root {p.root}, {status}")
    return lines


def _subscribe(session: Any, swarm: str, handler: Callable[[str, bytes, bool], None]) -> list[Any]:
    """Declare the subscribers; each callback copies the sample and returns at once."""
    import zenoh

    def callback(sample: Any) -> None:
        handler(
            str(sample.key_expr),
            sample.payload.to_bytes(),
            sample.kind == zenoh.SampleKind.DELETE,
        )

    leaves = ("range", "health", "neighbors", "tdma")
    keys = [f"{PREFIX}/{swarm}/*/{leaf}" for leaf in leaves]
    subs = [session.declare_subscriber(k, callback) for k in keys]
    subs.append(session.declare_subscriber(f"{PREFIX}/{swarm}/world/truth", callback))
    alive = f"{PREFIX}/{swarm}/*/alive"
    subs.append(session.liveliness().declare_subscriber(alive, callback, history=True))
    return subs


def _write_frame(out: TextIO, state: WatchState, tty: bool) -> None:
    state.now = time.monotonic()
    frame = render(state)
    out.write(CLEAR_HOME + frame if tty else frame + "\n")
    out.flush()


async def watch(
    session: Any,
    swarm: str,
    *,
    out: TextIO,
    refresh_s: float = 0.5,
    once_after_s: float | None = None,
    stop: asyncio.Event | None = None,
) -> int:
    """Show the swarm on ``out`` until cancelled or ``stop``, or one frame after ``once_after_s`` s.

    On a TTY each frame replaces the last (clear + home); otherwise frames follow
    each other, separated by a blank line, so the output can be logged or piped.
    """
    loop = asyncio.get_running_loop()
    state = WatchState(swarm)

    def on_loop(key: str, payload: bytes, deleted: bool) -> None:
        apply(state, key, payload, deleted=deleted, now=time.monotonic())

    def from_zenoh(key: str, payload: bytes, deleted: bool) -> None:
        with contextlib.suppress(RuntimeError):  # the loop closed while zenoh still delivered
            loop.call_soon_threadsafe(on_loop, key, payload, deleted)

    tty = bool(getattr(out, "isatty", lambda: False)())
    subs = await asyncio.to_thread(_subscribe, session, swarm, from_zenoh)
    stop = stop or asyncio.Event()

    async def stopped_within(seconds: float) -> bool:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), seconds)
        return stop.is_set()

    try:
        if once_after_s is not None:
            if not await stopped_within(once_after_s):
                _write_frame(out, state, tty)
            return 0
        while True:
            _write_frame(out, state, tty)
            if await stopped_within(refresh_s):
                return 0
    finally:
        for sub in subs:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(sub.undeclare)


async def run_watch(
    connect: list[str],
    swarm: str,
    *,
    out: TextIO,
    refresh_s: float = 0.5,
    once_after_s: float | None = None,
    extra: dict[str, Any] | None = None,
) -> int:
    """Open a client session to ``connect`` (waiting for a router), :func:`watch`, close.

    SIGINT and SIGTERM end it (exit 0). ``once_after_s`` bounds the whole run: the frame
    comes that long after the start, and :class:`~swarmd.daemon.SessionError` if no
    router answered by then.
    """
    from swarmd.config import ZenohSection
    from swarmd.daemon import SessionError, close_session, install_stop_handlers, open_session

    stop, gave_up = asyncio.Event(), asyncio.Event()
    install_stop_handlers(stop)
    loop = asyncio.get_running_loop()
    started = loop.time()

    def give_up() -> None:
        gave_up.set()
        stop.set()

    timer = None if once_after_s is None else loop.call_later(once_after_s, give_up)
    section = ZenohSection(mode="client", connect=connect, extra=extra or {})
    try:
        session = await open_session(section, stop, announce="swarmd watch")
    finally:
        if timer is not None:
            timer.cancel()
    if session is None:
        if gave_up.is_set():
            raise SessionError(f"no zenoh router at {', '.join(connect)} within {once_after_s:g} s")
        return 0
    if once_after_s is not None:
        once_after_s = max(0.0, once_after_s - (loop.time() - started))
    try:
        return await watch(session, swarm, out=out, refresh_s=refresh_s,
                           once_after_s=once_after_s, stop=stop)  # fmt: skip
    finally:
        await close_session(session)
