"""The public zenoh API: key expressions and payload models (a contract; see docs/zenoh-api.md).

Every payload is JSON (``application/json``) and carries ``node`` and ``t``
(Unix time, s). The models here are the single source of the JSON Schemas in
``docs/schemas/`` (``swarmd schemas`` regenerates them; a test keeps them equal),
so dashboards need nothing from swarmd but those schemas.

Key space, for swarm ``<swarm>`` and node ``<node>`` (its decimal address):

=====================================  ===========================================
``swarmd/<swarm>/<node>/range``        every distance as it is computed
``swarmd/<swarm>/<node>/neighbors``    about once a second
``swarmd/<swarm>/<node>/relpose``      EKF estimates per peer (estimation enabled)
``swarmd/<swarm>/<node>/tdma``         own slots and schedule view (TDMA enabled)
``swarmd/<swarm>/<node>/health``       about once a second
``swarmd/<swarm>/<node>/alive``        liveliness token
``swarmd/<swarm>/<node>/status``       queryable: config summary, uptime, counters
``swarmd/<swarm>/world/truth``         ground truth of a virtual world, ~10 Hz
``swarmd/<swarm>/world/medium/**``     the virtual radio medium's own traffic
=====================================  ===========================================
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

PREFIX = "swarmd"


def key(swarm: str, node: int | str, leaf: str) -> str:
    """``swarmd/<swarm>/<node>/<leaf>``."""
    return f"{PREFIX}/{swarm}/{node}/{leaf}"


def world_key(swarm: str, leaf: str) -> str:
    """``swarmd/<swarm>/world/<leaf>``."""
    return f"{PREFIX}/{swarm}/world/{leaf}"


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    #: Publishing node's address (``"world"`` for the world process).
    node: int | Literal["world"]
    #: Unix time of the sample, s.
    t: float


class RangePayload(_Payload):
    """``swarmd/<swarm>/<node>/range``: one distance, as soon as it is computed."""

    peer: int = Field(ge=1, le=254)
    distance_m: float
    kind: Literal["regular", "compensatory"]
    #: Sequence number of the peer's message whose reception completed it.
    seq: int = Field(ge=1)
    #: Time of flight in DW3000 ticks (15.65 ps), after antenna-delay correction.
    tof_ticks: int


class NeighborEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    peer: int = Field(ge=1, le=254)
    #: Unix time the peer was last heard.
    last_heard: float | None
    frames_received: int = Field(ge=0)
    distances: int = Field(ge=0)
    #: The peer's observed transmission period, s.
    period_s: float
    #: The last distance to the peer, m.
    distance_m: float | None


class NeighborsPayload(_Payload):
    """``swarmd/<swarm>/<node>/neighbors``: the node's neighbour table, about once a second."""

    neighbors: list[NeighborEntry]


class BackendHealthPayload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    state: Literal["up", "down", "connecting"]
    tx_requested: int
    tx_done: int
    tx_failed: dict[str, int]
    rx_frames: int
    dropped: dict[str, int]
    reconnects: int
    detail: str


class HealthPayload(_Payload):
    """``swarmd/<swarm>/<node>/health``: counters, about once a second."""

    uptime_s: float
    frames_sent: int
    frames_received: int
    #: Frames processed by the ranging core (the rest are in ``dropped``).
    frames_processed: int
    #: Received frames not processed, by reason (malformed:<reason>, duplicate, ...).
    dropped: dict[str, int]
    distances: int
    #: Transmissions started more than 5 ms after their deadline.
    late_tx: int
    backend: BackendHealthPayload
    #: Event-loop lag over the last interval, ms.
    loop_lag_ms: float


class StatusPayload(_Payload):
    """Reply of the ``swarmd/<swarm>/<node>/status`` queryable."""

    version: str
    uptime_s: float
    config: dict[str, Any]
    counters: dict[str, Any]


class TruthPayload(_Payload):
    """``swarmd/<swarm>/world/truth``: positions of every node in a virtual world, m."""

    node: Literal["world"] = "world"
    positions: dict[str, tuple[float, float, float]]


#: Payload model per key leaf, for schema generation and validation.
PAYLOADS: dict[str, type[_Payload]] = {
    "range": RangePayload,
    "neighbors": NeighborsPayload,
    "health": HealthPayload,
    "status": StatusPayload,
    "truth": TruthPayload,
}


def json_schemas() -> dict[str, dict[str, Any]]:
    """The JSON Schema of every payload, by leaf name."""
    return {name: model.model_json_schema() for name, model in PAYLOADS.items()}
