"""Observing a swarm from its public zenoh keys: what the recorder, the Foxglove bridge and the
web dashboard share.

They read what any dashboard may read (``docs/zenoh-api.md``): per node ``range``,
``neighbors``, ``health``, ``relpose`` and ``tdma``, the world's ``truth``, and the
liveliness tokens. Each subscribes to those leaves, not to ``swarmd/<swarm>/**``, so
the medium's binary traffic reaches Python only when asked for (``swarmd record
--frames``).

zenoh callbacks run on zenoh's threads: :func:`subscribe` turns each sample into a
:class:`Sample` (key, bytes, kind, arrival time) and hands it to a sink that must
return at once (a queue's ``put``, ``call_soon_threadsafe``). :class:`LiveState`
is the pure fold of samples into what the live views show; it takes ``now``.

``tdma`` and ``relpose`` are the youngest keys: the views read them tolerantly
(:func:`relpose_estimates`, :func:`tdma_slots`), holding each to its model in
:mod:`swarmd.api`.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, NamedTuple, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from swarmd.api import (
    PAYLOADS,
    PREFIX,
    HealthPayload,
    RangePayload,
    TruthPayload,
    node_address,
    parse_json,
    parse_payload,
)

#: Leaves every node may publish, in the order the views list them.
NODE_LEAVES = ("range", "neighbors", "health", "relpose", "tdma")
#: Leaves of the world process that carry samples (``stats`` is a queryable).
WORLD_LEAVES = ("truth",)
#: Window of the distance rate, s.
RATE_WINDOW_S = 5.0

_V = TypeVar("_V")


class Sample(NamedTuple):
    """One zenoh sample, copied out of the callback."""

    key: str
    payload: bytes
    #: A liveliness token went away (DELETE); puts are False.
    deleted: bool
    #: Unix time the sample reached this process, ns.
    received_ns: int


def parse_key(key: str, swarm: str) -> tuple[str, str] | None:
    """``swarmd/<swarm>/<who>/<leaf...>`` -> (who, leaf), or None for another swarm or shape."""
    parts = key.split("/", 3)
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != swarm:
        return None
    return parts[2], parts[3]


def model_for(leaf: str) -> type[BaseModel] | None:
    """The payload model of a sample leaf (None for the reserved leaves without a schema)."""
    return PAYLOADS.get(leaf)


def subscribe(
    session: Any,
    swarm: str,
    sink: Callable[[Sample], None],
    *,
    leaves: Sequence[str] = NODE_LEAVES,
    extra_keys: Sequence[str] = (),
    liveliness: bool = True,
) -> list[Any]:
    """Declare the subscribers of a view; each callback copies the sample and returns.

    ``extra_keys`` are further key expressions (the recorder's medium traffic).
    Liveliness is subscribed with history, so the tokens present now arrive first.
    """
    import zenoh

    delete = zenoh.SampleKind.DELETE

    def callback(sample: Any) -> None:
        sink(Sample(str(sample.key_expr), sample.payload.to_bytes(), sample.kind == delete,
                    time.time_ns()))  # fmt: skip

    keys = [f"{PREFIX}/{swarm}/*/{leaf}" for leaf in leaves]
    keys += [f"{PREFIX}/{swarm}/world/{leaf}" for leaf in WORLD_LEAVES]
    keys += list(extra_keys)
    subs = [session.declare_subscriber(k, callback) for k in keys]
    if liveliness:
        alive = f"{PREFIX}/{swarm}/*/alive"
        subs.append(session.liveliness().declare_subscriber(alive, callback, history=True))
    return subs


def open_client(connect: Sequence[str], extra: Mapping[str, Any] | None = None) -> Any:
    """A zenoh client session to ``connect`` (blocks until a router answers)."""
    import zenoh

    from swarmd.config import ZenohSection, zenoh_config

    section = ZenohSection(mode="client", connect=list(connect), extra=dict(extra or {}))
    return zenoh.open(zenoh_config(section))


def observe(
    connect: Sequence[str],
    swarm: str,
    sink: Callable[[Sample], None],
    *,
    leaves: Sequence[str] = NODE_LEAVES,
    extra_keys: Sequence[str] = (),
    liveliness: bool = True,
    duration_s: float | None = None,
    extra: Mapping[str, Any] | None = None,
    on_ready: Callable[[], None] | None = None,
    announce: str | None = None,
) -> float:
    """Feed a swarm's samples to ``sink`` until SIGINT/SIGTERM or ``duration_s``; seconds observed.

    The session opens on a daemon thread (it waits for a router), so a signal also
    ends the wait for one; with ``announce`` (the program's name) a long wait is
    said on stderr, as :func:`swarmd.daemon.open_session` does. On the way out the
    subscribers are undeclared before the session closes, and the previous signal
    handlers come back. Call from the main thread (signal handlers can only be set
    there).
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    session: list[Any] = []
    failed: list[BaseException] = []

    def open_session() -> None:
        try:
            session.append(open_client(connect, extra))
        except Exception as exc:  # reported on the main thread
            failed.append(exc)

    opener = threading.Thread(target=open_session, name="swarmd-open", daemon=True)
    subs: list[Any] = []
    started = time.monotonic()
    try:
        opener.start()
        from swarmd.daemon import WAITING_NOTE_S, waiting_line

        note_at = started + WAITING_NOTE_S if announce is not None else math.inf
        while not stop.is_set() and opener.is_alive():
            stop.wait(0.05)
            if time.monotonic() > note_at:
                note_at = math.inf
                print(waiting_line(str(announce), connect), file=sys.stderr, flush=True)
        if failed:
            raise failed[0]
        if not session:
            return 0.0
        subs = subscribe(session[0], swarm, sink, leaves=leaves, extra_keys=extra_keys,
                         liveliness=liveliness)  # fmt: skip
        started = time.monotonic()
        if on_ready is not None:
            on_ready()
        deadline = math.inf if duration_s is None else started + duration_s
        while not stop.is_set() and (left := deadline - time.monotonic()) > 0:
            stop.wait(min(0.2, left))
        return time.monotonic() - started
    finally:
        undeclare_all(subs)
        if session:
            session[0].close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def undeclare_all(subs: Iterable[Any]) -> None:
    """Undeclare subscribers (before the session closes), ignoring ones already gone."""
    for sub in subs:
        with contextlib.suppress(Exception):  # the session may be closing under us
            sub.undeclare()


# -- reserved leaves: read tolerantly -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Estimate:
    """A node's estimate of where a neighbour is, in the node's own horizontal frame."""

    peer: int
    x: float
    y: float
    #: Relative heading, rad, when the estimate has one.
    yaw: float | None
    #: Publisher's time of the estimate, s.
    t: float


def _number(value: Any) -> float | None:
    if type(value) in (int, float) and math.isfinite(value):
        return float(value)
    return None


def _entries(payload: Mapping[str, Any]) -> Iterator[Mapping[str, Any]]:
    """The payload itself if it names a peer, else the dict items of its list fields."""
    if "peer" in payload:
        yield payload
        return
    for value in payload.values():
        if isinstance(value, list):
            yield from (item for item in value if isinstance(item, dict))


def _by_address(values: Mapping[str, _V]) -> dict[int, _V]:
    """A truth table keyed by address: keys that are not node addresses are left out."""
    out = {}
    for key, value in values.items():
        address = node_address(key)
        if address is not None:
            out[address] = value
    return out


def relpose_estimates(payload: Mapping[str, Any]) -> list[Estimate]:
    """The estimates in a ``relpose`` payload: entries with ``peer``, ``x``, ``y`` (``yaw``).

    Entries may be the payload itself or the items of any of its lists; anything
    without an integer peer and finite x and y is skipped.
    """
    t = _number(payload.get("t")) or 0.0
    out = []
    for entry in _entries(payload):
        peer, x, y = entry.get("peer"), _number(entry.get("x")), _number(entry.get("y"))
        if type(peer) is int and 1 <= peer <= 254 and x is not None and y is not None:
            out.append(Estimate(peer, x, y, _number(entry.get("yaw")), t))
    return out


def tdma_slots(payload: Mapping[str, Any]) -> tuple[int, ...] | None:
    """The slots a ``tdma`` payload says its node sends in (``send_slots`` or ``slots``)."""
    for name in ("send_slots", "slots"):
        value = payload.get(name)
        if isinstance(value, list) and all(type(s) is int and s >= 0 for s in value):
            return tuple(sorted(value))
    return None


# -- the live state ---------------------------------------------------------------------------


@dataclass
class NodeLive:
    """What is known of one node now."""

    #: True: token present; False: token gone; None: never seen.
    alive: bool | None = None
    health: HealthPayload | None = None
    #: Arrival time of the latest health, Unix s.
    health_at: float | None = None
    #: Arrival times (Unix s) of the node's range samples in the rate window.
    range_times: deque[float] = field(default_factory=deque)
    #: Latest estimate per peer (from ``relpose``).
    estimates: dict[int, Estimate] = field(default_factory=dict)
    slots: tuple[int, ...] | None = None


class RangeRow(NamedTuple):
    """One distance as the views keep it."""

    #: Running number (for "what is new since" cursors).
    n: int
    #: Publisher's time, Unix s.
    t: float
    node: int
    peer: int
    distance_m: float
    #: True distance from the latest truth, m (None without truth).
    truth_m: float | None


class LiveState:
    """Every view's state of one swarm; changed by :meth:`apply` only, on one thread."""

    def __init__(self, swarm: str, *, history_s: float = 30.0, max_rows: int = 100_000) -> None:
        self.swarm = swarm
        self.history_s = history_s
        self.nodes: dict[int, NodeLive] = {}
        self.truth: dict[int, tuple[float, float, float]] = {}
        #: True headings (world frame, rad), when the world flies drones.
        self.truth_yaw: dict[int, float] = {}
        self.truth_t: float | None = None
        self.world_alive: bool | None = None
        #: Recent distances, oldest first (at most ``history_s`` old, at most ``max_rows``).
        self.ranges: deque[RangeRow] = deque(maxlen=max_rows)
        self.range_count = 0
        #: Samples that were not valid payloads, by leaf.
        self.rejected: dict[str, int] = {}

    def node(self, address: int) -> NodeLive:
        return self.nodes.setdefault(address, NodeLive())

    def estimate_in_world(self, observer: int, estimate: Estimate) -> tuple[float, float] | None:
        """Where ``observer`` estimates its peer, in world axes (None without its truth).

        An estimate is in the observer's own horizontal frame: rotated by the
        observer's true heading when the world publishes headings, else taken as
        aligned with the world's axes.
        """
        origin = self.truth.get(observer)
        if origin is None:
            return None
        yaw = self.truth_yaw.get(observer, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        x, y = estimate.x, estimate.y
        return (origin[0] + c * x - s * y, origin[1] + s * x + c * y)

    def true_distance(self, a: int, b: int) -> float | None:
        pa, pb = self.truth.get(a), self.truth.get(b)
        return None if pa is None or pb is None else math.dist(pa, pb)

    def rate(self, address: int, now: float) -> float:
        """Distances per second the node published over the last :data:`RATE_WINDOW_S`."""
        view = self.nodes.get(address)
        if view is None:
            return 0.0
        return sum(1 for t in view.range_times if t >= now - RATE_WINDOW_S) / RATE_WINDOW_S

    def _reject(self, leaf: str) -> None:
        self.rejected[leaf] = self.rejected.get(leaf, 0) + 1

    def apply(self, sample: Sample) -> BaseModel | dict[str, Any] | None:
        """Fold one sample in; returns the validated payload (a dict for reserved leaves)."""
        parsed = parse_key(sample.key, self.swarm)
        if parsed is None:
            return None
        who, leaf = parsed
        now = sample.received_ns / 1e9
        if leaf == "alive":
            if who == "world":
                self.world_alive = not sample.deleted
            elif (alive := node_address(who)) is not None:
                self.node(alive).alive = not sample.deleted
            return None
        if sample.deleted:
            return None
        if who == "world":
            if leaf != "truth":
                return None
            try:
                truth = parse_payload(TruthPayload, sample.payload)
            except ValueError:  # a ValidationError is one too
                self._reject(leaf)
                return None
            self.truth = _by_address(truth.positions)
            self.truth_yaw = _by_address(truth.yaws or {})
            self.truth_t = truth.t
            return truth
        address = node_address(who)
        if address is None or leaf not in NODE_LEAVES:
            return None
        try:
            if leaf == "range":
                r = parse_payload(RangePayload, sample.payload)
                self._add_range(address, r, now)
                return r
            if leaf == "health":
                h = parse_payload(HealthPayload, sample.payload)
                view = self.node(address)
                view.health, view.health_at = h, now
                return h
            if leaf in ("relpose", "tdma"):
                return self._reserved(address, leaf, sample.payload)
            model = model_for(leaf)
            return None if model is None else parse_payload(model, sample.payload)
        except ValueError:  # a ValidationError is one too
            self._reject(leaf)
            return None

    def _add_range(self, address: int, r: RangePayload, now: float) -> None:
        view = self.node(address)
        times = view.range_times
        times.append(now)
        while times[0] < now - RATE_WINDOW_S:
            times.popleft()
        self.range_count += 1
        self.ranges.append(RangeRow(self.range_count, r.t, address, r.peer, r.distance_m,
                                    self.true_distance(address, r.peer)))  # fmt: skip
        horizon = r.t - self.history_s
        while self.ranges[0].t < horizon:
            self.ranges.popleft()

    def _reserved(self, address: int, leaf: str, payload: bytes) -> dict[str, Any]:
        obj = parse_json(payload)
        if not isinstance(obj, dict):
            raise ValueError("not a JSON object")
        model = model_for(leaf)
        if model is not None:  # once the leaf has a schema, hold it to it
            model.model_validate(obj)
        view = self.node(address)
        if leaf == "relpose":  # every peer the node tracks: one it dropped is gone
            view.estimates = {e.peer: e for e in relpose_estimates(obj)}
        elif leaf == "tdma":
            view.slots = tdma_slots(obj)
        return obj

    def ranges_since(self, n: int) -> list[RangeRow]:
        """The kept distances numbered above ``n`` (0: all of them), oldest first."""
        if not self.ranges or self.ranges[-1].n <= n:
            return []
        first = self.ranges[0].n
        start = max(0, n + 1 - first)
        return [self.ranges[i] for i in range(start, len(self.ranges))]

    def addresses(self) -> list[int]:
        """Every node seen, by liveliness, a payload or the truth."""
        return sorted(set(self.nodes) | set(self.truth))

    def node_rows(self, now: float) -> list[NodeRow]:
        """One row per node: liveliness, position, counters, rates (table-friendly)."""
        rows = []
        for address in self.addresses():
            view = self.nodes.get(address, NodeLive())
            h = view.health
            pos = self.truth.get(address)
            rows.append(
                NodeRow(
                    node=address,
                    alive=view.alive,
                    position=pos,
                    backend=None if h is None else f"{h.backend.name} {h.backend.state}",
                    uptime_s=None if h is None else round(h.uptime_s, 1),
                    frames_sent=None if h is None else h.frames_sent,
                    frames_received=None if h is None else h.frames_received,
                    distances=None if h is None else h.distances,
                    dropped=None if h is None else sum(h.dropped.values()),
                    late_tx=None if h is None else h.late_tx,
                    loop_lag_ms=None if h is None else round(h.loop_lag_ms, 2),
                    distances_per_s=round(self.rate(address, now), 2),
                    health_age_s=None if view.health_at is None else round(now - view.health_at, 1),
                    slots=view.slots,
                )
            )
        return rows


class NodeRow(BaseModel):
    """One node as the live views' tables show it (``None``: not known yet)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    node: int = Field(description="address")
    alive: bool | None = Field(description="liveliness token present (None: never seen)")
    position: tuple[float, float, float] | None = Field(description="true position, m")
    backend: str | None = Field(description="radio backend and its state")
    uptime_s: float | None = Field(description="seconds since the node started")
    frames_sent: int | None = Field(description="ranging messages transmitted")
    frames_received: int | None = Field(description="frames received by the ranging core")
    distances: int | None = Field(description="distances computed")
    dropped: int | None = Field(description="received frames not processed, all reasons")
    late_tx: int | None = Field(description="transmissions more than 5 ms late")
    loop_lag_ms: float | None = Field(description="worst event-loop lag of the last interval")
    distances_per_s: float = Field(description="distances published per second, last 5 s")
    health_age_s: float | None = Field(description="seconds since the last health sample")
    slots: tuple[int, ...] | None = Field(description="TDMA send slots (when published)")
