"""The estimation side of the node: odometry, state blocks, onboard distances, relpose."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from swarmd.api import RangePayload, RelposePayload
from swarmd.backends.base import NeighborState, Odometry, OnboardDistance, RxFrame, SensorEvent
from swarmd.config import EstimationSection, NodeConfig
from swarmd.mac import wire
from swarmd.mac.events import DistanceMeasured, RangingKind
from swarmd.mac.message import RangingMessage, SenderState
from swarmd.mac.ranging import SwarmRanging
from swarmd.node import Node
from swarmd.node_estimation import NodeEstimation
from tests.test_node import _Radio, _Session

ON = EstimationSection(enabled=True)


def _estimation(config: EstimationSection = ON) -> NodeEstimation:
    return NodeEstimation(config, 1, wall_clock=lambda: 1000.0)


def _odo(t: float, vx: float = 0.0, vy: float = 0.0, height: float = 1.0) -> Odometry:
    return Odometry(t, vx, vy, 0.0, height)


def _message(src: int, state: SenderState) -> RangingMessage:
    return RangingMessage(src=src, seq=1, tx_stamps=(), units=(), state=state)


def test_the_state_block_is_the_mean_odometry_since_the_last_message_and_none_when_stale() -> None:
    est = _estimation()
    assert est.state_block(0.0) is None  # no odometry yet
    est.sensor(_odo(0.0, vx=0.2), 0.0)
    est.sensor(_odo(0.05, vx=0.4, height=1.5), 0.05)
    block = est.state_block(0.06)
    assert block is not None
    assert block.vx == pytest.approx(0.3) and block.height == 1.5
    assert est.state_block(0.06 + ON.odometry_max_age_s + 0.01) is None


@pytest.mark.parametrize("config", [ON, EstimationSection()], ids=["estimation", "odometry only"])
def test_non_finite_odometry_is_counted_and_changes_nothing(config: EstimationSection) -> None:
    est = _estimation(config)
    est.sensor(_odo(0.0, vx=0.2), 0.0)
    est.message(_message(2, SenderState(0.0, 0.0, 0.0, 1.25)), 0.01)
    est.sensor(_odo(0.02, vx=float("nan")), 0.02)
    est.sensor(Odometry(0.03, 0.0, 0.0, float("inf"), 1.0), 0.03)
    assert est.counters["odometry_rejected"] == 2 and est.counters["odometry"] == 1
    block = est.state_block(0.04)
    assert block is not None and block.vx == pytest.approx(0.2)
    wire.encode(RangingMessage(1, 2, state=block))  # the next message still encodes
    relpose = est.relpose(0.05)
    if config.enabled:
        assert relpose is not None and [e.peer for e in relpose.peers] == [2]
        assert all(math.isfinite(e.x) and math.isfinite(e.y) for e in relpose.peers)


@pytest.mark.parametrize("config", [ON, EstimationSection()], ids=["estimation", "odometry only"])
def test_finite_but_absurd_odometry_is_refused_and_relpose_stays_valid(
    config: EstimationSection,
) -> None:
    """One vx = 1e200 sample used to make P NaN for good (relpose cov: null, against its schema)."""
    est = _estimation(config)
    est.sensor(_odo(0.0), 0.0)
    est.message(_message(2, SenderState(0.1, 0.0, 0.0, 1.0)), 0.0)
    assert est.sensor(_odo(0.01, vx=1e200), 0.01) is None
    assert est.sensor(_odo(0.02, vy=-50.0), 0.02) is None  # finite, beyond max_speed_m_s
    assert est.counters["odometry_rejected"] == 2 and est.counters["odometry"] == 1
    block = est.state_block(0.03)
    assert block is not None and block.vx == 0.0  # not shared either
    if not config.enabled:
        return
    est.sensor(NeighborState(0.03, 2, SenderState(0.0, 1e9, 0.0, 1.0), True, 30), 0.03)
    assert est.counters["states_rejected"] == 1
    for k in range(1, 200):
        t = 0.03 + 0.05 * k
        est.sensor(_odo(t), t)
        est.message(_message(2, SenderState(0.0, 0.0, 0.0, 1.0)), t)
        est.ranging_event(DistanceMeasured(t, 2, 1, RangingKind.REGULAR, 640, 2.0, (0,) * 6))  # type: ignore[arg-type]
    assert est.counters["fused"] >= 190 and est.status()["tracks_reset"] == {}
    payload = est.relpose(10.0)
    assert payload is not None
    (entry,) = payload.peers
    assert all(math.isfinite(v) for v in (entry.x, entry.y, *entry.cov))
    assert entry.x == pytest.approx(2.0, abs=0.05)
    schema = json.loads(Path("docs/schemas/relpose.json").read_text())
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(json.loads(payload.model_dump_json()), schema)


def test_without_estimation_the_state_block_is_the_latest_odometry_and_no_relpose() -> None:
    est = _estimation(EstimationSection())
    est.sensor(_odo(0.0, vx=0.2), 0.0)
    est.sensor(_odo(0.05, vx=0.4), 0.05)
    block = est.state_block(0.06)
    assert block is not None and block.vx == 0.4
    assert est.relpose(0.1) is None


def test_a_tracked_neighbour_is_published_with_its_estimate_height_and_last_update() -> None:
    est = _estimation()
    est.sensor(_odo(0.0, height=1.0), 0.0)
    est.message(_message(2, SenderState(0.0, 0.0, 0.0, 1.25)), 0.01)
    before = est.relpose(0.02)
    assert before is not None and [e.peer for e in before.peers] == [2]
    assert before.peers[0].updated is None and before.peers[0].z == pytest.approx(0.25)
    # The filter starts at x = y = 0, where a distance has no gradient: not fused, and why.
    est.ranging_event(DistanceMeasured(0.03, 2, 1, RangingKind.REGULAR, 640, 3.0, (0,) * 6))  # type: ignore[arg-type]
    assert est.counters["fused"] == 0 and est.rejected == {"degenerate": 1}
    payload = est.relpose(0.04)
    assert payload is not None
    RelposePayload.model_validate_json(payload.model_dump_json())
    entry = payload.peers[0]
    assert len(entry.cov) == 6 and entry.cov[0] >= ON.to_config().ekf.p0[0]


def test_fresh_onboard_distances_become_range_samples_repeats_do_not() -> None:
    est = _estimation()
    fresh = est.sensor(OnboardDistance(0.0, 3, 2.5, True, 10), 0.0)
    assert isinstance(fresh, RangePayload)
    assert (fresh.kind, fresh.peer, fresh.distance_m, fresh.seq, fresh.tof_ticks) == (
        "onboard", 3, 2.5, None, None)  # fmt: skip
    assert est.sensor(OnboardDistance(0.1, 3, 2.5, False, 20), 0.1) is None
    assert est.counters["onboard_distances"] == 1
    assert est.rejected == {"no-state": 1}  # no state block from peer 3: not fused


class _SensorRadio(_Radio):
    """The fake radio of test_node, with odometry; the peer shares its state, 3 m away."""

    def __init__(self, peer: SwarmRanging, *, onboard: bool = False) -> None:
        super().__init__(peer, queue_wait_s=0.0)
        self.sensor_events: asyncio.Queue[SensorEvent] = asyncio.Queue()
        self.ranges_onboard = onboard
        self.our_states: list[SenderState | None] = []

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        self.our_states.append(wire.decode(frame).state)
        return super().transmit(frame, at_ts)

    def _peer_replies(self) -> None:
        loop = asyncio.get_running_loop()
        real = self.peer.build_message

        def with_state(now: float, **kw: object) -> RangingMessage:
            return real(now, state=SenderState(0.0, 0.0, 0.0, 1.0))

        self.peer.build_message = with_state  # type: ignore[method-assign]
        try:
            super()._peer_replies()
        finally:
            self.peer.build_message = real  # type: ignore[method-assign]
        del loop


async def _feed_odometry(radio: _SensorRadio, duration_s: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + duration_s
    while loop.time() < end:
        radio.sensor_events.put_nowait(Odometry(loop.time(), 0.0, 0.0, 0.0, 1.0))
        await asyncio.sleep(0.05)


async def _run(radio: _SensorRadio, duration_s: float) -> tuple[Node, _Session]:
    config = NodeConfig.model_validate({"node": {"address": 1}, "estimation": {"enabled": True}})
    session = _Session()
    node = Node(config, session=session, backend=radio)
    stop = asyncio.Event()
    task = asyncio.create_task(node.run(stop))
    await _feed_odometry(radio, duration_s)
    stop.set()
    await task
    return node, session


async def test_a_node_shares_its_odometry_and_publishes_relpose_of_its_neighbour() -> None:
    radio = _SensorRadio(SwarmRanging(2))
    node, session = await _run(radio, 1.5)
    assert radio.sent > 5
    assert any(s is not None and s.height == 1.0 for s in radio.our_states)
    puts = session.entities["swarmd/demo/1/relpose"].puts
    assert 10 <= len(puts) <= 16  # 10 Hz for 1.5 s
    last = RelposePayload.model_validate_json(puts[-1])
    assert [e.peer for e in last.peers] == [2]
    # Neither moves: the zero start has no gradient; after five degenerate distances the
    # sixth (3 m, level) re-seeds the estimate 3 m along +x, and the next ones are fused
    # there (the bearing stays unobservable: the world's manoeuvre resolves it,
    # test_e2e_estimation).
    status = node.status().counters["estimation"]
    assert status["tracked"] == [2] and status["rejected"] == {"degenerate": 6}
    assert status["reseeded"] == 1 and status["fused"] > 5
    assert status["odometry"] >= 15  # 20 Hz for 1.5 s, on a loaded machine


async def test_a_radio_that_ranges_onboard_silences_the_core_and_its_ranges_are_published() -> None:
    radio = _SensorRadio(SwarmRanging(2), onboard=True)
    config = NodeConfig.model_validate({"node": {"address": 1}})
    session = _Session()
    node = Node(config, session=session, backend=radio)
    stop = asyncio.Event()
    task = asyncio.create_task(node.run(stop))
    await asyncio.sleep(0.1)
    radio.sensor_events.put_nowait(OnboardDistance(0.0, 2, 2.5, True, 10))
    radio.sensor_events.put_nowait(OnboardDistance(0.0, 2, 2.5, False, 20))
    await asyncio.sleep(0.3)
    stop.set()
    await task
    assert radio.sent == 0 and node.frames_sent == 0
    ranges = [json.loads(p) for p in session.entities["swarmd/demo/1/range"].puts]
    assert [(r["peer"], r["distance_m"], r["kind"], r["seq"]) for r in ranges] == [
        (2, 2.5, "onboard", None)]  # fmt: skip
    assert "swarmd/demo/1/relpose" not in session.entities  # estimation is off


def test_only_messages_the_ranging_core_processed_reach_the_localizer() -> None:
    """A frame under our own address, a duplicate, or one from a neighbour with no table."""
    config = NodeConfig.model_validate(
        {"node": {"address": 1}, "estimation": {"enabled": True}, "ranging": {"max_neighbors": 1}}
    )
    node = Node(config, session=_Session(), backend=_Radio(SwarmRanging(2), queue_wait_s=0.0))
    still = SenderState(0.0, 0.0, 0.0, 1.0)
    frames = [
        RangingMessage(1, 5, state=still),  # someone using our address
        RangingMessage(2, 5, state=still),  # the one neighbour a table is left for
        RangingMessage(2, 5, state=still),  # the same frame again
        RangingMessage(3, 5, state=still),  # no table left
    ]
    for i, msg in enumerate(frames):
        node._handle(RxFrame(wire.encode(msg), 1000), 10.0 + i)
    assert node.core.counters.dropped == {"own-address": 1, "duplicate": 1, "table-full": 1}
    status = node.estimation.status() if node.estimation is not None else {}
    assert status["tracked"] == [2] and status["tracks_started"] == 1
