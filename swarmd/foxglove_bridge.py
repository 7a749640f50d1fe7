"""``swarmd foxglove``: a live Foxglove view of a swarm, over the Foxglove WebSocket protocol.

Built on ``foxglove-sdk``: it serves ``ws://HOST:PORT`` (subprotocol
``foxglove.sdk.v1``), which the Foxglove app opens as a "Foxglove WebSocket"
connection. What it reads is only the public zenoh API (:mod:`swarmd.observe`);
what it serves (``docs/foxglove.md``):

=================  ==========================  ===============================================
topic              schema                      what
=================  ==========================  ===============================================
``/scene``         ``foxglove.SceneUpdate``    every node at its true position (sphere and
                   (protobuf)                  label); each node's EKF estimates of its
                                               neighbours (``relpose``), drawn from it
``/range``         ``swarmd.foxglove.Range``   every distance with its truth and error
``/rates``         ``swarmd.foxglove.Rates``   per node, on each health: distances, frames
                                               sent and received per second
``/health``        ``swarmd.health``           each node's health payload, as published
``/nodes``         ``swarmd.foxglove.Nodes``   one row per node, once a second (a table)
``/relpose``,      JSON, ``swarmd.relpose``,   the nodes' payloads as published, once they
``/tdma``          ``swarmd.tdma``             publish them
=================  ==========================  ===============================================

zenoh callbacks put samples on a queue; one bridge thread folds them into a
:class:`~swarmd.observe.LiveState` and logs to the channels (the SDK sends to every
subscribed client from its own threads). The scene goes out at ``scene_hz``.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any, TextIO

from pydantic import BaseModel, ConfigDict, Field

from swarmd.api import PAYLOADS, HealthPayload, RangePayload
from swarmd.observe import LiveState, NodeRow, Sample, observe, parse_key

log = logging.getLogger("swarmd.foxglove")

#: Node colours (RGB, 0..1), by address modulo their number: matplotlib's tab10.
PALETTE = (
    (0.122, 0.467, 0.706), (1.000, 0.498, 0.055), (0.173, 0.627, 0.173), (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741), (0.549, 0.337, 0.294), (0.890, 0.467, 0.761), (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133), (0.090, 0.745, 0.812),
)  # fmt: skip
WORLD_FRAME = "world"


class _Json(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RangeSample(_Json):
    """``/range``: one distance, with the truth of that moment when a world publishes it."""

    t: float = Field(description="publisher's Unix time, s")
    node: int = Field(description="the node that computed it")
    peer: int = Field(description="the node it is to")
    pair: str = Field(description='"<node>-<peer>", one field to filter a Plot series on')
    distance_m: float = Field(description="distance, m")
    kind: str = Field(description="regular, compensatory or onboard")
    truth_m: float | None = Field(description="true distance from the world's truth, m")
    error_m: float | None = Field(description="distance_m - truth_m, m")


class Rates(_Json):
    """``/rates``: one node's rates between its last two health samples."""

    t: float = Field(description="publisher's Unix time of the later health sample, s")
    node: int = Field(description="address")
    distances_per_s: float = Field(description="distances computed per second")
    frames_sent_per_s: float = Field(description="ranging messages sent per second")
    frames_received_per_s: float = Field(description="frames received per second")


class NodeTable(_Json):
    """``/nodes``: every node's row, for a Table panel."""

    t: float = Field(description="Unix time of the table, s")
    nodes: list[NodeRow] = Field(description="one row per node, by address")


def _schema(name: str, model: type[BaseModel]) -> Any:
    import foxglove

    return foxglove.Schema(name=name, encoding="jsonschema",
                           data=json.dumps(model.model_json_schema()).encode())  # fmt: skip


