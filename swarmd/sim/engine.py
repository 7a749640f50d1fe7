"""The discrete-event simulator: the real ranging cores over the modelled DW3000 medium.

Only two kinds of events go through the event queue: a node starts a
transmission, and a transmission ends. Reception processing needs no events of
its own: a received frame waits in the node's bounded receive queue and its
processing time is known when it is enqueued (the ranging task is a FIFO
server), so the node's core is fed its pending receptions lazily, in order,
just before the node's next transmission and at the end of the run. That is
exactly the order of calls the core would see on hardware, including the case
where a node transmits before it has processed a frame it already received
(spec D3).

Each node has its own DW3000 clock (40-bit, offset, drift): timestamps, wraps
and drift reach the cores exactly as on hardware.

Every frame is encoded when it is sent and decoded once; all its receivers get
that one decoded message, so they see exactly what the wire carries (body unit
seqs modulo 2^16, body units looked up in place).

MAC: with ``mac = "aloha"`` each node transmits at the intervals of its period
model; with ``mac = "tdma"`` each node runs a :class:`~swarmd.mac.tdma.TdmaNode`
on its own drifting clock (local seconds = the unwrapped tick reading): at each
of its frame starts the engine asks it for the frame's transmissions, converts
their local start times to true time with :meth:`NodeClock.true_time_of` (the
radio's delayed TX), and sends the SRv2 message with the TDMA block in
``RangingMessage.tdma`` at each. A reception reaches the TDMA core with the
receiver's local time of the frame's start (its RX timestamp), in the same
processing step that feeds the ranging core. The engine holds no scheduling
logic of its own.

Cost: for a 25-node swarm most of the time goes to the ranging cores
themselves; the engine keeps its own per-reception work small (static swarms
reuse each sender's neighbourhood and the true pair distances, per-node
lookups instead of tuple-keyed ones). ``swarmd bench sim`` measures it
(docs/benchmarks.md).
"""

from __future__ import annotations

import heapq
import math
import random
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from swarmd.mac import wire
from swarmd.mac.dstwr import SPEED_OF_LIGHT, TICK_S, TS_MASK
from swarmd.mac.events import DistanceMeasured, RangingKind
from swarmd.mac.message import Extension, RangingMessage, SenderState
from swarmd.mac.ranging import ProtocolName, SwarmRanging, tdma_hears
from swarmd.mac.schedule import PeriodKind, PeriodModel
from swarmd.mac.tdma import TdmaBlock, TdmaConfig, TdmaNode, decode_block
from swarmd.mac.tdma import Transmission as SlotTx
from swarmd.mac.wire import DecodeError
from swarmd.sim.clock import NodeClock
from swarmd.sim.medium import LOSS_REASONS, Medium, ReceiveQueue, Transmission
from swarmd.sim.mobility import Mobility, Static
from swarmd.sim.scenario import Scenario
from swarmd.stats import PairCounts, RunningError
from swarmd.trace import TraceRecord


class NodeApp(Protocol):
    """Per-node logic that rides on the ranging messages (odometry, EKFs, maps).

    The engine asks it what to put in each outgoing message and tells it of
    every message the node's core processed and every distance it measured,
    all at the true simulated time ``t``. One app per node, made by the
    ``apps`` factory given to :class:`Simulation`.
    """

    def outgoing(self, t: float) -> tuple[SenderState | None, tuple[Extension, ...]]:
        """The sender state and extension blocks of the message sent at ``t``."""
        ...

    def incoming(self, msg: RangingMessage, t: float) -> None:
        """The node's core has just processed ``msg``."""
        ...

    def distance(self, event: DistanceMeasured, truth: float, t: float) -> None:
        """The node measured ``event`` (``truth``: the true distance at the measurement)."""
        ...


#: Makes the app of one node, given its address.
AppFactory = Callable[[int], NodeApp]


