"""The serial backend: a DW3000 radio module on a serial port (USB CDC or UART).

The module's firmware speaks the protocol of ``docs/serial-protocol.md``
(codec: :mod:`swarmd.backends.serial_proto`). One task owns the port for the
backend's whole life and runs it as a sequence of sessions:

1. open the configured path (re-resolved on every attempt, so a
   ``/dev/serial/by-id/...`` link that comes back after an unplug is found again)
   off the event loop, locked so that no second process shares the module, and
   flush what the device sent before we listened;
2. HELLO → HELLO_ACK (protocol version, capabilities), CONFIG → CONFIG_ACK, TIME_REQ;
3. UP: frames to send wait in a bounded queue that only this task writes to the
   port; received frames, TX outcomes and heartbeats are decoded as bytes arrive;
   a HEARTBEAT goes out every ``heartbeat_interval_s``, and a module that has sent
   none for ``heartbeat_misses`` intervals is taken for gone (some USB adapters
   never report an unplug);
4. on a lost port, a lost heartbeat or a module that says it lost its
   configuration: every outstanding transmission fails ("backend-down"), the
   state goes DOWN (a :class:`StateChanged` event; the node keeps running and
   publishes it in ``health``), and the next session starts after an exponential
   backoff (``reconnect_min_s`` doubling up to ``reconnect_max_s``).

A protocol version mismatch or a configuration the module rejects is not
something a retry fixes: the state is DOWN with a detail that says what to
change, logged once, and the port is tried again only every ``reconnect_max_s``
(the module may be reflashed meanwhile). Bytes that do not decode are counted in
``health.dropped`` by reason (``bad-crc``, ``bad-cobs``, ``truncated``, ...), and
frames missing from the module's sequence numbers in ``dropped["seq-gap"]``.

``radio_time`` extrapolates the module's clock from its recent HEARTBEATs and TIME
answers, the least delayed of them (good to the serial latency, ~1 ms, plus the drift
of the host's clock since; :class:`~swarmd.backends.base.RadioClockEstimate`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import termios
import time
from typing import Any, Final, Literal

import serial
import serial_asyncio
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from swarmd.backends import serial_proto as sp
from swarmd.backends.base import (
    BackendEvent,
    BackendHealth,
    BackendState,
    LinkQuality,
    PendingTx,
    RadioClockEstimate,
    RxFrame,
    StateChanged,
    TxDone,
    emit_event,
    tx_lead_s,
)
from swarmd.config import ConfigError
from swarmd.mac.dstwr import TS_MASK
from swarmd.sim.scenario import format_validation_error

__all__ = ["RadioSettings", "SerialBackend", "SerialOptions", "config_message", "parse_options"]

log = logging.getLogger("swarmd.backends.serial")

_U32: Final = 0xFFFF_FFFF
#: MAC header (9 bytes) and FCS (2) the module adds around each frame.
MAC_OVERHEAD: Final = 11
#: Beyond this many bytes waiting in the port's write buffer, the port is not
#: draining: transmissions fail "busy" instead of piling up.
_WRITE_BUFFER_LIMIT: Final = 16 * 1024
_HELLO_ATTEMPTS: Final = 3
_SFD_TYPES: Final = {"ieee-4a": 0, "dw-8": 1, "dw-16": 2, "ieee-4z": 3}
#: Preamble codes of channels 5 and 9 by PRF (IEEE 802.15.4-2020, table 15-6).
_PREAMBLE_CODES: Final = {16: (3, 4), 64: (9, 10, 11, 12)}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RadioSettings(_Strict):
    """``[backends.serial.radio]``: the DW3000's PHY settings (every node of a swarm alike)."""

    #: UWB channel: 5 (6.5 GHz) or 9 (8 GHz), the DW3000's two.
    channel: Literal[5, 9] = 5
    #: Pulse repetition frequency, MHz (implied by the preamble code on the DW3000).
    prf_mhz: Literal[16, 64] = 64
    #: 3 or 4 at 16 MHz; 9..12 at 64 MHz.
    preamble_code: int = 9
    #: Preamble symbols.
    preamble_length: Literal[32, 64, 72, 128, 256, 512, 1024, 1536, 2048, 4096] = 128
    data_rate_kbps: Literal[850, 6800] = 6800
    sfd: Literal["ieee-4a", "dw-8", "dw-16", "ieee-4z"] = "dw-8"
    #: "extended" for frames over 127 bytes (swarmd messages with many neighbours).
    phr_mode: Literal["standard", "extended"] = "extended"
    phr_rate: Literal["standard", "data"] = "standard"
    #: Antenna delays, DW3000 ticks (15.65 ps); see docs/calibration.md.
    tx_antenna_delay: int = Field(16385, ge=0, le=0xFFFF)
    rx_antenna_delay: int = Field(16385, ge=0, le=0xFFFF)
    pan_id: int = Field(0xDECA, ge=0, le=0xFFFF)
    #: The module's 16-bit address; default: the node's address.
    short_address: int | None = Field(None, ge=0, le=0xFFFE)
    #: TX_POWER register value; 0 keeps the module's calibrated default.
    tx_power: int = Field(0, ge=0, le=_U32)
    #: Pulse generator delay; 0 keeps the module's default.
    pg_delay: int = Field(0, ge=0, le=0xFF)

    @model_validator(mode="after")
    def _code_matches_prf(self) -> RadioSettings:
        codes = _PREAMBLE_CODES[self.prf_mhz]
        if self.preamble_code not in codes:
            raise ValueError(
                f"preamble_code {self.preamble_code} is not a {self.prf_mhz} MHz code on "
                f"channel {self.channel}; one of {', '.join(map(str, codes))}"
            )
        return self


