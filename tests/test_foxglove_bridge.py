"""``swarmd foxglove`` end to end: a Foxglove WebSocket client on loopback, a running swarm.

The client speaks the protocol itself (JSON ``serverInfo``/``advertise``/``subscribe``,
binary message data = opcode 1, u32 subscription id, u64 log time, payload), as the
Foxglove app would, and decodes every message against the schema its channel
advertised: JSON Schema for the JSON channels, the protobuf FileDescriptorSet for the
3D scene. It offers both names of the protocol, as the app does: ``foxglove-sdk``
accepts only the newer one, ``foxglove.sdk.v1`` (the same protocol as
``foxglove.websocket.v1``, renamed).
"""

from __future__ import annotations

import base64
import json
import math
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swarmd.daemon import free_port
from swarmd.foxglove_bridge import Bridge
from swarmd.observe import Estimate, LiveState, Sample, relpose_estimates
from tests.demo_swarm import demo_swarm, stop, swarmd, wait_port

jsonschema = pytest.importorskip("jsonschema")
pytest.importorskip("foxglove")
sync_client = pytest.importorskip("websockets.sync.client")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

SWARM = "fox"
NODES = [1, 2, 3, 4]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
TOPICS = {"/scene", "/range", "/rates", "/health", "/nodes"}


def protobuf_class(schema: str | bytes, name: str) -> Any:
    """The message class of ``name`` from a FileDescriptorSet (base64 as advertised, or raw)."""
    raw = base64.b64decode(schema) if isinstance(schema, str) else schema
    files = list(descriptor_pb2.FileDescriptorSet.FromString(raw).file)
    pool = descriptor_pool.DescriptorPool()
    while files:  # add each file once its dependencies are in
        added = [f for f in files if all(_has(pool, d) for d in f.dependency)]
        assert added, [f.name for f in files]
        for f in added:
            pool.Add(f)
            files.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _has(pool: Any, filename: str) -> bool:
    try:
        pool.FindFileByName(filename)
    except KeyError:
        return False
    return True


T = 1_765_600_000.0


def sample(key: str, body: Any, *, deleted: bool = False, t: float = T) -> Sample:
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    return Sample(key, data, deleted, int(t * 1e9))


def test_the_scene_draws_every_node_and_each_estimate_from_its_observer() -> None:
    import foxglove
    from foxglove.messages import SceneUpdate

    bridge = Bridge("s", foxglove.Context())
    bridge.handle(sample("swarmd/s/world/truth", {"node": "world", "t": T, "positions": {
        "1": [1.0, 2.0, 0.5], "2": [4.0, 2.0, 0.5]}}))  # fmt: skip
    bridge.handle(sample("swarmd/s/1/relpose", {"node": 1, "t": T, "peers": [
        {"peer": 2, "x": 2.9, "y": 0.1, "z": 0.0, "yaw": 0.0, "cov": [0.1, 0, 0, 0.1, 0, 0.1],
         "updated": T}]}))  # fmt: skip
    # Not a relpose payload: rejected, nothing drawn from it.
    bridge.handle(sample("swarmd/s/1/relpose", {"node": 1, "t": T, "peers": [{"peer": 3}]}))
    bridge.handle(sample("swarmd/s/2/alive", b"", deleted=True))
    update = protobuf_class(SceneUpdate.get_schema().data, "foxglove.SceneUpdate").FromString(
        bridge.scene_update(T).encode()
    )
    entities = {e.id: e for e in update.entities}
    assert set(entities) == {"node/1", "node/2", "estimates/1"}
    p = entities["node/2"].spheres[0].pose.position
    assert (p.x, p.y, p.z) == (4.0, 2.0, 0.5)
    assert entities["node/2"].spheres[0].color.a < 1.0  # its token is gone: drawn faded
    est = entities["estimates/1"].spheres
    assert len(est) == 1
    assert (est[0].pose.position.x, est[0].pose.position.y) == pytest.approx((3.9, 2.1))