@dataclass(slots=True)
class SimNode:
    addr: int
    core: SwarmRanging
    clock: NodeClock
    rxq: ReceiveQueue
    period: PeriodModel
    rng: random.Random
    #: Received frames waiting for the ranging task: (processing time, message, rx stamp,
    #: the TDMA block and the local RX time in s when the node runs TDMA).
    pending: deque[tuple[float, RangingMessage, int, tuple[TdmaBlock | bytes, float] | None]] = (
        field(default_factory=deque)
    )
    sent: int = 0
    #: This node's entries of Simulation.pairs, by peer (an int-keyed lookup per reception).
    heard: dict[int, PairCounts] = field(default_factory=dict)
    #: True distance to each peer, when nobody moves (else computed per distance).
    static_truth: dict[int, float] | None = None
    #: Logic riding on this node's messages, if the run has any.
    app: NodeApp | None = None
    #: The node's TDMA scheduler (``mac = "tdma"``), on the node's local clock.
    tdma: TdmaNode | None = None
    #: Its send and candidate slots at the last frame start (to see the schedule settle).
    tdma_sets: tuple[int, int] = (0, 0)


def local_s(clock: NodeClock, t: float) -> float:
    """The node's local time in seconds at true time ``t``: its tick reading, unwrapped."""
    return clock.offset_ticks * TICK_S + clock.rate * t


def true_time_at(clock: NodeClock, local: float, near_true_time: float) -> float:
    """True time at which ``clock`` reads ``local`` seconds (delayed TX at a radio time)."""
    return clock.true_time_of(round(local / TICK_S) & TS_MASK, near_true_time)


@dataclass(slots=True)
class _OnAir:
    tx: Transmission
    node: SimNode
    #: The message as its receivers decode it from the frame.
    msg: RangingMessage
    #: Its TDMA block, decoded once for every receiver (the raw bytes if malformed).
    block: TdmaBlock | bytes | None = None


#: A callback told of every distance: (node, measurement, true distance at that time).
DistanceSink = Callable[[int, DistanceMeasured, float], None]


