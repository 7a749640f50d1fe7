"""The backend interface: what the runtime needs of a radio, whatever the radio is.

A backend sends broadcast frames and reports, in the radio's own 40-bit clock,
when each one left the antenna; it delivers received frames with their RX
timestamps and link quality; and it says whether it is healthy. Three kinds
implement it: the zenoh virtual medium, a DW3000 module over a serial port and
a Crazyflie over cflib. Each is chosen by name in the node's configuration and
imported only when chosen (:func:`load_backend`), so a node never needs the
libraries of the backends it does not use.

Everything a backend reports arrives on one asyncio queue, in order, as
:data:`BackendEvent` values; the runtime is the queue's only reader. Backends
run their own I/O (serial reads, zenoh callbacks) and hand results to the loop
thread-safely; none of their callbacks ever blocks.
"""

from __future__ import annotations

import asyncio
import importlib
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final, NamedTuple, Protocol

from swarmd.mac.dstwr import TS_MASK, signed_delta
from swarmd.mac.message import SenderState
from swarmd.sim.clock import TICKS_PER_S


class LinkQuality(NamedTuple):
    """Receive diagnostics of one frame (DW3000: first-path and total receive power)."""

    rx_power_dbm: float | None = None
    fp_power_dbm: float | None = None


class RxFrame(NamedTuple):
    """A frame the radio received."""

    data: bytes
    #: RX timestamp in the radio's 40-bit clock.
    rx_ts: int
    quality: LinkQuality = LinkQuality()
    #: ``time.monotonic()`` when the frame reached this host (in the I/O callback), so the
    #: runtime's RX-to-publish latency includes the wait in the queue; None: not known.
    arrival: float | None = None


class TxDone(NamedTuple):
    """The outcome of one :meth:`Backend.transmit` request."""

    #: The handle :meth:`Backend.transmit` returned.
    handle: int
    #: TX timestamp in the radio's 40-bit clock (None when the frame was not sent).
    tx_ts: int | None
    #: "ok", or why it was not sent: "late" (a delayed TX whose time had passed),
    #: "busy", "backend-down".
    status: str = "ok"


class BackendState(StrEnum):
    UP = "up"
    DOWN = "down"
    CONNECTING = "connecting"


class StateChanged(NamedTuple):
    """The backend went up or down (a lost serial port, a world that restarted)."""

    state: BackendState
    detail: str = ""


BackendEvent = RxFrame | TxDone | StateChanged


class Odometry(NamedTuple):
    """The robot's own motion (one sample), as its flight controller measures it."""

    #: When the sample arrived, s on the receiving loop's monotonic clock.
    t: float
    #: Horizontal velocity in the robot's own horizontal frame (x forward), m/s.
    vx: float
    vy: float
    #: Yaw rate, rad/s.
    yaw_rate: float
    #: Height above the take-off point, m.
    height: float
    #: The Crazyflie firmware's log timestamp (ms since boot, 24 bits; wraps every
    #: 4.7 h); None from backends without one.
    cf_time_ms: int | None = None

    def sender_state(self) -> SenderState:
        """The ranging message's state block for this sample."""
        return SenderState(self.vx, self.vy, self.yaw_rate, self.height)


class OnboardDistance(NamedTuple):
    """A distance the radio's own ranging computed (Crazyflie onboard mode), from its log."""

    #: When the sample arrived, s on the receiving loop's monotonic clock.
    t: float
    peer: int
    distance_m: float
    #: True when the logged value differs from the previous sample of this peer: a new
    #: measurement. The log carries the latest value only, so an unchanged value is
    #: either a repeat or a new measurement equal to the centimetre.
    fresh: bool
    #: The firmware's log timestamp (ms since boot, 24 bits).
    cf_time_ms: int


class NeighborState(NamedTuple):
    """A neighbour's shared state, as the radio's own ranging received it (Crazyflie onboard mode).

    In onboard mode the neighbours' ranging messages stay on the Crazyflie; their
    state blocks (seed 001's velocity, yaw rate and height) reach the host only as
    log variables, and this is one peer's sample of them.
    """

    #: When the sample arrived, s on the receiving loop's monotonic clock.
    t: float
    peer: int
    #: The neighbour's velocity (its own horizontal frame), yaw rate and height.
    state: SenderState
    #: True when a value differs from the previous sample of this peer: a new message's
    #: state. An unchanged sample is a repeat of the latest (or a new state equal to it).
    fresh: bool
    #: The firmware's log timestamp (ms since boot, 24 bits).
    cf_time_ms: int


SensorEvent = Odometry | OnboardDistance | NeighborState
"""What a backend knows besides frames; on its optional ``sensor_events`` queue."""


def sensor_events(backend: object) -> asyncio.Queue[SensorEvent] | None:
    """The backend's sensor queue, if it has one (a robot that reports its odometry).

    A backend with odometry (the zenoh medium with a world that flies drones, a
    Crazyflie) has an attribute ``sensor_events``: an asyncio queue of
    :data:`SensorEvent` values, filled in order, read only by the runtime.
    """
    queue = getattr(backend, "sensor_events", None)
    return queue if isinstance(queue, asyncio.Queue) else None