class SerialOptions(_Strict):
    """``[backends.serial]`` of the node configuration."""

    #: The module's port; prefer the stable ``/dev/serial/by-id/...`` link.
    port: str = Field(min_length=1)
    #: Line rate (ignored by USB CDC modules, used by UART bridges).
    baudrate: int = Field(921_600, gt=0)
    #: Both sides send a HEARTBEAT this often, s.
    heartbeat_interval_s: float = Field(0.5, ge=0.01, le=60)
    #: The module is gone after this many intervals without its heartbeat.
    heartbeat_misses: int = Field(3, ge=1, le=100)
    #: Wait this long for each HELLO_ACK / CONFIG_ACK, s (HELLO is sent up to 3 times).
    handshake_timeout_s: float = Field(0.5, gt=0, le=60)
    #: Reconnection backoff: first wait, and cap of the doubling, s.
    reconnect_min_s: float = Field(0.1, gt=0, le=60)
    reconnect_max_s: float = Field(5.0, gt=0, le=600)
    #: A TX_DONE that has not come this long after its TX time is a "timeout", s.
    tx_timeout_s: float = Field(0.5, gt=0, le=60)
    #: Frames waiting for the port; more are refused "busy".
    tx_queue: int = Field(32, ge=1, le=4096)
    #: Queued events beyond which a received frame is dropped ("queue-overflow";
    #: :func:`~swarmd.backends.base.emit_event`).
    max_queue: int = Field(10_000, ge=1)
    radio: RadioSettings = RadioSettings()

    @model_validator(mode="after")
    def _backoff_order(self) -> SerialOptions:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must not exceed reconnect_max_s")
        return self


def parse_options(config: dict[str, Any]) -> SerialOptions:
    """``backends.serial`` validated; :class:`ConfigError` naming the field otherwise."""
    try:
        return SerialOptions.model_validate(config)
    except ValidationError as exc:
        raise ConfigError(format_validation_error("backends.serial", exc)) from None


def config_message(radio: RadioSettings, address: int) -> sp.Config:
    """The CONFIG message for ``radio`` on node ``address``."""
    return sp.Config(
        channel=radio.channel,
        prf_mhz=radio.prf_mhz,
        preamble_code=radio.preamble_code,
        sfd_type=_SFD_TYPES[radio.sfd],
        preamble_length=radio.preamble_length,
        data_rate_kbps=radio.data_rate_kbps,
        phr_mode=0 if radio.phr_mode == "standard" else 1,
        phr_rate=0 if radio.phr_rate == "standard" else 1,
        tx_antenna_delay=radio.tx_antenna_delay,
        rx_antenna_delay=radio.rx_antenna_delay,
        pan_id=radio.pan_id,
        short_address=address if radio.short_address is None else radio.short_address,
        tx_power=radio.tx_power,
        pg_delay=radio.pg_delay,
    )