def test_estimates_are_turned_by_the_observers_true_heading() -> None:
    """Node 1 faces +y (yaw pi/2): its estimate 'peer 2 is 3 m ahead' is world +y."""
    state = LiveState("s")
    state.apply(
        sample(
            "swarmd/s/world/truth",
            {
                "node": "world",
                "t": T,
                "positions": {"1": [1.0, 2.0, 0.5], "2": [1.0, 5.0, 0.5]},
                "yaws": {"1": math.pi / 2, "2": 0.0},
            },
        )
    )
    state.apply(sample("swarmd/s/1/relpose", {"node": 1, "t": T, "peers": [
        {"peer": 2, "x": 3.0, "y": 0.0, "z": 0.0, "yaw": -math.pi / 2,
         "cov": [0.1, 0, 0, 0.1, 0, 0.1], "updated": T}]}))  # fmt: skip
    estimate = state.nodes[1].estimates[2]
    assert state.estimate_in_world(1, estimate) == pytest.approx((1.0, 5.0))  # where 2 truly is
    assert state.estimate_in_world(7, estimate) is None  # no truth for that observer


def test_a_port_in_use_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    from swarmd.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["foxglove", "--port", str(port), "--duration", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"swarmd foxglove: error: cannot serve on 127.0.0.1:{port}")
    assert err.count("\n") == 1


def test_live_state_counts_what_it_cannot_read() -> None:
    state = LiveState("s")
    assert state.apply(sample("swarmd/s/1/range", b"{not json")) is None
    assert state.apply(sample("swarmd/s/1/health", {"node": 1, "t": T})) is None
    assert state.apply(sample("swarmd/s/1/relpose", [1, 2])) is None
    assert state.apply(sample("swarmd/other/1/range", b"{}")) is None  # another swarm: ignored
    assert state.rejected == {"range": 1, "health": 1, "relpose": 1}
    assert relpose_estimates({"t": T, "peer": 4, "x": 1, "y": 2}) == [
        Estimate(4, 1.0, 2.0, None, T)
    ]
    assert relpose_estimates({"peers": [{"peer": 300, "x": 1, "y": 2}, {"peer": 2, "x": 1}]}) == []


HEALTH = {
    "node": 1, "t": T, "uptime_s": 1.0, "frames_sent": 1, "frames_received": 1,
    "frames_processed": 1, "dropped": {}, "distances": 1, "late_tx": 0, "loop_lag_ms": 0.1,
    "backend": {"name": "zenoh", "state": "up", "tx_requested": 1, "tx_done": 1,
                "tx_failed": {}, "rx_frames": 1, "dropped": {}, "reconnects": 0, "detail": ""},
}  # fmt: skip


def test_what_a_rogue_publisher_sends_is_refused_and_the_views_go_on() -> None:
    """Keys that are not node addresses, NaN, and a node that stops tracking a peer."""
    import foxglove

    bridge = Bridge("s", foxglove.Context())
    state = bridge.state
    assert state.apply(sample("swarmd/s/1/health", HEALTH)) is not None
    for who in ("²", "0", "255", "0001", "+1"):  # "²".isdigit(), but int("²") raises
        bridge.handle(sample(f"swarmd/s/{who}/health", HEALTH))
        bridge.handle(sample(f"swarmd/s/{who}/alive", b""))
    assert sorted(state.nodes) == [1]
    nan = json.dumps({**HEALTH, "loop_lag_ms": float("nan")}).encode()  # "NaN": not JSON
    assert b"NaN" in nan
    assert state.apply(sample("swarmd/s/1/health", nan)) is None
    assert state.rejected == {"health": 1}
    state.apply(sample("swarmd/s/world/truth", {"node": "world", "t": T, "positions": {
        "1": [1.0, 2.0, 0.5], "²": [0.0, 0.0, 0.0], "7": [float("inf"), 0.0, 0.0]}}))  # fmt: skip
    assert state.truth == {}  # the whole sample refused: Infinity is not JSON either

    def relpose(*peers: int) -> dict[str, Any]:
        return {"node": 1, "t": T, "peers": [
            {"peer": p, "x": 1.0, "y": 0.0, "z": 0.0, "yaw": 0.0, "cov": [1, 0, 0, 1, 0, 1],
             "updated": T} for p in peers]}  # fmt: skip

    state.apply(sample("swarmd/s/1/relpose", relpose(2, 3)))
    state.apply(sample("swarmd/s/1/relpose", relpose(3)))  # 2 is no longer tracked
    assert sorted(state.nodes[1].estimates) == [3]
    assert bridge.failed == 0


