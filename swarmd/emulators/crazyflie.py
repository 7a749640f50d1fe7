"""``swarmd emulate crazyflie``: a fake Crazyflie on a loopback UDP port, for tests without one.

It speaks CRTP the way cflib's ``udp://`` link driver expects (one packet per
datagram: the header byte, then 0..30 payload bytes, no checksum) and plays as
much of the firmware as cflib's ``Crazyflie`` needs to connect: the link
service (echo, the "Bitcraze Crazyflie" source string), the platform protocol
version, an empty memory list, a small parameter TOC with readable values, and
the log subsystem (TOC v2, create/append/start/stop/delete/reset of blocks,
periodic data packets). On the app channel it is the swarmd app of
``docs/crazyflie-protocol.md``: TX requests go to its UWB radio, any
:class:`~swarmd.backends.base.Backend` (the zenoh virtual medium, so the fake
ranges with virtual nodes through ``swarmd world``; or a loopback radio), whose
TxDone and RxFrame events come back as TX_DONE and RX messages.

Log variables. Odometry (``stateEstimateZ.vx/vy/z/rateYaw``, ``stateEstimate.yaw``)
is its radio's odometry when the radio has some (a world that flies drones sends
each node its drone's, on the zenoh medium: horizontal-frame velocity, yaw rate
and height, logged with yaw 0 so that the backend's rotation leaves them as
they are); else it follows the world's ground truth for the fake's address when
a world publishes it (velocity by differencing positions; yaw and yaw rate 0),
or a constant (:class:`Odometry` values given at start).
``Ranging.distTo<peer>`` (int16 cm, -1 = none) holds, in onboard mode, the
distances of the fake's own ranging: it then plays the reference firmware
ranging by itself, running swarmd's SRv2 core over its radio every
``onboard_period_s`` (with swarmd's native wire format, so it ranges with
virtual nodes; a real Crazyflie would speak the firmware's format). Its messages
carry its odometry as their state block, and ``neighbor.vx/vy/gz/h<peer>``
(int16 mm/s, mrad/s, mm; -32768 = none) hold the state block of each
neighbour's latest message, back to none when the neighbour expires.

Faults (:class:`Faults`, for tests): drop a fraction of the data packets (app
channel and log data, each direction; connection set-up is never dropped:
cflib's radio path retries it, its udp path cannot), and go silent for a while
(:meth:`FakeCrazyflie.silence`, or SIGUSR1 in the CLI): nothing is answered or
sent, the way a Crazyflie out of radio range looks.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import random
import signal
import struct
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, TextIO

from swarmd.backends import crtp_frames as crtp
from swarmd.backends.base import (
    Backend,
    BackendState,
    Odometry,
    RxFrame,
    SensorEvent,
    TxDone,
    sensor_events,
)
from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.message import SenderState
from swarmd.sim.clock import TICKS_PER_S

__all__ = ["FakeCrazyflie", "Faults", "PortError", "check_port", "run_fake_crazyflie"]

log = logging.getLogger("swarmd.emulate.crazyflie")

#: CRTP protocol version the fake reports (cflib uses the v2 TOC/log commands from 4 on).
CRTP_PROTOCOL_VERSION: Final = 10
#: Longest UWB frame the fake's app accepts (a DW3000 1023-byte PSDU less MAC overhead).
MAX_FRAME: Final = min(crtp.MAX_TX_FRAME, 1012)

PORT_PARAM, PORT_MEM, PORT_LOG, PORT_PLATFORM, PORT_LINK = 2, 4, 5, 13, 15
_APP_CHANNEL: Final = 2
_NULL_HEADER: Final = 0xFF

# Log / param TOC type ids and their struct formats (cflib's LogTocElement / ParamTocElement).
_LOG_TYPES: Final = {1: "<B", 2: "<H", 3: "<I", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
_LOG_INT16, _LOG_FLOAT, _LOG_UINT8 = 5, 7, 1
_PARAM_UINT8_RO: Final = 0x08 | 0x40
_MAX_BLOCK_BYTES: Final = 26
_MAX_BLOCKS: Final = 16
#: Variables in all blocks together (the firmware's LOG_MAX_OPS).
_MAX_OPS: Final = 128
_ENOENT, _E2BIG, _ENOEXEC, _EEXIST = 2, 7, 8, 17

_TX_STATUS: Final = {
    "ok": crtp.TxStatus.OK,
    "late": crtp.TxStatus.LATE,
    "busy": crtp.TxStatus.BUSY,
    "too-long": crtp.TxStatus.TOO_LONG,
}


class PortError(Exception):
    """The UDP port to serve on cannot be bound (another process holds it)."""


def check_port(host: str, port: int) -> None:
    """Raise :class:`PortError` if ``host:port`` cannot be bound now (before a long start)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise PortError(f"udp {host}:{port}: {exc.strerror or exc}") from None