def ranges_onboard(backend: object) -> bool:
    """Whether the radio runs the ranging itself (the runtime's own core then never transmits).

    Such a backend (a Crazyflie in ``mode = "onboard"``) says so with an attribute
    ``ranges_onboard = True`` and reports its distances as :class:`OnboardDistance`
    and its neighbours' shared states as :class:`NeighborState` on ``sensor_events``.
    """
    return getattr(backend, "ranges_onboard", False) is True


@dataclass(slots=True)
class BackendHealth:
    """Counters every backend keeps; published in the node's ``health``."""

    state: BackendState = BackendState.CONNECTING
    tx_requested: int = 0
    tx_done: int = 0
    tx_failed: dict[str, int] = field(default_factory=dict)
    rx_frames: int = 0
    #: Bytes or messages from the device/medium that could not be used, by reason.
    dropped: dict[str, int] = field(default_factory=dict)
    reconnects: int = 0
    detail: str = ""
    #: Counters the device itself reports (the serial module, the Crazyflie app), as of
    #: its last report: what was lost on its side of the link, which ``dropped`` cannot see.
    device: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str, count: int = 1) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + count

    def to_json(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "tx_requested": self.tx_requested,
            "tx_done": self.tx_done,
            "tx_failed": dict(self.tx_failed),
            "rx_frames": self.rx_frames,
            "dropped": dict(self.dropped),
            "reconnects": self.reconnects,
            "detail": self.detail,
            "device": dict(self.device),
        }


def tx_lead_s(at_ts: int | None, radio_now: int | None, unknown_s: float = 0.0) -> float:
    """How far ahead of the radio's clock ``radio_now`` a delayed TX at ``at_ts`` is due, s
    (0 for an immediate one or one already due; ``unknown_s`` without a clock reading)."""
    if at_ts is None:
        return 0.0
    if radio_now is None:
        return unknown_s
    return max(0.0, signed_delta(at_ts, radio_now) / TICKS_PER_S)


class RadioClockEstimate:
    """The radio's clock, from (stamp, monotonic time the radio read it) samples.

    A sample reaches the host late by the link's delay, never early, so of the recent
    samples the one that predicts the latest reading now saw the least delay: that is
    the estimate. A sample well ahead of the prediction, or far behind it (more than any
    link delay), means the clock jumped (a reset, another world): the old ones are
    dropped. One merely delayed sample drops nothing.
    """

    __slots__ = ("_samples",)

    #: Samples older than this do not take part, s.
    WINDOW_S: Final = 2.0
    #: A sample this far (ticks) ahead of the prediction means the clock jumped forward...
    JUMP_TICKS: Final = int(0.005 * TICKS_PER_S)
    #: ... and this far behind it, back (a delayed answer lags by less than a second).
    JUMP_BACK_TICKS: Final = int(1.0 * TICKS_PER_S)

    def __init__(self) -> None:
        #: (ticks, monotonic time at which the radio read ``ticks``), oldest first.
        self._samples: deque[tuple[int, float]] = deque(maxlen=64)

    def reset(self) -> None:
        self._samples.clear()

    def add(self, ticks: int, at: float) -> None:
        samples = self._samples
        if samples:
            last_ticks, last_at = samples[-1]
            offset = signed_delta(ticks, last_ticks + round((at - last_at) * TICKS_PER_S))
            if offset > self.JUMP_TICKS or offset < -self.JUMP_BACK_TICKS:
                # Against the estimate (which the last sample may lag), before believing it.
                offset = signed_delta(ticks, self._predict(at))
                if offset > self.JUMP_TICKS or offset < -self.JUMP_BACK_TICKS:
                    samples.clear()
        samples.append((ticks, at))

    def read(self, now: float) -> int | None:
        """The radio's clock at monotonic time ``now`` (None before any sample)."""
        samples = self._samples
        while samples and samples[0][1] < now - self.WINDOW_S and len(samples) > 1:
            samples.popleft()
        if not samples:
            return None
        return self._predict(now) & TS_MASK

    def _predict(self, now: float) -> int:
        """The latest reading any sample predicts for ``now`` (the least delayed one's)."""
        samples = self._samples
        ref_ticks, ref_at = samples[-1]
        best = ref_ticks + round((now - ref_at) * TICKS_PER_S)
        lead = 0
        for ticks, at in samples:
            d = signed_delta(ticks + round((now - at) * TICKS_PER_S), best)
            if d > lead:
                lead = d
        return best + lead


