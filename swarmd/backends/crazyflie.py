"""The Crazyflie backend: a Crazyflie 2.x with a UWB deck, reached with cflib.

Two modes (``backends.crazyflie.mode``), both specified in ``docs/crazyflie-protocol.md``:

* **frames**: the node's ranging core runs here, and the Crazyflie is its radio.
  Each :meth:`CrazyflieBackend.transmit` becomes a TX message on the CRTP app
  channel (fragmented into 30-byte packets by :mod:`swarmd.backends.crtp_frames`);
  a swarmd app in the Crazyflie firmware sends the frame on UWB and answers
  TX_DONE with the 40-bit TX timestamp, and forwards every received frame (RX,
  with its RX timestamp and receive power). These become the usual
  :class:`TxDone` / :class:`RxFrame` events.
* **onboard**: the Crazyflie's firmware ranges by itself (the reference SRv2)
  and the backend only reads its distance log variables, as
  :class:`~swarmd.backends.crtp_frames.OnboardDistance` events, and the state
  blocks of the neighbours' messages the firmware received, as
  :class:`~swarmd.backends.crtp_frames.NeighborState` events (what the relative
  EKF needs of each neighbour). The backend transmits nothing (:meth:`transmit`
  answers ``"onboard-mode"``).

In both modes an odometry log block (velocity, yaw rate, height) arrives as
:class:`~swarmd.backends.crtp_frames.Odometry` events and as
:meth:`CrazyflieBackend.latest_odometry`, for the ranging message's state block
and the relative EKF. Those sensor events go on :attr:`CrazyflieBackend.sensor_events`,
a second queue, so :attr:`events` keeps the plain backend contract.

Why the full ``cflib.crazyflie.Crazyflie`` and not the raw link driver: log
blocks address variables by TOC id, which only the TOC download gives, and
cflib's log/TOC code is the one tested against real firmware (with TOC caching
for fast reconnects, ``toc_cache_dir``). The fake Crazyflie answers the same
TOC and log protocol over the udp driver.

Threads. cflib runs its own threads (link driver, incoming-packet dispatcher,
parameter updater, latency pings) and calls its callbacks from them. Every
callback only copies its data and ``call_soon_threadsafe``-s it to the loop,
where all state lives. Opening and closing a link run in ``asyncio.to_thread``;
sending runs in a sender thread of its own fed by a bounded queue, because
cflib's radio driver blocks up to 2 s when the Crazyradio is busy. Nothing on
the loop ever waits on the radio.

Link loss. cflib reports a lost radio link ("Too many packets lost") or a socket
error; a Crazyflie that just stops answering (the udp driver has no
acknowledgements) is caught by a silence timeout (``link_timeout_s``, on any
packet: app heartbeats, log data, cflib's latency pings). In frames mode the app's
session can end while the link stays up (the app restarted): its HEARTBEATs stop
(``link_timeout_s`` again) and it refuses TX "not ready". Either way the backend
goes DOWN (outstanding transmissions fail "backend-down"), closes the link,
and reconnects with exponential backoff; connection set-up that does not finish
within ``connect_timeout_s`` counts as a failed attempt.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)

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
from swarmd.backends.crtp_frames import (
    APP_PROTOCOL_VERSION,
    DEFAULT_DISTANCE_VARIABLE,
    DEFAULT_NEIGHBOR_VARIABLE,
    MAX_TX_FRAME,
    NEIGHBOR_FIELDS,
    NEIGHBORS_PER_BLOCK,
    ODOMETRY_VARIABLES,
    ErrorCode,
    ErrorMsg,
    Fragmenter,
    Heartbeat,
    Hello,
    HelloReply,
    HostHeartbeat,
    LinkDecodeError,
    NeighborStates,
    OnboardDistances,
    Reassembler,
    RxMsg,
    TxDoneMsg,
    TxRequestMsg,
    decode_message,
    encode_message,
    odometry_from_log,
)

__all__ = ["CrazyflieBackend", "CrazyflieConfig", "SensorEvent"]

log = logging.getLogger("swarmd.backends.crazyflie")

#: Int16 values per log block (26 bytes).
_DISTANCES_PER_BLOCK: Final = 13
_ODOMETRY_BLOCK: Final = "swarmd-odometry"
_DISTANCE_BLOCK: Final = "swarmd-distances-{}"
_NEIGHBOR_BLOCK: Final = "swarmd-neighbors-{}"
#: The firmware's log limits (``LOG_MAX_BLOCKS``, ``LOG_MAX_OPS``: variables in all blocks).
_MAX_LOG_BLOCKS: Final = 16
_MAX_LOG_VARIABLES: Final = 128


#: A connection that lasted this long was a working one: the reconnect backoff restarts, s.
_HEALTHY_S: Final = 5.0


class CrazyflieConfig(BaseModel):
    """``[backends.crazyflie]`` of a node's configuration."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: cflib URI: ``radio://0/80/2M/E7E7E7E7E7`` (Crazyradio), ``usb://0``, or
    #: ``udp://127.0.0.1:19850`` (the fake Crazyflie, or a simulator).
    uri: str = Field("radio://0/80/2M/E7E7E7E7E7", pattern=r"^(radio|usb|udp|tcp|serial)://\S+$")
    #: "frames": the Crazyflie is the node's UWB radio (swarmd app on board);
    #: "onboard": the firmware ranges by itself and the backend reads its distances.
    mode: Literal["frames", "onboard"] = "frames"
    #: Read velocity, yaw rate and height from a log block.
    odometry: bool = True
    #: Odometry log period, ms (a multiple of 10, the firmware's unit).
    odometry_period_ms: int = Field(20, ge=10, le=2540)
    #: Onboard mode: also read the neighbours' shared states (velocity, yaw rate, height
    #: from their messages' state blocks), which the relative EKF needs; firmware without
    #: the ``neighbor`` log variables needs False (distances only, no estimation).
    onboard_states: bool = True
    #: Onboard mode: the peers whose distances (and states) are logged, and the distance
    #: variable name pattern.
    onboard_peers: list[int] = Field(default_factory=lambda: list(range(1, 11)))
    onboard_variable: str = DEFAULT_DISTANCE_VARIABLE
    #: Onboard mode: distance log period, ms.
    onboard_period_ms: int = Field(50, ge=10, le=2540)
    #: Onboard mode: the neighbour state variable name pattern, and their log period, ms.
    onboard_state_variable: str = DEFAULT_NEIGHBOR_VARIABLE
    onboard_state_period_ms: int = Field(50, ge=10, le=2540)
    #: Frames mode: host heartbeat period, s.
    heartbeat_s: float = Field(0.25, gt=0)
    #: No packet at all from the Crazyflie for this long means the link is lost; in frames
    #: mode, no app HEARTBEAT for this long means the app's session is, s.
    link_timeout_s: float = Field(1.0, gt=0)
    #: A connection (TOC download, log blocks, app HELLO) must be up within this, s.
    connect_timeout_s: float = Field(10.0, gt=0)
    #: Frames mode: HELLO is repeated this often until the app answers, s.
    hello_retry_s: float = Field(0.5, gt=0)
    #: Reconnect backoff: first and largest delay, s (doubling in between).
    reconnect_min_s: float = Field(0.25, gt=0)
    reconnect_max_s: float = Field(5.0, gt=0)
    #: A TX request with no TX_DONE after this long fails "timeout", s.
    tx_timeout_s: float = Field(0.5, gt=0)
    #: App-channel packets waiting for the radio at most; a TX that does not fit fails "busy".
    tx_queue_packets: int = Field(128, ge=16, le=4096)
    #: An RX message whose fragments did not all arrive within this is dropped, s.
    reassembly_timeout_s: float = Field(0.05, gt=0)
    #: Queued events beyond which a received frame is dropped ("queue-overflow";
    #: :func:`~swarmd.backends.base.emit_event`).
    max_queue: int = Field(10_000, ge=1)
    #: Directory for cflib's TOC cache (reconnects skip the TOC download); None: no cache.
    toc_cache_dir: str | None = None

    @field_validator("odometry_period_ms", "onboard_period_ms", "onboard_state_period_ms")
    @classmethod
    def _tens_of_ms(cls, value: int) -> int:
        if value % 10:
            raise ValueError("log periods are in units of 10 ms")
        return value

    @field_validator("onboard_peers")
    @classmethod
    def _peers(cls, peers: list[int], info: ValidationInfo) -> list[int]:
        if not peers or len(set(peers)) != len(peers) or not all(1 <= p <= 254 for p in peers):
            raise ValueError("expected distinct addresses 1..254")
        # (odometry and onboard_states are declared above, so they are validated already.)
        blocks, variables = _log_budget(
            len(peers), odometry=info.data.get("odometry", True),
            states=info.data.get("onboard_states", True),
        )  # fmt: skip
        if blocks > _MAX_LOG_BLOCKS or variables > _MAX_LOG_VARIABLES:
            raise ValueError(
                f"{len(peers)} peers need {blocks} log blocks and {variables} log variables; "
                f"the Crazyflie has {_MAX_LOG_BLOCKS} and {_MAX_LOG_VARIABLES}"
            )
        return peers

    @field_validator("onboard_variable")
    @classmethod
    def _template(cls, template: str) -> str:
        if "{peer}" not in template or template.count(".") != 1:
            raise ValueError("expected 'group.name{peer}', e.g. 'Ranging.distTo{peer}'")
        return template

    @field_validator("onboard_state_variable")
    @classmethod
    def _state_template(cls, template: str) -> str:
        if "{peer}" not in template or "{field}" not in template or template.count(".") != 1:
            raise ValueError("expected 'group.{field}{peer}', e.g. 'neighbor.{field}{peer}'")
        return template


