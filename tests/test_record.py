"""``swarmd record`` and ``swarmd replay --format mcap``.

In process: the air-bundle decoding, the MCAP layout (one channel per key, JSON
Schemas, a complete summary), invalid payloads left out, and the mcap trace reader's
errors. End to end: ``swarmd record --frames`` on a running ``swarmd demo``, stopped
by SIGINT and by SIGTERM with complete files, and the recorded frames replayed by
``swarmd replay --format mcap`` into the distances the nodes themselves published.
"""

from __future__ import annotations

import base64
import io
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from swarmd.api import json_schemas
from swarmd.backends.medium_wire import encode_air
from swarmd.mac import wire
from swarmd.mac.message import RangingMessage
from swarmd.observe import Sample
from swarmd.record import FramePayload, Recorder, frames_from_air
from swarmd.trace import TraceError, read_mcap
from tests.demo_swarm import demo_swarm, stop, swarmd, wait_ranging

jsonschema = pytest.importorskip("jsonschema")

SWARM = "rec"
NODES = [1, 2, 3, 4]


def frame(src: int, seq: int) -> bytes:
    return wire.encode(RangingMessage(src=src, seq=seq))


def air_bundle(*messages: bytes) -> bytes:
    return b"".join(messages)


def test_frames_from_air_keeps_the_transmissions_that_went_on_air() -> None:
    bundle = air_bundle(
        encode_air(1, 7, "ok", tx_ts=1000, frame=frame(1, 5),
                   deliveries=[(2, 2000, -80.0, -81.0), (3, 3000, None, None)], age_us=2500),
        encode_air(2, 8, "late", age_us=10),  # refused: never on air
        encode_air(3, 9, "ok", tx_ts=5, frame=b"\xff\x00", deliveries=[(1, 6, None, None)]),
        encode_air(4, 1, "ok", tx_ts=(1 << 40) - 1, frame=frame(4, 1)),  # heard by nobody
    )  # fmt: skip
    received_ns = 1_765_600_000_000_000_000
    rows = frames_from_air(bundle, received_ns)
    assert [(r.src, r.seq, r.tx_ts) for r in rows] == [(1, 5, 1000), (4, 1, (1 << 40) - 1)]
    first = rows[0]
    assert first.rx == {"2": 2000, "3": 3000}
    assert first.t == pytest.approx(1_765_600_000.0 - 0.0025)
    assert first.rx_t == {"2": 1_765_600_000.0, "3": 1_765_600_000.0}
    assert base64.b64decode(first.frame) == frame(1, 5)
    assert rows[1].rx == {}
    with pytest.raises(ValueError, match="medium:truncated"):
        frames_from_air(bundle[:-3], received_ns)


def _payload(leaf: str, node: int, t: float) -> bytes:
    if leaf == "range":
        body: dict[str, Any] = {"node": node, "t": t, "peer": 3 - node, "distance_m": 2.0,
                                "kind": "regular", "seq": 1, "tof_ticks": 426}  # fmt: skip
    else:
        body = {"node": "world", "t": t, "positions": {"1": [0, 0, 0], "2": [2, 0, 0]}}
    return json.dumps(body).encode()


