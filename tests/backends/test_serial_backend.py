"""The serial backend over a real pseudo-terminal, against the module emulator in the same loop.

The emulator's radio is a :class:`LoopbackRadio` (its own clock, every frame sent,
frames received only when a test injects them), so what crosses the pty is
exactly what the test asked for.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from swarmd import cli
from swarmd.backends import serial_proto as sp
from swarmd.backends.base import (
    BackendEvent,
    BackendState,
    LinkQuality,
    RxFrame,
    StateChanged,
    TxDone,
    load_backend,
)
from swarmd.backends.serial_dw3000 import (
    RadioSettings,
    SerialBackend,
    config_message,
    parse_options,
)
from swarmd.config import ConfigError, NodeConfig, load
from swarmd.emulators.dw3000 import Dw3000Emulator, Faults, LoopbackRadio
from swarmd.sim.clock import TICKS_PER_S
from tests.backends import wait_for

#: Short intervals, but forgiving of a loaded machine (5 missed heartbeats = 0.5 s).
FAST: dict[str, Any] = {
    "heartbeat_interval_s": 0.1,
    "heartbeat_misses": 5,
    "handshake_timeout_s": 0.5,
    "reconnect_min_s": 0.05,
    "reconnect_max_s": 0.4,
    "tx_timeout_s": 0.5,
}
MS = TICKS_PER_S // 1000


@dataclass
class Rig:
    emulator: Dw3000Emulator
    backend: SerialBackend
    radios: list[LoopbackRadio]
    events: list[BackendEvent] = field(default_factory=list)

    @property
    def radio(self) -> LoopbackRadio:
        return self.radios[-1]

    def pump(self) -> list[BackendEvent]:
        """Move what the backend queued into ``events``; returns the new ones."""
        new: list[BackendEvent] = []
        while not self.backend.events.empty():
            new.append(self.backend.events.get_nowait())
        self.events += new
        return new

    def states(self) -> list[BackendState]:
        self.pump()
        return [e.state for e in self.events if isinstance(e, StateChanged)]

    def done(self) -> dict[int, list[TxDone]]:
        self.pump()
        out: dict[int, list[TxDone]] = {}
        for e in self.events:
            if isinstance(e, TxDone):
                out.setdefault(e.handle, []).append(e)
        return out

    async def until_state(self, state: BackendState, timeout: float = 5.0) -> None:
        await wait_for(lambda: self.backend.health.state is state, timeout, f"state {state}")
        self.pump()

    async def tx(self, frame: bytes, at_ts: int | None = None, timeout: float = 3.0) -> TxDone:
        handle = self.backend.transmit(frame, at_ts)
        await wait_for(lambda: handle in self.done(), timeout, f"TxDone {handle}")
        return self.done()[handle][0]

    async def rx(self, timeout: float = 3.0) -> RxFrame:
        def got() -> bool:
            self.pump()
            return any(isinstance(e, RxFrame) for e in self.events)

        await wait_for(got, timeout, "RxFrame")
        first = next(e for e in self.events if isinstance(e, RxFrame))
        self.events.remove(first)
        return first


def decode_errors(backend: SerialBackend) -> int:
    return sum(n for reason, n in backend.health.dropped.items() if reason in sp.REASONS)


@asynccontextmanager
async def rig(
    tmp_path: Path,
    *,
    options: dict[str, Any] | None = None,
    up: bool = True,
    **emulator: Any,
) -> AsyncIterator[Rig]:
    radios: list[LoopbackRadio] = []

    def factory(address: int) -> LoopbackRadio:
        radios.append(LoopbackRadio(offset_ticks=address * 10**9))
        return radios[-1]

    link = tmp_path / "dw3000"
    emu = Dw3000Emulator(factory, link=link, **emulator)
    await emu.start()
    backend = SerialBackend({"port": str(link), **FAST, **(options or {})}, swarm="t", address=3)
    r = Rig(emu, backend, radios)
    try:
        await backend.start()
        if up:
            await r.until_state(BackendState.UP)
        yield r
    finally:
        await backend.close()
        await emu.close()


# --- configuration ------------------------------------------------------------------------------


def test_options_are_validated_and_errors_name_the_field() -> None:
    assert load_backend("serial") is SerialBackend
    cases = {
        "port": {},
        "colour": {"port": "/dev/x", "colour": 1},
        "radio.channel": {"port": "/dev/x", "radio": {"channel": 2}},
        "radio.data_rate_kbps": {"port": "/dev/x", "radio": {"data_rate_kbps": 110}},
        "radio.tx_antenna_delay": {"port": "/dev/x", "radio": {"tx_antenna_delay": -1}},
        "heartbeat_misses": {"port": "/dev/x", "heartbeat_misses": 0},
    }
    for where, config in cases.items():
        with pytest.raises(ConfigError, match=rf"^backends\.serial: {where}"):
            parse_options(config)
    with pytest.raises(ConfigError, match="preamble_code 3 is not a 64 MHz code"):
        parse_options({"port": "/dev/x", "radio": {"preamble_code": 3}})
    with pytest.raises(ConfigError, match="reconnect_min_s"):
        parse_options({"port": "/dev/x", "reconnect_min_s": 9, "reconnect_max_s": 1})
    with pytest.raises(ValueError, match="address"):
        SerialBackend({"port": "/dev/x"}, swarm="t", address=0)


def test_the_example_configuration_is_valid() -> None:
    path = Path(__file__).resolve().parents[2] / "configs" / "node.serial.example.toml"
    node = load(NodeConfig, path, environ={})
    assert node.node.backend == "serial"
    opts = parse_options(node.backends["serial"])
    assert opts.port.startswith("/dev/serial/by-id/") and opts.radio == RadioSettings()


def test_swarmd_run_rejects_bad_serial_options_before_waiting_for_a_router(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "node.toml"
    cfg.write_text(
        '[node]\naddress = 3\nbackend = "serial"\n[backends.serial.radio]\nchannel = 7\n'
    )
    # No router listens on port 1: only a check made before zenoh is opened can return.
    assert cli.main(["run", "--config", str(cfg), "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err == f"swarmd run: error: {cfg}: backends.serial: port: Field required (and 1 more)\n"


def test_the_config_message_carries_the_settings() -> None:
    opts = parse_options(
        {
            "port": "/dev/x",
            "radio": {
                "channel": 9,
                "prf_mhz": 16,
                "preamble_code": 4,
                "sfd": "ieee-4z",
                "phr_mode": "standard",
            },
        }
    )
    msg = config_message(opts.radio, 7)
    assert (msg.channel, msg.prf_mhz, msg.preamble_code, msg.sfd_type, msg.phr_mode) == (
        9,
        16,
        4,
        3,
        0,
    )
    assert (msg.short_address, msg.pan_id, msg.tx_antenna_delay) == (7, 0xDECA, 16385)
    pinned = parse_options({"port": "/dev/x", "radio": {"short_address": 0x1234}})
    assert config_message(pinned.radio, 7).short_address == 0x1234


async def test_misuse_raises_and_close_is_idempotent() -> None:
    b = SerialBackend({"port": "/nonexistent/tty"}, swarm="t", address=1)
    with pytest.raises(RuntimeError):
        b.transmit(b"x")  # not started
    await b.start()
    with pytest.raises(ValueError):
        b.transmit(b"")
    with pytest.raises(ValueError):
        b.transmit(bytes(sp.MAX_FRAME + 1))
    assert b.radio_time() is None
    await b.close()
    await b.close()
    assert b.health.state is BackendState.DOWN


# --- a working module ---------------------------------------------------------------------------


async def test_handshake_configures_the_module_and_reports_up(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        assert r.states() == [BackendState.UP]
        assert r.emulator.config == r.backend.config_message
        assert r.emulator.radio_address == 3  # the node's address, as the default short address
        module = r.backend.module
        assert module is not None and module.device_id == 0xDECA0302
        assert module.capabilities & sp.CAP_DELAYED_TX
        assert r.backend.health.detail.endswith("module v1, device 0xdeca0302, firmware 1.0")
        assert r.emulator.received["Hello"] == 1 and r.emulator.received["Config"] == 1
        # Heartbeats flow both ways.
        await wait_for(lambda: r.emulator.received.get("Heartbeat", 0) >= 3, 2.0, "heartbeats")
        assert r.backend.module_heartbeat is not None
        assert r.backend.module_heartbeat.flags & sp.HB_CONFIGURED


async def test_tx_done_carries_the_radio_stamp_and_rx_its_stamp_and_powers(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        done = await r.tx(b"\x01\x00\x02")  # zeros in a frame cross COBS unharmed
        assert done.status == "ok"
        assert r.radio.sent[-1] == (b"\x01\x00\x02", done.tx_ts)
        # Delayed TX: the stamp is the requested one; a time already past is "late".
        radio_now = r.backend.radio_time()
        true_now = r.radio.radio_time()
        assert radio_now is not None and true_now is not None
        assert abs(radio_now - true_now) < 20 * MS  # the heartbeat's clock, a few ms old at most
        at = (true_now + 20 * MS) & ((1 << 40) - 1)
        assert await r.tx(b"later", at) == TxDone(done.handle + 1, at, "ok")
        late = await r.tx(b"too late", (true_now - 100 * MS) & ((1 << 40) - 1))
        assert late.status == "late" and late.tx_ts is None
        injected = time.monotonic()
        r.radio.inject(b"\x00hello\x00", rx_ts=(1 << 40) - 5, quality=LinkQuality(-85.5, -88.25))
        rx = await r.rx()
        assert rx[:3] == (b"\x00hello\x00", (1 << 40) - 5, LinkQuality(-85.5, -88.25))
        assert rx.arrival is not None and injected <= rx.arrival <= time.monotonic()
        r.radio.inject(b"x", rx_ts=7, quality=LinkQuality(None, None))
        assert (await r.rx())[:3] == (b"x", 7, LinkQuality(None, None))
        h = r.backend.health
        assert (h.tx_requested, h.tx_done, h.tx_failed, h.rx_frames) == (3, 2, {"late": 1}, 2)
        assert h.dropped == {}


async def test_frames_too_long_for_the_phr_mode_fail_without_reaching_the_module(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path, options={"radio": {"phr_mode": "standard"}}) as r:
        assert (await r.tx(bytes(116))).status == "ok"  # 127 - 9 MAC header - 2 FCS
        assert (await r.tx(bytes(117))).status == "too-long"
        assert r.emulator.received["Tx"] == 1


# --- the port goes away and comes back ----------------------------------------------------------


async def test_unplug_and_replug_mid_run_reconnects_with_consistent_counters(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path) as r:
        stop = asyncio.Event()
        handles: list[int] = []

        async def sender() -> None:  # as the node does: transmit on schedule, whatever the state
            while not stop.is_set():
                handles.append(r.backend.transmit(b"ranging message"))
                await asyncio.sleep(0.01)

        task = asyncio.create_task(sender())
        await asyncio.sleep(0.3)
        r.emulator.unplug()
        await r.until_state(BackendState.DOWN, 2.0)
        assert "port lost" in r.backend.health.detail
        await asyncio.sleep(0.3)
        assert "cannot open" in r.backend.health.detail  # retrying with backoff meanwhile
        r.emulator.replug()
        await r.until_state(BackendState.UP, 5.0)
        up_again = len(handles)
        await asyncio.sleep(0.3)
        stop.set()
        await task
        await wait_for(lambda: set(r.done()) == set(handles), 3.0, "every TxDone")
        r.radio.inject(b"after the replug")
        assert (await r.rx()).data == b"after the replug"

        done = r.done()
        assert all(len(v) == 1 for v in done.values())  # exactly one outcome per request
        statuses = [done[h][0].status for h in handles]
        assert set(statuses) == {"ok", "backend-down"}
        assert all(s == "ok" for s in statuses[up_again + 2 :])  # fine again after the replug
        h = r.backend.health
        ok = statuses.count("ok")
        assert h.tx_requested == len(handles)
        assert h.tx_done == ok and h.tx_failed == {"backend-down": len(handles) - ok}
        assert h.tx_done <= len(r.radio.sent) <= h.tx_done + 2  # TX_DONE lost in the unplug
        assert h.reconnects == 1 and r.states() == [
            BackendState.UP,
            BackendState.DOWN,
            BackendState.UP,
        ]
        assert h.rx_frames == 1 and h.dropped == {}
        assert len(r.radios) == 1  # the module kept its radio (same address)


async def test_a_module_that_hangs_is_detected_by_its_missing_heartbeat(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        r.emulator.faults.mute = True  # the port stays, nothing comes out
        t0 = time.monotonic()
        await r.until_state(BackendState.DOWN, 3.0)
        assert time.monotonic() - t0 >= 0.4  # 5 intervals of 0.1 s, not sooner
        assert r.backend.health.detail == "no heartbeat from the module for 0.5 s"
        assert (await r.tx(b"x")).status == "backend-down"
        await wait_for(lambda: "no answer to HELLO" in r.backend.health.detail, 5.0, "retry")
        r.emulator.faults.mute = False
        await r.until_state(BackendState.UP, 5.0)
        assert (await r.tx(b"y")).status == "ok"
        assert r.backend.health.reconnects == 1


async def test_a_module_reset_ends_the_session_and_the_host_sets_it_up_again(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path) as r:
        r.emulator.reset()  # the MCU restarts: no heartbeats until a new HELLO
        await r.until_state(BackendState.DOWN, 3.0)
        await r.until_state(BackendState.UP, 5.0)
        assert r.emulator.received["Hello"] == 2 and r.emulator.config is not None
        assert (await r.tx(b"x")).status == "ok"


async def test_a_radio_fault_reported_by_the_module_takes_the_backend_down(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path) as r:
        r.radio.health.state = BackendState.DOWN  # e.g. the DW3000 stopped answering on SPI
        await r.until_state(BackendState.DOWN, 2.0)
        assert r.backend.health.detail == "the module reports its radio not ready"
        assert (await r.tx(b"x")).status == "backend-down"
        r.radio.health.state = BackendState.UP
        await r.until_state(BackendState.UP, 2.0)
        assert (await r.tx(b"x")).status == "ok"
        assert r.emulator.received["Hello"] == 1  # the link itself never broke
        assert r.backend.health.reconnects == 0  # so it is not a reconnection


async def test_each_hello_starts_afresh_with_its_own_nonce_and_seq_0() -> None:
    """So that a late HELLO_ACK to an earlier attempt is not taken for the latest one."""
    import os
    import tty

    module, port = os.openpty()
    tty.setraw(module)
    tty.setraw(port)
    os.set_blocking(module, False)
    heard: list[sp.Frame] = []
    decoder = sp.FrameDecoder()

    def read() -> None:
        with contextlib.suppress(BlockingIOError):
            heard.extend(decoder.feed(os.read(module, 4096)))

    loop = asyncio.get_running_loop()
    loop.add_reader(module, read)
    backend = SerialBackend(
        {"port": os.ttyname(port), **FAST, "handshake_timeout_s": 0.1, "reconnect_min_s": 0.4},
        swarm="t", address=3,
    )  # fmt: skip
    try:
        await backend.start()
        await wait_for(lambda: len(heard) >= 3, 5.0, "three HELLOs")
    finally:
        await backend.close()
        loop.remove_reader(module)
        os.close(module)
        os.close(port)
    hellos = [f for f in heard[:3] if isinstance(f.msg, sp.Hello)]
    assert [f.seq for f in hellos] == [0, 0, 0]
    assert len({f.msg.nonce for f in hellos if isinstance(f.msg, sp.Hello)}) == 3


async def test_frames_received_between_config_ack_and_up_are_kept() -> None:
    """The module receives from its CONFIG_ACK on, even in the same read as the ACK; the host
    reports UP after one more request."""
    backend = SerialBackend({"port": "/dev/null", **FAST}, swarm="t", address=3)
    link = SimpleNamespace(rx_seq=None)
    rx = sp.Frame(sp.VERSION, 0, sp.Rx(rx_ts=123, frame=b"early"))
    backend._on_frame(link, rx, 1.0)  # type: ignore[arg-type]  # no session: receiver off
    assert backend.health.dropped == {"rx-while-down": 1} and backend.events.empty()
    waiter: asyncio.Future[sp.Frame] = asyncio.get_running_loop().create_future()
    backend._waiting = (sp.MsgType.CONFIG_ACK, 0, waiter)  # the session set-up awaits it
    ack = sp.Frame(sp.VERSION, 1, sp.ConfigAck(sp.ConfigStatus.OK))
    backend._on_frame(link, ack, 1.0)  # type: ignore[arg-type]
    backend._on_frame(link, rx._replace(seq=2), 1.0)  # type: ignore[arg-type]  # same read
    assert waiter.done() and backend.health.state is BackendState.CONNECTING
    assert backend.events.get_nowait() == RxFrame(b"early", 123, LinkQuality(None, None), 1.0)
    backend._radio_ok = False  # the module then reports its radio not ready
    backend._on_frame(link, rx._replace(seq=3), 1.0)  # type: ignore[arg-type]
    assert backend.health.dropped == {"rx-while-down": 2} and backend.health.rx_frames == 1


async def test_a_second_backend_cannot_take_a_port_in_use(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        other = SerialBackend({"port": str(r.emulator.link), **FAST}, swarm="t", address=4)
        try:
            await other.start()
            await wait_for(lambda: other.health.state is BackendState.DOWN, 2.0, "down")
            assert "cannot open" in other.health.detail and "lock" in other.health.detail
        finally:
            await other.close()
        assert r.emulator.received["Hello"] == 1  # the first one's session never noticed
        assert (await r.tx(b"x")).status == "ok"


async def test_a_port_that_appears_later_is_picked_up(tmp_path: Path) -> None:
    link = tmp_path / "dw3000"
    backend = SerialBackend({"port": str(link), **FAST}, swarm="t", address=3)
    emu = Dw3000Emulator(lambda a: LoopbackRadio(), link=link)
    try:
        await backend.start()
        await wait_for(lambda: backend.health.state is BackendState.DOWN, 2.0, "down")
        assert backend.health.detail.startswith(f"cannot open {link}")
        await asyncio.sleep(0.5)  # backoff: 0.05, 0.1, 0.2, 0.4, 0.4 ...
        await emu.start()
        await wait_for(lambda: backend.health.state is BackendState.UP, 3.0, "up")
        assert backend.health.reconnects == 0  # it came up, it did not come back
    finally:
        await backend.close()
        await emu.close()


# --- a bad line ---------------------------------------------------------------------------------


async def exchange(r: Rig, n: int) -> tuple[list[TxDone], list[bytes]]:
    """``n`` transmissions, one at a time, and ``n`` received frames."""
    results = [await r.tx(f"tx {i}".encode()) for i in range(n)]
    sent = [f"rx {i}".encode() for i in range(n)]
    for frame in sent:
        r.radio.inject(frame)
        await asyncio.sleep(0.002)
    await asyncio.sleep(0.3)  # heartbeats after the last: every cut frame is terminated
    r.pump()
    return results, [e.data for e in r.events if isinstance(e, RxFrame)]


async def test_garbage_on_the_line_costs_one_error_per_burst_and_no_frame(tmp_path: Path) -> None:
    async with rig(tmp_path, faults=Faults(garbage=0.5)) as r:
        results, received = await exchange(r, 40)
        assert [d.status for d in results] == ["ok"] * 40
        assert received == [f"rx {i}".encode() for i in range(40)]
        bursts = r.emulator.damaged["garbage"]
        assert bursts > 20
        assert decode_errors(r.backend) == bursts
        assert "seq-gap" not in r.backend.health.dropped
        assert r.states() == [BackendState.UP]


async def test_what_the_module_loses_on_its_side_reaches_health(tmp_path: Path) -> None:
    # Host-to-module bytes damaged: the host cannot see those losses; the module's ERRORs
    # and heartbeat counters are how they reach the node's health.
    async with rig(tmp_path, options={"tx_timeout_s": 0.2}) as r:
        r.emulator.faults.corrupt_in = 0.01
        await exchange(r, 30)
        r.emulator.faults.corrupt_in = 0.0
        await asyncio.sleep(0.3)  # a heartbeat after the last damaged frame
        device = r.backend.health.to_json()["device"]
        assert device["link_errors"] == r.emulator.counters.link_errors > 0
        assert device["error:bad-frame"] >= 1
        assert 0 < device["link_received"] <= r.emulator.counters.link_received  # still counting
        assert device["radio_tx"] == r.emulator.counters.radio_tx


async def test_an_rx_burst_the_line_cannot_carry_is_counted_as_overruns(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        burst = 400
        for i in range(burst):  # all at once: far more than the pty buffers
            r.radio.inject(i.to_bytes(2, "little") * 60)
        await asyncio.sleep(1.2)  # the line drains; heartbeats follow
        r.pump()
        c = r.emulator.counters
        assert c.rx_overruns > 0 and c.radio_rx + c.rx_overruns == burst
        device = r.backend.health.device
        assert device["rx_overruns"] == c.rx_overruns and device["radio_rx"] == c.radio_rx
        assert 1 <= device.get("error:rx-overrun", 0) <= 3  # at most one per heartbeat
        got = sum(1 for e in r.events if isinstance(e, RxFrame))
        assert got <= c.radio_rx  # what did go out, less frames cut on a full line
        assert r.states() == [BackendState.UP]
        # A new session starts its counts afresh, on both sides.
        for i in range(burst):
            r.radio.inject(i.to_bytes(2, "little") * 60)
        r.emulator.reset()  # before the overruns are reported
        await wait_for(lambda: r.backend.health.reconnects == 1, 5.0, "the new session")
        await asyncio.sleep(0.6)  # a heartbeat of the new session
        assert r.backend.health.device["rx_overruns"] == 0
        assert "error:rx-overrun" not in r.backend.health.device


async def test_truncated_frames_are_counted_and_the_stream_resyncs(tmp_path: Path) -> None:
    async with rig(tmp_path, options={"tx_timeout_s": 0.2}) as r:
        # From now on (a frame cut before a new HELLO_ACK restarts the numbering leaves no gap).
        r.emulator.faults.truncate = 0.15
        results, received = await exchange(r, 40)
        cut = r.emulator.damaged["truncate"]
        assert cut > 5
        dropped = r.backend.health.dropped
        assert decode_errors(r.backend) == cut
        assert dropped["seq-gap"] == cut  # each cut frame is also missing from the sequence
        statuses = [d.status for d in results]
        assert set(statuses) <= {"ok", "timeout"} and statuses.count("ok") >= 20
        wanted = [f"rx {i}".encode() for i in range(40)]
        assert len(received) >= 20 and all(frame in wanted for frame in received)
        assert received == sorted(received, key=wanted.index)  # in order, none invented
        assert r.states() == [BackendState.UP]


async def test_random_byte_corruption_never_breaks_the_backend(tmp_path: Path) -> None:
    async with rig(tmp_path, faults=Faults(corrupt=0.003), options={"tx_timeout_s": 0.2}) as r:
        results, received = await exchange(r, 40)
        assert decode_errors(r.backend) > 0
        assert {d.status for d in results} <= {"ok", "timeout"}
        assert [d.status for d in results].count("ok") >= 20 and len(received) >= 20
        h = r.backend.health
        assert h.tx_requested == h.tx_done + sum(h.tx_failed.values()) == 40
        r.emulator.faults.corrupt = 0.0
        await r.until_state(BackendState.UP, 5.0)
        assert (await r.tx(b"clean")).status == "ok"


# --- errors that retrying does not fix ----------------------------------------------------------


async def test_version_mismatch_is_a_clear_error_without_a_retry_storm(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="swarmd.backends.serial")
    async with rig(tmp_path, up=False, version=2, options={"reconnect_max_s": 0.5}) as r:
        await r.until_state(BackendState.DOWN, 3.0)
        t0 = time.monotonic()
        detail = r.backend.health.detail
        assert detail == (
            "protocol version mismatch: the module speaks v2, swarmd speaks v1 "
            "(update the module's firmware or swarmd)"
        )
        await asyncio.sleep(1.2)
        elapsed = time.monotonic() - t0
        # One HELLO per reconnect_max_s, not one per reconnect_min_s.
        assert 2 <= r.emulator.received["Hello"] <= 2 + elapsed / 0.5
        assert r.states() == [BackendState.DOWN] and r.backend.health.detail == detail
        assert [rec.message for rec in caplog.records].count(
            f"serial {r.backend.options.port}: down: {detail}"
        ) == 1
        assert (await r.tx(b"x")).status == "backend-down"


async def test_a_configuration_the_module_rejects_names_the_field(tmp_path: Path) -> None:
    # The emulator maps the short address to a virtual node, so it takes 1..254 only.
    async with rig(tmp_path, up=False, options={"radio": {"short_address": 300}}) as r:
        await r.until_state(BackendState.DOWN, 3.0)
        assert r.backend.health.detail == (
            "the module rejected the radio configuration (bad-value: short_address = 300); "
            "see [backends.serial.radio]"
        )
        assert r.emulator.received["Config"] == 1