class Bridge:
    """Logs one swarm's live state to Foxglove channels; every method on the bridge thread."""

    def __init__(self, swarm: str, context: Any, *, scene_hz: float = 10.0) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self.state = LiveState(swarm)
        self.context = context
        self.scene_period_s = 1.0 / scene_hz
        #: Samples whose handling raised (the first is logged): the bridge goes on.
        self.failed = 0
        self.scene = SceneUpdateChannel("/scene", context=context)

        def json_channel(topic: str, name: str, model: type[BaseModel]) -> foxglove.Channel:
            return foxglove.Channel(topic, schema=_schema(name, model), message_encoding="json",
                                    context=context)  # fmt: skip

        self.range = json_channel("/range", "swarmd.foxglove.Range", RangeSample)
        self.rates = json_channel("/rates", "swarmd.foxglove.Rates", Rates)
        self.health = json_channel("/health", "swarmd.health", HealthPayload)
        self.nodes = json_channel("/nodes", "swarmd.foxglove.Nodes", NodeTable)
        self._raw: dict[str, foxglove.Channel] = {}
        self._last_health: dict[int, HealthPayload] = {}
        self._next_scene = 0.0
        self._next_table = 0.0

    def handle(self, sample: Sample) -> None:
        """Fold one sample in and log what it brings."""
        payload = self.state.apply(sample)
        ns = sample.received_ns
        if isinstance(payload, RangePayload):
            truth = self.state.true_distance(payload.node, payload.peer)
            self.range.log(
                RangeSample(
                    t=payload.t, node=payload.node, peer=payload.peer,
                    pair=f"{payload.node}-{payload.peer}",
                    distance_m=payload.distance_m, kind=payload.kind, truth_m=truth,
                    error_m=None if truth is None else payload.distance_m - truth,
                ).model_dump_json().encode(),
                log_time=ns,
            )  # fmt: skip
        elif isinstance(payload, HealthPayload):
            self.health.log(sample.payload, log_time=ns)
            self._log_rates(payload, ns)
        elif isinstance(payload, dict):  # a reserved leaf: relpose or tdma
            parsed = parse_key(sample.key, self.state.swarm)
            leaf = "" if parsed is None else parsed[1]
            model = PAYLOADS.get(leaf)
            if model is None:
                return
            channel = self._raw.get(leaf)
            if channel is None:  # advertised once a node publishes the leaf
                import foxglove

                channel = self._raw[leaf] = foxglove.Channel(
                    f"/{leaf}", schema=_schema(f"swarmd.{leaf}", model), message_encoding="json",
                    context=self.context,
                )  # fmt: skip
            channel.log(sample.payload, log_time=ns)

    def _log_rates(self, h: HealthPayload, ns: int) -> None:
        last = self._last_health.get(h.node)
        self._last_health[h.node] = h
        if last is None or h.uptime_s <= last.uptime_s:  # first sample, or the node restarted
            return
        dt = h.uptime_s - last.uptime_s
        rates = Rates(
            t=h.t, node=h.node, distances_per_s=(h.distances - last.distances) / dt,
            frames_sent_per_s=(h.frames_sent - last.frames_sent) / dt,
            frames_received_per_s=(h.frames_received - last.frames_received) / dt,
        )  # fmt: skip
        self.rates.log(rates.model_dump_json().encode(), log_time=ns)

    def tick(self, now: float) -> float:
        """Log the scene (and the table once a second) when due; returns when to call again."""
        if now >= self._next_scene:
            self._next_scene = now + self.scene_period_s
            self.scene.log(self.scene_update(now), log_time=int(now * 1e9))
        if now >= self._next_table:
            self._next_table = now + 1.0
            table = NodeTable(t=now, nodes=self.state.node_rows(now))
            self.nodes.log(table.model_dump_json().encode(), log_time=int(now * 1e9))
        return min(self._next_scene, self._next_table)

    def scene_update(self, now: float) -> Any:
        """Spheres and labels at the true positions; estimates drawn from their observers."""
        from foxglove.messages import (
            Color,
            Duration,
            LinePrimitive,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            TextPrimitive,
            Timestamp,
            Vector3,
        )

        stamp = Timestamp.from_epoch_secs(now)
        lifetime = Duration(sec=1, nsec=0)
        identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def pose(x: float, y: float, z: float) -> Pose:
            return Pose(position=Vector3(x=x, y=y, z=z), orientation=identity)

        def colour(address: int, alpha: float) -> Color:
            r, g, b = PALETTE[address % len(PALETTE)]
            return Color(r=r, g=g, b=b, a=alpha)

        entities = []
        truth = self.state.truth
        for address, (x, y, z) in sorted(truth.items()):
            alive = self.state.nodes.get(address)
            alpha = 0.35 if alive is not None and alive.alive is False else 1.0
            entities.append(SceneEntity(
                timestamp=stamp, frame_id=WORLD_FRAME, id=f"node/{address}", lifetime=lifetime,
                spheres=[SpherePrimitive(pose=pose(x, y, z), size=Vector3(x=0.25, y=0.25, z=0.25),
                                         color=colour(address, alpha))],
                texts=[TextPrimitive(pose=pose(x, y, z + 0.35), billboard=True, font_size=14.0,
                                     scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                     text=str(address))],
            ))  # fmt: skip
        for address, view in sorted(self.state.nodes.items()):
            origin = truth.get(address)
            if origin is None or not view.estimates:
                continue
            ox, oy, oz = origin
            spheres, lines = [], []
            for est in view.estimates.values():
                placed = self.state.estimate_in_world(address, est)
                if placed is None:
                    continue
                ex, ey = placed
                spheres.append(SpherePrimitive(pose=pose(ex, ey, oz),
                                               size=Vector3(x=0.15, y=0.15, z=0.15),
                                               color=colour(est.peer, 0.5)))  # fmt: skip
                lines.append(LinePrimitive(pose=pose(0.0, 0.0, 0.0), thickness=0.02,
                                           points=[Point3(x=ox, y=oy, z=oz),
                                                   Point3(x=ex, y=ey, z=oz)],
                                           color=colour(address, 0.5)))  # fmt: skip
            entities.append(SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME,
                                        id=f"estimates/{address}", lifetime=lifetime,
                                        spheres=spheres, lines=lines))  # fmt: skip
        return SceneUpdate(entities=entities)