class _SessionEnd(Exception):
    """Why a session ended (the detail becomes ``health.detail``)."""

    def __init__(self, detail: str, *, fatal: bool = False) -> None:
        super().__init__(detail)
        self.detail = detail
        #: Not fixed by retrying soon (version mismatch, rejected configuration).
        self.fatal = fatal


class _Link(asyncio.Protocol):
    """One open port: decodes what arrives, numbers what leaves."""

    def __init__(self, backend: SerialBackend, loop: asyncio.AbstractEventLoop) -> None:
        self.backend = backend
        self.decoder = sp.FrameDecoder(on_error=self._on_decode_error)
        #: Resolves (with the reason) when the port is lost or the session must end.
        self.lost: asyncio.Future[str] = loop.create_future()
        self.transport: asyncio.WriteTransport | None = None
        self.tx_seq = 0
        self.rx_seq: int | None = None
        self.sent = 0
        self.received = 0
        self.errors = 0

    def _on_decode_error(self, reason: str) -> None:
        self.errors += 1
        self.backend.health.drop(reason)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.WriteTransport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        on_frame = self.backend._on_frame
        arrival = time.monotonic()  # RxFrame.arrival: when the bytes reached this host
        for frame in self.decoder.feed(data):
            self.received += 1
            on_frame(self, frame, arrival)

    def connection_lost(self, exc: Exception | None) -> None:
        self.end(f"port lost: {exc}" if exc else "port closed")

    def end(self, detail: str) -> None:
        if not self.lost.done():
            self.lost.set_result(detail)

    def send(self, msg: sp.Message) -> None:
        transport = self.transport
        if transport is None or transport.is_closing():
            return
        transport.write(sp.encode(msg, self.tx_seq))
        self.tx_seq = (self.tx_seq + 1) & 0xFFFF
        self.sent += 1

    def backlog(self) -> int:
        transport = self.transport
        return 0 if transport is None else transport.get_write_buffer_size()


