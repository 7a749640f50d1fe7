"""``swarmd emulate dw3000``: a DW3000 radio module on a pseudo-terminal, for testing without one.

The emulator plays the module's side of ``docs/serial-protocol.md`` on a pty
(``swarmd run`` with ``backend = "serial"`` opens the slave side, or ``--link``'s
symlink to it, as it would ``/dev/ttyACM0``) and uses a
:class:`~swarmd.backends.base.Backend` as its radio: normally the zenoh virtual
medium (:class:`~swarmd.backends.zenoh_medium.ZenohMediumBackend`), so a node on
the serial backend ranges with virtual nodes through the ``swarmd world``. The
radio's address is the CONFIG's short address (or ``--address``); a CONFIG with
another address brings up a radio with it.

It behaves as the documented firmware does where a host can tell: it answers
only after HELLO, sends HEARTBEAT every interval the host asked for, drops the
session after three intervals of host silence, stamps TX_DONE and RX with the
radio's clock, and answers bad frames with ERROR. What it cannot emulate: the
radio settings of CONFIG are checked but the virtual medium has its own PHY
model (``swarmd world``'s configuration).

Faults for tests (:class:`Faults`): corrupt outgoing or incoming bytes, insert garbage, cut
frames short, pretend another protocol version, go silent (``mute``), and
disappear and come back (:meth:`Dw3000Emulator.unplug` / :meth:`replug`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import sys
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TextIO

from swarmd.backends import serial_proto as sp
from swarmd.backends.base import (
    Backend,
    BackendEvent,
    BackendHealth,
    BackendState,
    LinkQuality,
    RxFrame,
    StateChanged,
    TxDone,
)
from swarmd.mac.dstwr import TS_MASK
from swarmd.sim.clock import TICKS_PER_S

__all__ = ["DEVICE_ID", "Dw3000Emulator", "Faults", "LoopbackRadio", "run_emulator"]

log = logging.getLogger("swarmd.emulate.dw3000")

#: ``dwt_readdevid()`` of a DW3000 C0 without PDoA.
DEVICE_ID: Final = 0xDECA0302
FIRMWARE: Final = 0x0100
#: MAC payload bytes of a 1023-byte PSDU (9-byte MAC header, 2-byte FCS).
MAX_FRAME: Final = 1023 - 11
_STANDARD_PHR_FRAME: Final = 127 - 11
_U32: Final = 0xFFFF_FFFF
#: The session ends after this many heartbeat intervals without a frame from the host.
_HOST_SILENCE_INTERVALS: Final = 3
_CAPABILITIES: Final = sp.CAP_DELAYED_TX | sp.CAP_DIAGNOSTICS | sp.CAP_TIME | sp.CAP_EXTENDED_FRAMES
_TX_STATUS: Final = {
    "ok": sp.TxStatus.OK,
    "late": sp.TxStatus.LATE,
    "busy": sp.TxStatus.BUSY,
    "too-long": sp.TxStatus.TOO_LONG,
}
_PREAMBLE_LENGTHS: Final = frozenset({32, 64, 72, 128, 256, 512, 1024, 1536, 2048, 4096})
_PREAMBLE_CODES: Final = {16: frozenset({3, 4}), 64: frozenset({9, 10, 11, 12})}


@dataclass(slots=True)
class Faults:
    """What the emulator does wrong on purpose (all off by default); mutable while running."""

    #: Probability that each byte the module sends is replaced by a random one.
    corrupt: float = 0.0
    #: Probability that each byte the module receives is replaced by a random one (it
    #: answers the damaged frames with ERROR bad-frame and counts them in its heartbeat).
    corrupt_in: float = 0.0
    #: Probability that random bytes (1..32, no delimiter) go out before a frame.
    garbage: float = 0.0
    #: Probability that a frame is cut short (its tail, with the closing delimiter, is lost).
    truncate: float = 0.0
    #: Read nothing and send nothing (a module that hangs without unplugging).
    mute: bool = False


class LoopbackRadio:
    """A radio alone in the world: every frame is sent, nothing is received but what is injected.

    Its clock is the monotonic clock in DW3000 ticks (plus ``offset_ticks``); an
    immediate TX is stamped when asked, a delayed one at ``at_ts`` (or "late" if that
    is more than 1 ms in the past).
    """

    name = "loopback"

    def __init__(self, *, offset_ticks: int = 0) -> None:
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        self.health = BackendHealth()
        self.offset_ticks = offset_ticks
        self.sent: list[tuple[bytes, int]] = []
        self._next_handle = 1

    async def start(self) -> None:
        self.health.state = BackendState.UP
        self.events.put_nowait(StateChanged(BackendState.UP, "loopback"))

    async def close(self) -> None:
        self.health.state = BackendState.DOWN

    def radio_time(self) -> int | None:
        return (round(time.monotonic() * TICKS_PER_S) + self.offset_ticks) & TS_MASK

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        handle = self._next_handle
        self._next_handle = handle % _U32 + 1
        self.health.tx_requested += 1
        now = self.radio_time()
        assert now is not None
        past = None if at_ts is None else (now - at_ts) & TS_MASK  # ≥ 2**39: in the future
        if past is not None and TICKS_PER_S // 1000 < past < 1 << 39:
            self.events.put_nowait(TxDone(handle, None, "late"))
            return handle
        ts = now if at_ts is None else at_ts
        self.health.tx_done += 1
        self.sent.append((bytes(frame), ts))
        self.events.put_nowait(TxDone(handle, ts))
        return handle

    def inject(
        self, frame: bytes, rx_ts: int | None = None, quality: LinkQuality | None = None
    ) -> None:
        """Pretend ``frame`` was received (now, unless ``rx_ts`` says when)."""
        ts = self.radio_time() if rx_ts is None else rx_ts
        assert ts is not None
        self.health.rx_frames += 1
        self.events.put_nowait(RxFrame(frame, ts, quality or LinkQuality(-80.0, -82.0)))


@dataclass(slots=True)
class _Counters:
    link_sent: int = 0
    link_received: int = 0
    link_errors: int = 0
    radio_tx: int = 0
    radio_rx: int = 0
    radio_rx_errors: int = 0
    rx_overruns: int = 0


class Dw3000Emulator:
    """The module side of the serial protocol on a pty, with ``radio_factory(address)`` as radio."""

    def __init__(
        self,
        radio_factory: Callable[[int], Backend],
        *,
        link: Path | None = None,
        address: int | None = None,
        version: int = sp.VERSION,
        faults: Faults | None = None,
        rng: random.Random | None = None,
        max_frame: int = MAX_FRAME,
    ) -> None:
        self.radio_factory = radio_factory
        self.link = link
        self.address = address
        self.version = version
        self.faults = faults or Faults()
        self.rng = rng or random.Random(1)
        self.max_frame = max_frame
        self.radio: Backend | None = None
        self.radio_address: int | None = None
        self.counters = _Counters()
        #: Frames received from the host, by type name (for tests and logs).
        self.received: dict[str, int] = {}
        #: Damaged pieces the faults put on the line (each costs the host one decode error),
        #: by fault: "truncate", "garbage" ("corrupt" is not counted: a byte that becomes
        #: 0x00 splits a frame, one that was 0x00 joins two).
        self.damaged: dict[str, int] = {}
        self._open_piece = False
        self.slave_path = ""
        self._master = -1
        self._slave = -1
        self._decoder = sp.FrameDecoder(version=version, on_error=self._on_decode_error)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._seq = 0
        self._active = False
        self._configured = False
        self._config: sp.Config | None = None
        self._heartbeat_s = 0.5
        self._last_host = 0.0
        #: An RX was lost to a full line since the last ERROR rx-overrun went out.
        self._overrun_unreported = False
        self._started = time.monotonic()
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._pump_task: asyncio.Task[None] | None = None
        self._config_task: asyncio.Task[None] | None = None
        #: Radio handle -> host handle.
        self._handles: dict[int, int] = {}

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> str:
        """Open the pty; returns the slave's path (the ``port`` the host opens)."""
        self._loop = asyncio.get_running_loop()
        if self.link is not None:
            check_link(self.link)
        try:
            self._open_pty()
        except OSError as exc:  # the symlink cannot be made there
            self._close_pty()
            if self.link is None:
                raise
            raise LinkError(f"--link: {exc.filename or self.link}: {exc.strerror or exc}") from None
        self._heartbeat_task = asyncio.create_task(self._heartbeats())
        return self.slave_path

    async def close(self) -> None:
        for task in (self._heartbeat_task, self._config_task, self._pump_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._close_pty()
        if self.radio is not None:
            await self.radio.close()
            self.radio = None

    def unplug(self) -> None:
        """The module disappears (USB unplugged): the pty closes and ``--link`` goes away."""
        self._close_pty()
        self._end_session()

    def replug(self) -> str:
        """The module comes back: a new pty (a new path, ``link`` pointing to it)."""
        self._open_pty()
        return self.slave_path

    def reset(self) -> None:
        """The module's MCU resets (no USB re-enumeration): session and configuration are gone."""
        self._end_session()

    @property
    def config(self) -> sp.Config | None:
        """The CONFIG in force (None before the first)."""
        return self._config if self._configured else None

    @property
    def active(self) -> bool:
        """A host has said HELLO and has not gone silent since."""
        return self._active

    def _open_pty(self) -> None:
        assert self._loop is not None
        master, slave = os.openpty()
        # Raw both ways, no echo. Holding the slave open too keeps the master readable
        # (no EIO) while no host has the port open.
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        self._decoder.reset()
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.slave_path)
            tmp.replace(self.link)  # atomic, like udev updating a by-id link
        self._loop.add_reader(master, self._on_readable)

    def _close_pty(self) -> None:
        if self._master < 0:
            return
        if self._loop is not None:
            self._loop.remove_reader(self._master)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                if self.link.is_symlink() and os.readlink(self.link) == self.slave_path:
                    self.link.unlink()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1

    # ---------------------------------------------------------------- the line

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return
        if not data or self.faults.mute:
            return
        if self.faults.corrupt_in:
            rng, p = self.rng, self.faults.corrupt_in
            data = bytes(rng.randrange(256) if rng.random() < p else b for b in data)
        for frame in self._decoder.feed(data):
            self.counters.link_received += 1
            self._last_host = time.monotonic()
            self._handle(frame)

    def _on_decode_error(self, reason: str) -> None:
        self.counters.link_errors += 1
        if self._active:
            self._send(sp.Error(sp.ErrorCode.BAD_FRAME, text=reason))

    def _send(self, msg: sp.Message) -> bool:
        """Encode and write one frame (faults applied); whether it all went out (a full pty
        cuts it: the host sees a damaged frame and a sequence gap)."""
        if self._master < 0 or self.faults.mute:
            return False
        data = sp.encode(msg, self._seq, version=self.version)
        self._seq = (self._seq + 1) & 0xFFFF
        faults, rng = self.faults, self.rng
        damaged = self.damaged
        after_cut, self._open_piece = self._open_piece, False
        if faults.truncate and rng.random() < faults.truncate:
            # Keep the leading delimiter and at least one byte, lose the rest.
            data = data[: rng.randrange(2, len(data) - 1)]
            damaged["truncate"] = damaged.get("truncate", 0) + 1
            self._open_piece = True
        if faults.garbage and rng.random() < faults.garbage:
            junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 33)))
            data = junk + data
            if not after_cut:  # else it only lengthens the cut frame before it
                damaged["garbage"] = damaged.get("garbage", 0) + 1
        if faults.corrupt:
            out = bytearray(data)
            for i in range(len(out)):
                if rng.random() < faults.corrupt:
                    out[i] = rng.randrange(256)
            data = bytes(out)
        try:
            written = os.write(self._master, data)
        except (BlockingIOError, OSError):
            written = 0
        if written < len(data):
            return False
        self.counters.link_sent += 1
        return True

    def _forward_rx(self, event: RxFrame) -> None:
        """An RX to the host, or, when the line is full, one more overrun (docs/serial-protocol.md
        §3.7: counted, and one ERROR rx-overrun with the next heartbeat)."""
        if self._master < 0 or self.faults.mute:
            return  # unplugged, or hung: nothing runs to count it
        q = event.quality
        if self._send(sp.Rx(event.rx_ts, event.data, q.rx_power_dbm, q.fp_power_dbm)):
            self.counters.radio_rx += 1
            return
        self.counters.rx_overruns += 1
        self._overrun_unreported = True  # reported with the next heartbeat

    # ---------------------------------------------------------------- messages

    def _handle(self, frame: sp.Frame) -> None:
        msg = frame.msg
        name = type(msg).__name__
        self.received[name] = self.received.get(name, 0) + 1
        if isinstance(msg, sp.Hello):
            self._on_hello(frame.version, msg)
        elif not self._active:
            self._send(sp.Error(sp.ErrorCode.NOT_CONFIGURED, frame.seq, "send HELLO first"))
        elif isinstance(msg, sp.Config):
            self._on_config(msg)
        elif isinstance(msg, sp.Tx):
            self._on_tx(msg)
        elif isinstance(msg, sp.TimeReq):
            self._send(sp.Time(self.radio.radio_time() if self.radio is not None else None))
        elif isinstance(msg, sp.Heartbeat):
            pass  # liveness only (any frame counts)
        else:
            self._send(sp.Error(sp.ErrorCode.UNKNOWN_TYPE, frame.seq, f"unexpected {name}"))

    def _on_hello(self, version: int, msg: sp.Hello) -> None:
        if version != self.version:
            self._seq = 0
            self._send(sp.HelloAck(msg.nonce, sp.HelloStatus.VERSION_UNSUPPORTED, _CAPABILITIES,
                                   self.max_frame, DEVICE_ID, FIRMWARE))  # fmt: skip
            return
        self._seq = 0
        self._active = True
        self._configured = False
        self._heartbeat_s = msg.heartbeat_ms / 1000
        self.counters = _Counters()
        self._overrun_unreported = False
        self._send(sp.HelloAck(msg.nonce, sp.HelloStatus.OK, _CAPABILITIES, self.max_frame,
                               DEVICE_ID, FIRMWARE))  # fmt: skip

    def _check_config(self, c: sp.Config) -> str | None:
        """The first CONFIG field this module cannot take, or None."""
        codes = _PREAMBLE_CODES.get(c.prf_mhz)
        checks = {
            "channel": c.channel in (5, 9),
            "prf_mhz": codes is not None,
            "preamble_code": codes is not None and c.preamble_code in codes,
            "sfd_type": c.sfd_type <= 3,
            "preamble_length": c.preamble_length in _PREAMBLE_LENGTHS,
            "data_rate_kbps": c.data_rate_kbps in (850, 6800),
            "phr_mode": c.phr_mode <= 1,
            "phr_rate": c.phr_rate <= 1,
            # The virtual medium knows nodes 1..254 (a real module takes any but 0xFFFF).
            "short_address": self.address is not None or 1 <= c.short_address <= 254,
        }
        return next((name for name, ok in checks.items() if not ok), None)

    def _on_config(self, msg: sp.Config) -> None:
        bad = self._check_config(msg)
        if bad is not None:
            field = sp.CONFIG_FIELDS.index(bad)
            self._send(sp.ConfigAck(sp.ConfigStatus.BAD_VALUE, field))
            return
        self._configured = False
        if self._config_task is not None:
            self._config_task.cancel()
        self._config_task = asyncio.create_task(self._apply_config(msg))

    async def _apply_config(self, msg: sp.Config) -> None:
        address = self.address if self.address is not None else msg.short_address
        if self.radio is None or self.radio_address != address:
            if self.radio is not None:
                if self._pump_task is not None:
                    self._pump_task.cancel()
                await self.radio.close()
            self.radio = None
            try:
                radio = self.radio_factory(address)
                await radio.start()
            except Exception as exc:  # the host hears of it; the emulator goes on
                log.warning("radio for address %s failed: %s", address, exc)
                self._send(sp.ConfigAck(sp.ConfigStatus.DRIVER_ERROR))
                return
            self.radio, self.radio_address = radio, address
            self._handles.clear()
            self._pump_task = asyncio.create_task(self._pump(radio))
        self._config = msg
        self._configured = True
        self._send(sp.ConfigAck(sp.ConfigStatus.OK))

    def _on_tx(self, msg: sp.Tx) -> None:
        radio, config = self.radio, self._config
        if not self._configured or radio is None or config is None:
            self._send(sp.TxDoneMsg(msg.handle, sp.TxStatus.NOT_CONFIGURED, None))
            return
        limit = min(self.max_frame, _STANDARD_PHR_FRAME if config.phr_mode == 0 else MAX_FRAME)
        if len(msg.frame) > limit:
            self._send(sp.TxDoneMsg(msg.handle, sp.TxStatus.TOO_LONG, None))
            return
        try:
            handle = radio.transmit(msg.frame, msg.at_ts)
        except (ValueError, RuntimeError):
            self._send(sp.TxDoneMsg(msg.handle, sp.TxStatus.RADIO_ERROR, None))
            return
        self._handles[handle] = msg.handle

    async def _pump(self, radio: Backend) -> None:
        """The radio's events, as the module reports them to the host."""
        while True:
            event = await radio.events.get()
            if isinstance(event, TxDone):
                host_handle = self._handles.pop(event.handle, None)
                if host_handle is None:
                    continue
                if event.status == "ok" and event.tx_ts is not None:
                    self.counters.radio_tx += 1
                    self._send(sp.TxDoneMsg(host_handle, sp.TxStatus.OK, event.tx_ts))
                else:
                    status = _TX_STATUS.get(event.status, sp.TxStatus.RADIO_ERROR)
                    self._send(sp.TxDoneMsg(host_handle, status, None))
            elif isinstance(event, RxFrame):
                if not (self._active and self._configured):
                    continue  # the receiver is off without a configured session
                if len(event.data) > MAX_FRAME:
                    self.counters.radio_rx_errors += 1
                    continue
                self._forward_rx(event)

    async def _heartbeats(self) -> None:
        """HEARTBEAT every interval the host asked for; a silent host ends the session."""
        while True:
            await asyncio.sleep(self._heartbeat_s if self._active else 0.05)
            if not self._active:
                continue
            now = time.monotonic()
            if now - self._last_host > _HOST_SILENCE_INTERVALS * self._heartbeat_s:
                self._end_session()
                continue
            radio = self.radio
            sys_time = radio.radio_time() if radio is not None else None
            flags = (sp.HB_CONFIGURED if self._configured else 0) | (
                sp.HB_TIME_VALID if sys_time is not None else 0
            )
            if radio is None or radio.health.state is BackendState.UP:
                flags |= sp.HB_RADIO_OK
            if self._overrun_unreported and self._send(
                sp.Error(sp.ErrorCode.RX_OVERRUN, text="received frames lost: link full")
            ):
                self._overrun_unreported = False
            c = self.counters
            self._send(sp.Heartbeat(
                flags, round((now - self._started) * 1000), sys_time or 0, c.link_sent + 1,
                c.link_received, c.link_errors, c.radio_tx, c.radio_rx, c.radio_rx_errors,
                c.rx_overruns,
            ))  # fmt: skip

    def _end_session(self) -> None:
        """Back to waiting for HELLO (the receiver is off; the radio stays bridged)."""
        self._active = False
        self._configured = False
        self._overrun_unreported = False


