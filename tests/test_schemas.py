"""The committed JSON Schemas: up to date, and usable by a consumer that has only the files."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from pydantic import BaseModel

from swarmd import api
from swarmd.schemas import check_schemas, expected_files, write_schemas

SCHEMAS = Path(__file__).resolve().parent.parent / "docs" / "schemas"

BACKEND = api.BackendHealthPayload(
    name="zenoh", state="up", tx_requested=120, tx_done=119, tx_failed={"late": 1},
    rx_frames=340, dropped={}, reconnects=0, detail="medium swarmd/demo/world/medium",
)  # fmt: skip

SAMPLES: dict[str, BaseModel] = {
    "range": api.RangePayload(
        node=2, t=1765600000.25, peer=1, distance_m=3.0966, kind="regular", seq=3, tof_ticks=660
    ),
    "neighbors": api.NeighborsPayload(
        node=2,
        t=1765600001.0,
        neighbors=[
            api.NeighborEntry(
                peer=1,
                last_heard=1765600000.9,
                frames_received=20,
                distances=18,
                period_s=0.05,
                distance_m=3.1,
            ),
            api.NeighborEntry(
                peer=3,
                last_heard=None,
                frames_received=0,
                distances=0,
                period_s=0.0,
                distance_m=None,
            ),
        ],
    ),
    "health": api.HealthPayload(
        node=2,
        t=1765600001.0,
        uptime_s=12.5,
        frames_sent=250,
        frames_received=480,
        frames_processed=478,
        dropped={"duplicate": 2},
        distances=470,
        late_tx=0,
        backend=BACKEND,
        loop_lag_ms=0.4,
    ),
    "relpose": api.RelposePayload(
        node=2,
        t=1765600001.0,
        peers=[
            api.RelposeEntry(
                peer=1,
                x=1.52,
                y=-0.31,
                z=0.0,
                yaw=0.42,
                cov=(0.012, 0.001, 0.0, 0.015, 0.0, 0.004),
                updated=None,
            )
        ],
    ),
    "tdma": api.TdmaPayload(
        node=2,
        t=1765600001.0,
        frame=14,
        n_slots=12,
        slot_s=0.01,
        guard_s=0.0002,
        frame_s=0.24,
        send_slots=[2, 9],
        candidate_slots=[],
        converged=True,
        root=1,
        late_tx=0,
        neighbors=[api.TdmaNeighborEntry(peer=1, send_slots=[1, 10], candidate_slots=[])],
    ),
    "status": api.StatusPayload(
        node=2,
        t=1765600001.0,
        version="0.1.0",
        uptime_s=12.5,
        config={"swarm": "demo", "node": {"address": 2}},
        counters={"frames_sent": 250},
    ),
    "truth": api.TruthPayload(
        t=1765600001.0, node="world", positions={"1": (0.0, 0.0, 1.0), "2": (3.0, 0.5, 1.0)}
    ),
    "world_stats": api.WorldStatsPayload(
        t=1765600001.0,
        node="world",
        version="0.1.0",
        uptime_s=30.0,
        members=[1, 2],
        counters={"requests": 1000, "transmitted": 998, "late": 2, "deliveries": 995},
        losses={"half-duplex": 0, "collision": 1, "per": 2, "random-loss": 0},
        malformed={},
    ),
}


def _schema(leaf: str) -> dict[str, Any]:
    """What a dashboard does: read the file, nothing from swarmd."""
    schema: dict[str, Any] = json.loads((SCHEMAS / f"{leaf}.json").read_text())
    return schema


def _validator(leaf: str) -> jsonschema.protocols.Validator:
    schema = _schema(leaf)
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def test_committed_schemas_are_current() -> None:
    assert check_schemas(SCHEMAS) == [], "run `swarmd schemas` (swarmd.schemas.write_schemas)"
    committed = sorted(p.name for p in SCHEMAS.glob("*.json"))
    assert committed == sorted(expected_files()), "a schema file without a payload model"


def test_every_payload_has_a_sample() -> None:
    assert set(SAMPLES) == set(api.PAYLOADS)


def test_write_then_check(tmp_path: Path) -> None:
    written = write_schemas(tmp_path / "schemas")
    assert [p.name for p in written] == sorted(f"{leaf}.json" for leaf in api.PAYLOADS)
    assert check_schemas(tmp_path / "schemas") == []
    text = written[0].read_text()
    assert (
        text.endswith("}\n")
        and text == json.dumps(json.loads(text), indent=2, sort_keys=True) + "\n"
    )
    (tmp_path / "schemas" / "range.json").write_text("{}\n")
    (tmp_path / "schemas" / "truth.json").unlink()
    assert check_schemas(tmp_path / "schemas") == ["range.json", "truth.json"]


@pytest.mark.parametrize("leaf", sorted(SAMPLES))
def test_samples_validate(leaf: str) -> None:
    payload = json.loads(SAMPLES[leaf].model_dump_json())
    _validator(leaf).validate(payload)


@pytest.mark.parametrize("leaf", ["range", "neighbors", "health", "status"])
def test_missing_node_fails(leaf: str) -> None:
    payload = json.loads(SAMPLES[leaf].model_dump_json())
    del payload["node"]
    with pytest.raises(jsonschema.ValidationError, match="'node' is a required property"):
        _validator(leaf).validate(payload)


@pytest.mark.parametrize(
    ("leaf", "field", "value"),
    [
        ("range", "kind", "guessed"),
        ("range", "distance_m", "3.1"),
        ("range", "peer", 0),
        ("range", "peer", 255),
        ("health", "backend", {"name": "zenoh", "state": "sleepy"}),
        ("truth", "node", 3),
        ("truth", "positions", {"1": [0.0, 1.0]}),
        ("neighbors", "neighbors", [{"peer": 1}]),
    ],
)
def test_wrong_values_fail(leaf: str, field: str, value: Any) -> None:
    payload = json.loads(SAMPLES[leaf].model_dump_json())
    payload[field] = value
    with pytest.raises(jsonschema.ValidationError):
        _validator(leaf).validate(payload)


@pytest.mark.parametrize("leaf", sorted(SAMPLES))
def test_unknown_fields_fail(leaf: str) -> None:
    payload = json.loads(SAMPLES[leaf].model_dump_json())
    payload["surprise"] = 1
    with pytest.raises(jsonschema.ValidationError, match="Additional properties"):
        _validator(leaf).validate(payload)


def test_examples_in_the_api_doc_validate() -> None:
    """docs/zenoh-api.md shows one example per payload; each must be valid against its schema."""
    doc = (SCHEMAS.parent / "zenoh-api.md").read_text()
    examples = re.findall(r"<!-- example: (\w+) -->\n```json\n(.*?)\n```", doc, re.S)
    assert sorted(leaf for leaf, _ in examples) == sorted(api.PAYLOADS)
    for leaf, text in examples:
        _validator(leaf).validate(json.loads(text))