class SerialBackend:
    """A DW3000 module on a serial port (see the module docstring)."""

    name = "serial"

    def __init__(
        self, config: dict[str, Any], *, swarm: str, address: int, session: Any = None
    ) -> None:
        if not 1 <= address <= 254:
            raise ValueError(f"address must be 1..254, got {address!r}")
        self.options = opts = parse_options(config)
        self.swarm = swarm
        self.address = address
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        self.health = BackendHealth()
        self.config_message = config_message(opts.radio, address)
        #: The module's HELLO_ACK of the current session (None when not connected).
        self.module: sp.HelloAck | None = None
        #: The module's last HEARTBEAT (its link and radio counters).
        self.module_heartbeat: sp.Heartbeat | None = None
        self._txq: asyncio.Queue[tuple[int, bytes, int | None]] = asyncio.Queue(opts.tx_queue)
        #: Outstanding handles -> monotonic deadline for their TX_DONE.
        self._pending = PendingTx()
        self._next_handle = 1
        self._nonce = 0
        #: The module's clock, from its HEARTBEATs and TIME answers.
        self._clock = RadioClockEstimate()
        self._last_heartbeat = 0.0
        self._radio_ok = True
        #: The module's CONFIG_ACK (OK) of this session has arrived: its receiver is on.
        self._receiving = False
        self._was_up = False
        self._waiting: tuple[sp.MsgType, int, asyncio.Future[sp.Frame]] | None = None
        self._task: asyncio.Task[None] | None = None
        self._closed = False
        self._started_at = time.monotonic()
        self._logged = ""

    @staticmethod
    def check_config(config: dict[str, Any]) -> None:
        """Validate ``backends.serial`` without opening anything (:class:`ConfigError`)."""
        parse_options(config)

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Start the task that owns the port; UP comes once the module has answered."""
        if self._task is not None:
            raise RuntimeError("backend already started")
        self._started_at = time.monotonic()
        self._task = asyncio.create_task(self._own_port(), name=f"serial:{self.options.port}")

    async def close(self) -> None:
        """Stop the port's task, fail what is outstanding, release the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._fail_outstanding()
        self.health.state = BackendState.DOWN
        self.health.detail = "closed"

    # ---------------------------------------------------------------- radio

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        """Queue ``frame`` for the module (now, or with its TX stamp at ``at_ts``); a handle."""
        if self._task is None or self._closed:
            raise RuntimeError("backend not started or closed")
        if not 1 <= len(frame) <= sp.MAX_FRAME:
            raise ValueError(f"frame must be 1..{sp.MAX_FRAME} bytes, got {len(frame)}")
        if at_ts is not None and not 0 <= at_ts <= TS_MASK:
            raise ValueError(f"at_ts must be a 40-bit value, got {at_ts!r}")
        handle = self._next_handle
        self._next_handle = handle % _U32 + 1
        health = self.health
        health.tx_requested += 1
        module = self.module
        if health.state is not BackendState.UP or module is None:
            self._fail(handle, "backend-down")
        elif len(frame) > self._frame_limit(module):
            self._fail(handle, "too-long")
        elif at_ts is not None and not module.capabilities & sp.CAP_DELAYED_TX:
            self._fail(handle, "unsupported")
        else:
            try:
                self._txq.put_nowait((handle, bytes(frame), at_ts))
            except asyncio.QueueFull:
                self._fail(handle, "busy")
        return handle

    def radio_time(self) -> int | None:
        """The module's clock now, from its recent HEARTBEATs and TIME (None when not UP)."""
        if self.health.state is not BackendState.UP:
            return None
        return self._clock.read(time.monotonic())

    def _frame_limit(self, module: sp.HelloAck) -> int:
        phy = 127 if self.config_message.phr_mode == 0 else sp.MAX_FRAME
        return min(module.max_frame, phy - MAC_OVERHEAD)

    # ---------------------------------------------------------------- state

    def _emit(self, event: BackendEvent) -> None:
        emit_event(self.events, event, self.options.max_queue, self.health)

    def _fail(self, handle: int, status: str) -> None:
        failed = self.health.tx_failed
        failed[status] = failed.get(status, 0) + 1
        self._emit(TxDone(handle, None, status))

    def _fail_outstanding(self) -> None:
        for handle in self._pending.fail_all():
            self._fail(handle, "backend-down")
        while not self._txq.empty():
            self._fail(self._txq.get_nowait()[0], "backend-down")

    def _set_state(self, state: BackendState, detail: str, *, reconnected: bool = True) -> None:
        health = self.health
        if state is not health.state:
            if state is BackendState.UP and self._was_up and reconnected:
                health.reconnects += 1
            health.state = state
            if state is BackendState.UP:
                self._was_up = True
            if state is not BackendState.CONNECTING:
                self._emit(StateChanged(state, detail))
        health.detail = detail
        if detail != self._logged:  # once per distinct situation, not once per retry
            self._logged = detail
            level = logging.WARNING if state is BackendState.DOWN else logging.INFO
            log.log(level, "serial %s: %s: %s", self.options.port, state.value, detail)

    # ---------------------------------------------------------------- the port's task

    async def _own_port(self) -> None:
        opts = self.options
        backoff = opts.reconnect_min_s
        while True:
            try:
                await self._session()
                outcome = _SessionEnd("session ended")
            except _SessionEnd as end:
                outcome = end
            except Exception as exc:  # a bug must not take the port's task down with it
                log.exception("serial %s: unexpected error", self.options.port)
                outcome = _SessionEnd(f"unexpected error: {exc!r}")
            up_before = self.health.state is BackendState.UP
            self._fail_outstanding()
            self.module = None
            self._receiving = False
            self._clock.reset()
            self._set_state(BackendState.DOWN, outcome.detail)
            if outcome.fatal:
                wait = opts.reconnect_max_s
            elif up_before:
                wait = backoff = opts.reconnect_min_s
            else:
                wait = backoff
                backoff = min(backoff * 2, opts.reconnect_max_s)
            await asyncio.sleep(wait)

    async def _open(self) -> serial.Serial:
        """Open the port in a worker thread (USB devices can take a while)."""
        opts = self.options
        loop = asyncio.get_running_loop()
        opener = functools.partial(serial.serial_for_url, opts.port, baudrate=opts.baudrate,
                                   timeout=0, write_timeout=0, exclusive=True)  # fmt: skip
        fut = loop.run_in_executor(None, opener)
        try:
            return await asyncio.shield(fut)
        except asyncio.CancelledError:
            fut.add_done_callback(_close_opened)
            raise
        except (serial.SerialException, OSError, ValueError) as exc:
            raise _SessionEnd(f"cannot open {opts.port}: {exc}") from None

    async def _session(self) -> None:
        """One connection: open, handshake, run until lost; always ends in :class:`_SessionEnd`."""
        loop = asyncio.get_running_loop()
        port = await self._open()
        with contextlib.suppress(serial.SerialException, OSError, termios.error):
            port.reset_input_buffer()  # stale bytes from before we listened
        link = _Link(self, loop)
        transport, _ = await serial_asyncio.connection_for_serial(loop, lambda: link, port)
        link.connection_made(transport)  # now, not on the loop's next turn: HELLO goes next
        try:
            await self._handshake(link)
            await self._run_up(link)
        finally:
            self._waiting = None
            # Discard unsent output first: closing drains it, and a device that stopped
            # reading would block the loop there.
            with contextlib.suppress(serial.SerialException, OSError, termios.error):
                port.reset_output_buffer()
            if not transport.is_closing():
                transport.abort()

    async def _request(
        self, link: _Link, msg: sp.Message, reply: sp.MsgType, nonce: int = 0
    ) -> sp.Frame | None:
        """Send ``msg`` and wait for its ``reply`` (None after one handshake timeout)."""
        fut: asyncio.Future[sp.Frame] = asyncio.get_running_loop().create_future()
        self._waiting = (reply, nonce, fut)
        link.send(msg)
        waiters: set[asyncio.Future[Any]] = {fut, link.lost}
        await asyncio.wait(waiters, timeout=self.options.handshake_timeout_s,
                           return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
        self._waiting = None
        if fut.done():
            return fut.result()
        if link.lost.done():
            raise _SessionEnd(link.lost.result())
        return None

    async def _handshake(self, link: _Link) -> None:
        opts = self.options
        frame = None
        for _ in range(_HELLO_ATTEMPTS):
            # Each HELLO starts a session: a fresh nonce, so that a late answer to the last
            # one is not taken for this one, and our seq from 0 (docs/serial-protocol.md §2).
            self._nonce = nonce = (self._nonce + 1) & _U32
            link.tx_seq = 0
            hello = sp.Hello(nonce, max(1, round(opts.heartbeat_interval_s * 1000)))
            frame = await self._request(link, hello, sp.MsgType.HELLO_ACK, nonce)
            if frame is not None:
                break
        if frame is None:
            raise _SessionEnd(f"no answer to HELLO on {opts.port} (is the module's firmware up?)")
        ack = frame.msg
        assert isinstance(ack, sp.HelloAck)
        if frame.version != sp.VERSION or ack.status is not sp.HelloStatus.OK:
            raise _SessionEnd(
                f"protocol version mismatch: the module speaks v{frame.version}, swarmd "
                f"speaks v{sp.VERSION} (update the module's firmware or swarmd)",
                fatal=True,
            )
        self.health.device = {}  # the module counts from HELLO: a new session, new counts
        frame = await self._request(link, self.config_message, sp.MsgType.CONFIG_ACK)
        if frame is None:
            raise _SessionEnd("no answer to CONFIG")
        cack = frame.msg
        assert isinstance(cack, sp.ConfigAck)
        if cack.status is sp.ConfigStatus.DRIVER_ERROR:  # PLL or calibration: try again
            raise _SessionEnd("the module's radio driver failed to apply the configuration")
        if cack.status is not sp.ConfigStatus.OK:
            what = cack.field_name or "unknown field"
            reason = cack.status.name.lower().replace("_", "-")
            raise _SessionEnd(
                f"the module rejected the radio configuration ({reason}: {what} = "
                f"{getattr(self.config_message, what, '?')}); see [backends.serial.radio]",
                fatal=True,
            )
        self.module = ack
        self._radio_ok = True  # configured: ready until a heartbeat says otherwise
        if ack.capabilities & sp.CAP_TIME:  # so that radio_time() is known once UP
            frame = await self._request(link, sp.TimeReq(), sp.MsgType.TIME)
            if (
                frame is not None
                and isinstance(frame.msg, sp.Time)
                and frame.msg.sys_time is not None
            ):
                self._clock.add(frame.msg.sys_time, time.monotonic())

    async def _run_up(self, link: _Link) -> None:
        loop = asyncio.get_running_loop()
        opts = self.options
        interval = opts.heartbeat_interval_s
        silence = interval * opts.heartbeat_misses
        module = self.module
        assert module is not None
        self._last_heartbeat = loop.time()
        self._radio_ok = True
        self._set_state(
            BackendState.UP,
            f"{opts.port}: module v{sp.VERSION}, device {module.device_id:#010x}, firmware "
            f"{module.firmware >> 8}.{module.firmware & 0xFF}",
        )
        next_heartbeat = loop.time()
        get: asyncio.Future[tuple[int, bytes, int | None]] = asyncio.ensure_future(self._txq.get())
        try:
            while True:
                now = loop.time()
                if link.lost.done():
                    raise _SessionEnd(link.lost.result())
                if now - self._last_heartbeat > silence:
                    raise _SessionEnd(f"no heartbeat from the module for {silence:g} s")
                if now >= next_heartbeat:
                    link.send(self._heartbeat(link))
                    next_heartbeat = max(next_heartbeat + interval, now)
                self._expire(now)
                tx_due = self._pending.next_deadline()
                deadline = min(next_heartbeat, self._last_heartbeat + silence + 1e-3,
                               now + interval if tx_due is None else tx_due)  # fmt: skip
                waiters: set[asyncio.Future[Any]] = {get, link.lost}
                await asyncio.wait(waiters, timeout=max(0.0, deadline - now),
                                   return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
                while get.done():
                    self._send_tx(link, get.result())
                    get = asyncio.ensure_future(self._txq.get())
                    await asyncio.sleep(0)  # let a queued item complete ``get`` at once
        finally:
            if get.done() and not get.cancelled():
                self._fail(get.result()[0], "backend-down")
            get.cancel()

    def _send_tx(self, link: _Link, item: tuple[int, bytes, int | None]) -> None:
        handle, frame, at_ts = item
        if self.health.state is not BackendState.UP:
            self._fail(handle, "backend-down")
            return
        if link.backlog() > _WRITE_BUFFER_LIMIT:
            self._fail(handle, "busy")
            return
        now = time.monotonic()
        ahead = tx_lead_s(at_ts, self.radio_time())
        link.send(sp.Tx(handle, frame, at_ts))
        self._pending.add(handle, now + ahead + self.options.tx_timeout_s)

    def _expire(self, now: float) -> None:
        for handle in self._pending.expire(now):
            self._fail(handle, "timeout")

    def _heartbeat(self, link: _Link) -> sp.Heartbeat:
        uptime_ms = round((time.monotonic() - self._started_at) * 1000)
        return sp.Heartbeat(0, uptime_ms, 0, link.sent + 1, link.received, link.errors)

    # ---------------------------------------------------------------- what arrives

    def _on_frame(self, link: _Link, frame: sp.Frame, arrival: float) -> None:
        """One decoded frame from the module (on the loop thread, as bytes arrive)."""
        expected = link.rx_seq
        if expected is not None and frame.seq != expected:
            gap = (frame.seq - expected) & 0xFFFF
            if gap < 0x8000:
                dropped = self.health.dropped
                dropped["seq-gap"] = dropped.get("seq-gap", 0) + gap
        link.rx_seq = (frame.seq + 1) & 0xFFFF
        msg = frame.msg
        waiting = self._waiting
        if (
            waiting is not None
            and msg.TYPE is waiting[0]
            and (not isinstance(msg, sp.HelloAck) or msg.nonce == waiting[1])
        ):
            if not waiting[2].done():
                waiting[2].set_result(frame)
            if isinstance(msg, sp.ConfigAck) and msg.status is sp.ConfigStatus.OK:
                # Its receiver is on from now: RX frames may follow in this very read,
                # before the session's set-up resumes.
                self._receiving = True
            return
        if isinstance(msg, sp.Rx):
            self._on_rx(msg, arrival)
        elif isinstance(msg, sp.TxDoneMsg):
            self._on_tx_done(msg)
        elif isinstance(msg, sp.Heartbeat):
            self._on_heartbeat(link, msg)
        elif isinstance(msg, sp.Time):
            if msg.sys_time is not None:
                self._clock.add(msg.sys_time, time.monotonic())
        elif isinstance(msg, sp.Error):
            self._on_error(msg)
        else:
            self.health.drop("unexpected")

    def _on_rx(self, msg: sp.Rx, arrival: float) -> None:
        health = self.health
        # A configured module receives from its CONFIG_ACK on, a moment before the host,
        # asking for its clock still, reports UP: those frames are as good as any.
        if health.state is not BackendState.UP and not (self._receiving and self._radio_ok):
            health.drop("rx-while-down")
            return
        health.rx_frames += 1
        quality = LinkQuality(msg.rx_power_dbm, msg.fp_power_dbm)
        self._emit(RxFrame(msg.frame, msg.rx_ts, quality, arrival))

    def _on_tx_done(self, msg: sp.TxDoneMsg) -> None:
        if (reason := self._pending.settle(msg.handle)) is not None:
            self.health.drop(reason)
            return
        if msg.tx_ts is None:
            self._fail(msg.handle, msg.status.label)
            return
        self.health.tx_done += 1
        self._emit(TxDone(msg.handle, msg.tx_ts, "ok"))

    def _on_heartbeat(self, link: _Link, msg: sp.Heartbeat) -> None:
        self._last_heartbeat = asyncio.get_running_loop().time()
        self.module_heartbeat = msg
        # The module's counters since HELLO, beside the ERRORs it sent this session.
        errors = {k: v for k, v in self.health.device.items() if k.startswith("error:")}
        self.health.device = {
            "link_sent": msg.link_sent, "link_received": msg.link_received,
            "link_errors": msg.link_errors, "radio_tx": msg.radio_tx, "radio_rx": msg.radio_rx,
            "radio_rx_errors": msg.radio_rx_errors, "rx_overruns": msg.rx_overruns, **errors,
        }  # fmt: skip
        if msg.flags & sp.HB_TIME_VALID:
            self._clock.add(msg.sys_time, time.monotonic())
        if self.module is None:
            return  # still in the handshake
        if not msg.flags & sp.HB_CONFIGURED:
            link.end("the module lost its configuration (did it reset?)")
            return
        radio_ok = bool(msg.flags & sp.HB_RADIO_OK)
        if radio_ok != self._radio_ok:
            self._radio_ok = radio_ok
            if radio_ok:  # the same session, not a reconnection
                detail = f"{self.options.port}: the module's radio is back"
                self._set_state(BackendState.UP, detail, reconnected=False)
            else:
                self._set_state(BackendState.DOWN, "the module reports its radio not ready")
                for handle in self._pending.fail_all():
                    self._fail(handle, "backend-down")

    def _on_error(self, msg: sp.Error) -> None:
        name = msg.code_name
        device = self.health.device
        key = f"error:{name}"
        count = device[key] = device.get(key, 0) + 1
        if count == 1:
            log.warning("serial %s: module error %s: %s", self.options.port, name, msg.text)


def _close_opened(fut: asyncio.Future[serial.Serial]) -> None:
    """A port opened after its opener was cancelled: close it."""
    if not fut.cancelled() and fut.exception() is None:
        with contextlib.suppress(Exception):
            fut.result().close()
