"""The zenoh virtual-medium backend: a node's radio is the ``swarmd world`` process.

``transmit`` puts a TX request on ``swarmd/<swarm>/world/medium/tx/<address>``
and returns a handle at once. An immediate TX is sent as a *soft* delayed TX
``tx_lead_s`` ahead in our radio clock (the world sends it as soon as possible if
that instant has passed): so frames go on air when the node asked, however long
the request queued on a busy host on its way to the world, and do not bunch up
into collisions there. The world answers every transmission with one air
message, several of them to an air bundle on ``.../medium/air`` (format:
:mod:`swarmd.backends.medium_wire`), which this backend turns into events:

* our own air message -> :class:`TxDone` (``tx_ts`` in our radio clock, or a
  status saying why the frame was not sent: "late", "busy", "too-long",
  "unknown-node"); if none comes within ``tx_timeout_s`` of the expected TX
  time, ``TxDone(handle, None, "timeout")``;
* another node's air message with a delivery for us -> :class:`RxFrame`;
* the world's odometry bundle (``.../medium/odometry``, when it flies drones)
  -> an :class:`~swarmd.backends.base.Odometry` of our own drone on
  :attr:`ZenohMediumBackend.sensor_events` (what a flight controller would report);
* the world's liveliness token ``swarmd/<swarm>/world/alive`` appearing or going
  away -> :class:`StateChanged` UP / DOWN (a world restart shows as DOWN then UP).
  While not UP, ``transmit`` answers ``TxDone(handle, None, "backend-down")`` at
  once, and going DOWN fails every outstanding request the same way.

The radio clock lives in the world, so :meth:`radio_time` estimates it from the
stamps we see (our deliveries' ``rx_ts``, our own ``tx_ts``): each air message
says how long after the on-air instant it was published (``age_us``), so at
arrival our radio read about ``stamp + age + latency``. The estimate keeps the
freshest-looking sample of the last two seconds (least network delay), so it is
good to the jitter of the network, well under 1 ms on a LAN; it is None until
the first stamp arrives (send one immediate frame first).

Zenoh callbacks only copy the sample, stamp its arrival and append it to an
inbox; the first sample of a burst also schedules one drain of the inbox on the
loop (``call_soon_threadsafe``), so a busy loop wakes once per burst, not once
per sample. Everything else runs on the loop thread. The backends of one
session (nodes hosted in one process) share one air subscription and one pass
over each bundle (:class:`_AirTap`). Each :class:`RxFrame`
carries its bundle's arrival time, so the runtime can measure RX-to-publish from
the moment the frame reached the host. Malformed medium messages are counted in
``health.dropped`` ("malformed:<reason>") and never raise; an inbox that
outgrows ``max_queue`` (a stalled loop) drops its oldest samples
("queue-overflow"), as the event queue does.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Callable
from typing import Any, ClassVar, Final

import zenoh

from swarmd.api import world_key
from swarmd.backends.base import (
    BackendEvent,
    BackendHealth,
    BackendState,
    LinkQuality,
    Odometry,
    PendingTx,
    RadioClockEstimate,
    RxFrame,
    SensorEvent,
    StateChanged,
    TxDone,
    emit_event,
    tx_lead_s,
)
from swarmd.backends.medium_wire import (
    AirRecord,
    MediumDecodeError,
    encode_tx,
    find_odometry,
    scan_bundle_for,
)
from swarmd.mac.dstwr import TS_MASK
from swarmd.sim.clock import TICKS_PER_S

__all__ = ["ZenohMediumBackend"]

_U32: Final = 0xFFFF_FFFF

#: Options of ``backends.zenoh`` in the node configuration, with their defaults.
OPTIONS: Final[dict[str, float | int]] = {
    #: Assumed least one-way latency world -> node, s (added to the clock estimate).
    "latency_s": 0.0002,
    #: An immediate TX goes on air this long after ``transmit`` in our radio clock (a
    #: soft delayed TX), so queueing on the way to the world does not move it; 0: on
    #: arrival at the world (plus its ``tx_latency_s``), s. The node also hands each
    #: frame over this long before its deadline (a TDMA slot's too): raise it on a host
    #: so loaded that requests take longer than that to reach the world.
    "tx_lead_s": 0.005,
    #: A TxDone that has not come this long after the expected TX time is a "timeout", s.
    "tx_timeout_s": 1.0,
    #: Queued events beyond which a received frame is dropped ("queue-overflow";
    #: :func:`~swarmd.backends.base.emit_event`).
    "max_queue": 10_000,
}

_SWEEP_S: Final = 0.25


def direct_callback(fn: Callable[[Any], None]) -> Any:
    """A zenoh callback handler that runs ``fn`` on zenoh's receiving thread.

    By default zenoh-python runs a Python callback on a thread of its own, fed by a
    channel: one more thread hand-off (a futex wake-up and a context switch) per
    sample. The medium's callbacks only stamp and append, so they run directly.
    (``indirect`` is marked unstable in zenoh-python: without it, the default.)
    """
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # a zenoh-python without the option
        return fn


def medium_publisher_options() -> dict[str, Any]:
    """How TX requests and air messages are published (the world uses the same)."""
    return dict(MEDIUM_PUBLISHER)


#: Highest data priority, and batched (not ``express``): zenoh's TX queue holds 2 batches
#: per priority, so with express (one message per batch) a CPU-starved process drops the
#: third pending message after 1 ms; batched, thousands fit. Measured on loopback: same
#: latency either way, and no losses under full CPU load only when batched.
MEDIUM_PUBLISHER: Final[dict[str, Any]] = {
    "encoding": zenoh.Encoding.ZENOH_BYTES,
    "priority": zenoh.Priority.REAL_TIME,
}


def _options(config: dict[str, Any]) -> dict[str, float | int]:
    out = dict(OPTIONS)
    for name, value in config.items():
        if name not in OPTIONS:
            raise ValueError(
                f"backends.zenoh: unknown option {name!r}; known: {', '.join(sorted(OPTIONS))}"
            )
        if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
            raise ValueError(f"backends.zenoh.{name}: expected a number >= 0, got {value!r}")
        out[name] = value
    max_queue = out["max_queue"]
    if int(max_queue) != max_queue or max_queue < 1:
        raise ValueError(f"backends.zenoh.max_queue: expected an integer >= 1, got {max_queue!r}")
    if not out["tx_timeout_s"] > 0:
        raise ValueError("backends.zenoh.tx_timeout_s: must be > 0")
    return out


class _AirTap:
    """The air subscription of one zenoh session, shared by the backends on it.

    The nodes one process hosts (``swarmd run --address 1-5``) all need every air
    bundle. Subscribed one by one, zenoh would run one callback per node and
    bundle on its receiving thread, each taking the GIL from the loop thread, and
    the nodes would handle each bundle in the same order, the last one always
    waiting for all the others. So a session has one subscription, one inbox and
    one drain per burst, each bundle is scanned once for every hosted address
    (:func:`scan_bundle_for`), and the nodes take turns at handling a bundle first.
    """

    _by_session: ClassVar[dict[int, _AirTap]] = {}

    def __init__(self, session: Any, key: str, loop: asyncio.AbstractEventLoop, limit: int):
        self._session_id = id(session)
        self._backends: list[ZenohMediumBackend] = []
        #: Bundles from zenoh's thread with their arrival times (monotonic), not yet drained.
        self._inbox: deque[tuple[bytes, float]] = deque(maxlen=limit)
        #: A drain is scheduled (set by zenoh's thread, cleared by the loop).
        self._drain_scheduled = False
        #: Bundles the full inbox pushed out (written by zenoh's thread only).
        self._overflow = 0
        self._turn = 0
        call = loop.call_soon_threadsafe
        clock = time.monotonic
        inbox = self._inbox
        drain = self._drain

        def air_cb(sample: zenoh.Sample) -> None:
            # Append first, then look at the flag (the loop clears it before draining),
            # so a sample is never left behind.
            if len(inbox) == limit:
                self._overflow += 1
            inbox.append((sample.payload.to_bytes(), clock()))
            if not self._drain_scheduled:
                self._drain_scheduled = True
                with contextlib.suppress(RuntimeError):  # the loop is closed: nobody to wake
                    call(drain)

        self._subscriber = session.declare_subscriber(key, direct_callback(air_cb))

    @classmethod
    def join(cls, backend: ZenohMediumBackend, loop: asyncio.AbstractEventLoop) -> _AirTap:
        """The tap of ``backend``'s session (declared by its first backend)."""
        tap = cls._by_session.get(id(backend.session))
        if tap is None:
            tap = cls(backend.session, backend._air_key, loop, backend._max_queue)
            cls._by_session[tap._session_id] = tap
        tap._backends.append(backend)
        return tap

    def leave(self, backend: ZenohMediumBackend) -> Any:
        """Forget ``backend``; the subscriber to undeclare when it was the last, else None."""
        self._backends.remove(backend)
        if self._backends:
            return None
        del self._by_session[self._session_id]
        return self._subscriber

    def _drain(self) -> None:
        """Loop thread: every bundle that arrived since the last drain, in order."""
        self._drain_scheduled = False
        backends = self._backends
        if self._overflow:
            overflow, self._overflow = self._overflow, 0
            for backend in backends:
                backend.health.drop("queue-overflow", overflow)
        inbox = self._inbox
        addresses = [b.address for b in backends]
        while inbox and backends:
            payload, arrival = inbox.popleft()
            records: dict[int, list[AirRecord]] = {addr: [] for addr in addresses}
            error: MediumDecodeError | None = None
            try:
                for addr, record in scan_bundle_for(payload, addresses):
                    records[addr].append(record)
            except MediumDecodeError as exc:
                error = exc
            self._turn = (self._turn + 1) % len(backends)
            for backend in backends[self._turn :] + backends[: self._turn]:
                backend._on_air(records[backend.address], arrival, error)