class Simulation:
    """One run of a scenario. Deterministic: same scenario and seed, same result."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int | None = None,
        protocol: ProtocolName | None = None,
        duration_s: float | None = None,
        record_trace: bool = False,
        on_distance: DistanceSink | None = None,
        apps: AppFactory | None = None,
        mobility: Mobility | None = None,
    ) -> None:
        """One run of ``scenario``; ``mobility``, if given, replaces the scenario's motion model.

        Its nodes are then the swarm (e.g. drones flying closed loop on what their nodes estimate).
        """
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.duration = scenario.duration_s if duration_s is None else duration_s
        self.config = scenario.ranging.to_config(protocol)
        master = random.Random(self.seed)
        streams = {name: random.Random(master.getrandbits(64)) for name in
                   ("mobility", "clocks", "medium", "schedule")}  # fmt: skip
        self.mobility: Mobility = (
            scenario.mobility.build(scenario.nodes, streams["mobility"])
            if mobility is None
            else mobility
        )
        #: Positions when nobody ever moves: the medium and the truth then reuse distances.
        self.static_positions = (
            self.mobility.positions if isinstance(self.mobility, Static) else None
        )
        medium_cfg = scenario.medium
        self.medium = Medium(
            medium_cfg.phy_config(),
            medium_cfg.channel_config(),
            medium_cfg.error_config(),
            streams["medium"],
            static_positions=self.static_positions,
        )
        self.mac_overhead = medium_cfg.phy.mac_overhead_bytes
        rx_cfg = medium_cfg.rx_config()
        drift = scenario.clocks.max_drift_ppm
        #: The TDMA settings (``mac = "tdma"``), n_slots defaulting to the largest address.
        self.tdma_config: TdmaConfig | None = (
            scenario.tdma.to_config(max(self.mobility.addresses))
            if scenario.mac == "tdma"
            else None
        )
        #: True time of the last change of any send or candidate set (TDMA).
        self.tdma_changed_at = 0.0
        #: True time at which the TDMA schedule was found stable (and the run stopped), if it was.
        self.tdma_stable_at: float | None = None
        self.nodes: dict[int, SimNode] = {}
        for addr in self.mobility.addresses:
            self.nodes[addr] = SimNode(
                addr=addr,
                core=SwarmRanging(addr, self.config),
                clock=NodeClock.random(streams["clocks"], max_drift_ppm=drift),
                rxq=ReceiveQueue(rx_cfg),
                period=scenario.schedule.model_for(addr),
                rng=random.Random(streams["schedule"].getrandbits(64)),
                app=None if apps is None else apps(addr),
            )
        if self.static_positions is not None:
            pos = self.static_positions
            for addr, node in self.nodes.items():
                node.static_truth = {p: _dist(pos[addr], pos[p]) for p in pos if p != addr}
        self.pairs: dict[tuple[int, int], PairCounts] = {}
        #: Frames the medium delivered but a full receive queue dropped.
        self.queue_overflows = 0
        self.trace: list[TraceRecord] | None = [] if record_trace else None
        self.on_distance = on_distance
        self._queue: list[tuple[float, int, int, object]] = []
        self._order = 0

    # -- event queue --------------------------------------------------------------------------

    def _push(self, t: float, kind: int, item: object) -> None:
        self._order += 1
        heapq.heappush(self._queue, (t, self._order, kind, item))

    def _positions(self, t: float) -> dict[int, tuple[float, float, float]] | None:
        """Everyone's position at ``t``; None for a static swarm (the medium has them)."""
        if self.static_positions is not None:
            return None
        pos = self.mobility.position
        return {a: pos(a, t) for a in self.nodes}

    def _pair(self, node: SimNode, peer: int) -> PairCounts:
        pc = node.heard.get(peer)
        if pc is None:
            pc = node.heard[peer] = self.pairs[(node.addr, peer)] = PairCounts()
        return pc

    # -- node actions -----------------------------------------------------------------------

    def _process_pending(self, node: SimNode, until: float) -> None:
        """Feed the core every queued reception whose processing is done by ``until``.

        The core's events are drained once after the batch: nothing in between
        looks at them, and they come out in the same order as one by one.
        """
        pending = node.pending
        if not pending or pending[0][0] > until:
            return
        core = node.core
        heard = node.heard
        app = node.app
        while pending and pending[0][0] <= until:
            done, msg, rx_ts, slotted = pending.popleft()
            dropped = core.receive(msg, rx_ts, done)
            if slotted is not None and node.tdma is not None and tdma_hears(dropped):
                node.tdma.receive(slotted[1], msg.src, slotted[0])
            heard[msg.src].received += 1  # the pair exists: _end_tx counted the frame as sent
            if app is not None and dropped is None:
                # Distances first: an app sees a measurement before the message behind it.
                self._drain(node)
                app.incoming(msg, done)
        self._drain(node)

    def _drain(self, node: SimNode) -> None:
        for event in node.core.events():
            if isinstance(event, DistanceMeasured):
                self._record_distance(node, event)

    def _record_distance(self, node: SimNode, event: DistanceMeasured) -> None:
        truths = node.static_truth
        if truths is not None:
            truth = truths[event.peer]
        else:
            pos = self.mobility.position
            truth = _dist(pos(node.addr, event.t), pos(event.peer, event.t))
        # The pair exists: the node received the peer's frame.
        node.heard[event.peer].count(event.kind, truth - event.distance_m)
        if self.on_distance is not None:
            self.on_distance(node.addr, event, truth)
        if node.app is not None:
            node.app.distance(event, truth, event.t)

    def _start_tx(self, node: SimNode, t: float, slot_tx: SlotTx | None = None) -> None:
        """Send the node's message at ``t``; ``slot_tx``: the TDMA transmission it is."""
        self._process_pending(node, t)
        core = node.core
        core.handle_timer(t)
        core.events()
        tdma = None
        if node.tdma is not None and slot_tx is not None:
            tdma = node.tdma.block(slot_tx.start, slot_tx)
        if node.app is None:
            msg = core.build_message(t, tdma=tdma)
        else:
            state, extensions = node.app.outgoing(t)
            msg = core.build_message(t, state=state, tdma=tdma)
            if extensions:
                msg = msg._replace(extensions=extensions)
        frame = wire.encode(msg)
        tx = self.medium.begin(node.addr, t, len(frame) + self.mac_overhead, self._positions(t))
        node.sent += 1
        # Decoded once, shared by every receiver (messages are immutable).
        decoded = wire.decode(frame)
        block: TdmaBlock | bytes | None = None
        if decoded.tdma is not None:
            try:
                block = decode_block(decoded.tdma)
            except DecodeError:
                block = decoded.tdma  # each receiving core rejects it with the reason
        self._push(tx.end, 1, _OnAir(tx, node, decoded, block))
        if slot_tx is not None:
            return  # the TDMA core plans the next transmission at its frame start
        protocol_period = (
            core.period(node.period.period_s) if node.period.kind is PeriodKind.ADAPTIVE else None
        )
        # The node times its period with its own crystal, so drift moves phases apart.
        nxt = t + node.period.next_interval(node.rng, protocol_period) / node.clock.rate
        if nxt < self.duration:
            self._push(nxt, 0, node)

    def _frame_start(self, node: SimNode, t: float) -> None:
        """A TDMA frame start: schedule, then put the frame's transmissions on the radio's timer."""
        core = node.tdma
        assert core is not None
        self._process_pending(node, t)
        clock = node.clock
        # The event is at the tick of the frame start: float rounding must not leave it just short.
        now = max(local_s(clock, t), core.get_timer())
        core.handle_timer(now)
        core.events()
        sets = (core.send_mask, core.candidate_mask)
        if sets != node.tdma_sets:
            node.tdma_sets = sets
            self.tdma_changed_at = t
        frame_start = core.frame_start
        for slot_tx in core.transmissions(max(now, frame_start), core.get_timer()):
            at = true_time_at(clock, slot_tx.start, t)
            if at < self.duration:
                self._push(max(at, t), 3, (node, slot_tx))
        nxt = true_time_at(clock, core.get_timer(), t)
        if nxt < self.duration:
            self._push(nxt, 2, node)

    def _tdma_stable(self, t: float) -> bool:
        """No set changed for ``stop_after_stable_frames`` frames and no candidate is left."""
        cfg = self.tdma_config
        frames = self.scenario.tdma.stop_after_stable_frames
        if cfg is None or not frames or t - self.tdma_changed_at < frames * cfg.frame_s:
            return False
        return all(
            n.tdma is not None and n.tdma.frame >= 0 and not n.tdma_sets[1]
            for n in self.nodes.values()
        )

    def _end_tx(self, on_air: _OnAir) -> None:
        tx, sender, msg = on_air.tx, on_air.node, on_air.msg
        start, end, src = tx.start, tx.end, sender.addr
        tx_ts = sender.clock.ticks_at(start)
        sender.core.tx_done(msg.seq, tx_ts, end)
        nodes = self.nodes
        tracing = self.trace is not None
        rx: dict[int, int] = {}
        rx_t: dict[int, float] = {}
        for rec in self.medium.complete(tx):
            receiver = nodes[rec.receiver]
            pc = receiver.heard.get(src)
            if pc is None:
                pc = self._pair(receiver, src)
            pc.sent += 1
            if not rec.ok:
                continue  # counted by reason in Medium.stats
            done = receiver.rxq.offer(end, receiver.core.neighbor_count)
            if done is None:
                self.queue_overflows += 1
                continue
            flight = rec.apparent_distance_m / SPEED_OF_LIGHT
            arrival = start + flight
            rx_ts = receiver.clock.ticks_at(start, flight)
            slotted = None
            if on_air.block is not None and receiver.tdma is not None:
                slotted = (on_air.block, local_s(receiver.clock, arrival))
            receiver.pending.append((done, msg, rx_ts, slotted))
            if tracing:
                rx[rec.receiver] = rx_ts
                rx_t[rec.receiver] = done
        if self.trace is not None:
            self.trace.append(
                TraceRecord(
                    t=tx.start, src=sender.addr, seq=msg.seq, tx_ts=tx_ts, rx=rx,
                    truth={a: d for a, d in tx.distances.items() if a != sender.addr},
                    rx_t=rx_t,
                )
            )  # fmt: skip

    # -- running ------------------------------------------------------------------------------

    def run(self, progress: Callable[[float], None] | None = None) -> dict[str, Any]:
        """Run to the end; ``progress`` is called with the simulated time now and then."""
        started = time.perf_counter()
        tdma_cfg = self.tdma_config
        for node in self.nodes.values():
            if tdma_cfg is None:
                self._push(node.period.first_offset(node.rng), 0, node)
            else:
                # Power on at a random phase of a frame: the cores synchronise their frames.
                on = node.rng.uniform(0.0, tdma_cfg.frame_s)
                node.tdma = TdmaNode(node.addr, tdma_cfg, local_s(node.clock, on))
                self._push(true_time_at(node.clock, node.tdma.get_timer(), on), 2, node)
        queue = self._queue
        next_report = 1.0
        while queue:
            t, _, kind, item = heapq.heappop(queue)
            if kind == 0:
                assert isinstance(item, SimNode)
                self._start_tx(item, t)
            elif kind == 1:
                assert isinstance(item, _OnAir)
                self._end_tx(item)
            elif kind == 2:
                assert isinstance(item, SimNode)
                self._frame_start(item, t)
                if self._tdma_stable(t):
                    self.tdma_stable_at = self.duration = t
                    break
            else:
                assert isinstance(item, tuple)
                self._start_tx(item[0], t, item[1])
            if progress is not None and t >= next_report:
                progress(min(t, self.duration))
                next_report = t + 1.0
        for node in self.nodes.values():
            self._process_pending(node, math.inf)
        wall = time.perf_counter() - started
        if progress is not None:
            progress(self.duration)
        return self.result(wall)

    @property
    def losses(self) -> dict[str, int]:
        """Frames lost at a node in range, by reason (only the reasons that occurred).

        The medium counts its own reasons; the engine adds "queue-overflow".
        """
        stats = self.medium.stats
        out: dict[str, int] = {r: stats[r] for r in LOSS_REASONS if stats[r]}
        if self.queue_overflows:
            out["queue-overflow"] = self.queue_overflows
        return dict(sorted(out.items()))

    def trace_records(self) -> Iterator[TraceRecord]:
        """The delivery trace of the run, sorted by TX time (needs ``record_trace=True``)."""
        assert self.trace is not None, "run with record_trace=True"
        return iter(sorted(self.trace, key=lambda r: (r.t, r.src)))

    def result(self, wall_s: float) -> dict[str, Any]:
        sent = sum(p.sent for p in self.pairs.values())
        received = sum(p.received for p in self.pairs.values())
        regular = sum(p.regular for p in self.pairs.values())
        comp = sum(p.compensatory for p in self.pairs.values())
        total_err = RunningError()
        by_kind: dict[RangingKind, RunningError] = {}
        for p in self.pairs.values():
            total_err.merge(p.error)
            for k, e in p.error_by_kind.items():
                by_kind.setdefault(k, RunningError()).merge(e)
        distances = regular + comp
        return {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "protocol": self.config.protocol.value,
            "k": self.config.carried_stamps,
            "mac": self.scenario.mac,
            "nodes": len(self.nodes),
            "duration_s": self.duration,
            "totals": {
                "frames_transmitted": sum(n.sent for n in self.nodes.values()),
                "frames_sent_to_peers": sent,
                "frames_received": received,
                "distances": {"regular": regular, "compensatory": comp, "total": distances},
                "reception_rate": received / sent if sent else 0.0,
                "ranging_rate": distances / sent if sent else 0.0,
                "ranging_per_reception": distances / received if received else 0.0,
                "losses": self.losses,
                "error_m": total_err.to_json(),
                "error_m_by_kind": {k.value: e.to_json() for k, e in sorted(by_kind.items())},
            },
            "pairs": {f"{n}<-{p}": self.pairs[(n, p)].to_json() for n, p in sorted(self.pairs)},
            **self._tdma_result(),
            "timing": {
                "wall_s": wall_s,
                "sim_s_per_wall_s": self.duration / wall_s if wall_s > 0 else None,
                "receptions_per_wall_s": received / wall_s if wall_s > 0 else None,
            },
        }

    def _tdma_result(self) -> dict[str, Any]:
        """Positions, range and final send slots, so that anyone can check the schedule."""
        cfg = self.tdma_config
        if cfg is None:
            return {}
        pos = self.mobility.position
        t = self.duration
        return {
            "positions": {str(a): list(pos(a, t)) for a in sorted(self.nodes)},
            "range_m": self.scenario.medium.channel.range_m,
            "schedule": {
                str(a): sorted(n.tdma.send_slots) for a, n in sorted(self.nodes.items()) if n.tdma
            },
            "tdma": {
                "n_slots": cfg.n_slots,
                "slot_s": cfg.slot_s,
                "guard_s": cfg.guard_s,
                "frame_s": cfg.frame_s,
                "max_drift_ppm": self.scenario.clocks.max_drift_ppm,
                "last_change_s": self.tdma_changed_at,
                "stable_at_s": self.tdma_stable_at,
                "converged": sum(
                    1 for n in self.nodes.values() if n.tdma is not None and n.tdma.converged
                ),
            },
        }


def _dist(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return math.dist(a, b)
