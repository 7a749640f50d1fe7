"""The node runtime: one robot's radio, ranging core and published state, on asyncio.

The runtime is the only place where the ranging core meets the outside world.
It feeds the core with ``now`` from one clock (the event loop's monotonic
clock), keeps one deadline for each thing it must do (the next transmission,
the core's timer, the next periodic publication), and after every input drains
the core's events to the publisher. Transmissions follow absolute deadlines
(next = previous deadline + a fresh interval), so lateness never accumulates
into drift; one later than 5 ms is counted.

Zenoh callbacks run on zenoh's threads; everything they produce reaches the
loop through the backend's queue (``call_soon_threadsafe``), and the runtime
is that queue's only reader.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import time
from collections.abc import Callable
from typing import Any

from swarmd import __version__
from swarmd.api import (
    BackendHealthPayload,
    HealthPayload,
    NeighborEntry,
    NeighborsPayload,
    RangePayload,
    StatusPayload,
    key,
)
from swarmd.backends.base import Backend, BackendState, RxFrame, StateChanged, TxDone
from swarmd.config import NodeConfig
from swarmd.mac import wire
from swarmd.mac.events import DistanceMeasured
from swarmd.mac.ranging import SwarmRanging
from swarmd.mac.schedule import PeriodKind

#: A transmission started later than this after its deadline counts as late, s.
LATE_TX_S = 0.005


class _Publisher:
    """Declared zenoh publishers of one node, and JSON encoding of payloads."""

    def __init__(self, session: Any, swarm: str, address: int) -> None:
        import zenoh

        json_enc = zenoh.Encoding.APPLICATION_JSON
        self._pubs = {
            leaf: session.declare_publisher(key(swarm, address, leaf), encoding=json_enc)
            for leaf in ("range", "neighbors", "health")
        }

    def put(self, leaf: str, payload: Any) -> None:
        self._pubs[leaf].put(payload.model_dump_json())

    def undeclare(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


class Node:
    """A running node. Create it, then ``await node.run(stop)``."""

    def __init__(
        self,
        config: NodeConfig,
        *,
        session: Any,
        backend: Backend,
        rng: random.Random | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.address = config.node.address
        self.session = session
        self.backend = backend
        self.core = SwarmRanging(self.address, config.ranging.to_config())
        self.period = config.schedule.model_for(self.address)
        self.rng = rng or random.Random(self.address)
        self._wall = wall_clock
        self._pending_tx: dict[int, int] = {}  # backend handle -> message seq
        self.frames_sent = 0
        self.late_tx = 0
        self.tx_failed: dict[str, int] = {}
        self._lag_max = 0.0
        self._started_mono = 0.0
        self._rx_to_publish: list[float] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publisher: _Publisher | None = None
        self._token: Any = None
        self._queryable: Any = None
        #: Called on every tick of the main loop (the systemd watchdog hooks in here).
        self.on_tick: Callable[[], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event, *, on_ready: Callable[[], None] | None = None) -> None:
        """Run until ``stop`` is set; then publish a last health, withdraw liveliness, close."""
        loop = self._loop = asyncio.get_running_loop()
        self._started_mono = loop.time()
        swarm = self.config.swarm
        self._publisher = _Publisher(self.session, swarm, self.address)
        self._token = self.session.liveliness().declare_token(key(swarm, self.address, "alive"))
        self._queryable = self.session.declare_queryable(
            key(swarm, self.address, "status"), self._on_query
        )
        await self.backend.start()
        if on_ready is not None:
            on_ready()
        try:
            await self._main(stop)
        finally:
            self._publish_periodic(loop.time())
            self._shutdown_declarations()
            await self.backend.close()

    def _shutdown_declarations(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._publisher is not None:
            self._publisher.undeclare()
            self._publisher = None

    # -- the main loop -----------------------------------------------------------------------

    async def _main(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        events = self.backend.events
        now = loop.time()
        next_tx = now + self.period.first_offset(self.rng)
        publish_every = self.config.publish.interval_s
        next_publish = now + publish_every
        stop_wait = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                timer = self.core.get_timer()
                deadline = min(next_tx, next_publish, timer if timer is not None else math.inf)
                timeout = max(0.0, deadline - loop.time())
                get = asyncio.ensure_future(events.get())
                done, _ = await asyncio.wait({get, stop_wait}, timeout=timeout,
                                             return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
                now = loop.time()
                if get in done:
                    self._handle(get.result(), now)
                    # Drain what else is queued without yielding to the timers in between.
                    while not events.empty():
                        self._handle(events.get_nowait(), now)
                else:
                    get.cancel()
                    if deadline <= now:
                        self._lag_max = max(self._lag_max, now - deadline)
                if now >= next_tx:
                    if now - next_tx > LATE_TX_S:
                        self.late_tx += 1
                    self._transmit(now)
                    next_tx = self._next_deadline(next_tx, now)
                if timer is not None and now >= timer:
                    self.core.handle_timer(now)
                self._drain_core(now)
                if now >= next_publish:
                    self._publish_periodic(now)
                    next_publish += publish_every
                    if next_publish < now:
                        next_publish = now + publish_every
                if self.on_tick is not None:
                    self.on_tick()
        finally:
            stop_wait.cancel()

    def _next_deadline(self, deadline: float, now: float) -> float:
        proto = (
            self.core.period(self.period.period_s)
            if self.period.kind is PeriodKind.ADAPTIVE
            else None
        )
        nxt = deadline + self.period.next_interval(self.rng, proto)
        if nxt < now:  # fell more than a period behind (a stalled loop): restart the schedule
            nxt = now + self.period.next_interval(self.rng, proto)
        return nxt

    # -- inputs ------------------------------------------------------------------------------

    def _handle(self, event: RxFrame | TxDone | StateChanged, now: float) -> None:
        if isinstance(event, RxFrame):
            self.core.receive_frame(event.data, event.rx_ts, now)
            self._drain_core(now, rx_arrival=now)
        elif isinstance(event, TxDone):
            seq = self._pending_tx.pop(event.handle, None)
            if seq is None:
                return
            if event.status == "ok" and event.tx_ts is not None:
                self.core.tx_done(seq, event.tx_ts, now)
            else:
                self.tx_failed[event.status] = self.tx_failed.get(event.status, 0) + 1
        # StateChanged: the backend keeps its own health; nothing to do for the core.

    def _transmit(self, now: float) -> None:
        if self.backend.health.state is not BackendState.UP:
            self.tx_failed["backend-down"] = self.tx_failed.get("backend-down", 0) + 1
            return
        self.core.handle_timer(now)
        msg = self.core.build_message(now)
        handle = self.backend.transmit(wire.encode(msg))
        self._pending_tx[handle] = msg.seq
        if len(self._pending_tx) > 64:  # TX-done never came for the oldest: forget them
            for stale in list(self._pending_tx)[:-64]:
                del self._pending_tx[stale]
        self.frames_sent += 1

    # -- outputs -----------------------------------------------------------------------------

    def _drain_core(self, now: float, rx_arrival: float | None = None) -> None:
        publisher = self._publisher
        for event in self.core.events():
            if isinstance(event, DistanceMeasured) and publisher is not None:
                publisher.put(
                    "range",
                    RangePayload(
                        node=self.address, t=self._wall(), peer=event.peer,
                        distance_m=event.distance_m, kind=event.kind.value, seq=event.seq,
                        tof_ticks=event.tof_ticks,
                    ),
                )  # fmt: skip
                if rx_arrival is not None and self._loop is not None:
                    self._rx_to_publish.append(self._loop.time() - rx_arrival)

    def _mono_to_wall(self, mono: float | None, now: float) -> float | None:
        return None if mono is None else self._wall() - (now - mono)

    def health(self, now: float) -> HealthPayload:
        c = self.core.counters
        b = self.backend.health
        return HealthPayload(
            node=self.address,
            t=self._wall(),
            uptime_s=now - self._started_mono,
            frames_sent=self.frames_sent,
            frames_received=c.received,
            frames_processed=c.processed,
            dropped=dict(c.dropped),
            distances=c.distances,
            late_tx=self.late_tx,
            backend=BackendHealthPayload(name=self.backend.name, **b.to_json()),
            loop_lag_ms=self._lag_max * 1000,
        )

    def _publish_periodic(self, now: float) -> None:
        publisher = self._publisher
        if publisher is None:
            return
        neighbors = [
            NeighborEntry(
                peer=n.peer, last_heard=self._mono_to_wall(n.last_heard, now),
                frames_received=n.received, distances=n.ranged, period_s=n.period_s,
                distance_m=n.distance_m,
            )
            for n in self.core.neighbors()
        ]  # fmt: skip
        publisher.put(
            "neighbors", NeighborsPayload(node=self.address, t=self._wall(), neighbors=neighbors)
        )
        publisher.put("health", self.health(now))
        self._lag_max = 0.0

    def status(self) -> StatusPayload:
        loop = self._loop
        now = loop.time() if loop is not None else self._started_mono
        latencies = sorted(self._rx_to_publish[-10_000:])
        p99 = latencies[int(0.99 * (len(latencies) - 1))] * 1000 if latencies else None
        return StatusPayload(
            node=self.address,
            t=self._wall(),
            version=__version__,
            uptime_s=now - self._started_mono,
            config=_redacted(json.loads(self.config.model_dump_json())),
            counters={
                "frames_sent": self.frames_sent,
                "late_tx": self.late_tx,
                "tx_failed": dict(self.tx_failed),
                "frames_received": self.core.counters.received,
                "frames_processed": self.core.counters.processed,
                "dropped": dict(self.core.counters.dropped),
                "distances": self.core.counters.distances,
                "neighbors": self.core.neighbor_count,
                "rx_to_publish_p99_ms": p99,
                "backend": self.backend.health.to_json(),
            },
        )

    def _on_query(self, query: Any) -> None:
        """Zenoh thread: hand the query to the loop, which replies (never block here)."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self._reply, query)

    def _reply(self, query: Any) -> None:
        try:
            # Reply on our own key: a wildcard query (*/status) gets one reply per node.
            query.reply(
                key(self.config.swarm, self.address, "status"), self.status().model_dump_json()
            )
        finally:
            query.drop()


def _redacted(config: dict[str, Any]) -> dict[str, Any]:
    """The config for the status reply, without zenoh's extra settings (TLS keys, passwords)."""
    zenoh = config.get("zenoh")
    if isinstance(zenoh, dict) and zenoh.get("extra"):
        zenoh["extra"] = dict.fromkeys(zenoh["extra"], "<redacted>")
    return config