def run_bridge(
    connect: Sequence[str],
    *,
    swarm: str,
    host: str,
    port: int,
    duration_s: float | None,
    out: TextIO,
    extra: dict[str, Any] | None = None,
) -> int:
    """Serve the Foxglove WebSocket on ``host:port`` until SIGINT/SIGTERM or ``duration_s``."""
    import foxglove

    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"swarmd {swarm}", host=host, port=port,
                                       context=context)  # fmt: skip
    except RuntimeError as exc:  # the SDK reports a port in use this way
        print(f"swarmd foxglove: error: cannot serve on {host}:{port}: {exc}", file=sys.stderr)
        return 1
    bridge = Bridge(swarm, context)
    inbox: queue.SimpleQueue[Sample | None] = queue.SimpleQueue()

    def pump() -> None:
        due = 0.0
        while True:
            try:
                sample = inbox.get(timeout=max(0.0, due - time.time()))
            except queue.Empty:
                sample = None
            else:
                if sample is None:
                    return
                try:
                    bridge.handle(sample)
                except Exception:  # a sample no view expected: count it, keep the bridge
                    bridge.failed += 1
                    if bridge.failed == 1:
                        log.exception("swarmd foxglove: a sample could not be handled")
            now = time.time()
            if now >= due:
                due = bridge.tick(now)

    thread = threading.Thread(target=pump, name="swarmd-foxglove", daemon=True)
    thread.start()

    def ready() -> None:
        out.write(f"swarmd foxglove: swarm {swarm!r} from {', '.join(connect)} on "
                  f"ws://{host}:{server.port} (open it in Foxglove as a Foxglove WebSocket "
                  f"connection; Ctrl-C stops)\n")  # fmt: skip
        out.flush()

    try:
        observe(connect, swarm, inbox.put, duration_s=duration_s, extra=extra, on_ready=ready,
                announce="swarmd foxglove")  # fmt: skip
    finally:
        inbox.put(None)
        thread.join(timeout=5.0)
        server.stop()
    return 0