@pytest.fixture(scope="module")
def bridge(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    tmp: Path = tmp_path_factory.mktemp("foxglove")
    with demo_swarm(SWARM, len(NODES), tmp) as endpoint:
        port = free_port()
        proc = swarmd("foxglove", "--connect", endpoint, "--swarm", SWARM, "--port", str(port))
        try:
            wait_port(port, 20.0, proc)
            yield port
        finally:
            assert stop(proc) == 0


def test_a_foxglove_client_sees_the_channels_and_decodes_every_message(bridge: int) -> None:
    with sync_client.connect(f"ws://127.0.0.1:{bridge}", subprotocols=SUBPROTOCOLS,
                             open_timeout=10, max_size=None) as ws:  # fmt: skip
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo"
        channels: dict[int, dict[str, Any]] = {}
        while not {c["topic"] for c in channels.values()} >= TOPICS:
            msg = json.loads(ws.recv(timeout=10))
            if msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        by_topic = {c["topic"]: c for c in channels.values()}
        scene = by_topic["/scene"]
        assert (scene["encoding"], scene["schemaName"]) == ("protobuf", "foxglove.SceneUpdate")
        scene_class = protobuf_class(scene["schema"], "foxglove.SceneUpdate")
        validators = {
            c["id"]: jsonschema.Draft202012Validator(json.loads(c["schema"]))
            for c in channels.values()
            if c["encoding"] == "json" and c.get("schema")
        }
        assert {c["topic"] for c in channels.values() if c["id"] in validators} >= TOPICS - {
            "/scene"
        }
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": cid} for i, cid in enumerate(channels)]}))  # fmt: skip
        sub_to_channel = dict(enumerate(channels))

        pairs: set[tuple[int, int]] = set()
        errors: list[float] = []
        health_nodes: set[int] = set()
        rates_nodes: set[int] = set()
        table_rows: list[dict[str, Any]] = []
        scene_nodes: dict[int, tuple[float, float, float]] = {}
        decoded = 0
        want = {(a, b) for a in NODES for b in NODES if a != b}
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and not (
            want <= pairs and set(NODES) <= health_nodes and set(NODES) <= rates_nodes
            and len(table_rows) == len(NODES) and set(NODES) <= set(scene_nodes)
        ):  # fmt: skip
            data = ws.recv(timeout=10)
            if isinstance(data, str):
                continue  # further advertisements, status
            opcode, sub_id, log_time = struct.unpack_from("<BIQ", data)
            assert opcode == 1
            assert abs(log_time / 1e9 - time.time()) < 60
            channel = channels[sub_to_channel[sub_id]]
            payload = data[13:]
            decoded += 1
            if channel["topic"] == "/scene":
                update = scene_class.FromString(payload)
                for entity in update.entities:
                    assert entity.frame_id == "world"
                    if entity.id.startswith("node/"):
                        p = entity.spheres[0].pose.position
                        scene_nodes[int(entity.id.split("/")[1])] = (p.x, p.y, p.z)
                        assert entity.texts[0].text == entity.id.split("/")[1]
                continue
            obj = json.loads(payload)
            if channel["id"] in validators:
                validators[channel["id"]].validate(obj)
            if channel["topic"] == "/range":
                pairs.add((obj["node"], obj["peer"]))
                assert obj["pair"] == f"{obj['node']}-{obj['peer']}"
                if obj["error_m"] is not None:
                    errors.append(abs(obj["error_m"]))
            elif channel["topic"] == "/health":
                health_nodes.add(obj["node"])
            elif channel["topic"] == "/rates":
                rates_nodes.add(obj["node"])
                assert obj["frames_sent_per_s"] > 5  # the default schedule sends ~16.7 Hz
            elif channel["topic"] == "/nodes":
                table_rows = obj["nodes"]
    assert want <= pairs, want - pairs
    assert set(NODES) <= health_nodes and set(NODES) <= rates_nodes
    assert [row["node"] for row in table_rows] == NODES
    assert all(row["alive"] and row["backend"] == "zenoh up" for row in table_rows), table_rows
    assert set(NODES) <= set(scene_nodes), scene_nodes
    # The scene puts every node where the truth (in the table) says it is.
    for row in table_rows:
        assert math.dist(row["position"], scene_nodes[row["node"]]) < 1.0
    assert len(errors) > 50 and max(errors) < 0.3, (len(errors), max(errors, default=None))
    assert decoded > 100