class LinkError(Exception):
    """``--link`` cannot be made: ``held`` when another running emulator's pty is behind it."""

    def __init__(self, message: str, *, held: bool = False) -> None:
        super().__init__(message)
        self.held = held


def check_link(link: Path) -> None:
    """Raise :class:`LinkError` unless ``link`` is free for this emulator's symlink.

    Free: nothing there, or a stale symlink (its pty is gone: that emulator has died).
    A symlink to a live pty is another emulator's port, which a node may have open.
    """
    if not link.parent.is_dir():
        raise LinkError(f"--link: no directory {str(link.parent)!r}")
    if link.is_symlink():
        target = link.resolve()
        if target.exists():
            if target.is_char_device():
                raise LinkError(f"--link: {link} is held by another emulator (-> {target})",
                                held=True)  # fmt: skip
            raise LinkError(f"--link: {link} is a symlink to {target}, not an emulator's")
    elif link.exists():
        raise LinkError(f"--link: {link} exists and is not a symlink")


# --- the command ------------------------------------------------------------------------------


async def run_emulator(
    *,
    connect: list[str],
    swarm: str,
    link: Path | None = None,
    address: int | None = None,
    standalone: bool = False,
    version: int = sp.VERSION,
    faults: Faults | None = None,
    seed: int = 1,
    out: TextIO = sys.stdout,
    stop: asyncio.Event | None = None,
) -> int:
    """``swarmd emulate dw3000``: run until SIGTERM/SIGINT (or ``stop``)."""
    from swarmd.daemon import close_session, install_stop_handlers, open_session

    stop = stop or asyncio.Event()
    install_stop_handlers(stop)
    session: Any = None
    if standalone:

        def factory(address: int) -> Backend:
            return LoopbackRadio()
    else:
        from swarmd.backends.zenoh_medium import ZenohMediumBackend
        from swarmd.config import ZenohSection

        session = await open_session(ZenohSection(mode="client", connect=connect))

        def factory(address: int) -> Backend:
            return ZenohMediumBackend({}, swarm=swarm, address=address, session=session)

    emulator = Dw3000Emulator(factory, link=link, address=address, version=version,
                              faults=faults, rng=random.Random(seed))  # fmt: skip
    try:
        path = await emulator.start()
        where = f" (link {link})" if link is not None else ""
        radio = "loopback radio" if standalone else f"swarm {swarm!r} via {', '.join(connect)}"
        out.write(f"dw3000 emulator on {path}{where}, {radio}, protocol v{version}\n")
        out.flush()
        await stop.wait()
    finally:
        await emulator.close()
        if session is not None:
            await close_session(session)
    return 0