class PendingTx:
    """Transmissions handed to a device and not confirmed yet: handle -> monotonic deadline.

    A confirmation after its handle timed out is told apart from one for a handle never
    handed over (or from an earlier session): :meth:`settle` names which, so that the
    drop counters say what happened.
    """

    #: Timed-out handles remembered, for late confirmations.
    REMEMBER = 256

    def __init__(self) -> None:
        self._deadlines: dict[int, float] = {}
        self._timed_out: dict[int, None] = {}  # insertion-ordered set

    def __len__(self) -> int:
        return len(self._deadlines)

    def add(self, handle: int, deadline: float) -> None:
        self._timed_out.pop(handle, None)  # a handle number used again
        self._deadlines[handle] = deadline

    def next_deadline(self) -> float | None:
        return min(self._deadlines.values(), default=None)

    def expire(self, now: float) -> list[int]:
        """The handles whose deadline has passed, now failed (remembered, for a late TX_DONE)."""
        return self._fail([h for h, deadline in self._deadlines.items() if deadline <= now])

    def fail_all(self) -> list[int]:
        """Every pending handle, now failed (the device went down; it may still confirm)."""
        return self._fail(list(self._deadlines))

    def _fail(self, handles: list[int]) -> list[int]:
        for handle in handles:
            del self._deadlines[handle]
            self._timed_out[handle] = None
        while len(self._timed_out) > self.REMEMBER:
            del self._timed_out[next(iter(self._timed_out))]
        return handles

    def settle(self, handle: int) -> str | None:
        """A confirmation for ``handle``: None if it was pending (now settled), else the drop
        reason: ``tx-done-late`` (it had already failed: timed out, or the device went down)
        or ``unknown-handle``."""
        if self._deadlines.pop(handle, None) is not None:
            return None
        if handle in self._timed_out:
            del self._timed_out[handle]
            return "tx-done-late"
        return "unknown-handle"


def emit_event(
    events: asyncio.Queue[BackendEvent], event: BackendEvent, limit: int, health: BackendHealth
) -> None:
    """Queue ``event`` for the runtime; a received frame that finds ``limit`` queued is dropped.

    Only received frames are ever dropped ("queue-overflow"): a TX-done or a state change
    is what the runtime's accounting rests on, and there are few of them (one per frame
    handed over, one per link change), so they always go in, even past the limit.
    """
    if isinstance(event, RxFrame) and events.qsize() >= limit:
        health.drop("queue-overflow")
        return
    events.put_nowait(event)


class Backend(Protocol):
    """A radio. All methods are called from the event loop's thread.

    Each backend class also has a static ``check_config(options)``, which validates its
    ``[backends.<name>]`` table without any I/O (``ValueError`` naming the option), so
    that ``swarmd run`` refuses a bad option at once with exit code 2.
    """

    #: The registry name ("zenoh", "serial", "crazyflie").
    name: str
    #: Events, in order; only the runtime reads this queue.
    events: asyncio.Queue[BackendEvent]
    health: BackendHealth

    async def start(self) -> None:
        """Connect (or start connecting: a backend may come up later and say so)."""

    async def close(self) -> None:
        """Stop all I/O and release the device. Idempotent."""

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        """Queue a broadcast frame; returns a handle that a later :class:`TxDone` carries.

        ``at_ts``: send when the radio's own clock reads this 40-bit value
        (delayed TX, as the DW3000 offers); None sends as soon as possible.
        """
        ...

    def radio_time(self) -> int | None:
        """The radio's 40-bit clock now, as well as the backend knows it (for delayed TX)."""
        ...


def handover_lead_s(backend: object, default: float) -> float:
    """How long before a frame's on-air time the runtime hands it to ``backend``, s.

    A backend whose path to the air has a configurable allowance says so with a
    ``tx_lead_s`` attribute (the zenoh medium's option of that name: its requests
    cross a router to the world); the others get ``default``.
    """
    lead = getattr(backend, "tx_lead_s", None)
    return float(lead) if isinstance(lead, int | float) and lead > 0 else default


def takes_soft_delayed_tx(backend: object) -> bool:
    """Whether ``backend.transmit`` takes ``soft=True``: "at ``at_ts``, or at once if passed".

    A backend that can hand a frame over ahead of its on-air time without losing it
    when the handover is late (the zenoh medium) says so with a class attribute
    ``soft_delayed_tx = True``; the runtime then prepares each transmission a little
    ahead of its deadline, so that a late wake-up of its loop does not make the
    frame late on air.
    """
    return getattr(backend, "soft_delayed_tx", False) is True


#: Backend name -> "module:factory", called as
#: ``factory(config_dict, swarm=..., address=..., session=zenoh_session)``.
REGISTRY = {
    "zenoh": "swarmd.backends.zenoh_medium:ZenohMediumBackend",
    "serial": "swarmd.backends.serial_dw3000:SerialBackend",
    "crazyflie": "swarmd.backends.crazyflie:CrazyflieBackend",
}


def load_backend(name: str) -> Any:
    """The factory of backend ``name``, imported now (so unused backends cost nothing)."""
    try:
        target = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; one of: {', '.join(REGISTRY)}") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)
