"""The ``swarmd world`` process: the radio channel and the physical world of a virtual swarm.

Every ``swarmd run`` node with the zenoh backend sends its frames to the world
(``swarmd/<swarm>/world/medium/tx/<node>``); the world runs the very
:class:`swarmd.sim.medium.Medium` the simulator uses, in real time, and answers
each transmission with one air message (format in
:mod:`swarmd.backends.medium_wire`) that tells the sender its TX timestamp and
every receiver its RX timestamp and link quality. It also publishes ground truth
(``swarmd/<swarm>/world/truth``) so dashboards and tests can score the ranging,
and answers ``swarmd/<swarm>/world/stats`` queries with its counters (frames,
deliveries, losses by reason, members).

Bundles. The air messages of frames that complete within ``linger_s`` of each
other go out as one air bundle on ``.../medium/air``: the world wakes
``linger_s`` after its earliest medium step is due, runs every step due by then
and publishes what completed as one bundle. Every zenoh message and every
wake-up costs CPU in the world, the router and each of the N nodes, far more
than the medium's computation, so at 25 nodes this cuts the swarm's messages
about threefold and the world's wake-ups more, for a few ms more delivery
delay (which the radio timestamps do not see: ranging is exact whatever the
delivery delay). Each message's ``age_us`` is taken when the bundle is
published, so the nodes' clock estimates stay right.

Time. True time is the monotonic clock (the asyncio loop's). An immediate TX goes
on air ``tx_latency_s`` after its request arrives (stamped in the zenoh callback,
so requests queued behind a busy loop keep their spacing); a delayed TX at the instant the
sender's :class:`~swarmd.sim.clock.NodeClock` reads ``at_ts`` (and its
``tx_ts`` is then exactly ``at_ts``). A request whose on-air instant is already
more than ``late_tolerance_s`` in the past is answered "late" and not sent,
unless it is *soft* (what the zenoh backend sends for an immediate TX: "at
``at_ts``, a few ms after I asked"): then it goes as an immediate one would
(counted in ``soft_moved``), as does a soft one more than ``_SOFT_AHEAD_S``
ahead (a sender whose clock estimate is off).

Why frames wait ``late_tolerance_s`` past their start before entering the
medium: :meth:`Medium.begin` needs nondecreasing starts, and
:meth:`Medium.complete` needs every frame that starts before the end to be
begun. So a request may not start before the last frame begun, nor before the
end of the last frame completed (its ``floor``; an immediate TX is pushed up to
it, a delayed one is "late"), and every medium step runs at least
``late_tolerance_s`` after its instant, which gives requests that long to
arrive (network jitter) before a step could push them. The floor depends only on
what the medium has done, not on how late the loop is: a world that falls behind
(a starved process) still gives queued requests the spacing their arrival
stamps say, instead of one common start at which they would all collide. An air
message is published ``tx_latency_s + airtime + late_tolerance_s`` (≈3.3 ms by
default) plus at most ``linger_s`` after an immediate request.

Who is in the world. A node joins when its liveliness token
``swarmd/<swarm>/<node>/alive`` appears (or when it first transmits, unless
``require_token``) and leaves when the token goes away; only joined nodes
receive. Each node has a clock with a random offset and drift drawn from the
seed and its address alone (so it is the same in every run and across world
restarts: clocks are anchored to the monotonic clock, not to the world's start),
and a position from the mobility model (addresses 1..``nodes``) or a fixed
random spot in ``mobility.box_m`` (other addresses).

Drones. With ``[drones]`` enabled, nodes 1..``nodes`` are virtual quadrotors
(:class:`~swarmd.sim.drones.DroneSwarm`) that take off where the mobility model
puts them, with random headings, fly seed 001's Eq. (10) initialization
manoeuvre and then a random flight (or hover, or a formation in which the
followers fly on the relpose their own nodes publish: :mod:`swarmd.world_formation`,
with a ``formation`` section in ``world/stats``). Truth then carries their yaws
too, and every ``1/odometry_hz`` the world publishes one odometry bundle
(``.../medium/odometry``, :mod:`swarmd.backends.medium_wire`) with each drone's
mean odometry since the previous one: one put per period for the whole swarm,
and each node's backend hands its own record to the node as what its flight
controller measured. The drones' history is kept (about 0.3 kB per drone and
control step of 10 ms) for the last :data:`DRONE_HISTORY_S` only, so a world
runs for days in constant memory.

What the world does not model: the receiving node's ISR queue and processing
time (:class:`~swarmd.sim.medium.ReceiveQueue`). On a real radio those belong
to the node, and a ``swarmd run`` node really processes frames as they arrive,
so the world delivers every frame it decides was received.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import json
import logging
import math
import struct
import time
from pathlib import Path
from random import Random
from typing import Any, Final, TypeVar

import zenoh

from swarmd import __version__
from swarmd.api import TruthPayload, WorldStatsPayload, key, world_key
from swarmd.backends.medium_wire import (
    MAX_FRAME,
    MediumDecodeError,
    OdometryRecord,
    decode_tx,
    encode_air,
    encode_odometry,
)
from swarmd.backends.zenoh_medium import direct_callback, medium_publisher_options
from swarmd.config import DronesSection, WorldConfig
from swarmd.daemon import install_stop_handlers, open_session
from swarmd.mac.dstwr import SPEED_OF_LIGHT, TS_MASK
from swarmd.sim.clock import NodeClock
from swarmd.sim.drones import (
    DroneConfig,
    DroneSwarm,
    Hover,
    InitializationManoeuvre,
    Phases,
    Pilot,
    WaypointFlight,
)
from swarmd.sim.medium import LOSS_REASONS, Medium, Transmission
from swarmd.sim.mobility import Mobility, Static, Vec3
from swarmd.world_faults import (
    CLOCK_CONTROL_KEY,
    ClockControlError,
    apply_clock_request,
    parse_clock_request,
)
from swarmd.world_formation import FormationLink, subscribe_relpose

__all__ = ["World", "run_world"]

log = logging.getLogger("swarmd.world")

#: The drones' history the world keeps, s (transmissions and truth ask only for recent times).
DRONE_HISTORY_S: Final = 30.0

#: Default slack for a delayed TX whose instant has just passed (network jitter), s.
LATE_TOLERANCE_S: Final = 0.001
#: Default time an air bundle stays open for more frames after the first, s.
LINGER_S: Final = 0.004
#: A soft delayed TX further ahead than this is sent as soon as possible instead, s.
_SOFT_AHEAD_S: Final = 0.1
#: Transmissions one node may have scheduled and not yet on air; more are refused "busy"
#: (a DW3000 holds one; a TDMA node hands over a few slots ahead).
MAX_PENDING_TX: Final = 16
#: Where ``age_us`` sits in an air message, and its layout.
_AGE_OFFSET: Final = 13
_AGE: Final = struct.Struct("<I")
_U32: Final = 0xFFFF_FFFF

#: The world's counters (``World.stats``), besides losses and malformed requests.
_COUNTERS: Final = (
    "requests",  # TX requests received, well-formed or not
    "transmitted",  # frames that went on air
    "late",  # delayed TX whose instant had passed
    "busy",  # the sender's radio was still sending an earlier frame
    "too-long",  # frame + MAC overhead over 1023 bytes
    "unknown-node",  # sender without a token, with require_token
    "soft_moved",  # soft delayed TX sent as soon as possible: its instant could not be met
    "deliveries",  # receptions published
    "air_published",  # air messages published (one per request answered)
    "bundles_published",  # zenoh puts carrying them
    "publish_errors",
    "joined",
    "left",
    "truth_published",
    "odometry_published",
)

_BEGIN: Final = 0
_COMPLETE: Final = 1

_T = TypeVar("_T")


class _Pending:
    """One accepted TX request on its way through the medium."""

    __slots__ = ("at_ts", "end", "frame", "handle", "src", "start", "tx")

    def __init__(
        self, src: int, handle: int, at_ts: int | None, frame: bytes, start: float, end: float
    ) -> None:
        self.src = src
        self.handle = handle
        self.at_ts = at_ts
        self.frame = frame
        self.start = start
        self.end = end
        self.tx: Transmission | None = None


class World:
    """The real-time virtual medium and world of one swarm (asyncio; one per swarm).

    ``start()`` opens the zenoh session and serves until ``close()``. All state is
    touched on the loop thread only; zenoh callbacks just hand samples over.
    """

    def __init__(
        self,
        config: WorldConfig,
        *,
        base_dir: Path | None = None,
        late_tolerance_s: float = LATE_TOLERANCE_S,
        linger_s: float = LINGER_S,
        require_token: bool = False,
    ) -> None:
        for name, value in (("late_tolerance_s", late_tolerance_s), ("linger_s", linger_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        self.config = config
        self.late_tolerance_s = late_tolerance_s
        self.linger_s = linger_s
        #: Answer "unknown-node" to nodes that transmit without a liveliness token.
        self.require_token = require_token
        master = Random(config.seed)
        mobility_rng = Random(master.getrandbits(64))
        medium_rng = Random(master.getrandbits(64))
        self.mobility: Mobility = config.mobility.build(config.nodes, mobility_rng, base_dir)
        #: The virtual drones (``[drones]``), which are then the mobility.
        self.drones: DroneSwarm | None = None
        #: Followers flying on their nodes' relpose (``[drones] then = "formation"``).
        self.formation: FormationLink | None = None
        if config.drones.enabled:
            self.drones, self.formation = _drone_swarm(
                config.drones, self.mobility, Random(master.getrandbits(64))
            )
            self.mobility = self.drones
        self._mobility_addrs = frozenset(self.mobility.addresses)
        self._static = isinstance(self.mobility, Static)
        medium = config.medium
        self.medium = Medium(
            medium.phy_config(), medium.channel_config(), medium.error_config(), medium_rng
        )
        self._channel = self.medium.channel
        self._mac_overhead = medium.phy.mac_overhead_bytes
        self._airtime: dict[int, float] = {}
        self._clocks: dict[int, NodeClock] = {}
        self._places: dict[int, Vec3] = {}
        self._members: set[int] = set()
        self._static_positions: dict[int, Vec3] | None = None
        #: Accepted frames not yet completed, per sender (a radio sends one at a time).
        self._scheduled: dict[int, list[_Pending]] = {}
        self._heap: list[tuple[float, int, int, _Pending]] = []
        self._order = 0
        self._timer: asyncio.TimerHandle | None = None
        self._timer_due = math.inf
        self._last_begun = -math.inf
        self._last_completed_end = -math.inf
        self._counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._losses: dict[str, int] = dict.fromkeys(LOSS_REASONS, 0)
        self._malformed: dict[str, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._t0 = 0.0
        self._session: Any = None
        self._entities: list[Any] = []
        self._air_pub: Any = None
        #: The open air bundle: (encoded air message, its on-air instant or None).
        self._bundle: list[tuple[bytes, float | None]] = []
        self._truth_pub: Any = None
        self._truth_task: asyncio.Task[None] | None = None
        self._odometry_pub: Any = None
        self._odometry_task: asyncio.Task[None] | None = None
        self._tx_prefix = world_key(config.swarm, "medium/tx/")
        self._closed = False

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the session, subscribe, announce ``world/alive`` and start publishing truth."""
        if self._session is not None:
            raise RuntimeError("world already started")
        loop = self._loop = asyncio.get_running_loop()
        self._t0 = time.monotonic()
        self._session = await open_session(self.config.zenoh, announce="swarmd world")
        swarm = self.config.swarm
        if await asyncio.to_thread(_world_alive, self._session, swarm):
            # Two worlds would both answer every TX request: doubled frames, two truths.
            raise RuntimeError(
                f"another world serves swarm {swarm!r} (its token "
                f"{world_key(swarm, 'alive')} is up): stop it first"
            )
        call = loop.call_soon_threadsafe
        on_tx = self._on_tx_sample
        on_alive = self._on_alive_sample

        monotonic = time.monotonic

        def tx_cb(sample: zenoh.Sample) -> None:
            # Stamped here, not on the loop: requests queued behind a busy loop
            # must not all get the same on-air time (and so collide).
            with contextlib.suppress(RuntimeError):  # the loop is closed
                call(on_tx, str(sample.key_expr), sample.payload.to_bytes(), monotonic())

        def alive_cb(sample: zenoh.Sample) -> None:
            call(on_alive, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        def stats_cb(query: zenoh.Query) -> None:
            call(self._reply_stats, query)

        session = self._session
        self._truth_pub = session.declare_publisher(
            world_key(swarm, "truth"), encoding=zenoh.Encoding.APPLICATION_JSON
        )
        self._air_pub = session.declare_publisher(
            world_key(swarm, "medium/air"), **medium_publisher_options()
        )
        self._entities += [self._truth_pub, self._air_pub]
        if self.drones is not None:
            self._odometry_pub = session.declare_publisher(
                world_key(swarm, "medium/odometry"), **medium_publisher_options()
            )
            self._entities.append(self._odometry_pub)
        if self.formation is not None:
            self._entities.append(subscribe_relpose(session, swarm, self.formation, loop, self._t0))
        self._entities.append(
            session.declare_subscriber(self._tx_prefix + "*", direct_callback(tx_cb))
        )
        self._entities.append(session.declare_queryable(world_key(swarm, "stats"), stats_cb))
        if self.config.faults.control:  # off by default: nothing declared

            def clock_control_cb(query: zenoh.Query) -> None:
                call(self._reply_clock_control, query)

            self._entities.append(session.declare_queryable(
                world_key(swarm, CLOCK_CONTROL_KEY), clock_control_cb
            ))  # fmt: skip
        liveliness = session.liveliness()
        self._entities.append(
            liveliness.declare_subscriber(key(swarm, "*", "alive"), alive_cb, history=True)
        )
        # Last: a node that sees the world alive can be heard at once.
        self._entities.append(liveliness.declare_token(world_key(swarm, "alive")))
        self._truth_task = loop.create_task(self._truth_loop(), name="swarmd-world-truth")
        if self.drones is not None:
            self._odometry_task = loop.create_task(
                self._odometry_loop(self.drones), name="swarmd-world-odometry"
            )
        log.info(
            "world up: swarm %r, %d mobility nodes, seed %d",
            swarm,
            len(self._mobility_addrs),
            self.config.seed,
        )

    async def close(self) -> None:
        """Stop serving: undeclare everything (token first), then close the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._bundle.clear()
        for task in (self._truth_task, self._odometry_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        session, self._session = self._session, None
        entities = list(reversed(self._entities))
        self._entities.clear()
        self._air_pub = self._truth_pub = self._odometry_pub = None
        if session is not None:
            await asyncio.to_thread(_undeclare_and_close, session, entities)
        dropped = len(self._heap)
        self._heap.clear()
        if dropped:
            log.info("world closed with %d frames not yet on air", dropped)

    # ---------------------------------------------------------------- queries

    @property
    def stats(self) -> dict[str, Any]:
        """Counters (a copy): requests and their fates, deliveries, losses by reason, members."""
        out: dict[str, Any] = dict(self._counters)
        out["losses"] = dict(self._losses)
        out["malformed"] = dict(self._malformed)
        out["members"] = sorted(self._members)
        out["medium"] = self.medium.stats
        return out

    def stats_payload(self) -> WorldStatsPayload:
        """The reply to ``swarmd/<swarm>/world/stats``."""
        return WorldStatsPayload(
            t=time.time(),
            node="world",
            version=__version__,
            uptime_s=time.monotonic() - self._t0 if self._loop is not None else 0.0,
            members=sorted(self._members),
            counters=dict(self._counters),
            losses=dict(self._losses),
            malformed=dict(self._malformed),
            formation=None
            if self.formation is None or self.drones is None or self._loop is None
            else self.formation.stats(max(0.0, self.now()), self.drones),
        )

    def _reply_stats(self, query: Any) -> None:
        try:
            if self._session is not None:
                payload = self.stats_payload().model_dump_json()
                query.reply(
                    world_key(self.config.swarm, "stats"),
                    payload,
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )
        finally:
            query.drop()

    def _reply_clock_control(self, query: Any) -> None:
        """Fault injection (``[faults] control``): jump or set a node's radio clock; the reply."""
        try:
            if self._session is None:
                return
            payload = query.payload
            try:
                request = parse_clock_request(b"" if payload is None else payload.to_bytes())
                clock, jump = apply_clock_request(self.clock(request.node), request, self.now())
            except ClockControlError as exc:
                query.reply_err(
                    json.dumps({"error": exc.reason}), encoding=zenoh.Encoding.APPLICATION_JSON
                )
                return
            retimed = self.jump_clock(request.node, clock)
            log.warning(
                "fault control: node %d's clock jumped by %d ticks (%d -> %d)",
                jump.node, jump.jump_ticks, jump.before_ticks, jump.after_ticks,
            )  # fmt: skip
            reply = jump.to_json(retimed=retimed)
            query.reply(
                world_key(self.config.swarm, CLOCK_CONTROL_KEY),
                reply,
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        finally:
            query.drop()

    def jump_clock(self, addr: int, clock: NodeClock) -> int:
        """Give node ``addr`` the radio clock ``clock`` from now on; frames retimed.

        A jump takes effect for every stamp the world computes from now on. Frames
        already accepted keep their on-air instants (the medium's order is fixed once
        a frame is accepted), and a delayed TX among them no longer reports the
        ``at_ts`` it asked for but what the new clock reads when it goes on air, as
        every reception does: the stamps stay those of one counter that jumped. Frames
        on air in the last few ms (not yet completed: ``late_tolerance_s`` plus
        ``linger_s``) are stamped with the new clock too, so the jump happens at the
        control's instant to within those few ms. Returns how many delayed TX were
        retimed so.
        """
        self._clocks[addr] = clock
        retimed = 0
        for pending in self._scheduled.get(addr, ()):
            if pending.at_ts is not None:
                pending.at_ts = None
                retimed += 1
        return retimed

    @property
    def members(self) -> tuple[int, ...]:
        """Nodes currently in the world (they receive), ascending."""
        return tuple(sorted(self._members))

    def now(self) -> float:
        """True time, s since the world started (``time.monotonic``, as the asyncio loop's)."""
        assert self._loop is not None, "world not started"
        return time.monotonic() - self._t0

    def clock(self, addr: int) -> NodeClock:
        """The radio clock of node ``addr`` on the world's time axis (:meth:`now`).

        Its offset and drift come from the seed and the address alone, and it reads
        what it would read on the host's monotonic axis, so a node's radio clock runs
        on across a restart of the world on the same host. (Times stay relative to
        the start for precision: ``1e6 s + 10 ns`` loses ~7 ticks in a float.)
        """
        clock = self._clocks.get(addr)
        if clock is None:
            assert self._loop is not None, "world not started"
            rng = Random(f"swarmd-clock:{self.config.seed}:{addr}")
            base = NodeClock.random(rng, self.config.clocks.max_drift_ppm)
            clock = NodeClock(offset_ticks=base.ticks_at(self._t0), drift_ppm=base.drift_ppm)
            self._clocks[addr] = clock
        return clock

    def radio_time(self, addr: int, true_time: float | None = None) -> int:
        """What node ``addr``'s radio clock reads at ``true_time`` (default: now)."""
        return self.clock(addr).ticks_at(self.now() if true_time is None else true_time)

    def position(self, addr: int, true_time: float | None = None) -> Vec3:
        """Where node ``addr`` is at ``true_time`` (default: now)."""
        t = self.now() if true_time is None else true_time
        if addr in self._mobility_addrs:
            return self.mobility.position(addr, max(0.0, t))
        place = self._places.get(addr)
        if place is None:
            rng = Random(f"swarmd-place:{self.config.seed}:{addr}")
            box = self.config.mobility.box_m
            place = (rng.uniform(0, box[0]), rng.uniform(0, box[1]), rng.uniform(0, box[2]))
            self._places[addr] = place
        return place

    def yaws(self, true_time: float | None = None) -> dict[str, float] | None:
        """Headings of the drones (world frame, rad), keyed by decimal address; None without."""
        drones = self.drones
        if drones is None:
            return None
        t = max(0.0, self.now() if true_time is None else true_time)
        return {str(a): drones.pose(a, t).yaw for a in drones.addresses}

    def truth(self, true_time: float | None = None) -> dict[str, tuple[float, float, float]]:
        """Positions of every mobility node and every member, keyed by decimal address."""
        t = self.now() if true_time is None else true_time
        addrs = sorted(self._mobility_addrs | self._members)
        return {str(a): self.position(a, t) for a in addrs}

    # ---------------------------------------------------------------- membership

    def _on_alive_sample(self, key_expr: str, alive: bool) -> None:
        """A node's liveliness token appeared or went away."""
        if self._closed:
            return
        parts = key_expr.split("/")
        addr = _parse_address(parts[2]) if len(parts) == 4 else None
        if addr is None:
            return  # the world's own token, or not a node
        if alive:
            self._join(addr)
        elif addr in self._members:
            self._members.discard(addr)
            self._static_positions = None
            self._counters["left"] += 1
            log.info("node %d left", addr)

    def _join(self, addr: int) -> None:
        if addr not in self._members:
            self._members.add(addr)
            self._static_positions = None
            self._counters["joined"] += 1
            self.clock(addr)
            log.info("node %d joined", addr)

    def _positions(self, t: float) -> dict[int, Vec3]:
        """Where every member is at true time ``t`` (cached while nobody moves)."""
        if self._static:
            cached = self._static_positions
            if cached is None:
                cached = self._static_positions = {a: self.position(a, t) for a in self._members}
            return cached
        return {a: self.position(a, t) for a in self._members}

    # ---------------------------------------------------------------- TX requests

    def _on_tx_sample(self, key_expr: str, payload: bytes, arrival: float) -> None:
        """A TX request: validate, place it in time, and queue it for the medium."""
        if self._closed:
            return
        counters = self._counters
        counters["requests"] += 1
        addr = None
        if key_expr.startswith(self._tx_prefix):
            addr = _parse_address(key_expr[len(self._tx_prefix) :])
        if addr is None:
            self._malformed_count("bad-key")
            return
        try:
            req = decode_tx(payload)
        except MediumDecodeError as exc:
            self._malformed_count(exc.reason)
            return
        if addr not in self._members:
            if self.require_token:
                self._refuse(addr, req.handle, "unknown-node")
                return
            self._join(addr)
        psdu = len(req.frame) + self._mac_overhead
        if psdu > MAX_FRAME:
            self._refuse(addr, req.handle, "too-long")
            return
        # The node is judged by when its request arrived; the medium's contract by what it
        # did: nothing may start before a frame already begun or completed (the module doc).
        arrived = arrival - self._t0
        floor = max(self._last_begun, self._last_completed_end)
        at_ts = req.at_ts
        if at_ts is None:
            start = max(arrived + self.config.tx_latency_s, floor)
        else:
            start = self.clock(addr).true_time_of(at_ts, near_true_time=arrived)
            if start < arrived - self.late_tolerance_s or start < floor:
                if not req.soft:
                    self._refuse(addr, req.handle, "late")
                    return
                at_ts, start = None, max(arrived + self.config.tx_latency_s, floor)
                self._counters["soft_moved"] += 1
            elif req.soft and start > arrived + _SOFT_AHEAD_S:
                at_ts, start = None, max(arrived + self.config.tx_latency_s, floor)
                self._counters["soft_moved"] += 1
        airtime = self._airtime.get(psdu)
        if airtime is None:
            airtime = self._airtime[psdu] = self.medium.phy.airtime_s(psdu)
        end = start + airtime
        queue = self._scheduled.setdefault(addr, [])
        if len(queue) >= MAX_PENDING_TX:  # a radio holds a few; a flood would stall everyone
            self._refuse(addr, req.handle, "busy")
            return
        for other in queue:
            if start < other.end and other.start < end:
                self._refuse(addr, req.handle, "busy")
                return
        pending = _Pending(addr, req.handle, at_ts, req.frame, start, end)
        queue.append(pending)
        self._push(start + self.late_tolerance_s, _BEGIN, pending)

    def _refuse(self, src: int, handle: int, status: str) -> None:
        self._counters[status] += 1
        self._bundle.append((encode_air(src, handle, status), None))
        self._arm(self.now() + self.linger_s)

    def _malformed_count(self, reason: str) -> None:
        self._malformed[reason] = self._malformed.get(reason, 0) + 1

    # ---------------------------------------------------------------- the medium

    def _push(self, due: float, kind: int, pending: _Pending) -> None:
        self._order += 1
        heapq.heappush(self._heap, (due, kind, self._order, pending))
        self._arm(due + self.linger_s)

    def _arm(self, at: float) -> None:
        """Wake at ``at`` (world time), unless the one timer is due earlier already."""
        if at >= self._timer_due or self._loop is None:
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer_due = at
        self._timer = self._loop.call_later(max(0.0, at - self.now()), self._run_due)

    def _run_due(self) -> None:
        """Begin and complete every frame whose time has come, in time order; publish them.

        Steps run late by up to ``linger_s`` (see the module doc): beginning late is
        harmless (the medium only needs the order), and completing late is what
        gathers the bundle.
        """
        self._timer = None
        self._timer_due = math.inf
        if self._closed:
            return
        heap = self._heap
        now = self.now() + 1e-6  # asyncio may fire a hair early
        while heap and heap[0][0] <= now:
            _, kind, _, pending = heapq.heappop(heap)
            try:
                if kind == _BEGIN:
                    self._begin(pending)
                else:
                    self._complete(pending)
            except Exception:  # a bug must not stop the medium for everyone
                log.exception("medium step failed for node %d", pending.src)
                self._drop_scheduled(pending)
                if kind == _BEGIN:  # never on air: the sender still gets its answer
                    self._refuse(pending.src, pending.handle, "busy")
        self._flush()
        if heap:
            self._arm(heap[0][0] + self.linger_s)

    def _begin(self, pending: _Pending) -> None:
        positions = self._positions(pending.start)
        if pending.src not in positions:  # it left after asking: still on air, from its spot
            positions = {**positions, pending.src: self.position(pending.src, pending.start)}
        psdu = len(pending.frame) + self._mac_overhead
        tx = self.medium.begin(pending.src, pending.start, psdu, positions)
        self._last_begun = pending.start
        pending.tx = tx
        self._push(tx.end + self.late_tolerance_s, _COMPLETE, pending)

    def _complete(self, pending: _Pending) -> None:
        tx = pending.tx
        assert tx is not None
        receptions = self.medium.complete(tx)
        self._last_completed_end = max(self._last_completed_end, tx.end)
        self._drop_scheduled(pending)
        start = tx.start
        src = pending.src
        tx_ts = pending.at_ts
        if tx_ts is None:
            tx_ts = self.clock(src).ticks_at(start)
        members = self._members
        clocks = self._clocks
        rx_power = self._channel.rx_power_dbm
        losses = self._losses
        deliveries: list[tuple[int, int, float | None, float | None]] = []
        for rec in receptions:
            if not rec.ok:
                assert rec.reason is not None
                losses[rec.reason] += 1
            elif rec.receiver in members:
                r = rec.receiver
                rx_ts = clocks[r].ticks_at(start, rec.apparent_distance_m / SPEED_OF_LIGHT)
                # A single-path channel: all the power arrives in the first path.
                power = rx_power(rec.distance_m)
                deliveries.append((r, rx_ts & TS_MASK, power, power))
        counters = self._counters
        counters["transmitted"] += 1
        counters["deliveries"] += len(deliveries)
        # age_us is set when the bundle goes out.
        message = encode_air(src, pending.handle, "ok", tx_ts, pending.frame, deliveries)
        self._bundle.append((message, start))

    def _drop_scheduled(self, pending: _Pending) -> None:
        queue = self._scheduled.get(pending.src)
        if queue is not None and pending in queue:
            queue.remove(pending)

    def _flush(self) -> None:
        """Publish the open bundle, each message's ``age_us`` measured now."""
        bundle, self._bundle = self._bundle, []
        pub = self._air_pub
        if not bundle or pub is None:
            return
        payload = bytearray(b"".join([message for message, _ in bundle]))
        now = self.now()
        off = 0
        for message, on_air in bundle:
            if on_air is not None:
                age = min(_U32, max(0, round((now - on_air) * 1e6)))
                _AGE.pack_into(payload, off + _AGE_OFFSET, age)
            off += len(message)
        try:
            pub.put(bytes(payload))
        except zenoh.ZError:
            self._counters["publish_errors"] += 1
            return
        self._counters["bundles_published"] += 1
        self._counters["air_published"] += len(bundle)

    # ---------------------------------------------------------------- ground truth

    async def _truth_loop(self) -> None:
        """Publish ``world/truth`` at ``truth_hz`` on a drift-free schedule."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.truth_hz
        due = loop.time()
        while True:
            self._publish_truth()
            due += period
            delay = due - loop.time()
            if delay < -period:  # fell behind (a stalled loop): skip, do not burst
                due = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _publish_truth(self) -> None:
        pub = self._truth_pub
        if pub is None:
            return
        now = self.now()
        payload = TruthPayload(
            t=time.time(), node="world", positions=self.truth(now), yaws=self.yaws(now)
        )
        try:
            pub.put(payload.model_dump_json(exclude_none=True))
        except zenoh.ZError:
            self._counters["publish_errors"] += 1
            return
        self._counters["truth_published"] += 1

    async def _odometry_loop(self, drones: DroneSwarm) -> None:
        """Publish each drone's mean odometry since the last bundle, at ``odometry_hz``."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.drones.odometry_hz
        due = loop.time()
        last = -1.0
        while True:
            now = max(0.0, self.now())
            self._publish_odometry(drones, last, now)
            drones.forget_before(now - DRONE_HISTORY_S)
            last = now
            due += period
            delay = due - loop.time()
            if delay < -period:  # fell behind: skip, do not burst
                due = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _publish_odometry(self, drones: DroneSwarm, after: float, until: float) -> None:
        pub = self._odometry_pub
        if pub is None:
            return
        records = []
        for addr in drones.addresses:
            samples = drones.odometry_between(addr, after, until) or [drones.odometry(addr, until)]
            n = len(samples)
            records.append(OdometryRecord(
                addr, sum(o.vx for o in samples) / n, sum(o.vy for o in samples) / n,
                sum(o.yaw_rate for o in samples) / n, samples[-1].height,
            ))  # fmt: skip
        if self.formation is not None:
            self.formation.odometry(records)
        try:
            pub.put(encode_odometry(records))
        except zenoh.ZError:
            self._counters["publish_errors"] += 1
            return
        self._counters["odometry_published"] += 1


def _drone_swarm(
    config: DronesSection, layout: Mobility, rng: Random
) -> tuple[DroneSwarm, FormationLink | None]:
    """Drones where ``layout`` puts nodes at t = 0, with random headings and their pilots.

    In formation, also the link that gives the followers' pilots their nodes' relpose.
    """
    start: dict[int, tuple[float, float, float, float]] = {}
    phases: dict[int, list[tuple[float, Pilot]]] = {}
    spread = config.yaw_spread_rad
    for addr in layout.addresses:
        x, y, z = layout.position(addr, 0.0)
        start[addr] = (x, y, z, rng.uniform(-spread, spread))
        manoeuvre = InitializationManoeuvre(
            Random(rng.getrandbits(64)), v_max=config.init_v_max_m_s,
            half_period_s=config.init_half_period_s,
            phase_s=rng.uniform(0.0, 2.0 * config.init_half_period_s),
        )  # fmt: skip
        after: Pilot = Hover()
        leads = config.then == "formation" and addr == config.formation_leader
        if config.then == "random" or leads:
            after = WaypointFlight(
                Random(rng.getrandbits(64)), half_side_m=config.random_half_side_m,
                speed_m_s=config.random_speed_m_s,
            )  # fmt: skip
        phases[addr] = [(0.0, manoeuvre), (config.init_s, after)]
    formation = None
    if config.then == "formation":
        formation = FormationLink.from_config(config, start)
        for follower in formation.followers:
            phases[follower][1] = (config.init_s, formation.pilot(follower))
    drone_config = DroneConfig(
        velocity_noise_m_s=config.velocity_noise_m_s,
        yaw_rate_noise_rad_s=config.yaw_rate_noise_rad_s,
    )
    pilots: dict[int, Pilot] = {a: Phases(p) for a, p in phases.items()}
    return DroneSwarm(start, Random(rng.getrandbits(64)), drone_config, pilots), formation


def _parse_address(chunk: str) -> int | None:
    """A node address 1..254 in canonical decimal, else None."""
    if not chunk.isdigit() or (chunk[0] == "0") or len(chunk) > 3:
        return None
    addr = int(chunk)
    return addr if 1 <= addr <= 254 else None


def _world_alive(session: Any, swarm: str) -> bool:
    """Whether a world's liveliness token for ``swarm`` is up (a blocking zenoh query)."""
    replies = session.liveliness().get(world_key(swarm, "alive"), timeout=2.0)
    return any(reply.ok is not None for reply in replies)


def _undeclare_and_close(session: Any, entities: list[Any]) -> None:
    """Undeclare (zenoh wants it before close), then close; runs off the loop thread."""
    for entity in entities:
        with contextlib.suppress(Exception):
            entity.undeclare()
    with contextlib.suppress(Exception):
        session.close()


async def run_world(
    config: WorldConfig, *, stop: asyncio.Event | None = None, world: World | None = None
) -> int:
    """Serve a world until ``stop`` is set (or SIGINT/SIGTERM without one); the exit code.

    0 after a clean shutdown; 1 if the world could not start (no session); 2 if the
    configuration cannot be built (e.g. a missing trajectory file). Errors are logged.
    ``world``: the world of ``config``, if the caller has built it already.
    """
    if world is None:
        try:
            world = World(config)
        except (ValueError, OSError) as exc:
            log.error("world configuration: %s", exc)
            return 2
    if stop is None:  # the process's own world: stopped like every other swarmd process
        stop = asyncio.Event()
        install_stop_handlers(stop)
    starting = asyncio.ensure_future(world.start())
    stopping = asyncio.ensure_future(stop.wait())
    try:
        done, _ = await asyncio.wait({starting, stopping}, return_when=asyncio.FIRST_COMPLETED)
        if starting in done:
            error = starting.exception()
            if error is not None:
                log.error("world could not start: %s", error)
                return 1
            await stopping
        return 0
    finally:
        for task in (starting, stopping):
            task.cancel()
        await world.close()
