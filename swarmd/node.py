"""The node runtime: one robot's radio, ranging core and published state, on asyncio.

The runtime is the only place where the ranging core meets the outside world.
It feeds the core with ``now`` from one clock (the event loop's monotonic
clock), keeps one deadline for each thing it must do (the next transmission,
the core's timer, the next periodic publication), and after every input drains
the core's events to the publisher. Transmissions follow absolute deadlines
(next = previous deadline + a fresh interval), so lateness never accumulates
into drift; a frame handed to the radio more than 5 ms after it was due is
counted (``late_tx``: the runtime's own real-time performance). With a backend
that takes a soft delayed TX (the zenoh medium), each frame is built and handed
over a lead before its deadline (the backend's ``tx_lead_s``, else ``TX_LEAD_S``),
to go on air at the deadline in the
radio's clock (as firmware programs a DW3000's delayed TX): a loop that wakes a
few ms late then still transmits on time, so frames do not bunch up behind a
busy host. The radio says when the frame really went out; one more than 5 ms
after the instant asked for is counted apart (``late_on_air`` in ``status``:
on the virtual medium, a request that queued on its way to the world). A
handover that is itself past the deadline is an immediate TX.

Why it is callback-driven: on a small host most of a node's CPU went to the
machinery around each event (a task and an ``asyncio.wait`` per wake-up), not
to ranging. So the deadlines share one ``loop.call_at`` timer, re-armed only
when the earliest deadline moves earlier, and one long-lived task reads the
backend's queue, handling every event that is queued in one go. Zenoh
callbacks run on zenoh's threads; everything they produce reaches the loop
through the backend's queue, and the runtime is that queue's only reader.

The distances of everything handled in one go are put after it, back to back:
a put wakes zenoh's transmit thread, and puts that follow each other closely
share the wake-up and the socket write. Each distance is still its own ``range``
sample, published within microseconds of being computed.

RX-to-publish latency runs from a frame's arrival at the host (the backend's
:attr:`RxFrame.arrival`, stamped in its I/O callback) to the return of the
``range`` put, so it includes the time the frame waited for the loop; it is
kept as a histogram (:class:`LatencyHistogram`) over a sliding window and in
total.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import random
import threading
import time
from collections.abc import Callable
from typing import Any, Final

from swarmd import __version__
from swarmd.api import (
    BackendHealthPayload,
    HealthPayload,
    NeighborEntry,
    NeighborsPayload,
    StatusPayload,
    TdmaNeighborEntry,
    TdmaPayload,
    key,
)
from swarmd.backends.base import (
    Backend,
    BackendState,
    RxFrame,
    SensorEvent,
    StateChanged,
    TxDone,
    handover_lead_s,
    ranges_onboard,
    sensor_events,
    takes_soft_delayed_tx,
)
from swarmd.config import NodeConfig
from swarmd.keys import CounterStore, HeardCounters, load_keyring
from swarmd.mac import wire
from swarmd.mac.auth import AuthError, Keyring, Verifier, seal
from swarmd.mac.dstwr import TS_MASK, signed_delta
from swarmd.mac.events import DistanceMeasured, MessageDropped
from swarmd.mac.message import SenderState
from swarmd.mac.ranging import Selection, SwarmRanging, tdma_hears
from swarmd.mac.schedule import PeriodKind
from swarmd.mac.tdma import slots_of
from swarmd.node_estimation import NodeEstimation
from swarmd.node_tdma import NodeTdma
from swarmd.sim.clock import TICKS_PER_S

#: A transmission started later than this after its deadline counts as late, s.
LATE_TX_S: Final = 0.005
#: How long before its deadline a frame is handed to a backend that takes soft delayed TX
#: (or a TDMA slot's frame to any backend), unless the backend has a ``tx_lead_s``, s.
TX_LEAD_S: Final = 0.005
#: asyncio may run a timer this much before its time; a deadline this close counts as due, s.
_EARLY_S: Final = 1e-6
#: Longest the node's timer sleeps, s (the systemd watchdog wants a ping every 5 s).
_ALIVE_S: Final = 1.0
#: How often the senders' newest frame counters are saved (a crash forgets at most this).
_HEARD_SAVE_S: Final = 10.0
#: At most one "address in use" warning this often, s.
_ADDRESS_WARNING_S: Final = 60.0
_LATE_TICKS: Final = round(LATE_TX_S * TICKS_PER_S)
#: A delayed TX is "at its time" when on air within this of the instant asked for: the
#: DW3000 schedules in units of 512 ticks (8 ns), ignoring the low 9 bits of the time.
_AT_TIME_TICKS: Final = 512
#: Frames handed over and awaiting their TX-done; beyond this the oldest are forgotten
#: (a backend whose event queue overflowed lost their TX-done).
_MAX_PENDING_TX: Final = 64

log = logging.getLogger("swarmd.node")


def _slots(mask: int) -> list[int]:
    return list(slots_of(mask))


class LatencyHistogram:
    """Latencies in fixed bins, in total and over a sliding window of whole slots.

    Recording is two list increments (it runs for every distance); quantiles are
    computed only when asked (a ``status`` query). The cumulative counts let a
    reader take the difference of two snapshots for any window it likes.
    """

    __slots__ = ("_slot_end", "_slots", "bin_s", "slot_s", "total")

    @property
    def window_s(self) -> float:
        """Length of the sliding window, s."""
        return self.slot_s * len(self._slots)

    def __init__(
        self, *, bin_s: float = 0.0001, bins: int = 500, slot_s: float = 1.0, slots: int = 10
    ) -> None:
        if not (bin_s > 0 and bins >= 1 and slot_s > 0 and slots >= 1):
            raise ValueError("bin_s and slot_s must be > 0, bins and slots >= 1")
        self.bin_s = bin_s
        self.slot_s = slot_s
        #: Counts per bin since the start; the last bin holds everything beyond the others.
        self.total = [0] * (bins + 1)
        #: The window: one histogram per slot, the newest last.
        self._slots = [[0] * (bins + 1) for _ in range(slots)]
        self._slot_end = -math.inf

    def record(self, latency_s: float, now: float) -> None:
        """Count one latency, observed at monotonic time ``now``."""
        if now >= self._slot_end:
            self._advance(now)
        top = len(self.total) - 1
        i = int(latency_s / self.bin_s) if latency_s > 0 else 0
        if i > top:
            i = top
        self.total[i] += 1
        self._slots[-1][i] += 1

    def _advance(self, now: float) -> None:
        slots = self._slots
        if now >= self._slot_end + self.slot_s * len(slots):
            for counts in slots:
                counts[:] = [0] * len(counts)
            self._slot_end = now + self.slot_s
            return
        while now >= self._slot_end:
            oldest = slots.pop(0)
            oldest[:] = [0] * len(oldest)
            slots.append(oldest)
            self._slot_end += self.slot_s

    def window(self, now: float) -> list[int]:
        """Counts per bin over the last ``slots × slot_s`` seconds (the current slot included)."""
        if now >= self._slot_end:
            self._advance(now)
        return [sum(column) for column in zip(*self._slots, strict=True)]

    def quantile_s(self, counts: list[int], q: float) -> float | None:
        """The ``q`` quantile of ``counts`` (upper edge of its bin), s; None without samples."""
        return quantile_s(counts, q, self.bin_s)


def quantile_s(counts: list[int], q: float, bin_s: float) -> float | None:
    """The ``q`` quantile of a histogram with bins of ``bin_s`` (upper edge of its bin), s."""
    n = sum(counts)
    if not n:
        return None
    rank = max(1, math.ceil(q * n))
    seen = 0
    for i, c in enumerate(counts):
        seen += c
        if seen >= rank:
            return (i + 1) * bin_s
    raise AssertionError("unreachable")


class _Publisher:
    """Declared zenoh publishers of one node, and JSON encoding of payloads."""

    def __init__(
        self, session: Any, swarm: str, address: int, *, relpose: bool = False, tdma: bool = False
    ) -> None:
        import zenoh

        json_enc = zenoh.Encoding.APPLICATION_JSON
        leaves = ("range", "neighbors", "health") + (("relpose",) if relpose else ())
        leaves += ("tdma",) if tdma else ()
        self._pubs = {
            leaf: session.declare_publisher(key(swarm, address, leaf), encoding=json_enc)
            for leaf in leaves
        }
        self._range = self._pubs["range"]
        self._range_head = f'{{"node":{address},"t":'

    def put(self, leaf: str, payload: Any) -> None:
        self._pubs[leaf].put(payload.model_dump_json())

    def put_range(self, t: float, event: DistanceMeasured) -> None:
        """A ``range`` payload, written directly (one per distance: the hot path).

        The same JSON as ``RangePayload(...).model_dump_json()`` (a test keeps them
        equal), without building and validating a model for every distance.
        """
        self._range.put(
            f'{self._range_head}{t!r},"peer":{event.peer},"distance_m":{event.distance_m!r},'
            f'"kind":"{event.kind.value}","seq":{event.seq},"tof_ticks":{event.tof_ticks}}}'
        )

    def undeclare(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


class RangeOutbox:
    """The ``range`` puts of every node of a process: one burst per turn of the loop.

    A put that finds zenoh's transmit thread asleep pays for waking it (25-35 µs
    here, against 3-5 µs for each further put of the same burst), and every burst
    is a batch that the router and each subscriber wake up for. So the distances
    that the nodes of a process compute in one turn of the event loop (one air
    bundle, mostly) are put back to back at the start of the next turn, instead
    of in one short burst per node (docs/benchmarks.md § Daemon).
    """

    def __init__(self) -> None:
        self._due: list[Node] = []

    def defer(self, node: Node, loop: asyncio.AbstractEventLoop) -> None:
        """Put ``node``'s distances in the coming burst (once per node and burst)."""
        if not self._due:
            loop.call_soon(self._flush)
        self._due.append(node)

    def _flush(self) -> None:
        due, self._due = self._due, []
        for node in due:
            node.put_ranges()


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
        outbox: RangeOutbox | None = None,
    ) -> None:
        self.config = config
        self.address = config.node.address
        self.session = session
        self.backend = backend
        self.core = SwarmRanging(self.address, config.ranging.to_config())
        self.period = config.schedule.model_for(self.address)
        self.rng = rng or random.Random(self.address)
        self._wall = wall_clock
        #: Frame authentication (docs/security.md): keys, verifier, persistent frame counter.
        self._keyring: Keyring | None = None
        self._verifier: Verifier | None = None
        self._counter: CounterStore | None = None
        #: The senders' newest counters, saved every _HEARD_SAVE_S and at stop.
        self._heard: HeardCounters | None = None
        self._next_heard_save = 0.0
        self._next_address_warning = -math.inf
        self._next_seq: int | None = None
        auth = config.auth
        if auth.enabled and auth.key_file is not None and auth.counter_file is not None:
            self._keyring = load_keyring(auth.key_file, config.swarm)
            self._heard = HeardCounters(HeardCounters.beside(auth.counter_file))
            self._verifier = Verifier(self._keyring, floors=self._heard.load())
            self._counter = CounterStore(auth.counter_file)
            self._next_seq = self._counter.start()
        #: Backend handle -> (message seq, the at_ts asked for, or None: immediate).
        self._pending_tx: dict[int, tuple[int, int | None]] = {}
        lead_s = handover_lead_s(backend, TX_LEAD_S)
        self._tx_lead_s = lead_s if takes_soft_delayed_tx(backend) else 0.0
        self.frames_sent = 0
        self.late_tx = 0
        #: Frames handed over in time that the radio still sent > LATE_TX_S after at_ts.
        self.late_on_air = 0
        #: Delayed TX on air at the radio time asked for (within 8 ns), and elsewhere: how
        #: exactly TDMA slots are met, whatever the loop's jitter.
        self.delayed_tx_at_time = 0
        self.delayed_tx_moved = 0
        #: TDMA over a backend that offers soft delayed TX (the zenoh medium): hand slots
        #: over soft (sent at once if late) until one went on air at its time, and again
        #: after a "late" refusal; hard otherwise. A hard TX that comes too late is refused,
        #: never sent into another node's slot, but a radio clock estimated from stamps
        #: (the zenoh backend's) can start or fall more than the lead behind, and only a
        #: frame on air brings it a fresh stamp.
        self._tdma_soft = True
        self.tx_failed: dict[str, int] = {}
        self._warned_left_out = False
        self._lag_max = 0.0
        self._started_mono = 0.0
        #: RX-to-publish latencies: arrival at the host to the return of the range put.
        self.rx_to_publish = LatencyHistogram()
        #: Distances computed but not yet put: (wall time, event, arrival of the frame or None).
        self._unpublished: list[tuple[float, DistanceMeasured, float | None]] = []
        #: Where they wait for their put when several nodes share the process (swarmd.daemon);
        #: None: put at once (alone, a burst of its own is what a node gets anyway).
        self._outbox = outbox
        self._in_outbox = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publisher: _Publisher | None = None
        self._token: Any = None
        self._queryable: Any = None
        # The deadlines (monotonic, s) and the one timer that serves them.
        self._next_tx = math.inf
        self._next_publish = math.inf
        #: The timer wakes at least this often (on_tick, the watchdog, must not depend on a
        #: node having frequent deadlines: an onboard node with a long publish interval).
        self._next_alive = math.inf
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = math.inf
        #: Set (with an exception) when a timer callback fails: the node must stop.
        self._failed: asyncio.Future[None] | None = None
        #: Called on every deadline the runtime serves (the systemd watchdog hooks in here).
        self.on_tick: Callable[[], None] | None = None
        #: Own odometry and relative localization (swarmd.node_estimation): with a backend
        #: that reports odometry, or with estimation enabled.
        self._sensors = sensor_events(backend)
        self.estimation: NodeEstimation | None = None
        if self._sensors is not None or config.estimation.enabled:
            self.estimation = NodeEstimation(config.estimation, self.address, wall_clock=wall_clock)
        #: The radio ranges by itself (a Crazyflie in onboard mode): our core never transmits.
        self._onboard = ranges_onboard(backend)
        #: mac = "tdma": the slots of the TDMA core, in the radio's clock (swarmd.node_tdma).
        self.tdma: NodeTdma | None = None
        if config.mac == "tdma":
            assert config.tdma.n_slots is not None  # NodeConfig checks it
            self.tdma = NodeTdma(self.address, config.tdma.to_config(config.tdma.n_slots),
                                 lead_s)  # fmt: skip

    # -- lifecycle ---------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event, *, on_ready: Callable[[], None] | None = None) -> None:
        """Run until ``stop`` is set; then publish a last health, withdraw liveliness, close."""
        loop = self._loop = asyncio.get_running_loop()
        self._started_mono = loop.time()
        swarm = self.config.swarm
        self._publisher = _Publisher(
            self.session, swarm, self.address, relpose=self.config.estimation.enabled,
            tdma=self.tdma is not None,
        )  # fmt: skip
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
            self.put_ranges()  # now: an outbox burst would come after the undeclaration
            self._publish_periodic(loop.time())
            self._shutdown_declarations()
            await self.backend.close()
            self._save_heard()

    def _save_heard(self) -> None:
        """Persist the senders' newest counters (a restart then refuses their recordings)."""
        if self._heard is not None and self._verifier is not None:
            self._heard.save(self._verifier.newest())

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
        """Serve deadlines and backend events until ``stop``; a failure in either ends it."""
        loop = asyncio.get_running_loop()
        now = loop.time()
        self._next_tx = now + self.period.first_offset(self.rng)
        if self.tdma is not None:
            self._next_tx = now + self._tx_lead_s  # due now: start the core on the radio's clock
        if self._onboard:
            self._next_tx = math.inf
        self._next_publish = now + self.config.publish.interval_s
        self._next_alive = now + _ALIVE_S
        self._failed = loop.create_future()
        self._arm(loop.time())
        reader = loop.create_task(self._read_events(), name=f"swarmd-node-{self.address}-events")
        stopping = loop.create_task(stop.wait())
        watched: set[asyncio.Future[Any]] = {reader, stopping, self._failed}
        estimating = self._estimation_tasks(loop)
        watched.update(estimating)
        try:
            await asyncio.wait(watched, return_when=asyncio.FIRST_COMPLETED)
            for done in (self._failed, reader):
                if done.done():
                    done.result()  # only ever done by failing: re-raise it here
        finally:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            self._timer_at = math.inf
            for task in (reader, stopping, *estimating):
                task.cancel()
            await asyncio.gather(reader, stopping, *estimating, return_exceptions=True)

    async def _read_events(self) -> None:
        """The backend queue's only reader: every queued event in one go, then the deadlines."""
        loop = asyncio.get_running_loop()
        events = self.backend.events
        handle = self._handle
        while True:
            event = await events.get()
            handle(event, loop.time())
            while not events.empty():
                handle(events.get_nowait(), loop.time())
            self._publish_ranges()
            timer = self.core.get_timer()
            if timer is not None and timer < self._timer_at:
                self._arm(loop.time())

    def _arm(self, now: float) -> None:
        """Point the one timer at the earliest deadline (moving it only when that changed)."""
        timer = self.core.get_timer()
        due = min(
            self._tx_due(),
            self._next_publish,
            self._next_alive,
            timer if timer is not None else math.inf,
        )
        if due == self._timer_at and self._timer is not None:
            return
        if self._timer is not None:
            self._timer.cancel()
        assert self._loop is not None
        self._timer_at = due
        self._timer = None
        if due < math.inf:
            self._timer = self._loop.call_at(max(due, now), self._on_deadline)

    def _on_deadline(self) -> None:
        """The timer: do whatever is due (transmit, the core's timer, periodic publishing)."""
        assert self._loop is not None
        loop = self._loop
        self._timer = None
        try:
            now = loop.time()
            due_at = now + _EARLY_S
            if due_at >= self._timer_at:
                self._lag_max = max(self._lag_max, now - self._timer_at)
            if due_at >= self._tx_due() and self.tdma is not None:
                self._next_tx = now + self._tdma_step(now) + self._tx_lead_s
            elif due_at >= self._tx_due():
                self._transmit(now)
                self._next_tx = self._next_deadline(self._next_tx, now)
            timer = self.core.get_timer()
            if timer is not None and due_at >= timer:
                self.core.handle_timer(now)
            self._drain_core(now)
            self._publish_ranges()
            if due_at >= self._next_publish:
                self._publish_periodic(now)
                self._next_publish += self.config.publish.interval_s
                if self._next_publish < now:
                    self._next_publish = now + self.config.publish.interval_s
            self._next_alive = now + _ALIVE_S
            if now >= self._next_heard_save:
                self._save_heard()
                self._next_heard_save = now + _HEARD_SAVE_S
            if self.on_tick is not None:
                self.on_tick()
        except Exception as exc:  # a bug: stop the node (as an exception in a task would)
            if self._failed is not None and not self._failed.done():
                self._failed.set_exception(exc)
            return
        self._timer_at = math.inf
        self._arm(loop.time())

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
            data = event.data
            if self._verifier is not None:
                try:
                    data = self._verifier.open(data, self._wall())
                except AuthError as exc:  # forged, altered, replayed: never ranged with
                    self.core.refuse_frame(now, exc.reason)
                    self._drain_core(now)
                    return
            arrival = now if event.arrival is None else event.arrival
            if self.estimation is None and self.tdma is None:
                self.core.receive_frame(data, event.rx_ts, now)
                self._drain_core(now, rx_arrival=arrival)
                return
            try:  # decoded here: the localizer wants the neighbour's state block too
                msg = wire.decode(data)
            except wire.DecodeError:
                self.core.receive_frame(data, event.rx_ts, now)  # counts it as malformed
                self._drain_core(now)
                return
            dropped = self.core.receive(msg, event.rx_ts, now)
            self._drain_core(now, rx_arrival=arrival)  # its distances before its state
            if self.tdma is not None and msg.tdma is not None and tdma_hears(dropped):
                self.tdma.receive(event.rx_ts, msg.src, msg.tdma)
            if self.estimation is not None and dropped is None:
                self.estimation.message(msg, now)
        elif isinstance(event, TxDone):
            pending = self._pending_tx.pop(event.handle, None)
            if pending is None:
                return
            seq, at_ts = pending
            if event.status == "ok" and event.tx_ts is not None:
                if at_ts is not None:
                    off = signed_delta(event.tx_ts, at_ts)
                    if abs(off) <= _AT_TIME_TICKS:
                        self.delayed_tx_at_time += 1
                        self._tdma_soft = False
                    else:
                        self.delayed_tx_moved += 1
                    if off > _LATE_TICKS:
                        self.late_on_air += 1  # handed over in time, yet on air late (moved)
                self.core.tx_done(seq, event.tx_ts, now)
            else:
                self.tx_failed[event.status] = self.tx_failed.get(event.status, 0) + 1
                if event.status == "late":
                    self._tdma_soft = True
        # StateChanged: the backend keeps its own health; nothing to do for the core.

    def _tx_due(self) -> float:
        """When the next transmission is handed to the backend (its deadline, or a lead before)."""
        return self._next_tx - self._tx_lead_s

    def _tdma_step(self, now: float) -> float:
        """TDMA: hand over the frame of a slot that is a lead away; seconds until the next one."""
        assert self.tdma is not None
        radio = self.backend.radio_time()
        if radio is None:
            # A backend that learns its radio's clock from stamps (the zenoh medium) knows it
            # after one frame: send a plain one now and then until it does.
            self._transmit(now)
            return 0.2
        tx, wait_s, new_frame = self.tdma.due(radio)
        if new_frame:
            self._publish_tdma()
        if tx is None:
            return wait_s
        if self.backend.health.state is not BackendState.UP:
            self.tx_failed["backend-down"] = self.tx_failed.get("backend-down", 0) + 1
            return wait_s
        self.core.handle_timer(now)
        state = None if self.estimation is None else self.estimation.state_block(now)
        seq, frame = self._frame(now, state, self.tdma.block(tx))
        at_ts = self.tdma.at_ts(tx)
        # Soft only while its instant is still ahead: a soft frame already late would go
        # on air "as soon as possible", in a later slot, another node's.
        ahead = signed_delta(at_ts, radio) > 0
        if self._tdma_soft and ahead and takes_soft_delayed_tx(self.backend):
            handle = self.backend.transmit(frame, at_ts, soft=True)  # type: ignore[call-arg]
        else:  # hard: too late for its slot, it is refused ("late" in tx_failed)
            handle = self.backend.transmit(frame, at_ts)
        self._sent(handle, seq, at_ts)
        return wait_s

    def _publish_tdma(self) -> None:
        """The ``tdma`` payload: own slots, timing and the 2-hop schedule view."""
        assert self.tdma is not None
        core, publisher = self.tdma.core, self._publisher
        if core is None or publisher is None:
            return
        cfg = core.config
        view = core.view()
        neighbors = [
            TdmaNeighborEntry(
                peer=peer, send_slots=sorted(_slots(state.send_mask)),
                candidate_slots=sorted(_slots(state.candidates)) if state.cs_known else [],
            )
            for peer, state in sorted(view.items())
            if peer != self.address
        ]  # fmt: skip
        publisher.put(
            "tdma",
            TdmaPayload(
                node=self.address, t=self._wall(), frame=core.frame, n_slots=cfg.n_slots,
                slot_s=cfg.slot_s, guard_s=cfg.guard_s, frame_s=cfg.frame_s,
                send_slots=sorted(core.send_slots), candidate_slots=sorted(core.candidate_slots),
                converged=core.converged, root=core.root, neighbors=neighbors,
                late_tx=self.tdma.late_tx, clock_jumps=self.tdma.clock.jumps,
            ),
        )  # fmt: skip

    def _transmit(self, now: float) -> None:
        """Hand the next frame over: delayed to its deadline, or at once if that has passed."""
        deadline = self._next_tx
        if now - (deadline - self._tx_lead_s) > LATE_TX_S:
            self.late_tx += 1
        if self.backend.health.state is not BackendState.UP:
            self.tx_failed["backend-down"] = self.tx_failed.get("backend-down", 0) + 1
            return
        self.core.handle_timer(now)
        state = None if self.estimation is None else self.estimation.state_block(now)
        seq, frame = self._frame(now, state)
        at_ts = None
        radio_now = self.backend.radio_time() if self._tx_lead_s else None
        if radio_now is not None and deadline > now:
            at_ts = (radio_now + round((deadline - now) * TICKS_PER_S)) & TS_MASK
            handle = self.backend.transmit(frame, at_ts, soft=True)  # type: ignore[call-arg]
        else:
            handle = self.backend.transmit(frame)
        self._sent(handle, seq, at_ts)

    def _frame(
        self, now: float, state: SenderState | None, tdma: bytes | None = None
    ) -> tuple[int, bytes]:
        """The next message's sequence number and frame, sealed when the swarm has keys."""
        if self._keyring is None:
            msg = self.core.build_message(now, state=state, tdma=tdma)
            return msg.seq, wire.encode(msg)
        # Authenticated: the frame counter is the seq, continued across restarts.
        assert self._counter is not None and self._next_seq is not None
        msg = self.core.build_message(now, seq=self._next_seq, state=state, tdma=tdma)
        self._counter.advance(msg.seq)
        self._next_seq = msg.seq + 1
        return msg.seq, seal(wire.encode(msg), self._keyring, self._wall())

    def _sent(self, handle: int, seq: int, at_ts: int | None) -> None:
        """Remember a handed-over frame until its TX-done (a bounded number of them)."""
        pending = self._pending_tx
        pending[handle] = (seq, at_ts)
        if len(pending) > _MAX_PENDING_TX:  # TX-done never came for the oldest: forget them
            for stale in list(pending)[:-_MAX_PENDING_TX]:
                del pending[stale]
        self.frames_sent += 1

    # -- outputs -----------------------------------------------------------------------------

    def _drain_core(self, now: float, rx_arrival: float | None = None) -> None:
        """Take the core's events; distances wait for :meth:`_publish_ranges`."""
        estimation = self.estimation
        for event in self.core.events():
            if isinstance(event, DistanceMeasured):
                self._unpublished.append((self._wall(), event, rx_arrival))
            elif isinstance(event, MessageDropped) and event.reason == "own-address":
                self._warn_address_in_use(now)
            if estimation is not None:
                estimation.ranging_event(event)

    def _warn_address_in_use(self, now: float) -> None:
        """A frame from our own address: another node has it (once a minute, on the log)."""
        if now >= self._next_address_warning:
            self._next_address_warning = now + _ADDRESS_WARNING_S
            log.warning(
                "node %d: another radio sends as address %d in swarm %s; its frames are "
                "dropped (own-address) and both nodes' neighbours confuse the two",
                self.address, self.address, self.config.swarm,
            )  # fmt: skip

    def _publish_ranges(self) -> None:
        """Put the distances not yet published, or have them put in the outbox's coming burst."""
        if self._outbox is None:
            self.put_ranges()
        elif self._unpublished and not self._in_outbox:
            assert self._loop is not None
            self._in_outbox = True
            self._outbox.defer(self, self._loop)

    def put_ranges(self) -> None:
        """Put every distance not yet published, one ``range`` sample each (the outbox calls it)."""
        self._in_outbox = False
        publisher = self._publisher
        if not self._unpublished:
            return
        pending, self._unpublished = self._unpublished, []
        if publisher is None:
            return
        record = self.rx_to_publish.record
        monotonic = time.monotonic
        for t, event, arrival in pending:
            publisher.put_range(t, event)
            if arrival is not None:
                done = monotonic()
                record(done - arrival, done)

    def _estimation_tasks(self, loop: asyncio.AbstractEventLoop) -> list[asyncio.Task[None]]:
        """The sensor reader and the ``relpose`` publisher, when there is anything to do."""
        tasks = []
        if self.estimation is not None and self._sensors is not None:
            tasks.append(loop.create_task(
                self._read_sensors(self._sensors), name=f"swarmd-node-{self.address}-sensors"
            ))  # fmt: skip
        if self.estimation is not None and self.estimation.localizer is not None:
            tasks.append(loop.create_task(
                self._publish_relpose(), name=f"swarmd-node-{self.address}-relpose"
            ))  # fmt: skip
        return tasks

    async def _read_sensors(self, queue: asyncio.Queue[SensorEvent]) -> None:
        """The backend's sensor queue: own odometry; a radio's own distances go out as ranges."""
        loop = asyncio.get_running_loop()
        estimation = self.estimation
        assert estimation is not None
        while True:
            event = await queue.get()
            payload = estimation.sensor(event, loop.time())
            if payload is not None and self._publisher is not None:
                self._publisher.put("range", payload)

    async def _publish_relpose(self) -> None:
        """Publish every tracked neighbour's estimate at ``publish_hz``, drift-free."""
        loop = asyncio.get_running_loop()
        estimation = self.estimation
        assert estimation is not None
        period = 1.0 / self.config.estimation.publish_hz
        due = loop.time() + period
        while True:
            await asyncio.sleep(max(0.0, due - loop.time()))
            now = loop.time()
            estimation.timer(now)
            payload = estimation.relpose(now)
            if payload is not None and self._publisher is not None:
                self._publisher.put("relpose", payload)
            due += period
            if due < now:  # fell behind (a stalled loop): skip, do not burst
                due = now + period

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
        self._warn_left_out()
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

    def _warn_left_out(self) -> None:
        """Once: peers that never get a body unit (address order, more than ``max_units``)."""
        left_out = self.core.counters.left_out
        if self._warned_left_out or not left_out:
            return
        if self.core.config.selection is Selection.ADDRESS:
            self._warned_left_out = True
            log.warning(
                "node %d: %d neighbours get no body unit in our messages (%d fit, in "
                "address order), so they compute no distance to us; set "
                'ranging.selection = "bus-boarding" to report to every neighbour in turn',
                self.address, left_out, self.core.config.max_units,
            )  # fmt: skip

    def status(self) -> StatusPayload:
        loop = self._loop
        now = loop.time() if loop is not None else self._started_mono
        hist = self.rx_to_publish
        window = hist.window(time.monotonic())

        def ms(q: float) -> float | None:
            s = hist.quantile_s(window, q)
            return None if s is None else round(s * 1000, 3)

        return StatusPayload(
            node=self.address,
            t=self._wall(),
            version=__version__,
            uptime_s=now - self._started_mono,
            config=_redacted(json.loads(self.config.model_dump_json())),
            counters={
                "frames_sent": self.frames_sent,
                "late_tx": self.late_tx,
                "late_on_air": self.late_on_air,
                "delayed_tx": {"at_time": self.delayed_tx_at_time, "moved": self.delayed_tx_moved},
                "tx_failed": dict(self.tx_failed),
                "frames_received": self.core.counters.received,
                "frames_processed": self.core.counters.processed,
                "dropped": dict(self.core.counters.dropped),
                "distances": self.core.counters.distances,
                # Computed distances withheld, by reason (docs/reliability.md, the clock check).
                "distances_refused": {"clock-check": self.core.clock_refused},
                "neighbors": self.core.neighbor_count,
                # Neighbours the last message had no body unit for (ranging.max_units).
                "neighbors_left_out": self.core.counters.left_out,
                "rx_to_publish_window_s": hist.window_s,
                "rx_to_publish_p50_ms": ms(0.50),
                "rx_to_publish_p99_ms": ms(0.99),
                "rx_to_publish_max_ms": ms(1.0),
                "rx_to_publish_hist": {
                    "bin_ms": hist.bin_s * 1000,
                    "counts": {str(i): c for i, c in enumerate(hist.total) if c},
                },
                "backend": self.backend.health.to_json(),
                "estimation": None if self.estimation is None else self.estimation.status(),
                # For soak tests: growth here is a leak.
                "asyncio_tasks": len(asyncio.all_tasks(loop)) if loop is not None else 0,
                "threads": threading.active_count(),
            },
        )

    def _on_query(self, query: Any) -> None:
        """Zenoh thread: hand the query to the loop, which replies (never block here)."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self._reply, query)

    def _reply(self, query: Any) -> None:
        import zenoh

        try:
            # Reply on our own key: a wildcard query (*/status) gets one reply per node.
            query.reply(
                key(self.config.swarm, self.address, "status"),
                self.status().model_dump_json(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        finally:
            query.drop()


def _redacted(config: dict[str, Any]) -> dict[str, Any]:
    """The config for the status reply, without zenoh's extra settings (TLS keys, passwords)."""
    zenoh = config.get("zenoh")
    if isinstance(zenoh, dict) and zenoh.get("extra"):
        zenoh["extra"] = dict.fromkeys(zenoh["extra"], "<redacted>")
    return config