def test_one_channel_per_key_with_the_payloads_json_schemas() -> None:
    stream = io.BytesIO()
    recorder = Recorder(stream, "s", metadata={"connect": "tcp/127.0.0.1:7447"})
    t = 1_765_600_000.0
    ns = int(t * 1e9)
    samples = [
        Sample("swarmd/s/world/truth", _payload("truth", 0, t), False, ns),
        Sample("swarmd/s/1/range", _payload("range", 1, t + 0.1), False, ns + 1),
        Sample("swarmd/s/2/range", _payload("range", 2, t + 0.2), False, ns + 2),
        Sample("swarmd/s/2/range", b'{"node": 2, "t": 1.0}', False, ns + 3),  # invalid
        Sample("swarmd/s/2/range", b"not json", False, ns + 4),
        Sample("swarmd/s/1/relpose", b'{"node": 1, "t": 1.0, "peers": []}', False, ns + 5),
        Sample("swarmd/other/1/range", _payload("range", 1, t), False, ns + 6),  # another swarm
        # NaN is not JSON (a browser or another MCAP reader refuses it), and a sample must be
        # filed under its own node: both refused.
        Sample("swarmd/s/1/range", _payload("range", 1, t).replace(b"2.0", b"NaN"), False, ns),
        Sample("swarmd/s/3/range", _payload("range", 1, t), False, ns),
        Sample("swarmd/s/foo/range", _payload("range", 1, t), False, ns),
        Sample("swarmd/s/world/medium/air", encode_air(1, 1, "ok", tx_ts=9, frame=frame(1, 1),
                                                       deliveries=[(2, 10, None, None)]),
               False, ns + 7),
    ]  # fmt: skip
    for sample in samples:
        recorder.submit(sample)
    stats = recorder.close()
    assert stats.dropped == {"range:invalid": 5}
    assert stats.frames == 1
    reader = make_reader(io.BytesIO(stream.getvalue()))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"swarmd/s/world/truth", "swarmd/s/1/range", "swarmd/s/2/range",
                           "swarmd/s/1/relpose", "swarmd/s/frames"}  # fmt: skip
    counts = summary.statistics.channel_message_counts
    assert {t: counts[c.id] for t, c in topics.items()} == {
        "swarmd/s/world/truth": 1, "swarmd/s/1/range": 1, "swarmd/s/2/range": 1,
        "swarmd/s/1/relpose": 1, "swarmd/s/frames": 1,
    }  # fmt: skip
    schemas = summary.schemas
    assert topics["swarmd/s/1/relpose"].schema_id != 0  # relpose has its schema
    assert topics["swarmd/s/1/range"].schema_id == topics["swarmd/s/2/range"].schema_id
    expected = json_schemas() | {"frame": FramePayload.model_json_schema()}
    for channel in topics.values():
        assert channel.message_encoding == "json"
        if channel.schema_id:
            schema = schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == expected[schema.name.removeprefix("swarmd.")]
    for schema, channel, message in reader.iter_messages():
        obj = json.loads(message.data)
        if schema is not None:
            jsonschema.validate(obj, json.loads(schema.data))
        if channel.topic.endswith("/range"):
            assert message.publish_time == int(obj["t"] * 1e9)
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata["swarmd"]["swarm"] == "s"


def _recording(tmp_path: Path, rows: list[dict[str, Any]], truth: bool = True) -> Path:
    """An MCAP file with the given frames-channel rows (as JSON) and two truth samples."""
    from mcap.writer import Writer

    path = tmp_path / "run.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        frames = writer.register_channel(
            "swarmd/s/frames", "json", writer.register_schema("swarmd.frame", "jsonschema", b"{}")
        )
        world = writer.register_channel(
            "swarmd/s/world/truth", "json",
            writer.register_schema("swarmd.truth", "jsonschema", b"{}"),
        )  # fmt: skip
        if truth:
            for t, x in ((0.0, 2.0), (1.0, 4.0)):
                body = {"node": "world", "t": t, "positions": {"1": [0, 0, 0], "2": [x, 0, 0]}}
                data = json.dumps(body).encode()
                writer.add_message(world, log_time=1, publish_time=1, data=data)
        for row in rows:
            writer.add_message(frames, log_time=2, publish_time=2, data=json.dumps(row).encode())
        writer.finish()
    return path


def _row(t: float, src: int, seq: int, **kw: Any) -> dict[str, Any]:
    return {"t": t, "src": src, "seq": seq, "tx_ts": 100 * seq, "rx": {"2" if src == 1 else "1": 7},
            "frame": "AA==", **kw}  # fmt: skip


def test_read_mcap_sorts_by_time_and_interpolates_the_truth(tmp_path: Path) -> None:
    path = _recording(tmp_path, [_row(0.5, 1, 2), _row(0.25, 2, 1), _row(0.75, 2, 2)])
    records = read_mcap(path)
    assert [(r.t, r.src, r.seq) for r in records] == [(0.25, 2, 1), (0.5, 1, 2), (0.75, 2, 2)]
    # Node 2 moves from x = 2 to x = 4 between t = 0 and 1: 3 m at t = 0.5.
    assert records[1].truth == {2: pytest.approx(3.0)}
    assert records[0].truth == {1: pytest.approx(2.5)}


