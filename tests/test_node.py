"""The node runtime without a network: deadlines, events, range payloads, RX-to-publish latency."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path
from typing import Any, cast

import jsonschema
import pytest

from swarmd.api import RangePayload
from swarmd.backends.base import BackendEvent, BackendHealth, BackendState, RxFrame, TxDone
from swarmd.config import NodeConfig
from swarmd.mac import wire
from swarmd.mac.dstwr import SPEED_OF_LIGHT, TS_MASK
from swarmd.mac.events import DistanceMeasured, RangingKind
from swarmd.mac.ranging import SwarmRanging
from swarmd.node import LatencyHistogram, Node, RangeOutbox, _Publisher, quantile_s
from swarmd.sim.clock import TICKS_PER_S

SCHEMAS = Path(__file__).resolve().parent.parent / "docs" / "schemas"
DISTANCE_M = 3.0
TOF_TICKS = round(DISTANCE_M / SPEED_OF_LIGHT * TICKS_PER_S)


class _Entity:
    def __init__(self, key: str) -> None:
        self.key = key
        self.puts: list[str] = []

    def put(self, payload: str) -> None:
        self.puts.append(payload)

    def undeclare(self) -> None:
        pass


class _Session:
    """Just enough of a zenoh session for a node: publishers, a token, a queryable."""

    def __init__(self) -> None:
        self.entities: dict[str, _Entity] = {}

    def declare_publisher(self, key: str, **_: Any) -> _Entity:
        return self.entities.setdefault(key, _Entity(key))

    def declare_token(self, key: str) -> _Entity:
        return _Entity(key)

    def declare_queryable(self, key: str, _callback: Any) -> _Entity:
        return _Entity(key)

    def liveliness(self) -> _Session:
        return self


class _Radio:
    """A backend whose "air" is one peer core 3 m away; both radio clocks read true time.

    The peer answers each of our frames with one of its own ``reply_after_s`` later;
    each RxFrame is queued ``queue_wait_s`` after it "arrived" (its ``arrival`` stamp).
    """

    name = "fake"

    def __init__(self, peer: SwarmRanging, *, queue_wait_s: float) -> None:
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        self.health = BackendHealth(state=BackendState.UP)
        self.peer = peer
        self.queue_wait_s = queue_wait_s
        self.sent = 0
        self._handle = 0

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def radio_time(self) -> int | None:
        return _ticks(time.monotonic())

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        loop = asyncio.get_running_loop()
        self._handle += 1
        self.sent += 1
        tx_ts = _ticks(loop.time())
        self.events.put_nowait(TxDone(self._handle, tx_ts))
        self.peer.receive_frame(frame, (tx_ts + TOF_TICKS) & TS_MASK, loop.time())
        loop.call_later(0.01, self._peer_replies)
        return self._handle

    def _peer_replies(self) -> None:
        loop = asyncio.get_running_loop()
        msg = self.peer.build_message(loop.time())
        tx_ts = _ticks(loop.time())
        self.peer.tx_done(msg.seq, tx_ts, loop.time())
        frame = RxFrame(wire.encode(msg), (tx_ts + TOF_TICKS) & TS_MASK,
                        arrival=time.monotonic())  # fmt: skip
        loop.call_later(self.queue_wait_s, self.events.put_nowait, frame)


class _SoftRadio(_Radio):
    """A radio that takes soft delayed TX; every other frame goes on air ``moved_s`` late."""

    soft_delayed_tx = True

    def __init__(self, peer: SwarmRanging, *, moved_s: float) -> None:
        super().__init__(peer, queue_wait_s=0.0)
        self.moved_s = moved_s
        self.handovers: list[tuple[float, int | None, bool]] = []

    def transmit(self, frame: bytes, at_ts: int | None = None, *, soft: bool = False) -> int:
        loop = asyncio.get_running_loop()
        self.handovers.append((loop.time(), at_ts, soft))
        self._handle += 1
        self.sent += 1
        tx_ts = _ticks(loop.time()) if at_ts is None else at_ts
        if at_ts is not None and self.sent % 2 == 0:
            tx_ts = (tx_ts + round(self.moved_s * TICKS_PER_S)) & TS_MASK
        self.events.put_nowait(TxDone(self._handle, tx_ts))
        return self._handle


def _ticks(t: float) -> int:
    return round(t * TICKS_PER_S) & TS_MASK


async def _run_node(
    seconds: float, queue_wait_s: float, radio: _Radio | None = None
) -> tuple[Node, _Radio, _Session]:
    config = NodeConfig.model_validate({"swarm": "t", "node": {"address": 1}})
    session = _Session()
    radio = radio or _Radio(SwarmRanging(2), queue_wait_s=queue_wait_s)
    node = Node(config, session=session, backend=radio)
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    await asyncio.wait_for(node.run(stop), seconds + 5)
    return node, radio, session


async def test_node_ranges_on_schedule_and_measures_rx_to_publish_from_arrival() -> None:
    node, radio, session = await _run_node(1.2, queue_wait_s=0.004)
    # Periods U[40, 80] ms: about 20 transmissions in 1.2 s (absolute deadlines: a busy
    # machine makes some late, not fewer).
    assert 12 <= radio.sent <= 30 and node.frames_sent == radio.sent
    assert node.late_tx <= radio.sent // 2
    ranges = [json.loads(p) for p in session.entities["swarmd/t/1/range"].puts]
    assert len(ranges) >= 5
    schema = json.loads((SCHEMAS / "range.json").read_text())
    for r in ranges:
        jsonschema.validate(r, schema)
        assert r["node"] == 1 and r["peer"] == 2
        assert r["distance_m"] == pytest.approx(DISTANCE_M, abs=0.01)
    # Every frame waited 4 ms in the queue: the latency counts that wait.
    hist = node.rx_to_publish
    assert sum(hist.total) == len(ranges)
    p50 = quantile_s(hist.total, 0.5, hist.bin_s)
    assert p50 is not None and 0.004 <= p50 < 0.05
    counters = node.status().counters
    assert counters["rx_to_publish_p50_ms"] == pytest.approx(p50 * 1000)
    assert sum(counters["rx_to_publish_hist"]["counts"].values()) == len(ranges)
    # The last health went out on stop.
    health = json.loads(session.entities["swarmd/t/1/health"].puts[-1])
    assert health["frames_sent"] == radio.sent


async def test_frames_are_handed_over_a_lead_ahead_and_late_means_late_on_air() -> None:
    radio = _SoftRadio(SwarmRanging(2), moved_s=0.006)
    node, _, _ = await _run_node(0.8, 0.0, radio)
    assert len(radio.handovers) >= 8
    leads = []
    for at, at_ts, soft in radio.handovers:
        if at_ts is None:  # a wake-up after the deadline itself: immediate
            continue
        assert soft
        leads.append(((at_ts - _ticks(at) + (1 << 39)) & TS_MASK) - (1 << 39))
    # Handed over TX_LEAD_S (5 ms) ahead of the on-air instant, less the loop's lateness
    # (on a loaded host some wake-ups come after the deadline: those go at once).
    assert len(leads) >= len(radio.handovers) // 2
    assert all(0 < lead <= 0.0051 * TICKS_PER_S for lead in leads)
    # Every other frame went on air 6 ms after the instant asked for: late on air, by the
    # radio's word, and apart from the runtime's own lateness (handovers > 5 ms late).
    moved = sum(1 for i, (_, at_ts, _) in enumerate(radio.handovers, 1)
                if at_ts is not None and i % 2 == 0)  # fmt: skip
    assert moved >= 3 and node.late_on_air == moved
    assert node.status().counters["late_on_air"] == moved
    assert node.late_tx <= len(radio.handovers) // 2


async def test_a_backend_with_a_tx_lead_gets_its_frames_that_far_ahead() -> None:
    radio = _SoftRadio(SwarmRanging(2), moved_s=0.0)
    radio.tx_lead_s = 0.02  # type: ignore[attr-defined]  # as the zenoh medium's option
    await _run_node(0.8, 0.0, radio)
    leads = [((at_ts - _ticks(at) + (1 << 39)) & TS_MASK) - (1 << 39)
             for at, at_ts, _ in radio.handovers if at_ts is not None]  # fmt: skip
    assert len(leads) >= 8
    # 20 ms ahead less the loop's lateness; most wake-ups are within 5 ms of their time.
    assert all(0 < lead <= 0.0201 * TICKS_PER_S for lead in leads)
    assert sum(lead > 0.015 * TICKS_PER_S for lead in leads) >= len(leads) // 2


class _SilentRadio(_Radio):
    """A radio that transmits but whose TX-done never arrives (its event queue overflowed)."""

    def transmit(self, frame: bytes, at_ts: int | None = None) -> int:
        self._handle += 1
        self.sent += 1
        return self._handle


async def test_a_backend_that_never_confirms_leaves_at_most_64_frames_pending_in_tdma() -> None:
    config = NodeConfig.model_validate(
        {"node": {"address": 1}, "mac": "tdma", "tdma": {"n_slots": 2, "slot_ms": 5}}
    )
    radio = _SilentRadio(SwarmRanging(2), queue_wait_s=0.0)
    node = Node(config, session=_Session(), backend=radio)
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(1.0, stop.set)
    await asyncio.wait_for(node.run(stop), 6.0)
    assert radio.sent > 100  # alone, it sends in both slots of both cycles
    assert node.frames_sent == radio.sent
    assert len(node._pending_tx) == 64


async def test_the_outbox_puts_the_distances_of_one_loop_turn_in_one_burst() -> None:
    """Nodes of one process defer their range puts; they all go out at the next turn, in order."""
    loop = asyncio.get_running_loop()
    log: list[str] = []

    class _Stub:
        def __init__(self, name: str) -> None:
            self.name = name

        def put_ranges(self) -> None:
            log.append(self.name)

    outbox = RangeOutbox()
    a, b = cast(Node, _Stub("a")), cast(Node, _Stub("b"))
    outbox.defer(a, loop)
    outbox.defer(b, loop)
    assert log == []  # not during the turn that computed them
    await asyncio.sleep(0)
    assert log == ["a", "b"]
    outbox.defer(b, loop)
    await asyncio.sleep(0)
    assert log == ["a", "b", "b"]  # a new turn, a new burst


def test_range_json_is_the_models_json() -> None:
    session = _Session()
    publisher = _Publisher(session, "t", 7)
    for kind, distance in ((RangingKind.REGULAR, 3.0966), (RangingKind.COMPENSATORY, -0.012)):
        event = DistanceMeasured(1.0, 12, 345, kind, 660, distance, None)  # type: ignore[arg-type]
        publisher.put_range(1765600000.25, event)
        model = RangePayload(node=7, t=1765600000.25, peer=12, distance_m=distance,
                             kind=kind.value, seq=345, tof_ticks=660)  # fmt: skip
        got = json.loads(session.entities["swarmd/t/7/range"].puts[-1])
        assert got == json.loads(model.model_dump_json())
        assert RangePayload.model_validate(got) == model


def test_histogram_window_slides_and_quantiles_are_bin_edges() -> None:
    h = LatencyHistogram(bin_s=0.001, bins=10, slot_s=1.0, slots=3)
    for i in range(99):
        h.record(0.0005, now=100.0 + i * 0.001)  # bin 0
    h.record(0.0042, now=100.2)  # bin 4
    window = h.window(100.5)
    assert h.quantile_s(window, 0.5) == pytest.approx(0.001)
    assert h.quantile_s(window, 0.99) == pytest.approx(0.001)
    assert h.quantile_s(window, 1.0) == pytest.approx(0.005)
    h.record(0.5, now=101.5)  # beyond the last bin: counted in it
    assert h.quantile_s(h.window(101.5), 1.0) == pytest.approx(0.011)
    # Three 1 s slots: at 103.2 the samples of [100, 101) have left the window.
    assert sum(h.window(103.2)) == 1
    assert sum(h.window(110.0)) == 0
    assert sum(h.total) == 101  # the total keeps everything
    assert h.quantile_s([0] * 11, 0.99) is None
    with pytest.raises(ValueError):
        LatencyHistogram(bin_s=0.0)
    assert math.isclose(h.window_s, 3.0)


@pytest.mark.parametrize("selection", ["address", "bus-boarding"])
def test_neighbours_left_out_in_address_order_are_warned_of_once(
    selection: str, caplog: pytest.LogCaptureFixture
) -> None:
    ranging = {"max_units": 2, "selection": selection}
    config = NodeConfig.model_validate({"swarm": "t", "node": {"address": 1}, "ranging": ranging})
    node = Node(config, session=_Session(), backend=_Radio(SwarmRanging(2), queue_wait_s=0.0))
    for addr in (2, 3, 4, 5):
        node.core.receive(SwarmRanging(addr).build_message(0.0), rx_ts=addr, now=0.0)
    node.core.build_message(0.1)
    with caplog.at_level("WARNING", logger="swarmd.node"):
        node._publish_periodic(0.1)
        node._publish_periodic(1.1)
    assert node.status().counters["neighbors_left_out"] == 2
    warnings = [r.getMessage() for r in caplog.records]
    if selection == "address":
        assert len(warnings) == 1
        assert "node 1: 2 neighbours get no body unit" in warnings[0]
        assert 'ranging.selection = "bus-boarding"' in warnings[0]
    else:
        assert warnings == []  # they are taken in turn


def test_frames_from_our_own_address_warn_that_another_node_has_it(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A second node started with the same address: warned of once a minute, frames dropped."""
    config = NodeConfig.model_validate({"swarm": "t", "node": {"address": 1}})
    node = Node(config, session=_Session(), backend=_Radio(SwarmRanging(2), queue_wait_s=0.0))
    twin = SwarmRanging(1)
    with caplog.at_level("WARNING", logger="swarmd.node"):
        for i, now in enumerate((0.0, 0.1, 30.0, 61.0)):
            frame = RxFrame(wire.encode(twin.build_message(now)), rx_ts=1000 * (i + 1))
            node._handle(frame, now)
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 2  # at 0 and at 61 s
    assert "another radio sends as address 1 in swarm t" in warnings[0]
    assert node.core.counters.dropped == {"own-address": 4}