def crtp_header(port: int, channel: int) -> int:
    """The CRTP header byte (the two reserved bits set, as the firmware sends them)."""
    return (port & 0x0F) << 4 | 0x0C | (channel & 0x03)


@dataclass(slots=True)
class Faults:
    """What the fake does wrong on purpose."""

    #: Probability that a data packet (app channel, log data) is lost, each direction.
    drop: float = 0.0


@dataclass(slots=True)
class _Var:
    group: str
    name: str
    type_id: int
    read: Callable[[], float]


@dataclass(slots=True)
class _Block:
    items: list[tuple[int, int]] = field(default_factory=list)  # (variable id, fetch type)
    timer: asyncio.TimerHandle | None = None

    def size(self) -> int:
        return sum(struct.calcsize(_LOG_TYPES[t]) for _, t in self.items)


class _Motion:
    """Odometry of the fake: the world's truth for its address, or constants."""

    def __init__(self, address: int, constant: crtp.Odometry | None) -> None:
        self.address = address
        self.vx = self.vy = self.yaw_rate = 0.0
        self.height = 0.0
        if constant is not None:
            self.vx, self.vy = constant.vx, constant.vy
            self.yaw_rate, self.height = constant.yaw_rate, constant.height
        self._last: tuple[float, tuple[float, float, float]] | None = None
        #: Odometry came from the radio: truth is not differenced any more.
        self.measured = False
        #: Anything known of the motion (constants, the radio's odometry, the world's truth).
        self.known = constant is not None

    def sender_state(self) -> SenderState | None:
        """The state block of the fake's own messages (onboard mode); None if nothing is known."""
        if not self.known:
            return None
        return SenderState(self.vx, self.vy, self.yaw_rate, self.height)

    def on_odometry(self, odometry: Odometry) -> None:
        self.measured = self.known = True
        self.vx, self.vy = odometry.vx, odometry.vy
        self.yaw_rate, self.height = odometry.yaw_rate, odometry.height

    def on_truth(self, positions: dict[str, Any], t: float) -> None:
        if self.measured:
            return
        pos = positions.get(str(self.address))
        if not isinstance(pos, list | tuple) or len(pos) != 3:
            return
        x, y, z = (float(v) for v in pos)
        if self._last is not None:
            t0, (x0, y0, _) = self._last
            dt = t - t0
            if dt > 1e-3:
                self.vx, self.vy = (x - x0) / dt, (y - y0) / dt
        self.height = z
        self.known = True
        self._last = (t, (x, y, z))


