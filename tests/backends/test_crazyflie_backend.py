"""The Crazyflie backend against the fake Crazyflie, through cflib's own udp:// link driver.

Real cflib (``Crazyflie``, its TOC download and log blocks, the udp driver's
socket and threads) on loopback, no mocks; the fake's radio is a loopback radio
(every frame sent, frames received only when a test injects them), or the zenoh
virtual medium where a test needs other nodes.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import pytest

pytest.importorskip("cflib")

from swarmd.backends.base import (
    BackendState,
    LinkQuality,
    RxFrame,
    StateChanged,
    TxDone,
    load_backend,
)
from swarmd.backends.crazyflie import CrazyflieBackend
from swarmd.backends.crtp_frames import NeighborState, Odometry, OnboardDistance
from swarmd.emulators.crazyflie import FakeCrazyflie, Faults
from swarmd.emulators.dw3000 import LoopbackRadio
from swarmd.mac.message import SenderState

#: Fast supervision, so link loss and reconnects fit in a test on a loaded machine.
FAST = {
    "link_timeout_s": 0.6, "reconnect_min_s": 0.1, "reconnect_max_s": 0.4,
    "connect_timeout_s": 5.0, "hello_retry_s": 0.2, "tx_timeout_s": 1.0,
}  # fmt: skip


async def next_event(queue: asyncio.Queue[Any], kind: type, timeout: float = 5.0) -> Any:
    async with asyncio.timeout(timeout):
        while True:
            event = await queue.get()
            if isinstance(event, kind):
                return event


async def wait_for(cond: Any, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


@asynccontextmanager
async def linked(
    fake_kwargs: dict[str, Any] | None = None, **options: Any
) -> AsyncIterator[tuple[FakeCrazyflie, CrazyflieBackend]]:
    """A fake Crazyflie on a free port and a backend connected to it (UP)."""
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=0, **(fake_kwargs or {}))
    uri = await fake.start()
    backend = CrazyflieBackend({"uri": uri, **FAST, **options}, swarm="t", address=3)
    try:
        await backend.start()
        up = await next_event(backend.events, StateChanged, timeout=10.0)
        assert up.state is BackendState.UP, up
        yield fake, backend
    finally:
        await backend.close()
        await fake.close()


def test_registry_and_config_errors_name_the_field() -> None:
    assert load_backend("crazyflie") is CrazyflieBackend
    bad_configs: list[tuple[dict[str, Any], str]] = [
        ({"uri": "http://x"}, "uri"),
        ({"mode": "both"}, "mode"),
        ({"odometry_period_ms": 15}, "odometry_period_ms"),
        ({"onboard_peers": [1, 1]}, "onboard_peers"),
        ({"onboard_variable": "Ranging.dist"}, "onboard_variable"),
        ({"onboard_state_variable": "neighbor.vx{peer}"}, "onboard_state_variable"),
        ({"onboard_state_period_ms": 5}, "onboard_state_period_ms"),
        # 25 peers with states: 5 + 25 + 100 log variables, beyond the firmware's 128.
        ({"onboard_peers": list(range(1, 26))}, "onboard_peers"),
        ({"colour": 1}, "colour"),
    ]
    for bad, field in bad_configs:
        with pytest.raises(ValueError, match=rf"^backends\.crazyflie\.{field}: "):
            CrazyflieBackend(bad, swarm="t", address=1)
    many = CrazyflieBackend({"onboard_peers": list(range(1, 25))}, swarm="t", address=1)
    assert len(many.config.onboard_peers) == 24  # 125 variables in 11 blocks: fits
    no_states = {"onboard_peers": list(range(1, 101)), "onboard_states": False}
    assert CrazyflieBackend(no_states, swarm="t", address=1).config.onboard_states is False
    b = CrazyflieBackend({}, swarm="t", address=1)
    assert b.config.uri.startswith("radio://") and b.health.state is BackendState.CONNECTING


async def test_transmit_and_receive_through_the_app_channel() -> None:
    async with linked() as (fake, backend):
        radio = fake.radio
        assert isinstance(radio, LoopbackRadio)
        frame = bytes(range(200)) + bytes(range(200))  # 15 fragments each way up
        handle = backend.transmit(frame)
        done = await next_event(backend.events, TxDone)
        assert done.handle == handle and done.status == "ok"
        assert radio.sent == [(frame, done.tx_ts)]  # the very bytes, stamped by the radio
        # The radio clock estimate follows the stamps the Crazyflie sends (within 50 ms here).
        ours, theirs = backend.radio_time(), radio.radio_time()
        assert ours is not None and theirs is not None
        assert abs(((ours - theirs + (1 << 39)) % (1 << 40)) - (1 << 39)) < 0.05 * 63.8976e9
        # A frame the Crazyflie's radio receives comes back with its stamp and power.
        radio.inject(b"\x01" * 90, rx_ts=123_456_789, quality=LinkQuality(-81.5, -84.25))
        rx = await next_event(backend.events, RxFrame)
        assert rx == RxFrame(b"\x01" * 90, 123_456_789, LinkQuality(-81.5, -84.25))
        # That stamp is the frame's, read before its fragments crossed the link: it does not
        # move the clock estimate, which only the app's HEARTBEATs (stamped as sent) feed.
        ours, theirs = backend.radio_time(), radio.radio_time()
        assert ours is not None and theirs is not None
        assert abs(((ours - theirs + (1 << 39)) % (1 << 40)) - (1 << 39)) < 0.05 * 63.8976e9
        assert backend.health.tx_done == 1 and backend.health.rx_frames == 1
        # The app's own loss counters (its HEARTBEAT) are in health too.
        await wait_for(lambda: bool(backend.health.device), 2.0, "an app heartbeat")
        assert backend.health.to_json()["device"] == {
            "rx_overflows": 0, "reassembly_dropped": 0, "uwb_rx_dropped": 0,
        }  # fmt: skip


async def test_odometry_from_the_log_block() -> None:
    constant = Odometry(0.0, vx=0.5, vy=-0.25, yaw_rate=0.3, height=1.2, cf_time_ms=0)
    async with linked({"odometry": constant}, odometry_period_ms=20) as (_, backend):
        od = await next_event(backend.sensor_events, Odometry)
        assert (od.vx, od.vy, od.yaw_rate, od.height) == (0.5, -0.25, 0.3, 1.2)
        await asyncio.sleep(0.3)
        # 20 ms period: about 15 samples in 0.3 s (loose: a loaded machine is slow).
        assert backend.sensor_events.qsize() >= 5
        latest = backend.latest_odometry()
        assert latest is not None and latest.sender_state().height == 1.2


async def test_onboard_mode_reads_distances_and_does_not_transmit() -> None:
    async with linked(mode="onboard", onboard_peers=[1, 2, 7], onboard_period_ms=20,
                      odometry=False) as (fake, backend):  # fmt: skip
        fake.distances_cm[2] = 345
        d = await next_event(backend.sensor_events, OnboardDistance)
        assert (d.peer, d.distance_m, d.fresh) == (2, 3.45, True)
        fake.distances_cm[7] = 99
        d = await next_event(backend.sensor_events, OnboardDistance)
        while d.peer != 7:
            assert (d.peer, d.fresh) == (2, False)  # unchanged: a repeat, not new
            d = await next_event(backend.sensor_events, OnboardDistance)
        assert (d.distance_m, d.fresh) == (0.99, True)
        handle = backend.transmit(b"frame")
        assert await next_event(backend.events, TxDone) == TxDone(handle, None, "onboard-mode")


async def test_onboard_mode_reads_the_neighbours_states() -> None:
    async with linked(mode="onboard", onboard_peers=[1, 2, 7], onboard_period_ms=50,
                      onboard_state_period_ms=20, odometry=False) as (fake, backend):  # fmt: skip
        fake.neighbor_states[2] = SenderState(0.5, -0.25, 0.3, 1.2)
        s = await next_event(backend.sensor_events, NeighborState)
        assert (s.peer, s.state, s.fresh) == (2, SenderState(0.5, -0.25, 0.3, 1.2), True)
        s = await next_event(backend.sensor_events, NeighborState)
        assert (s.peer, s.fresh) == (2, False)  # the log repeats it: not a new state
        fake.neighbor_states[7] = SenderState(-1.0, 0.0, -0.5, 0.75)
        s = await next_event(backend.sensor_events, NeighborState)
        while s.peer != 7:
            assert (s.peer, s.fresh) == (2, False)
            s = await next_event(backend.sensor_events, NeighborState)
        assert (s.state, s.fresh) == (SenderState(-1.0, 0.0, -0.5, 0.75), True)
        # Peer 1 never had a state; peer 2 expires on the Crazyflie: no events for either.
        fake.neighbor_states[2] = None
        await asyncio.sleep(0.1)
        _drain(backend.sensor_events)  # samples from before the change
        await asyncio.sleep(0.2)
        seen = {e.peer for e in _drain(backend.sensor_events) if isinstance(e, NeighborState)}
        assert seen == {7}
        assert not any(k.startswith("malformed") for k in backend.health.dropped)


def _drain(queue: asyncio.Queue[Any]) -> list[Any]:
    out = []
    while not queue.empty():
        out.append(queue.get_nowait())
    return out


async def test_firmware_without_neighbour_states_is_named_with_the_way_out() -> None:
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=0)
    uri = await fake.start()
    backend = CrazyflieBackend({"uri": uri, **FAST, "mode": "onboard", "onboard_peers": [2],
                                "onboard_state_variable": "swarm.{field}{peer}"},
                               swarm="t", address=3)  # fmt: skip
    try:
        await backend.start()
        down = await next_event(backend.events, StateChanged, timeout=10.0)
        assert down.state is BackendState.DOWN
        assert "swarm.vx2" in down.detail and "onboard_states = false" in down.detail
    finally:
        await backend.close()
        await fake.close()


async def test_unknown_log_variable_is_a_clear_error() -> None:
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=0)
    uri = await fake.start()
    backend = CrazyflieBackend({"uri": uri, **FAST, "mode": "onboard", "onboard_peers": [42]},
                               swarm="t", address=3)  # fmt: skip
    try:
        await backend.start()
        down = await next_event(backend.events, StateChanged, timeout=10.0)
        assert down.state is BackendState.DOWN
        assert "Ranging.distTo42" in down.detail and "TOC" in down.detail
    finally:
        await backend.close()
        await fake.close()


async def test_app_protocol_version_mismatch_keeps_the_backend_down() -> None:
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=0, app_version=2)
    uri = await fake.start()
    backend = CrazyflieBackend({"uri": uri, **FAST}, swarm="t", address=3)
    try:
        await backend.start()
        down = await next_event(backend.events, StateChanged, timeout=10.0)
        assert down.state is BackendState.DOWN
        assert "version 2" in down.detail and "this host 1" in down.detail
        handle = backend.transmit(b"frame")
        assert await next_event(backend.events, TxDone) == TxDone(handle, None, "backend-down")
    finally:
        await backend.close()
        await fake.close()


async def test_silent_crazyflie_is_link_loss_then_reconnect() -> None:
    async with linked() as (fake, backend):
        fake.silence(2.5)
        t0 = time.monotonic()
        down = await next_event(backend.events, StateChanged)
        assert down.state is BackendState.DOWN and "no packet" in down.detail
        assert time.monotonic() - t0 < 2.4  # link_timeout_s is 0.6 s
        handle = backend.transmit(b"while down")
        assert await next_event(backend.events, TxDone) == TxDone(handle, None, "backend-down")
        up = await next_event(backend.events, StateChanged, timeout=10.0)
        assert up.state is BackendState.UP
        assert backend.health.reconnects == 1
        handle = backend.transmit(b"after")
        done = await next_event(backend.events, TxDone)
        assert done.handle == handle and done.status == "ok"


async def test_app_session_lost_under_a_live_link_is_noticed_and_reopened() -> None:
    # The app restarted, the CRTP link did not: log data and pings keep coming, the app's
    # HEARTBEATs stop. The backend must say HELLO again, not stay UP with every TX lost.
    async with linked() as (fake, backend):
        fake.end_session()
        t0 = time.monotonic()
        down = await next_event(backend.events, StateChanged)
        assert down.state is BackendState.DOWN and "session lost" in down.detail, down
        assert "heartbeat" in down.detail
        assert backend.radio_time() is None  # no clock to plan a delayed TX on while down
        assert time.monotonic() - t0 < 2.0  # link_timeout_s is 0.6 s
        up = await next_event(backend.events, StateChanged, timeout=10.0)
        assert up.state is BackendState.UP and fake.session
        assert backend.health.reconnects == 1
        handle = backend.transmit(b"after")
        done = await next_event(backend.events, TxDone)
        assert done.handle == handle and done.status == "ok"


async def test_not_ready_refusal_reopens_the_session_at_once() -> None:
    # A long link timeout: only the app's "not ready" can make the backend notice in time.
    async with linked(link_timeout_s=30.0) as (fake, backend):
        fake.end_session()
        handle = backend.transmit(b"refused")
        down = await next_event(backend.events, StateChanged, timeout=3.0)
        assert down.state is BackendState.DOWN and "not ready" in down.detail, down
        assert await next_event(backend.events, TxDone) == TxDone(handle, None, "backend-down")
        assert backend.health.dropped.get("app-error:not_ready") == 1
        up = await next_event(backend.events, StateChanged, timeout=10.0)
        assert up.state is BackendState.UP and fake.session
        handle = backend.transmit(b"after")
        done = await next_event(backend.events, TxDone)
        assert done.handle == handle and done.status == "ok"


async def test_an_app_that_refuses_every_session_is_retried_with_backoff() -> None:
    # Onboard firmware answers HELLO but refuses every TX "not ready": each session ends at
    # once. The backend must back off (0.1 s doubling to 0.4 s here), not spin at 0.1 s.
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=0, onboard=True)
    uri = await fake.start()
    backend = CrazyflieBackend({"uri": uri, **FAST}, swarm="t", address=3)
    try:
        await backend.start()
        delays = []
        for _ in range(4):
            await next_event(backend.events, StateChanged, timeout=10.0)  # UP
            backend.transmit(b"refused")
            down = await next_event(backend.events, StateChanged, timeout=10.0)
            assert down.state is BackendState.DOWN and "not ready" in down.detail
            await wait_for(lambda: "reconnecting in" in backend.health.detail, 2.0, "detail")
            delays.append(float(backend.health.detail.rsplit("in ", 1)[1].split(" s")[0]))
        assert delays == [0.1, 0.2, 0.4, 0.4], delays
    finally:
        await backend.close()
        await fake.close()


async def test_crazyflie_that_goes_away_and_comes_back() -> None:
    async with linked() as (fake, backend):
        port = fake.port
        await fake.close()  # the socket is gone: ICMP port unreachable, or silence
        down = await next_event(backend.events, StateChanged)
        assert down.state is BackendState.DOWN
        await asyncio.sleep(0.5)  # a few failed attempts against a closed port
        again = FakeCrazyflie(LoopbackRadio(), address=3, port=port)
        await again.start()
        try:
            up = await next_event(backend.events, StateChanged, timeout=10.0)
            assert up.state is BackendState.UP and backend.health.reconnects == 1
            backend.transmit(b"x")
            assert (await next_event(backend.events, TxDone)).status == "ok"
        finally:
            await again.close()


async def test_a_first_connection_after_waiting_is_no_reconnection_and_close_fails_the_rest() -> (
    None
):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    backend = CrazyflieBackend({"uri": f"udp://127.0.0.1:{port}", **FAST}, swarm="t", address=3)
    fake = FakeCrazyflie(LoopbackRadio(), address=3, port=port)
    try:
        await backend.start()
        await asyncio.sleep(0.5)  # nobody there yet: attempts fail
        await fake.start()
        state = await next_event(backend.events, StateChanged, timeout=10.0)
        while state.state is not BackendState.UP:  # the failed attempts' DOWN
            state = await next_event(backend.events, StateChanged, timeout=10.0)
        assert backend.health.reconnects == 0
        fake.silence(5.0)  # the frame goes out, its TX-done never comes back
        handle = backend.transmit(b"unanswered")
        await asyncio.sleep(0.05)
        await backend.close()
        assert await next_event(backend.events, TxDone) == TxDone(handle, None, "backend-down")
        assert backend.health.tx_failed == {"backend-down": 1}
    finally:
        await backend.close()
        await fake.close()


async def test_lossy_link_counters_stay_consistent() -> None:
    async with linked({"faults": Faults(drop=0.15)}, tx_timeout_s=0.3) as (fake, backend):
        radio = fake.radio
        assert isinstance(radio, LoopbackRadio)
        outcomes: list[TxDone] = []
        for i in range(60):
            backend.transmit(bytes([i]) * 60)  # 3 fragments: lost if any of them is
            radio.inject(bytes([i]) * 60)
            await asyncio.sleep(0.005)
        await wait_for(lambda: backend.health.tx_done + sum(backend.health.tx_failed.values())
                       == 60, timeout=5.0, what="every TX resolved")  # fmt: skip
        while not backend.events.empty():
            event = backend.events.get_nowait()
            if isinstance(event, TxDone):
                outcomes.append(event)
        health = backend.health
        assert len(outcomes) == 60 and health.tx_requested == 60
        assert 0 < health.tx_failed.get("timeout", 0) < 60
        assert health.tx_done == sum(1 for o in outcomes if o.status == "ok")
        assert 0 < health.rx_frames < 60
        assert sum(v for k, v in health.dropped.items() if k.startswith("reassembly:")) > 0
        assert health.state is BackendState.UP  # loss is not link loss


async def test_onboard_ranging_in_a_virtual_world_gives_true_distances() -> None:
    """Two fake Crazyflies ranging by themselves (onboard) in the world; read one's log."""
    from swarmd.api import key
    from swarmd.backends.zenoh_medium import ZenohMediumBackend
    from swarmd.world import World
    from tests.backends import clients, router, world_config

    async with router() as endpoint:
        config = world_config(endpoint, nodes=2)
        world = World(config)
        await world.start()
        fakes: list[FakeCrazyflie] = []
        try:
            async with clients(endpoint, 2) as sessions:
                tokens = []
                for addr, session in zip((1, 2), sessions, strict=True):
                    radio = ZenohMediumBackend({}, swarm=config.swarm, address=addr,
                                               session=session)  # fmt: skip
                    fake = FakeCrazyflie(radio, address=addr, port=0, onboard=True)
                    await fake.start()
                    fakes.append(fake)
                    token_key = key(config.swarm, addr, "alive")
                    tokens.append(session.liveliness().declare_token(token_key))
                backend = CrazyflieBackend(
                    {"uri": fakes[1].uri, **FAST, "mode": "onboard", "onboard_peers": [1],
                     "onboard_period_ms": 50, "odometry": False},
                    swarm="t", address=2,
                )  # fmt: skip
                try:
                    await backend.start()
                    up = await next_event(backend.events, StateChanged, timeout=10.0)
                    assert up.state is BackendState.UP
                    fresh = []
                    async with asyncio.timeout(8.0):
                        while len(fresh) < 5:
                            d = await next_event(backend.sensor_events, OnboardDistance)
                            if d.fresh:
                                fresh.append(d)
                    truth = world.truth()
                    true_d = math.dist(truth["1"], truth["2"])
                    assert all(d.peer == 1 for d in fresh)
                    # The firmware's centimetres (truncated) against the world's truth.
                    assert all(abs(d.distance_m - true_d) < 0.3 for d in fresh), (fresh, true_d)
                    assert fakes[0].distances_cm[2] > 0  # and the other one ranges with it
                finally:
                    await backend.close()
                    for token in tokens:
                        token.undeclare()
                    for fake in fakes:
                        await fake.close()
        finally:
            await world.close()
