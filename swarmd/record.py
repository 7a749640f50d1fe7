"""``swarmd record``: a swarm's zenoh traffic into an MCAP file, the robotics log format.

One MCAP channel per zenoh key (topic = the key, e.g. ``swarmd/demo/3/range``),
JSON messages (``message_encoding`` json) with the payload's JSON Schema from
:mod:`swarmd.api` (``schema_encoding`` jsonschema, schema name ``swarmd.<leaf>``). Each
message's ``log_time`` is its arrival at the recorder, ``publish_time`` the payload's
own ``t``. Payloads that do not validate are counted and left out, so every message
of a channel matches its schema.

With ``--frames`` the virtual medium's air traffic is recorded too, decoded into one
message per transmission on ``swarmd/<swarm>/frames`` (schema ``swarmd.frame``,
:class:`FramePayload`): a delivery-trace record (``t``, ``src``, ``seq``, ``tx_ts``,
``rx``, ``rx_t``: the format ``swarmd replay`` reads) plus the frame's bytes, so that
``swarmd replay --format mcap`` re-runs the protocols on them. :func:`frames_from_air`
is the only code that knows the medium's wire format.

zenoh callbacks only put samples on a queue; one writer thread decodes, validates and
writes, so a slow disk never stalls zenoh. SIGINT/SIGTERM (or ``--duration``) stop
the subscriptions, drain the queue and finish the file (summary and index written).
"""

from __future__ import annotations

import base64
import json
import queue
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TextIO

from pydantic import BaseModel, ConfigDict, Field

from swarmd import __version__
from swarmd.api import PAYLOADS, node_address, parse_json
from swarmd.observe import Sample, observe, parse_key
from swarmd.trace import MCAP_FRAME_SCHEMA

#: MCAP profile: none of the ROS ones (JSON with JSON Schemas needs no profile).
PROFILE = ""
#: Where, under ``swarmd/<swarm>/world/``, the world publishes air messages.
AIR_KEY = "medium/air"