class FakeCrazyflie:
    """A fake Crazyflie on ``udp://host:port`` (see the module docstring)."""

    def __init__(
        self,
        radio: Backend,
        *,
        address: int,
        port: int = 19850,
        host: str = "127.0.0.1",
        onboard: bool = False,
        onboard_period_s: float = 0.05,
        peers: range = range(1, 11),
        odometry: crtp.Odometry | None = None,
        faults: Faults | None = None,
        app_version: int = crtp.APP_PROTOCOL_VERSION,
        heartbeat_s: float = 0.1,
        rng: random.Random | None = None,
    ) -> None:
        self.radio = radio
        self.address = address
        self.host = host
        self.port = port
        self.onboard = onboard
        self.onboard_period_s = onboard_period_s
        self.faults = faults or Faults()
        self.app_version = app_version
        self.heartbeat_s = heartbeat_s
        self.rng = rng or random.Random(address)
        self.motion = _Motion(address, odometry)
        #: Onboard distances, cm (-1: none yet), as the reference firmware keeps them.
        self.distances_cm: dict[int, int] = dict.fromkeys(peers, -1)
        #: Onboard: the state block of each neighbour's latest message (None: none, or expired).
        self.neighbor_states: dict[int, SenderState | None] = dict.fromkeys(peers)
        #: Packets seen, sent and dropped, by kind (for tests and the CLI's summary).
        self.counters: dict[str, int] = {}
        self._variables = self._log_toc()
        self._params = [("deck", "bcAdHocUWB", 1), ("swarmd", "fake", 1)]
        self._blocks: dict[int, _Block] = {}
        self._reassembler = crtp.Reassembler()
        self._fragmenter = crtp.Fragmenter()
        self._transport: asyncio.DatagramTransport | None = None
        self._client: tuple[str, int] | None = None
        self._session = False
        self._silent_until = 0.0
        self._boot = time.monotonic()
        self._heartbeat_seq = 0
        self._radio_handles: dict[int, int] = {}  # radio handle -> host's TX handle
        self._tasks: list[asyncio.Task[None]] = []
        self._core: Any = None
        self._core_pending: dict[int, int] = {}  # radio handle -> message seq (onboard)

    async def _follow_odometry(self, queue: asyncio.Queue[SensorEvent]) -> None:
        """The radio's odometry (a world's drone) is what the fake's estimator logs."""
        while True:
            event = await queue.get()
            if isinstance(event, Odometry):
                self.motion.on_odometry(event)

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> str:
        """Bind the UDP port, start the radio; returns the URI to connect to."""
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), local_addr=(self.host, self.port)
            )
        except OSError as exc:
            raise PortError(f"udp {self.host}:{self.port}: {exc.strerror or exc}") from None
        self._transport = transport
        self.port = transport.get_extra_info("sockname")[1]
        await self.radio.start()
        self._tasks.append(asyncio.create_task(self._pump(), name="fake-cf-radio"))
        self._tasks.append(asyncio.create_task(self._heartbeats(), name="fake-cf-heartbeat"))
        odometry = sensor_events(self.radio)
        if odometry is not None:
            self._tasks.append(
                asyncio.create_task(self._follow_odometry(odometry), name="fake-cf-odometry")
            )
        if self.onboard:
            from swarmd.mac.ranging import SwarmRanging

            self._core = SwarmRanging(self.address)
            self._tasks.append(asyncio.create_task(self._ranging(), name="fake-cf-ranging"))
        return self.uri

    @property
    def uri(self) -> str:
        return f"udp://{self.host}:{self.port}"

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        self._stop_blocks()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        await self.radio.close()

    def silence(self, seconds: float) -> None:
        """Answer nothing and send nothing for ``seconds`` (a Crazyflie out of range)."""
        self._silent_until = time.monotonic() + seconds
        self._count("silenced")

    @property
    def silent(self) -> bool:
        return time.monotonic() < self._silent_until

    def end_session(self) -> None:
        """The app restarts while the CRTP link stays up: its session ends, its HEARTBEATs
        stop and it refuses TX "not ready" until the host says HELLO again."""
        self._session = False
        self._count("sessions-ended")

    @property
    def session(self) -> bool:
        """A host has said HELLO (frames mode) since the fake started or the link was lost."""
        return self._session

    # ---------------------------------------------------------------- CRTP in and out

    def _count(self, what: str, n: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + n

    def _dropped(self) -> bool:
        drop = self.faults.drop
        if drop > 0 and self.rng.random() < drop:
            self._count("dropped")
            return True
        return False

    def _send(self, port: int, channel: int, payload: bytes, *, data: bool = False) -> None:
        if self._transport is None or self._client is None or self.silent:
            return
        if data and self._dropped():
            return
        self._transport.sendto(bytes((crtp_header(port, channel),)) + payload, self._client)
        self._count("sent")

    def datagram(self, packet: bytes, addr: tuple[str, int]) -> None:
        """One datagram from the host: one CRTP packet."""
        if self.silent or not packet:
            return
        self._count("received")
        if addr != self._client:
            self._client = addr  # a new host (or the same after reconnecting)
            self._session = False
        header, payload = packet[0], packet[1:]
        if header == _NULL_HEADER:
            self._send(PORT_LINK, 3, b"")  # scan probe / keep-alive: answer something
            return
        port, channel = header >> 4, header & 0x03
        if port == PORT_PLATFORM and channel == _APP_CHANNEL:
            if not self._dropped():
                self._on_app_packet(payload)
        elif port == PORT_LINK:
            if channel == 0:
                self._send(PORT_LINK, 0, payload)  # echo (cflib's latency pings)
            elif channel == 1:
                self._send(PORT_LINK, 1, b"Bitcraze Crazyflie")
        elif port == PORT_PLATFORM and channel == 1:
            if payload[:1] == b"\x00":
                self._send(PORT_PLATFORM, 1, bytes((0, CRTP_PROTOCOL_VERSION)))
        elif port == PORT_LOG:
            self._on_log(channel, payload)
        elif port == PORT_PARAM:
            self._on_param(channel, payload)
        elif port == PORT_MEM and channel == 0 and payload[:1] == b"\x01":
            self._send(PORT_MEM, 0, b"\x01\x00")  # no memories
        # Everything else (setpoints, console, ...) is accepted and ignored.

    # ---------------------------------------------------------------- TOC, log, param

    def _log_toc(self) -> list[_Var]:
        m = self.motion
        variables = [
            _Var("stateEstimateZ", "vx", _LOG_INT16, lambda: _i16(m.vx * 1000)),
            _Var("stateEstimateZ", "vy", _LOG_INT16, lambda: _i16(m.vy * 1000)),
            _Var("stateEstimateZ", "z", _LOG_INT16, lambda: _i16(m.height * 1000)),
            _Var("stateEstimateZ", "rateYaw", _LOG_INT16, lambda: _i16(m.yaw_rate * 1000)),
            _Var("stateEstimate", "yaw", _LOG_FLOAT, lambda: 0.0),
            _Var("pm", "vbat", _LOG_FLOAT, lambda: 3.9),
        ]
        for peer in self.distances_cm:
            variables.append(_Var("Ranging", f"distTo{peer}", _LOG_INT16, self._distance(peer)))
        for peer in self.neighbor_states:
            for i, name in enumerate(crtp.NEIGHBOR_FIELDS):
                variables.append(_Var("neighbor", f"{name}{peer}", _LOG_INT16,
                                      self._neighbor_value(peer, i)))  # fmt: skip
        return variables

    def _distance(self, peer: int) -> Callable[[], float]:
        return lambda: self.distances_cm[peer]

    def _neighbor_value(self, peer: int, index: int) -> Callable[[], float]:
        return lambda: crtp.encode_neighbor_state(self.neighbor_states[peer])[index]

    @staticmethod
    def _toc_crc(entries: list[bytes]) -> int:
        return zlib.crc32(b"".join(entries))

    def _toc_entry(self, index: int, *, log_toc: bool) -> bytes:
        if log_toc:
            var = self._variables[index]
            return bytes((var.type_id,)) + f"{var.group}\0{var.name}\0".encode()
        group, name, _ = self._params[index]
        return bytes((_PARAM_UINT8_RO,)) + f"{group}\0{name}\0".encode()

    def _on_toc(self, port: int, payload: bytes, *, log_toc: bool) -> None:
        n = len(self._variables) if log_toc else len(self._params)
        if payload[:1] == b"\x03":  # info v2: count u16, crc u32, max packets, max ops
            crc = self._toc_crc([self._toc_entry(i, log_toc=log_toc) for i in range(n)])
            self._send(port, 0, struct.pack("<BHIBB", 3, n, crc, _MAX_BLOCKS, 128))
        elif payload[:1] == b"\x02" and len(payload) >= 3:  # item v2
            index = payload[1] | payload[2] << 8
            if index < n:
                self._send(port, 0, payload[:3] + self._toc_entry(index, log_toc=log_toc))

    def _on_param(self, channel: int, payload: bytes) -> None:
        if channel == 0:
            self._on_toc(PORT_PARAM, payload, log_toc=False)
        elif channel == 1 and len(payload) >= 2:  # read v2: id u16 -> id, status, value
            index = payload[0] | payload[1] << 8
            if index < len(self._params):
                self._send(PORT_PARAM, 1, payload[:2] + bytes((0, self._params[index][2])))

    def _on_log(self, channel: int, payload: bytes) -> None:
        if channel == 0:
            self._on_toc(PORT_LOG, payload, log_toc=True)
            return
        if channel != 1 or not payload:
            return
        cmd = payload[0]
        block_id = payload[1] if len(payload) > 1 else 0

        def reply(status: int) -> None:
            self._send(PORT_LOG, 1, bytes((cmd, block_id, status)))

        if cmd == 5:  # reset
            self._stop_blocks()
            self._blocks.clear()
            reply(0)
        elif cmd in (6, 7):  # create / append (v2: type byte, variable id u16)
            block = self._blocks.get(block_id)
            if cmd == 6 and block is not None:
                reply(_EEXIST)
                return
            if cmd == 7 and block is None:
                reply(_ENOENT)
                return
            if cmd == 6 and len(self._blocks) >= _MAX_BLOCKS:
                reply(12)  # ENOMEM
                return
            items = []
            body = payload[2:]
            for i in range(0, len(body) - 2, 3):
                fetch = body[i] & 0x0F
                var_id = body[i + 1] | body[i + 2] << 8
                if var_id >= len(self._variables) or fetch not in _LOG_TYPES:
                    reply(_ENOENT)
                    return
                items.append((var_id, fetch))
            new = _Block(items=(block.items if block else []) + items)
            if new.size() > _MAX_BLOCK_BYTES:
                reply(_E2BIG)
                return
            if sum(len(b.items) for b in self._blocks.values()) + len(items) > _MAX_OPS:
                reply(12)  # ENOMEM: the firmware's pool of log operations is used up
                return
            if block is not None and block.timer is not None:
                new.timer = block.timer
            self._blocks[block_id] = new
            reply(0)
        elif cmd == 3 and len(payload) >= 3:  # start: period in 10 ms
            block = self._blocks.get(block_id)
            if block is None:
                reply(_ENOENT)
                return
            if block.timer is not None:
                block.timer.cancel()
            period = max(1, payload[2]) / 100
            self._schedule(block_id, period)
            reply(0)
        elif cmd == 4:  # stop
            block = self._blocks.get(block_id)
            if block is None:
                reply(_ENOENT)
                return
            if block.timer is not None:
                block.timer.cancel()
                block.timer = None
            reply(0)
        elif cmd == 2:  # delete
            block = self._blocks.pop(block_id, None)
            if block is None:
                reply(_ENOENT)
                return
            if block.timer is not None:
                block.timer.cancel()
            reply(0)
        else:
            reply(_ENOEXEC)

    def _schedule(self, block_id: int, period: float) -> None:
        block = self._blocks.get(block_id)
        if block is None:
            return
        loop = asyncio.get_running_loop()
        block.timer = loop.call_later(period, self._log_tick, block_id, period)

    def _log_tick(self, block_id: int, period: float) -> None:
        block = self._blocks.get(block_id)
        if block is None or block.timer is None:
            return
        ms = round((time.monotonic() - self._boot) * 1000) & 0xFFFFFF
        values = b"".join(
            struct.pack(_LOG_TYPES[fetch], _coerce(fetch, self._variables[var_id].read()))
            for var_id, fetch in block.items
        )
        self._send(PORT_LOG, 2, bytes((block_id,)) + ms.to_bytes(3, "little") + values,
                   data=True)  # fmt: skip
        self._schedule(block_id, period)

    def _stop_blocks(self) -> None:
        for block in self._blocks.values():
            if block.timer is not None:
                block.timer.cancel()
                block.timer = None

    # ---------------------------------------------------------------- the swarmd app

    def _send_app(self, msg: crtp.AppMessage) -> None:
        for packet in self._fragmenter.fragment(crtp.encode_message(msg)):
            self._send(PORT_PLATFORM, _APP_CHANNEL, packet, data=True)

    def _radio_ts(self) -> int:
        ts = self.radio.radio_time()
        if ts is None:  # a radio that has not seen its clock yet: the fake's own
            ts = round((time.monotonic() - self._boot) * TICKS_PER_S)
        return ts & TS_MASK

    def _on_app_packet(self, packet: bytes) -> None:
        data = self._reassembler.feed(packet, time.monotonic())
        if data is None:
            return
        try:
            msg = crtp.decode_message(data)
        except crtp.LinkDecodeError as exc:
            self._count(f"app-malformed:{exc.reason}")
            ref = data[0] if data else 0
            self._send_app(crtp.ErrorMsg(crtp.ErrorCode.MALFORMED, ref))
            return
        if isinstance(msg, crtp.Hello):
            self._session = True
            self._send_app(crtp.HelloReply(self.app_version, MAX_FRAME, self._radio_ts()))
        elif isinstance(msg, crtp.TxRequestMsg):
            self._on_tx(msg)
        elif isinstance(msg, crtp.HostHeartbeat):
            self._count("host-heartbeats")
        else:
            self._send_app(crtp.ErrorMsg(crtp.ErrorCode.UNKNOWN_TYPE, data[0]))

    def _on_tx(self, msg: crtp.TxRequestMsg) -> None:
        if not self._session or self.onboard:
            self._send_app(crtp.ErrorMsg(crtp.ErrorCode.NOT_READY, msg.handle))
            return
        if len(msg.frame) > MAX_FRAME:
            self._send_app(crtp.TxDoneMsg(msg.handle, crtp.TxStatus.TOO_LONG, None))
            return
        if self.radio.health.state is not BackendState.UP:
            self._send_app(crtp.TxDoneMsg(msg.handle, crtp.TxStatus.RADIO_ERROR, None))
            return
        try:
            handle = self.radio.transmit(msg.frame, msg.at_ts)
        except ValueError:
            self._send_app(crtp.TxDoneMsg(msg.handle, crtp.TxStatus.TOO_LONG, None))
            return
        self._count("uwb-tx")
        self._radio_handles[handle] = msg.handle
        if len(self._radio_handles) > 256:  # TX_DONE never came for the oldest
            del self._radio_handles[next(iter(self._radio_handles))]

    async def _pump(self) -> None:
        """The radio's events: to the host (frames mode) or to the onboard ranging core."""
        events = self.radio.events
        while True:
            event = await events.get()
            if isinstance(event, TxDone):
                if self._core is not None:
                    self._onboard_tx_done(event)
                    continue
                host_handle = self._radio_handles.pop(event.handle, None)
                if host_handle is None:
                    continue
                if event.status == "ok" and event.tx_ts is not None:
                    self._send_app(crtp.TxDoneMsg(host_handle, crtp.TxStatus.OK, event.tx_ts))
                else:
                    status = _TX_STATUS.get(event.status, crtp.TxStatus.RADIO_ERROR)
                    self._send_app(crtp.TxDoneMsg(host_handle, status, None))
            elif isinstance(event, RxFrame):
                self._count("uwb-rx")
                if self._core is not None:
                    self._onboard_rx(event)
                elif self._session:
                    q = event.quality
                    self._send_app(crtp.RxMsg(event.rx_ts, event.data, q.rx_power_dbm,
                                            q.fp_power_dbm))  # fmt: skip

    async def _heartbeats(self) -> None:
        while True:
            await asyncio.sleep(self.heartbeat_s)
            if self._session:
                self._heartbeat_seq = (self._heartbeat_seq + 1) & 0xFFFF
                self._send_app(crtp.Heartbeat(
                    self._heartbeat_seq, self._radio_ts(),
                    reassembly_dropped=sum(self._reassembler.dropped.values()),
                ))  # fmt: skip

    # ---------------------------------------------------------------- onboard ranging

    async def _ranging(self) -> None:
        """The reference firmware's behaviour: range every period, keep the latest distance."""
        from swarmd.mac import wire

        core = self._core
        while True:
            await asyncio.sleep(self.onboard_period_s * (0.9 + 0.2 * self.rng.random()))
            if self.radio.health.state is not BackendState.UP:
                continue
            now = time.monotonic()
            core.handle_timer(now)
            msg = core.build_message(now, state=self.motion.sender_state())
            handle = self.radio.transmit(wire.encode(msg))
            self._core_pending[handle] = msg.seq
            if len(self._core_pending) > 64:
                del self._core_pending[next(iter(self._core_pending))]
            self._drain_core()

    def _onboard_rx(self, event: RxFrame) -> None:
        """A neighbour's frame: ranged, and its state block kept for the ``neighbor`` log."""
        from swarmd.mac import wire

        now = time.monotonic()
        try:
            msg = wire.decode(event.data)
        except wire.DecodeError as exc:
            self._core.refuse_frame(now, f"malformed:{exc.reason}")
            return
        self._core.receive(msg, event.rx_ts, now)
        if msg.state is not None and msg.src != self.address and msg.src in self.neighbor_states:
            self.neighbor_states[msg.src] = msg.state
        self._drain_core()

    def _onboard_tx_done(self, event: TxDone) -> None:
        seq = self._core_pending.pop(event.handle, None)
        if seq is not None and event.status == "ok" and event.tx_ts is not None:
            self._core.tx_done(seq, event.tx_ts, time.monotonic())
            self._drain_core()

    def _drain_core(self) -> None:
        from swarmd.mac.events import DistanceMeasured, NeighborExpired

        for event in self._core.events():
            if isinstance(event, DistanceMeasured) and event.peer in self.distances_cm:
                cm = int(event.distance_m * 100)  # the firmware truncates to cm
                if 0 < cm <= 1000:  # and keeps only plausible values
                    self.distances_cm[event.peer] = cm
            elif isinstance(event, NeighborExpired) and event.peer in self.neighbor_states:
                self.neighbor_states[event.peer] = None  # a stale state is worse than none


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, fake: FakeCrazyflie) -> None:
        self.fake = fake

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.fake.datagram(data, addr)
        except Exception:  # a bug in the fake must not kill the endpoint
            log.exception("fake crazyflie: packet handling failed")

    def error_received(self, exc: Exception) -> None:
        self.fake._count("socket-errors")


