"""A node on the Crazyflie backend (through the fake, cflib's udp:// driver): odometry and onboard.

The node reads the backend's sensor queue: the log block's odometry fills the state
block of its messages and, with estimation, its filters; in onboard mode the
firmware's distances are published as ``range`` samples of kind ``onboard`` and the
node's own core never transmits.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from typing import Any

import pytest

pytest.importorskip("cflib")

from swarmd.backends.base import Odometry
from swarmd.backends.crazyflie import CrazyflieBackend
from swarmd.config import NodeConfig
from swarmd.emulators.crazyflie import FakeCrazyflie
from swarmd.emulators.dw3000 import LoopbackRadio
from swarmd.mac import wire
from swarmd.mac.message import SenderState
from swarmd.node import Node
from tests.backends.test_crazyflie_backend import FAST, wait_for
from tests.test_node import _Session

CONSTANT = Odometry(0.0, vx=0.5, vy=-0.25, yaw_rate=0.3, height=1.2, cf_time_ms=0)


async def _node(
    mode: str, publish: dict[str, Any] | None = None, **options: Any
) -> tuple[FakeCrazyflie, LoopbackRadio, Node, _Session]:
    radio = LoopbackRadio()
    fake = FakeCrazyflie(radio, address=3, port=0, odometry=CONSTANT, onboard=mode == "onboard")
    uri = await fake.start()
    config = NodeConfig.model_validate({
        "node": {"address": 3, "backend": "crazyflie"}, "estimation": {"enabled": True},
        "schedule": {"min_ms": 20.0, "max_ms": 30.0}, "publish": publish or {},
    })  # fmt: skip
    backend = CrazyflieBackend({"uri": uri, **FAST, "mode": mode, "odometry_period_ms": 20,
                                **options}, swarm="demo", address=3)  # fmt: skip
    session = _Session()
    return fake, radio, Node(config, session=session, backend=backend), session


async def _run(node: Node, until: Any, timeout: float = 15.0) -> None:
    stop = asyncio.Event()
    task = asyncio.create_task(node.run(stop))
    try:
        await wait_for(until, timeout=timeout)
    finally:
        stop.set()
        await task


async def test_frames_mode_messages_carry_the_crazyflies_odometry() -> None:
    fake, radio, node, _ = await _node("frames")
    try:

        def shared() -> bool:
            states = [wire.decode(frame).state for frame, _ in radio.sent]
            return any(s is not None for s in states)

        await _run(node, shared)
        state = next(s for s in (wire.decode(f).state for f, _ in radio.sent) if s is not None)
        # The state block is the mean of the samples since the previous message: constant here.
        assert (state.vx, state.vy, state.yaw_rate, state.height) == pytest.approx(
            (0.5, -0.25, 0.3, 1.2), abs=0.01)  # fmt: skip
        assert node.status().counters["estimation"]["odometry"] > 0
    finally:
        await fake.close()


async def test_onboard_mode_publishes_the_firmwares_distances_and_never_transmits() -> None:
    fake, _, node, session = await _node("onboard", onboard_peers=[2], onboard_period_ms=20)
    fake.distances_cm[2] = 345
    try:

        def published() -> bool:
            entity = session.entities.get("swarmd/demo/3/range")
            return entity is not None and len(entity.puts) > 0

        await _run(node, published)
        ranges = [json.loads(p) for p in session.entities["swarmd/demo/3/range"].puts]
        expected = {"node": 3, "t": 0, "peer": 2, "distance_m": 3.45, "kind": "onboard",
                    "seq": None, "tof_ticks": None}  # fmt: skip
        assert ranges[0] | {"t": 0} == expected
        assert node.frames_sent == 0 and node.core.counters.sent == 0
    finally:
        await fake.close()


async def test_onboard_mode_fuses_the_firmwares_distances_with_the_neighbours_states() -> None:
    fake, _, node, session = await _node("onboard", onboard_peers=[2], onboard_period_ms=20,
                                         onboard_state_period_ms=20)  # fmt: skip
    neighbour = SenderState(-0.3, 0.2, 0.0, 1.5)
    fake.neighbor_states[2] = neighbour

    async def ranging() -> None:  # a distance that changes, as in flight
        for i in itertools.count():
            fake.distances_cm[2] = 300 + i % 7
            await asyncio.sleep(0.03)

    mover = asyncio.create_task(ranging())
    try:

        def fused() -> bool:
            entity = session.entities.get("swarmd/demo/3/relpose")
            return node.status().counters["estimation"]["fused"] >= 3 and entity is not None

        await _run(node, fused)
        status = node.status().counters["estimation"]
        assert status["tracked"] == [2] and status["neighbor_states"] >= 1
        assert status["rejected"].get("no-state", 0) <= 1  # at most one before the first state
        assert node.estimation is not None and node.estimation.localizer is not None
        assert node.estimation.localizer.peer_state(2) == neighbour
        relpose = [json.loads(p) for p in session.entities["swarmd/demo/3/relpose"].puts]
        assert any(e["peer"] == 2 for sample in relpose for e in sample["peers"])
        assert node.frames_sent == 0
    finally:
        mover.cancel()
        await fake.close()


async def test_an_onboard_node_with_a_long_publish_interval_still_ticks_the_watchdog() -> None:
    # No transmissions and a publication every 30 s: the timer must still wake (and ping
    # systemd's watchdog, which wants one every 5 s) at least every second.
    fake, _, node, _ = await _node("onboard", publish={"interval_s": 30.0}, onboard_peers=[2])
    ticks: list[float] = []
    node.on_tick = lambda: ticks.append(asyncio.get_running_loop().time())
    try:
        await _run(node, lambda: len(ticks) >= 3, timeout=6.0)
        gaps = [b - a for a, b in itertools.pairwise(ticks)]
        assert max(gaps) < 1.5, gaps
    finally:
        await fake.close()