def test_read_mcap_rejects_bad_recordings_with_a_reason(tmp_path: Path) -> None:
    with pytest.raises(TraceError, match="no frames channel"):
        read_mcap(_recording(tmp_path, []))
    with pytest.raises(TraceError, match="frames message 2: seq: 0 < 1"):
        read_mcap(_recording(tmp_path, [_row(0.1, 1, 1), _row(0.2, 1, 0)]))
    with pytest.raises(TraceError, match="frames message 1: frame: missing"):
        read_mcap(_recording(tmp_path, [{k: v for k, v in _row(0.1, 1, 1).items()
                                         if k != "frame"}]))  # fmt: skip
    with pytest.raises(TraceError, match="frames record 2: seq: 1 of node 1 does not increase"):
        read_mcap(_recording(tmp_path, [_row(0.1, 1, 5), _row(0.2, 1, 1)]))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(TraceError, match=r"^not an MCAP file$"):
        read_mcap(junk)
    # What a recorder killed by SIGKILL leaves: the start of a file, no summary.
    whole = _recording(tmp_path, [_row(0.1 * i, 1, i) for i in range(1, 200)]).read_bytes()
    junk.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(TraceError, match="not a complete MCAP file"):
        read_mcap(junk)


# -- end to end ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    """Two recordings of one running swarm: with frames (stopped by SIGINT), without (SIGTERM)."""
    tmp = tmp_path_factory.mktemp("record")
    paths = {"frames": tmp / "frames.mcap", "plain": tmp / "plain.mcap"}
    with demo_swarm(SWARM, len(NODES), tmp) as endpoint:
        procs = {
            "frames": swarmd("record", "--connect", endpoint, "--swarm", SWARM, "--frames",
                             "--out", str(paths["frames"]), stdout=subprocess.PIPE),
            "plain": swarmd("record", "--connect", endpoint, "--swarm", SWARM,
                            "--out", str(paths["plain"]), stdout=subprocess.PIPE),
        }  # fmt: skip
        try:
            wait_ranging(endpoint, SWARM, NODES)
            time.sleep(3.0)
            assert all(proc.poll() is None for proc in procs.values())
        finally:
            codes = {"frames": stop(procs["frames"], signal.SIGINT),
                     "plain": stop(procs["plain"], signal.SIGTERM)}  # fmt: skip
    assert codes == {"frames": 0, "plain": 0}
    for proc in procs.values():
        assert proc.stdout is not None
        assert b"swarmd record: wrote" in proc.stdout.read()
    yield paths


def test_recordings_stopped_by_a_signal_are_complete(recordings: dict[str, Path]) -> None:
    for name, path in recordings.items():
        with path.open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None, name
            counts = summary.statistics.channel_message_counts
            topics = {c.topic: counts.get(c.id, 0) for c in summary.channels.values()}
        for node in NODES:
            for leaf in ("range", "health", "neighbors"):
                assert topics.get(f"swarmd/{SWARM}/{node}/{leaf}", 0) > 0, (name, node, leaf)
        assert topics[f"swarmd/{SWARM}/world/truth"] > 0
        assert (f"swarmd/{SWARM}/frames" in topics) == (name == "frames"), name


def test_replay_of_the_recorded_frames_gives_the_nodes_own_distances(
    recordings: dict[str, Path],
) -> None:
    path = recordings["frames"]
    live: dict[tuple[int, int, int, str], float] = {}
    with path.open("rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.topic.endswith("/range"):
                r = json.loads(message.data)
                live[(r["node"], r["peer"], r["seq"], r["kind"])] = r["distance_m"]
    done = subprocess.run(
        [sys.executable, "-m", "swarmd", "replay", "--format", "mcap", str(path), "--summary",
         str(path.with_suffix(".json"))],
        capture_output=True, check=True, timeout=120,
    )  # fmt: skip
    replayed = {}
    for line in done.stdout.decode().splitlines():
        d = json.loads(line)
        replayed[(d["node"], d["peer"], d["seq"], d["kind"])] = d["distance_m"]
    pairs = {(a, b) for a, b, _, _ in replayed}
    assert pairs == {(a, b) for a in NODES for b in NODES if a != b}
    # The same protocol on the same radio events: many distances come out identical (75 % at
    # 8 nodes, 60 % on a loaded machine; the rest differ where the recorder's arrival time
    # only approximates when a node processed a frame). A replay of the wrong stamps would
    # match none.
    same = [k for k in live if k in replayed and abs(live[k] - replayed[k]) < 1e-6]
    assert len(same) >= 0.4 * len(live), (len(same), len(live))
    summary = json.loads(path.with_suffix(".json").read_text())
    for pair, stats in summary["pairs"].items():
        assert stats["error_m"]["max_abs"] < 0.3, (pair, stats["error_m"])