def _i16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def _coerce(type_id: int, value: float) -> float | int:
    return float(value) if type_id in (7, 8) else int(value)


async def run_fake_crazyflie(
    *,
    connect: list[str],
    swarm: str,
    address: int,
    port: int = 19850,
    onboard: bool = False,
    standalone: bool = False,
    drop: float = 0.0,
    silence_s: float = 3.0,
    seed: int = 1,
    out: TextIO = sys.stdout,
    stop: asyncio.Event | None = None,
) -> int:
    """``swarmd emulate crazyflie``: run until SIGTERM/SIGINT (or ``stop``)."""
    from swarmd.daemon import close_session, install_stop_handlers, open_session

    stop = stop or asyncio.Event()
    install_stop_handlers(stop)
    session: Any = None
    subscriber: Any = None
    radio: Backend
    if standalone:
        from swarmd.emulators.dw3000 import LoopbackRadio

        radio = LoopbackRadio()
    else:
        from swarmd.api import world_key
        from swarmd.backends.zenoh_medium import ZenohMediumBackend
        from swarmd.config import ZenohSection

        session = await open_session(ZenohSection(mode="client", connect=connect))
        radio = ZenohMediumBackend({}, swarm=swarm, address=address, session=session)
    fake = FakeCrazyflie(radio, address=address, port=port, onboard=onboard,
                         faults=Faults(drop=drop), rng=random.Random(seed))  # fmt: skip
    loop = asyncio.get_running_loop()
    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGUSR1, fake.silence, silence_s)
    try:
        uri = await fake.start()
        if session is not None:
            motion = fake.motion

            def on_truth(sample: Any) -> None:
                try:
                    positions = json.loads(sample.payload.to_bytes())["positions"]
                except (ValueError, KeyError, TypeError):
                    return
                loop.call_soon_threadsafe(motion.on_truth, positions, time.monotonic())

            subscriber = session.declare_subscriber(world_key(swarm, "truth"), on_truth)
        mode = "onboard" if onboard else "frames"
        radio_desc = "loopback radio" if standalone else f"swarm {swarm!r} via {', '.join(connect)}"
        out.write(f"fake crazyflie {address} on {uri} ({mode} mode), {radio_desc}\n")
        out.flush()
        await stop.wait()
    finally:
        if subscriber is not None:
            with contextlib.suppress(Exception):
                subscriber.undeclare()
        await fake.close()
        if session is not None:
            await close_session(session)
    return 0
