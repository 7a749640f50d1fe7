"""The Crazyflie backend against a real Crazyflie (skipped unless one is named).

    SWARMD_HW_CRAZYFLIE_URI=radio://0/80/2M/E7E7E7E7E7 pytest hwtests/test_crazyflie_hw.py

Optional: ``SWARMD_HW_CRAZYFLIE_MODE=onboard`` (default ``frames``: the swarmd app must be
flashed), ``SWARMD_HW_CRAZYFLIE_PEERS=1,2`` (onboard mode: addresses of other ranging
Crazyflies that are switched on nearby), ``SWARMD_HW_CRAZYFLIE_STATES=0`` (onboard mode with
firmware that lacks the ``neighbor`` log group: distances only), ``SWARMD_HW_INTERACTIVE=1``
(asks you to switch the Crazyflie off and on, to check reconnection). See hwtests/README.md.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from swarmd.backends.crazyflie import CrazyflieBackend

URI = os.environ.get("SWARMD_HW_CRAZYFLIE_URI")
MODE = os.environ.get("SWARMD_HW_CRAZYFLIE_MODE", "frames")
PEERS = [int(p) for p in os.environ.get("SWARMD_HW_CRAZYFLIE_PEERS", "").split(",") if p]
STATES = os.environ.get("SWARMD_HW_CRAZYFLIE_STATES", "1") != "0"

pytestmark = pytest.mark.skipif(not URI, reason="no Crazyflie: set SWARMD_HW_CRAZYFLIE_URI")

TICKS_PER_S = 499.2e6 * 128


@asynccontextmanager
async def backend(**options: object) -> AsyncIterator[CrazyflieBackend]:
    pytest.importorskip("cflib")
    from swarmd.backends.base import BackendState, StateChanged
    from swarmd.backends.crazyflie import CrazyflieBackend

    config = {"uri": URI, "mode": MODE, "connect_timeout_s": 30.0, "onboard_states": STATES,
              **options}  # fmt: skip
    if PEERS:
        config["onboard_peers"] = PEERS
    address = int(os.environ.get("SWARMD_HW_ADDRESS", "1"))
    b = CrazyflieBackend(config, swarm="hw", address=address)
    await b.start()
    try:
        async with asyncio.timeout(40):
            while True:
                event = await b.events.get()
                if isinstance(event, StateChanged):
                    assert event.state is BackendState.UP, event.detail
                    break
        yield b
    finally:
        await b.close()


async def test_connects_and_streams_odometry() -> None:
    from swarmd.backends.crtp_frames import Odometry

    async with backend(odometry_period_ms=20) as b:
        await asyncio.sleep(2.0)
        samples = []
        while not b.sensor_events.empty():
            event = b.sensor_events.get_nowait()
            if isinstance(event, Odometry):
                samples.append(event)
        assert len(samples) >= 50, f"{len(samples)} odometry samples in 2 s at 50 Hz"
        for od in samples:
            assert all(math.isfinite(v) for v in (od.vx, od.vy, od.yaw_rate, od.height))
            assert abs(od.vx) < 5 and abs(od.vy) < 5 and -1 < od.height < 10
        print(f"odometry: {len(samples) / 2:.0f} Hz, last {samples[-1]}")


@pytest.mark.skipif(MODE != "frames", reason="frames mode only")
async def test_frames_are_sent_and_stamped() -> None:
    from swarmd.backends.base import TxDone

    async with backend(odometry=False) as b:
        stamps: list[int] = []
        for i in range(50):
            handle = b.transmit(bytes([i % 256]) * 89)
            async with asyncio.timeout(2):
                while True:
                    event = await b.events.get()
                    if isinstance(event, TxDone) and event.handle == handle:
                        break
            if event.status == "ok" and event.tx_ts is not None:
                stamps.append(event.tx_ts)
            await asyncio.sleep(0.05)
        assert len(stamps) >= 45, f"only {len(stamps)} of 50 frames sent: {b.health.tx_failed}"
        gaps = [((b2 - a) % (1 << 40)) / TICKS_PER_S for a, b2 in itertools.pairwise(stamps)]
        # 50 ms sleeps plus the round trip: every gap between 45 and 150 ms of DW3000 time.
        assert all(0.045 < g < 0.15 for g in gaps), gaps
        print(f"TX: {len(stamps)} stamped, gaps {min(gaps) * 1e3:.1f}..{max(gaps) * 1e3:.1f} ms, "
              f"health {b.health.to_json()}")


@pytest.mark.skipif(MODE != "onboard" or not PEERS, reason="onboard mode with peers nearby")
async def test_onboard_distances_arrive() -> None:
    from swarmd.backends.crtp_frames import OnboardDistance

    async with backend(odometry=False, onboard_period_ms=50) as b:
        seen: dict[int, float] = {}
        deadline = time.monotonic() + 15
        while set(seen) != set(PEERS) and time.monotonic() < deadline:
            try:
                event = await asyncio.wait_for(b.sensor_events.get(), deadline - time.monotonic())
            except TimeoutError:
                break
            if isinstance(event, OnboardDistance):
                assert 0 < event.distance_m <= 10
                seen[event.peer] = event.distance_m
        assert set(seen) == set(PEERS), f"distances from {sorted(seen)}, expected {PEERS}"
        print(f"onboard distances: {seen}")


@pytest.mark.skipif(MODE != "onboard" or not PEERS or not STATES,
                    reason="onboard mode, peers nearby, firmware with neighbour states")
async def test_onboard_neighbour_states_arrive() -> None:
    from swarmd.backends.crtp_frames import NeighborState

    async with backend(odometry=False, onboard_state_period_ms=50) as b:
        fresh: dict[int, int] = {}
        deadline = time.monotonic() + 15
        while not all(fresh.get(p, 0) >= 3 for p in PEERS) and time.monotonic() < deadline:
            try:
                event = await asyncio.wait_for(b.sensor_events.get(), deadline - time.monotonic())
            except TimeoutError:
                break
            if isinstance(event, NeighborState) and event.fresh:
                s = event.state
                # Crazyflies on a table or hovering: plausible values, whatever the noise.
                assert math.hypot(s.vx, s.vy) < 5 and abs(s.yaw_rate) < 10, s
                assert -1 < s.height < 10, s
                fresh[event.peer] = fresh.get(event.peer, 0) + 1
        assert all(fresh.get(p, 0) >= 3 for p in PEERS), f"fresh states {fresh}, peers {PEERS}"
        assert not any(k.startswith("malformed") for k in b.health.dropped), b.health.dropped
        print(f"onboard neighbour states (fresh samples per peer): {fresh}")


@pytest.mark.skipif(not os.environ.get("SWARMD_HW_INTERACTIVE"), reason="interactive only")
async def test_reconnects_after_power_cycle() -> None:
    from swarmd.backends.base import BackendState, StateChanged

    async with backend() as b:
        print("\n>>> switch the Crazyflie OFF now (60 s) ...", flush=True)
        async with asyncio.timeout(60):
            while not (isinstance(e := await b.events.get(), StateChanged)
                       and e.state is BackendState.DOWN):  # fmt: skip
                pass
        print(">>> link lost; switch it ON again (60 s) ...", flush=True)
        async with asyncio.timeout(60):
            while not (isinstance(e := await b.events.get(), StateChanged)
                       and e.state is BackendState.UP):  # fmt: skip
                pass
        assert b.health.reconnects >= 1