class ZenohMediumBackend:
    """A node's radio on the zenoh virtual medium (see the module docstring)."""

    name = "zenoh"
    #: ``transmit`` takes ``soft=True`` (see :func:`~swarmd.backends.base.takes_soft_delayed_tx`).
    soft_delayed_tx = True

    @staticmethod
    def check_config(config: dict[str, Any]) -> None:
        """Validate ``backends.zenoh`` before connecting (``ValueError`` naming the option)."""
        _options(config)

    def __init__(self, config: dict[str, Any], *, swarm: str, address: int, session: Any) -> None:
        if not 1 <= address <= 254:
            raise ValueError(f"address must be 1..254, got {address!r}")
        opts = _options(config)
        self.swarm = swarm
        self.address = address
        self.session = session
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        self.health = BackendHealth()
        #: Our drone's odometry, when the world flies drones (bounded like ``events``).
        self.sensor_events: asyncio.Queue[SensorEvent] = asyncio.Queue()
        self._latency_s = float(opts["latency_s"])
        #: How far ahead the runtime hands frames over (`base.handover_lead_s`), s.
        self.tx_lead_s = float(opts["tx_lead_s"])
        self._lead_ticks = round(self.tx_lead_s * TICKS_PER_S)
        self._tx_timeout_s = float(opts["tx_timeout_s"])
        self._max_queue = int(opts["max_queue"])
        self._tx_key = world_key(swarm, f"medium/tx/{address}")
        self._air_key = world_key(swarm, "medium/air")
        self._tap: _AirTap | None = None
        self._next_handle = 1
        #: Outstanding handles -> monotonic deadline for their TxDone.
        self._pending = PendingTx()
        self._clock = RadioClockEstimate()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pub: Any = None
        self._entities: list[Any] = []
        self._sweep: asyncio.TimerHandle | None = None
        self._started = False
        self._closed = False

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Subscribe to the air and to the world's liveliness; UP comes when the world is seen."""
        if self._started:
            raise RuntimeError("backend already started")
        self._started = True
        loop = self._loop = asyncio.get_running_loop()
        call = loop.call_soon_threadsafe
        on_world = self._on_world
        clock = time.monotonic

        def world_cb(sample: zenoh.Sample) -> None:
            call(on_world, sample.kind == zenoh.SampleKind.PUT)

        on_odometry = self._on_odometry

        def odometry_cb(sample: zenoh.Sample) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is closed
                call(on_odometry, sample.payload.to_bytes(), clock())

        session = self.session
        self._pub = session.declare_publisher(self._tx_key, **medium_publisher_options())
        self._tap = _AirTap.join(self, loop)
        self._entities = [
            self._pub,
            session.declare_subscriber(
                world_key(self.swarm, "medium/odometry"), direct_callback(odometry_cb)
            ),
            session.liveliness().declare_subscriber(
                world_key(self.swarm, "alive"), world_cb, history=True
            ),
        ]

    async def close(self) -> None:
        """Undeclare everything (the session is the runtime's). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._sweep is not None:
            self._sweep.cancel()
            self._sweep = None
        entities, self._entities = self._entities, []
        if self._tap is not None:
            subscriber = self._tap.leave(self)
            self._tap = None
            if subscriber is not None:
                entities.append(subscriber)
        self._pub = None
        if entities:
            await asyncio.to_thread(_undeclare, entities)
        self.health.state = BackendState.DOWN
        self.health.detail = "closed"

    # ---------------------------------------------------------------- radio

    def transmit(self, frame: bytes, at_ts: int | None = None, *, soft: bool = False) -> int:
        """Ask the world to send ``frame`` (now, or when our clock reads ``at_ts``); a handle.

        ``soft`` (with ``at_ts``): if that instant has passed when the world gets the
        request, send as soon as possible instead of answering "late".
        """
        if self._loop is None or self._closed:
            raise RuntimeError("backend not started or closed")
        handle = self._next_handle
        now = time.monotonic()
        if at_ts is None and self._lead_ticks:
            radio_now = self._clock.read(now)
            if radio_now is not None:  # before the first stamp: plainly immediate
                at_ts, soft = (radio_now + self._lead_ticks) & TS_MASK, True
        # ValueError on a frame the medium cannot carry:
        payload = encode_tx(handle, frame, at_ts, soft=soft)
        self._next_handle = handle % _U32 + 1
        health = self.health
        health.tx_requested += 1
        if health.state is not BackendState.UP:
            self._fail(handle, "backend-down")
            return handle
        # A delayed TX confirms once it is on air: its timeout counts from then.
        ahead = tx_lead_s(at_ts, self._clock.read(now), unknown_s=8.6)
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            health.detail = f"put failed: {exc}"
            self._fail(handle, "backend-down")
            return handle
        self._pending.add(handle, now + ahead + self._tx_timeout_s)
        if self._sweep is None:
            self._sweep = self._loop.call_later(_SWEEP_S, self._sweep_pending)
        return handle

    def radio_time(self) -> int | None:
        """Our radio's clock now, estimated from the stamps seen (None before the first)."""
        return self._clock.read(time.monotonic())

    # ---------------------------------------------------------------- internals

    def _emit(self, event: BackendEvent) -> None:
        emit_event(self.events, event, self._max_queue, self.health)

    def _fail(self, handle: int, status: str) -> None:
        failed = self.health.tx_failed
        failed[status] = failed.get(status, 0) + 1
        self._emit(TxDone(handle, None, status))

    def _on_world(self, alive: bool) -> None:
        """The world's token appeared (UP) or went away (DOWN)."""
        if self._closed:
            return
        health = self.health
        if alive:
            if health.state is BackendState.UP:
                return
            if health.state is BackendState.DOWN:
                health.reconnects += 1
            health.state = BackendState.UP
            health.detail = ""
            self._emit(StateChanged(BackendState.UP, "world alive"))
        else:
            if health.state is BackendState.DOWN:
                return
            health.state = BackendState.DOWN
            health.detail = "world gone"
            self._emit(StateChanged(BackendState.DOWN, "world gone"))
            for handle in self._pending.fail_all():
                self._fail(handle, "backend-down")

    def _on_air(
        self, records: list[AirRecord], arrival: float, error: MediumDecodeError | None
    ) -> None:
        """Our records of one air bundle: TxDones and RxFrames; then its malformation, if any."""
        if self._closed:
            return
        health = self.health
        clock = self._clock
        latency = self._latency_s
        for rec in records:
            on_air_at = arrival - rec.age_us * 1e-6 - latency
            d = rec.delivery
            if d is not None:
                health.rx_frames += 1
                clock.add(d.rx_ts, on_air_at)
                quality = LinkQuality(d.rx_power_dbm, d.fp_power_dbm)
                self._emit(RxFrame(rec.frame, d.rx_ts, quality, arrival))
            elif (reason := self._pending.settle(rec.handle)) is not None:
                health.drop(reason)  # late, or another node with our address
            elif rec.tx_ts is None:
                self._fail(rec.handle, rec.status)
            else:
                health.tx_done += 1
                clock.add(rec.tx_ts, on_air_at)
                self._emit(TxDone(rec.handle, rec.tx_ts, "ok"))
        if error is not None:
            health.drop(f"malformed:{error.reason}")

    def _on_odometry(self, payload: bytes, arrival: float) -> None:
        """An odometry bundle: our drone's record, if any, as a sensor event."""
        if self._closed:
            return
        try:
            rec = find_odometry(payload, self.address)
        except MediumDecodeError as exc:
            self.health.drop(f"malformed:{exc.reason}")
            return
        if rec is None:
            return
        queue = self.sensor_events
        queue.put_nowait(Odometry(arrival, rec.vx, rec.vy, rec.yaw_rate, rec.height))
        if queue.qsize() > self._max_queue:
            queue.get_nowait()
            self.health.drop("sensor-queue-overflow")

    def _sweep_pending(self) -> None:
        """Time out requests the world never answered (a lost message, a dying world)."""
        self._sweep = None
        if self._closed or self._loop is None:
            return
        now = time.monotonic()
        for handle in self._pending.expire(now):
            self._fail(handle, "timeout")
        if self._pending:
            self._sweep = self._loop.call_later(_SWEEP_S, self._sweep_pending)


def _undeclare(entities: list[Any]) -> None:
    for entity in entities:
        with contextlib.suppress(Exception):
            entity.undeclare()