def _log_budget(peers: int, *, odometry: bool, states: bool) -> tuple[int, int]:
    """Log blocks and variables that onboard mode with ``peers`` peers takes."""
    blocks = -(-peers // _DISTANCES_PER_BLOCK)
    variables = peers
    if odometry:
        blocks += 1
        variables += len(ODOMETRY_VARIABLES)
    if states:
        blocks += -(-peers // NEIGHBORS_PER_BLOCK)
        variables += len(NEIGHBOR_FIELDS) * peers
    return blocks, variables


def parse_config(config: dict[str, Any]) -> CrazyflieConfig:
    """The validated options; ``ValueError`` naming the field (``backends.crazyflie.uri: ...``)."""
    try:
        return CrazyflieConfig.model_validate(config)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ValueError(f"backends.crazyflie.{where}: {first['msg']}") from None


_DRIVERS_READY = False
_DRIVERS_LOCK = threading.Lock()


def _init_drivers() -> None:
    """cflib's driver list is a module global: fill it once per process."""
    global _DRIVERS_READY
    with _DRIVERS_LOCK:
        if not _DRIVERS_READY:
            import cflib.crtp

            cflib.crtp.init_drivers()
            _DRIVERS_READY = True


class _MemoryTocCache:
    """cflib's TOC cache interface (``fetch``/``insert`` by CRC), kept in memory.

    One per backend, so a reconnect skips the TOC download (seconds over a real
    radio) without writing files; ``toc_cache_dir`` uses cflib's file cache instead.
    """

    def __init__(self) -> None:
        self._tocs: dict[int, Any] = {}

    def fetch(self, crc: int) -> Any:
        return self._tocs.get(crc)

    def insert(self, crc: int, toc: Any) -> None:
        self._tocs[crc] = toc


class _LinkLost(Exception):
    """The current connection failed; ``str`` says why."""


class _Link:
    """One connection attempt: a cflib ``Crazyflie``, its callbacks bridged to the loop.

    Every method but :meth:`send` runs off the loop (``to_thread``); callbacks run
    on cflib's threads and only post to the loop with ``call_soon_threadsafe``.
    """

    def __init__(
        self,
        uri: str,
        loop: asyncio.AbstractEventLoop,
        post: Callable[..., None],
        *,
        tx_queue_packets: int,
        toc_cache_dir: str | None,
        toc_cache: _MemoryTocCache,
    ) -> None:
        self.uri = uri
        self._loop = loop
        self._post = post  # called on the loop as post(link, kind, *args)
        self._queue: queue.Queue[bytes | None] = queue.Queue()
        self._max_queued = tx_queue_packets
        self._toc_cache_dir = toc_cache_dir
        self._toc_cache = toc_cache
        self._cf: Any = None
        self._sender: threading.Thread | None = None
        #: open() and close() may overlap (a timed-out open is still running): serialise them.
        self._lock = threading.Lock()
        self._closing = False
        #: Monotonic time of the last packet of any kind from the Crazyflie (written by
        #: cflib's dispatcher thread; a float store is atomic).
        self.last_rx = time.monotonic()
        self.connected = asyncio.Event()
        self.lost: asyncio.Future[str] = loop.create_future()

    # -- cflib threads -> loop

    def _call(self, kind: str, *args: Any) -> None:
        with contextlib.suppress(RuntimeError):  # loop closed: nothing left to tell
            self._loop.call_soon_threadsafe(self._post, self, kind, *args)

    def open(self) -> None:
        """Create the ``Crazyflie`` and start connecting (cflib continues in its threads)."""
        _init_drivers()
        from cflib.crazyflie import Crazyflie

        with self._lock:
            if self._closing:
                return
            cf = self._cf = Crazyflie(rw_cache=self._toc_cache_dir)
            if self._toc_cache_dir is None and hasattr(cf, "_toc_cache"):
                cf._toc_cache = self._toc_cache  # cflib has no public hook for this
            self._open(cf)

    def _open(self, cf: Any) -> None:
        """Register the callbacks, start the sender, then let cflib connect."""

        def on_packet(_pk: Any) -> None:
            self.last_rx = time.monotonic()

        def on_app(data: Any) -> None:
            self._call("app", bytes(data), time.monotonic())

        cf.packet_received.add_callback(on_packet)
        cf.appchannel.packet_received.add_callback(on_app)
        cf.connected.add_callback(lambda uri: self._call("connected"))
        cf.connection_failed.add_callback(lambda uri, msg: self._call("failed", str(msg)))
        cf.connection_lost.add_callback(lambda uri, msg: self._call("failed", str(msg)))
        self._sender = threading.Thread(target=self._send_loop, name="swarmd-cf-send", daemon=True)
        self._sender.start()
        cf.open_link(self.uri)
        self.last_rx = time.monotonic()  # opening a radio dongle takes a while: count from here

    def start_log(self, name: str, period_ms: int, variables: list[tuple[str, str]]) -> None:
        """Add and start one log block (after ``connected``); KeyError if a variable is unknown."""
        from cflib.crazyflie.log import LogConfig

        config = LogConfig(name=name, period_in_ms=period_ms)
        for var, fetch_as in variables:
            config.add_variable(var, fetch_as)

        def on_data(timestamp: int, data: dict[str, float], _conf: Any) -> None:
            self._call("log", name, timestamp, dict(data), time.monotonic())

        def on_error(_conf: Any, msg: str) -> None:
            self._call("failed", f"log block {name}: {msg}")

        self._cf.log.add_config(config)
        config.data_received_cb.add_callback(on_data)
        config.error_cb.add_callback(on_error)
        config.start()

    def _send_loop(self) -> None:
        q = self._queue
        while True:
            packet = q.get()
            if packet is None:
                return
            cf = self._cf
            try:
                cf.appchannel.send_packet(packet)
            except Exception as exc:  # a link going away under us; the supervisor handles it
                self._call("failed", f"send failed: {exc}")
                return

    def close(self) -> None:
        """Stop the sender thread and close the link (blocking: run off the loop)."""
        with self._lock:
            self._closing = True
            self._queue.put(None)
            if self._sender is not None:
                self._sender.join(timeout=3.0)
            cf, self._cf = self._cf, None
            if cf is not None:
                # cflib can deadlock closing a link that fails at the same moment (two of
                # its threads stop its link statistics and join each other): give it a few
                # seconds on a daemon thread, then abandon it rather than hang the shutdown.
                closer = threading.Thread(
                    target=_close_link_quietly, args=(cf,), name="swarmd-cf-close", daemon=True
                )
                closer.start()
                closer.join(timeout=_CLOSE_TIMEOUT_S)

    # -- loop thread

    def send(self, packets: list[bytes]) -> bool:
        """Queue ``packets`` for the radio, all or none (False: the queue is full)."""
        q = self._queue
        if q.qsize() + len(packets) > self._max_queued:
            return False
        for packet in packets:
            q.put_nowait(packet)
        return True


_CLOSE_TIMEOUT_S: Final = 3.0


def _close_link_quietly(cf: Any) -> None:
    with contextlib.suppress(Exception):
        cf.close_link()


class CrazyflieBackend:
    """A node's radio (frames mode) or its ranging source (onboard mode) on a Crazyflie."""

    name = "crazyflie"

    @staticmethod
    def check_config(config: dict[str, Any]) -> None:
        """Validate ``backends.crazyflie`` before any link (``ValueError`` naming the field)."""
        parse_config(config)

    def __init__(
        self, config: dict[str, Any], *, swarm: str, address: int, session: Any = None
    ) -> None:
        if not 1 <= address <= 254:
            raise ValueError(f"address must be 1..254, got {address!r}")
        self.config = parse_config(config)
        #: True in onboard mode: the Crazyflie ranges by itself, so the runtime should not
        #: run its own ranging core over this backend (it reads ``sensor_events`` instead).
        self.ranges_onboard = self.config.mode == "onboard"
        self.swarm = swarm
        self.address = address
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        #: Odometry, onboard distances and neighbour states, in order (bounded like ``events``).
        self.sensor_events: asyncio.Queue[SensorEvent] = asyncio.Queue()
        self.health = BackendHealth()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._supervisor: asyncio.Task[None] | None = None
        self._link: _Link | None = None
        self._fragmenter = Fragmenter()
        self._reassembler = self._new_reassembler()
        self._hello: asyncio.Future[HelloReply] | None = None
        self._max_frame = MAX_TX_FRAME
        self._next_handle = 1
        #: Outstanding handles -> monotonic deadline for their TX_DONE.
        self._pending = PendingTx()
        #: Whether the link has been UP before (only then is UP again a reconnection).
        self._was_up = False
        #: The DW3000 clock, from the app's HEARTBEATs and HELLO_REPLY: stamped as they are
        #: sent, one packet each, ahead of RX messages (an RX or TX_DONE stamp is older
        #: than its message by the fragments' transfer: not a clock reading).
        self._clock = RadioClockEstimate()
        self._odometry: Odometry | None = None
        self._distances = OnboardDistances(self.config.onboard_peers, self.config.onboard_variable)
        self._states = NeighborStates(self.config.onboard_peers, self.config.onboard_state_variable)
        self._heartbeat_seq = 0
        #: Frames mode: monotonic time of the app's last HEARTBEAT or HELLO_REPLY, and why
        #: the app's session ended while the link stayed up (ERROR not-ready), if it did.
        self._app_alive = 0.0
        self._session_lost: str | None = None
        self._toc_cache = _MemoryTocCache()
        self._closed = False

    def _new_reassembler(self) -> Reassembler:
        return Reassembler(timeout_s=self.config.reassembly_timeout_s)

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Start connecting; UP is reported once the link (and in frames mode the app) answers."""
        if self._loop is not None:
            raise RuntimeError("backend already started")
        self._loop = asyncio.get_running_loop()
        self.health.detail = f"connecting to {self.config.uri}"
        self._supervisor = asyncio.create_task(self._supervise(), name="crazyflie-link")

    async def close(self) -> None:
        """Stop reconnecting, close the link, fail what is outstanding. Idempotent."""
        if self._closed:
            return
        self._closed = True
        task, self._supervisor = self._supervisor, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        link, self._link = self._link, None
        if link is not None:
            await asyncio.to_thread(link.close)
        self.health.state = BackendState.DOWN
        self.health.detail = "closed"
        self._clock.reset()
        for handle in self._pending.fail_all():
            self._fail(handle, "backend-down")

    # ---------------------------------------------------------------- radio

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        """Send ``frame`` through the Crazyflie's UWB radio; a handle for the later TxDone."""
        if self._loop is None or self._closed:
            raise RuntimeError("backend not started or closed")
        if not frame or len(frame) > MAX_TX_FRAME:
            raise ValueError(f"frame of {len(frame)} bytes: expected 1..{MAX_TX_FRAME}")
        handle = self._next_handle
        self._next_handle = handle % 0xFFFF + 1
        health = self.health
        health.tx_requested += 1
        link = self._link
        if self.ranges_onboard:
            self._fail(handle, "onboard-mode")
        elif health.state is not BackendState.UP or link is None:
            self._fail(handle, "backend-down")
        elif len(frame) > self._max_frame:
            self._fail(handle, "too-long")
        else:
            message = encode_message(TxRequestMsg(handle, frame, at_ts))
            if not link.send(self._fragmenter.fragment(message)):
                self._fail(handle, "busy")
            else:
                ahead = tx_lead_s(at_ts, self.radio_time())
                self._pending.add(handle, time.monotonic() + ahead + self.config.tx_timeout_s)
        return handle

    def radio_time(self) -> int | None:
        """The DW3000 clock now, from the app's HEARTBEATs (None while not connected).

        Good to the radio link's one-way latency (about 1 ms over a Crazyradio).
        """
        return self._clock.read(time.monotonic())

    def latest_odometry(self, max_age_s: float = 0.5) -> Odometry | None:
        """The newest odometry sample, unless it is older than ``max_age_s``."""
        od = self._odometry
        if od is None or time.monotonic() - od.t > max_age_s:
            return None
        return od

    # ---------------------------------------------------------------- supervision

    async def _supervise(self) -> None:
        cfg = self.config
        backoff = cfg.reconnect_min_s
        loop = asyncio.get_running_loop()
        while not self._closed:
            link = _Link(
                cfg.uri, loop, self._on_link_event,
                tx_queue_packets=cfg.tx_queue_packets, toc_cache_dir=cfg.toc_cache_dir,
                toc_cache=self._toc_cache,
            )  # fmt: skip
            self._link = link
            try:
                await asyncio.wait_for(self._connect_watched(link), cfg.connect_timeout_s)
                self._up()
                up_at = time.monotonic()
                reason = await self._watch(link)
                if time.monotonic() - up_at >= _HEALTHY_S:
                    # It worked for a while: the next loss starts the backoff afresh. (A
                    # Crazyflie that refuses every session at once keeps backing off.)
                    backoff = cfg.reconnect_min_s
            except TimeoutError:
                reason = f"no connection within {cfg.connect_timeout_s:g} s"
            except _LinkLost as exc:
                reason = str(exc)
            # (Cancelled by close(), which closes self._link itself.)
            self._down(reason)  # before closing: cflib takes up to a second to wind down
            self._link = None
            await asyncio.to_thread(link.close)
            log.info("crazyflie %s: %s; reconnecting in %.2f s", cfg.uri, reason, backoff)
            self.health.detail = f"{reason}; reconnecting in {backoff:g} s"
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, cfg.reconnect_max_s)

    async def _connect_watched(self, link: _Link) -> None:
        """:meth:`_connect`, given up as soon as the Crazyflie falls silent for ``link_timeout_s``.

        Connection set-up is a steady exchange (TOC download, log blocks, HELLO), so
        silence means nobody is there; the udp driver would otherwise wait forever.
        """
        cfg = self.config
        task = asyncio.ensure_future(self._connect(link))
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=min(0.1, cfg.link_timeout_s / 4))
                if done:
                    return task.result()
                silent = time.monotonic() - link.last_rx
                if silent > cfg.link_timeout_s:
                    raise _LinkLost(f"no answer from the Crazyflie for {silent:.1f} s")
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, _LinkLost):
                    await task

    async def _connect(self, link: _Link) -> None:
        """Open the link, start the log blocks, and (frames mode) shake hands with the app."""
        cfg = self.config
        await asyncio.to_thread(link.open)
        await _first(link.connected.wait(), link.lost)
        blocks: list[tuple[str, int, list[tuple[str, str]]]] = []
        if cfg.odometry:
            blocks.append((_ODOMETRY_BLOCK, cfg.odometry_period_ms, list(ODOMETRY_VARIABLES)))
        if cfg.mode == "onboard":
            names = self._distances.variables
            for i in range(0, len(names), _DISTANCES_PER_BLOCK):
                chunk = [(n, "int16_t") for n in names[i : i + _DISTANCES_PER_BLOCK]]
                name = _DISTANCE_BLOCK.format(i // _DISTANCES_PER_BLOCK)
                blocks.append((name, cfg.onboard_period_ms, chunk))
            if cfg.onboard_states:
                for i, names in enumerate(self._states.blocks()):
                    chunk = [(n, "int16_t") for n in names]
                    blocks.append((_NEIGHBOR_BLOCK.format(i), cfg.onboard_state_period_ms, chunk))
        for name, period, variables in blocks:
            try:
                await asyncio.to_thread(link.start_log, name, period, variables)
            except (KeyError, AttributeError) as exc:
                hint = ""
                if name.startswith(_NEIGHBOR_BLOCK.format("")):
                    hint = " (for firmware without neighbour states: onboard_states = false)"
                raise _LinkLost(f"log block {name}: {exc}{hint}") from None
        if cfg.mode == "frames":
            reply = await self._handshake(link)
            if reply.version != APP_PROTOCOL_VERSION:
                raise _LinkLost(
                    f"the Crazyflie app speaks protocol version {reply.version}, "
                    f"this host {APP_PROTOCOL_VERSION}"
                )
            self._max_frame = min(reply.max_frame, MAX_TX_FRAME)

    async def _handshake(self, link: _Link) -> HelloReply:
        assert self._loop is not None
        self._hello = self._loop.create_future()
        self._reassembler = self._new_reassembler()
        hello = self._fragmenter.fragment(encode_message(Hello()))
        try:
            while True:
                link.send(hello)
                with contextlib.suppress(TimeoutError):
                    return await asyncio.wait_for(
                        _first(asyncio.shield(self._hello), link.lost), self.config.hello_retry_s
                    )
        finally:
            self._hello = None

    async def _watch(self, link: _Link) -> str:
        """While UP: heartbeats, timeouts, silence detection; returns why the link ended."""
        cfg = self.config
        tick = min(0.1, cfg.heartbeat_s, cfg.link_timeout_s / 4)
        next_heartbeat = 0.0
        while True:
            with contextlib.suppress(TimeoutError):
                return await asyncio.wait_for(asyncio.shield(link.lost), tick)
            now = time.monotonic()
            silent = now - link.last_rx
            if silent > cfg.link_timeout_s:
                return f"no packet from the Crazyflie for {silent:.1f} s"
            if cfg.mode == "frames":
                # The link can outlive the app's session (the app restarted): its
                # HEARTBEATs stop and it refuses TX "not ready". A new HELLO is needed.
                if self._session_lost is not None:
                    return self._session_lost
                quiet = now - self._app_alive
                if quiet > cfg.link_timeout_s:
                    return f"the Crazyflie app sent no heartbeat for {quiet:.1f} s (session lost)"
            if cfg.mode == "frames" and now >= next_heartbeat:
                self._heartbeat_seq = (self._heartbeat_seq + 1) & 0xFFFF
                link.send(self._fragmenter.fragment(encode_message(HostHeartbeat(
                    self._heartbeat_seq))))  # fmt: skip
                next_heartbeat = now + cfg.heartbeat_s
            self._reassembler.expire(now)
            self._sync_drops()
            for handle in self._pending.expire(now):
                self._fail(handle, "timeout")

    def _up(self) -> None:
        health = self.health
        if self._was_up and health.state is not BackendState.UP:
            health.reconnects += 1  # (DOWN before the first connection is no reconnection)
        self._was_up = True
        self._app_alive = time.monotonic()
        self._session_lost = None
        health.state = BackendState.UP
        health.detail = ""
        self._emit(StateChanged(BackendState.UP, f"connected to {self.config.uri}"))

    def _down(self, reason: str) -> None:
        health = self.health
        was = health.state
        health.state = BackendState.DOWN
        health.detail = reason
        if was is not BackendState.DOWN:
            self._emit(StateChanged(BackendState.DOWN, reason))
        for handle in self._pending.fail_all():
            self._fail(handle, "backend-down")
        self._reassembler = self._new_reassembler()
        self._clock.reset()  # a Crazyflie that comes back may have rebooted

    # ---------------------------------------------------------------- inputs (loop thread)

    def _on_link_event(self, link: _Link, kind: str, *args: Any) -> None:
        """Everything cflib's threads report, in order, on the loop."""
        if link is not self._link or self._closed:
            return  # an earlier connection's late news
        if kind == "app":
            self._on_app_packet(args[0], args[1])
        elif kind == "log":
            self._on_log(*args)
        elif kind == "connected":
            link.connected.set()
        elif kind == "failed" and not link.lost.done():
            link.lost.set_result(args[0])

    def _on_app_packet(self, packet: bytes, arrival: float) -> None:
        data = self._reassembler.feed(packet, arrival)
        self._sync_drops()
        if data is None:
            return
        try:
            msg = decode_message(data)
        except LinkDecodeError as exc:
            self.health.drop(f"malformed:{exc.reason}")
            return
        health = self.health
        if isinstance(msg, RxMsg):
            health.rx_frames += 1
            quality = LinkQuality(msg.rx_power_dbm, msg.fp_power_dbm)
            self._emit(RxFrame(msg.frame, msg.rx_ts, quality))
        elif isinstance(msg, TxDoneMsg):
            if (reason := self._pending.settle(msg.handle)) is not None:
                health.drop(reason)
            elif msg.tx_ts is None:
                self._fail(msg.handle, msg.status.label)
            else:
                health.tx_done += 1
                self._emit(TxDone(msg.handle, msg.tx_ts, "ok"))
        elif isinstance(msg, Heartbeat):
            self._app_alive = time.monotonic()
            self._clock.add(msg.radio_ts, arrival)
            # The app's own losses since boot (docs/crazyflie-protocol.md, HEARTBEAT).
            health.device = {
                "rx_overflows": msg.rx_overflows,
                "reassembly_dropped": msg.reassembly_dropped,
                "uwb_rx_dropped": msg.uwb_rx_dropped,
            }
        elif isinstance(msg, HelloReply):
            self._clock.add(msg.radio_ts, arrival)
            if self._hello is not None and not self._hello.done():
                self._hello.set_result(msg)
        elif isinstance(msg, ErrorMsg):
            health.drop(f"app-error:{msg.code.name.lower()}")
            if msg.code is ErrorCode.NOT_READY and health.state is BackendState.UP:
                self._session_lost = "the Crazyflie app refused a TX: not ready (session lost)"
        else:
            health.drop("unexpected-message")  # a host-to-Crazyflie type

    def _on_log(self, name: str, cf_time_ms: int, values: dict[str, float], t: float) -> None:
        try:
            if name == _ODOMETRY_BLOCK:
                od = odometry_from_log(values, t=t, cf_time_ms=cf_time_ms)
                self._odometry = od
                self._emit_sensor(od)
            elif name.startswith(_NEIGHBOR_BLOCK.format("")):
                for state in self._states.feed(values, t=t, cf_time_ms=cf_time_ms):
                    self._emit_sensor(state)
                self._sync_state_rejects()
            else:
                for distance in self._distances.feed(values, t=t, cf_time_ms=cf_time_ms):
                    self._emit_sensor(distance)
        except (KeyError, TypeError, ValueError):
            self.health.drop("malformed:log-block")

    def _sync_state_rejects(self) -> None:
        """Fold the neighbour-state decoder's rejections into health ("malformed:<reason>")."""
        rejected = self._states.rejected
        if rejected:
            for reason, n in rejected.items():
                key = f"malformed:{reason}"
                self.health.dropped[key] = self.health.dropped.get(key, 0) + n
            rejected.clear()

    # ---------------------------------------------------------------- outputs

    def _sync_drops(self) -> None:
        """Fold the reassembler's drop counters into health ("reassembly:<reason>")."""
        dropped = self._reassembler.dropped
        if dropped:
            for reason, n in dropped.items():
                key = f"reassembly:{reason}"
                self.health.dropped[key] = self.health.dropped.get(key, 0) + n
            dropped.clear()

    def _emit(self, event: BackendEvent) -> None:
        emit_event(self.events, event, self.config.max_queue, self.health)

    def _emit_sensor(self, event: SensorEvent) -> None:
        events = self.sensor_events
        events.put_nowait(event)
        if events.qsize() > self.config.max_queue:
            events.get_nowait()
            self.health.drop("sensor-queue-overflow")

    def _fail(self, handle: int, status: str) -> None:
        failed = self.health.tx_failed
        failed[status] = failed.get(status, 0) + 1
        self._emit(TxDone(handle, None, status))


async def _first(awaitable: Any, lost: asyncio.Future[str]) -> Any:
    """Await ``awaitable`` unless the link is lost first (then raise :class:`_LinkLost`)."""
    task = asyncio.ensure_future(awaitable)
    try:
        done, _ = await asyncio.wait({task, lost}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not task.done():
            task.cancel()
    if task in done:
        return task.result()
    raise _LinkLost(lost.result())