class _SlotRadio:
    """A soft-delayed-TX radio whose clock reads what the test sets; it records handovers."""

    name = "fake"
    soft_delayed_tx = True

    def __init__(self) -> None:
        self.events: asyncio.Queue[BackendEvent] = asyncio.Queue()
        self.health = BackendHealth(state=BackendState.UP)
        self.reading_s = 1.0
        self.handovers: list[tuple[int | None, bool]] = []

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def radio_time(self) -> int:
        return _ticks(self.reading_s)

    def transmit(self, frame: bytes, at_ts: int | None = None, *, soft: bool = False) -> int:
        self.handovers.append((at_ts, soft))
        return len(self.handovers)


def test_a_tdma_slot_frame_already_late_is_not_sent_soft() -> None:
    """Soft means "on air as soon as possible if late": in a later slot, another node's.

    So a slot frame whose instant has passed goes hard (refused "late" if it is), and only
    one still ahead goes soft.
    """
    config = NodeConfig.model_validate({
        "swarm": "t", "node": {"address": 2}, "mac": "tdma",
        "tdma": {"n_slots": 4, "slot_ms": 10.0, "guard_us": 200.0, "listen_frames": 0},
    })  # fmt: skip
    radio = _SlotRadio()
    node = Node(config, session=_Session(), backend=radio)
    assert node.tdma is not None
    lead = node.tdma.lead_s
    node._tdma_step(0.0)  # the core starts at radio time 1.0: own slot 2 at 1.0102
    radio.reading_s = 1.0102 - lead  # a lead ahead: on time
    node._tdma_step(0.0)
    radio.reading_s = 1.0152 + 0.002  # its join beacon's instant passed 2 ms ago
    node._tdma_step(0.0)
    (on_time, soft_on_time), (late, soft_late) = radio.handovers
    assert on_time == _ticks(1.0102) and soft_on_time
    assert late == _ticks(1.0152) and not soft_late