# --- the benchmark ----------------------------------------------------------------------------


async def bench_link(*, rounds: int = 500, frame_len: int = 149) -> dict[str, float]:
    """Host and emulator in this process over a pty: TX → TX_DONE and RX → ``RxFrame`` latency.

    ``swarmd bench serial``. What it measures is the host's side of the link (the
    codec, pyserial-asyncio, the pty), not a module's firmware or a USB bus.
    """
    import tempfile

    from swarmd.backends.serial_dw3000 import SerialBackend

    radio = LoopbackRadio()
    frame = bytes(i % 255 + 1 for i in range(frame_len))
    tx_s: list[float] = []
    rx_s: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "dw3000"
        emulator = Dw3000Emulator(lambda address: radio, link=link)
        await emulator.start()
        backend = SerialBackend({"port": str(link)}, swarm="bench", address=1)
        try:
            await backend.start()
            while not isinstance(await backend.events.get(), StateChanged):
                pass
            for _ in range(rounds):
                t = time.perf_counter()
                backend.transmit(frame)
                while not isinstance(await backend.events.get(), TxDone):
                    pass
                tx_s.append(time.perf_counter() - t)
                t = time.perf_counter()
                radio.inject(frame)
                while not isinstance(await backend.events.get(), RxFrame):
                    pass
                rx_s.append(time.perf_counter() - t)
                await asyncio.sleep(0.002)
        finally:
            await backend.close()
            await emulator.close()
    encoded = sp.encode(sp.Rx(1, frame, -80.0, -82.0), 1)
    decoder = sp.FrameDecoder()
    n = 20_000
    t = time.perf_counter()
    for _ in range(n):
        decoder.feed(encoded)
    decode_s = (time.perf_counter() - t) / n
    tx_msg = sp.Tx(1, frame)
    t = time.perf_counter()
    for _ in range(n):
        sp.encode(tx_msg, 1)
    encode_s = (time.perf_counter() - t) / n

    def q(values: list[float], p: float) -> float:
        return sorted(values)[int(p * (len(values) - 1))] * 1000

    return {
        "rounds": rounds,
        "frame_bytes": frame_len,
        "rx_line_bytes": len(encoded),
        "tx_done_median_ms": q(tx_s, 0.5),
        "tx_done_p99_ms": q(tx_s, 0.99),
        "rx_median_ms": q(rx_s, 0.5),
        "rx_p99_ms": q(rx_s, 0.99),
        "encode_tx_us": encode_s * 1e6,
        "decode_rx_us": decode_s * 1e6,
    }


def run_link_bench(*, rounds: int, out: TextIO) -> int:
    """``swarmd bench serial``: print the figures of :func:`bench_link`."""
    r = asyncio.run(bench_link(rounds=rounds))
    out.write(
        f"serial link over a pty, {r['rounds']:.0f} rounds, {r['frame_bytes']:.0f}-byte frames "
        f"({r['rx_line_bytes']:.0f} bytes per RX on the line)\n"
        f"  TX -> TX_DONE  median {r['tx_done_median_ms']:.2f} ms, "
        f"p99 {r['tx_done_p99_ms']:.2f} ms\n"
        f"  RX -> RxFrame  median {r['rx_median_ms']:.2f} ms, p99 {r['rx_p99_ms']:.2f} ms\n"
        f"  codec          encode TX {r['encode_tx_us']:.1f} us, "
        f"decode RX {r['decode_rx_us']:.1f} us\n"
    )
    return 0