class FramePayload(BaseModel):
    """One transmission on the virtual medium, as the ``swarmd/<swarm>/frames`` channel holds it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    t: float = Field(
        description="Unix time the frame went on air, s: its air message's arrival at the "
        "recorder minus the age the world stamped on it"
    )
    src: int = Field(description="sender address, 1..254", ge=1, le=254)
    seq: int = Field(description="the frame's sequence number (from its header)", ge=1)
    tx_ts: int = Field(description="TX timestamp, 40-bit DW3000 ticks of the sender's clock")
    rx: dict[str, int] = Field(
        description="receiver address -> RX timestamp in its own clock (40-bit ticks); "
        "a node missing here did not receive the frame"
    )
    rx_t: dict[str, float] = Field(
        description="receiver address -> Unix time it got the frame, s: estimated by the "
        "air message's arrival at the recorder (the nodes get it through the same router)"
    )
    frame: str = Field(description="the frame's bytes, base64")


def frames_from_air(bundle: bytes, received_ns: int) -> list[FramePayload]:
    """The transmissions in one air bundle; raises ``ValueError`` (with a reason) if malformed.

    Air messages whose request failed (late, busy, ...) put nothing on air and are
    skipped; so are frames that are not swarmd ranging messages (their ``seq`` is
    unknown, and no node could use them).
    """
    from swarmd.backends.medium_wire import MediumDecodeError, decode_bundle
    from swarmd.mac.wire import DecodeError, decode

    try:
        messages = decode_bundle(bundle)
    except MediumDecodeError as exc:
        raise ValueError(f"medium:{exc.reason}") from exc
    out = []
    arrived = received_ns / 1e9
    for air in messages:
        if air.status != "ok" or air.tx_ts is None:
            continue
        try:
            seq = decode(air.frame).seq
        except DecodeError:
            continue
        out.append(
            FramePayload(
                t=(received_ns - air.age_us * 1000) / 1e9,
                src=air.src,
                seq=seq,
                tx_ts=air.tx_ts,
                rx={str(d.addr): d.rx_ts for d in air.deliveries},
                rx_t={str(d.addr): arrived for d in air.deliveries},
                frame=base64.b64encode(air.frame).decode("ascii"),
            )
        )
    return out


@dataclass
class RecordStats:
    """What a recording holds, for the closing line and the tests."""

    messages: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    #: Samples left out, by reason (``<leaf>:invalid``, ``medium:<reason>``, ...).
    dropped: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1


class Recorder:
    """Writes samples of one swarm to an MCAP stream on its own thread.

    :meth:`submit` may be called from any thread and never blocks; :meth:`close`
    writes what is queued and finishes the file.
    """

    def __init__(
        self,
        out: str | Path | IO[bytes],
        swarm: str,
        *,
        metadata: dict[str, str] | None = None,
    ) -> None:
        from mcap.writer import Writer

        self.swarm = swarm
        self.stats = RecordStats()
        # Closed by close(), which also finishes the file: no context manager fits here.
        self._stream: IO[bytes] = (
            Path(out).open("wb") if isinstance(out, str | Path) else out  # noqa: SIM115
        )
        self._owns_stream = isinstance(out, str | Path)
        self._writer = Writer(self._stream)
        self._writer.start(profile=PROFILE, library=f"swarmd {__version__}")
        self._writer.add_metadata("swarmd", {"swarm": swarm, "version": __version__,
                                             **(metadata or {})})  # fmt: skip
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._queue: queue.SimpleQueue[Sample | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="swarmd-record", daemon=True)
        self._closed = False
        self._thread.start()

    def submit(self, sample: Sample) -> None:
        """Queue a sample (any thread, never blocks)."""
        self._queue.put(sample)

    def close(self) -> RecordStats:
        """Write what is queued, finish the file (summary, index) and close it."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join()
            self._writer.finish()  # type: ignore[no-untyped-call]
            if self._owns_stream:
                self._stream.close()
        return self.stats

    # -- the writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        while (sample := self._queue.get()) is not None:
            try:
                self._write(sample)
            except Exception as exc:  # a bug must not silently stop the recording
                self.stats.drop(f"error:{type(exc).__name__}")

    def _schema(self, leaf: str) -> int:
        """The schema id of a leaf (registered once); 0 (schemaless) for leaves without one."""
        sid = self._schemas.get(leaf)
        if sid is None:
            model = FramePayload if leaf == "frames" else PAYLOADS.get(leaf)
            if model is None:
                sid = 0
            else:
                name = MCAP_FRAME_SCHEMA if leaf == "frames" else f"swarmd.{leaf}"
                data = json.dumps(model.model_json_schema()).encode()
                sid = self._writer.register_schema(name, "jsonschema", data)
            self._schemas[leaf] = sid
        return sid

    def _channel(self, topic: str, leaf: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", self._schema(leaf))
            self._channels[topic] = cid
        return cid

    def _add(self, topic: str, leaf: str, data: bytes, log_ns: int, publish_ns: int) -> None:
        self._sequence += 1
        self._writer.add_message(self._channel(topic, leaf), log_time=log_ns, data=data,
                                 publish_time=publish_ns, sequence=self._sequence)  # fmt: skip
        self.stats.messages[topic] = self.stats.messages.get(topic, 0) + 1

    def _write(self, sample: Sample) -> None:
        parsed = parse_key(sample.key, self.swarm)
        if parsed is None or sample.deleted:
            return
        who, leaf = parsed
        if who == "world" and leaf.startswith(AIR_KEY):
            self._write_frames(sample)
            return
        if leaf == "alive":
            return
        try:
            obj = parse_json(sample.payload)  # NaN and Infinity are not JSON: refused
            if not isinstance(obj, dict):
                raise ValueError("not a JSON object")
            if who != "world" and node_address(who) != obj.get("node"):
                raise ValueError("the key's node is not the payload's")
            model = PAYLOADS.get(leaf)
            if model is not None:
                model.model_validate(obj)
        except ValueError:  # JSONDecodeError and ValidationError are ValueErrors
            self.stats.drop(f"{leaf}:invalid")
            return
        t = obj.get("t")
        publish_ns = sample.received_ns
        if isinstance(t, int | float) and 0 <= t < 2**33:  # MCAP times are u64 ns
            publish_ns = int(t * 1e9)
        self._add(sample.key, leaf, sample.payload, sample.received_ns, publish_ns)

    def _write_frames(self, sample: Sample) -> None:
        try:
            frames = frames_from_air(sample.payload, sample.received_ns)
        except ValueError as exc:
            self.stats.drop(str(exc))
            return
        topic = f"swarmd/{self.swarm}/frames"
        for frame in frames:
            data = frame.model_dump_json().encode()
            self._add(topic, "frames", data, sample.received_ns, int(frame.t * 1e9))
            self.stats.frames += 1


def record_keys(swarm: str, frames: bool) -> list[str]:
    """The key expressions beyond the node and world leaves: the air traffic with ``frames``."""
    return [f"swarmd/{swarm}/world/{AIR_KEY}/**"] if frames else []


def run_record(
    connect: Sequence[str],
    out_path: Path,
    *,
    swarm: str,
    frames: bool,
    duration_s: float | None,
    out: TextIO,
    extra: dict[str, Any] | None = None,
) -> int:
    """Record until SIGINT/SIGTERM or ``duration_s``; the file is complete either way."""
    recorder = Recorder(out_path, swarm, metadata={"connect": ",".join(connect),
                                                   "frames": str(frames).lower()})  # fmt: skip

    def ready() -> None:
        out.write(f"swarmd record: recording swarm {swarm!r} from {', '.join(connect)} "
                  f"into {out_path} (Ctrl-C stops)\n")  # fmt: skip
        out.flush()

    try:
        seconds = observe(connect, swarm, recorder.submit, extra_keys=record_keys(swarm, frames),
                          liveliness=False, duration_s=duration_s, extra=extra,
                          on_ready=ready, announce="swarmd record")  # fmt: skip
    finally:
        stats = recorder.close()
    total = sum(stats.messages.values())
    dropped = f", left out {stats.dropped}" if stats.dropped else ""
    out.write(f"swarmd record: wrote {out_path}: {total} messages on {len(stats.messages)} "
              f"channels ({stats.frames} frames) in {seconds:.1f} s{dropped}\n")  # fmt: skip
    return 0
