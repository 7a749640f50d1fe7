"""The public zenoh API: key expressions and payload models (a contract; see docs/zenoh-api.md).

Every payload is JSON (``application/json``) and carries ``node`` and ``t``
(Unix time, s). The models here are the single source of the JSON Schemas in
``docs/schemas/`` (``swarmd schemas`` regenerates them; a test keeps them equal),
so dashboards need nothing from swarmd but those schemas.

Key space, for swarm ``<swarm>`` and node ``<node>`` (its decimal address):

=======================================  ===========================================
``swarmd/<swarm>/<node>/range``          every distance as it is computed
``swarmd/<swarm>/<node>/neighbors``      about once a second
``swarmd/<swarm>/<node>/relpose``        EKF estimates per peer (estimation enabled)
``swarmd/<swarm>/<node>/tdma``           own slots and schedule view (TDMA enabled)
``swarmd/<swarm>/<node>/health``         about once a second
``swarmd/<swarm>/<node>/alive``          liveliness token
``swarmd/<swarm>/<node>/status``         queryable: config summary, uptime, counters
``swarmd/<swarm>/world/truth``           ground truth of a virtual world, ~10 Hz
``swarmd/<swarm>/world/stats``           queryable: the world's counters
``swarmd/<swarm>/world/alive``           liveliness token of the world process
``swarmd/<swarm>/world/medium/**``       the virtual radio medium's own traffic
``swarmd/<swarm>/world/control/clock``   queryable: fault injection (off by default)
=======================================  ===========================================
"""

from __future__ import annotations

import json
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

PREFIX = "swarmd"


def key(swarm: str, node: int | str, leaf: str) -> str:
    """``swarmd/<swarm>/<node>/<leaf>``."""
    return f"{PREFIX}/{swarm}/{node}/{leaf}"


def world_key(swarm: str, leaf: str) -> str:
    """``swarmd/<swarm>/world/<leaf>``."""
    return f"{PREFIX}/{swarm}/world/{leaf}"


_P = TypeVar("_P", bound=BaseModel)


def _not_a_number(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def parse_json(data: bytes | str) -> Any:
    """JSON as RFC 8259 defines it: the NaN and Infinity that Python (and pydantic) accept
    are refused, because a browser's ``JSON.parse`` refuses the whole message for them."""
    return json.loads(data, parse_constant=_not_a_number)


def parse_payload(model: type[_P], data: bytes | str) -> _P:
    """A received sample validated against its payload model (ValueError if it is not one).

    What every reader of the API uses, so that what it shows or records is what the
    schemas say: a ``NaN`` from a rogue publisher is refused like any other bad value.
    """
    return model.model_validate(parse_json(data))


def node_address(segment: str) -> int | None:
    """The node address a key's ``<node>`` segment names (1..254, in ASCII digits), or None.

    ``str.isdigit`` is not enough: it holds for "²", which ``int`` refuses.
    """
    if 1 <= len(segment) <= 3 and segment.isascii() and segment.isdigit():
        address = int(segment)
        if 1 <= address <= 254:
            return address
    return None


def _f(description: str, **kw: Any) -> Any:
    """A field with its description (units included): it reaches the JSON Schemas."""
    return Field(description=description, **kw)


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    t: float = _f("Unix time of the sample, s")


class _NodePayload(_Payload):
    node: int = _f("address of the publishing node, 1..254", ge=1, le=254)


class RangePayload(_NodePayload):
    """``swarmd/<swarm>/<node>/range``: one distance, as soon as it is computed."""

    peer: int = _f("the neighbour ranged with, 1..254", ge=1, le=254)
    distance_m: float = _f("distance, m")
    kind: Literal["regular", "compensatory", "onboard"] = _f(
        "regular: send-receive-send; compensatory: receive-send-receive (SRv2); onboard: "
        "computed by the radio's own ranging (a Crazyflie in onboard mode), without seq "
        "and tof_ticks"
    )
    seq: int | None = _f(
        "sequence number of the peer's message whose reception completed it (null: onboard)",
        ge=1,
    )
    tof_ticks: int | None = _f(
        "time of flight, DW3000 ticks of 15.65 ps, after antenna-delay correction (null: onboard)"
    )


class NeighborEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    peer: int = _f("neighbour address", ge=1, le=254)
    last_heard: float | None = _f("Unix time the neighbour was last heard, s")
    frames_received: int = _f("frames received from it", ge=0)
    distances: int = _f("distances computed with it", ge=0)
    period_s: float = _f(
        "its observed transmission period, s (adaptive schedule: the period asked of it)"
    )
    distance_m: float | None = _f("the last distance to it, m")


class NeighborsPayload(_NodePayload):
    """``swarmd/<swarm>/<node>/neighbors``: the node's neighbour table, about once a second."""

    neighbors: list[NeighborEntry] = _f("one entry per live neighbour, by address")


class RelposeEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    peer: int = _f("the neighbour, 1..254", ge=1, le=254)
    x: float = _f("its position ahead of us, m, in our horizontal frame (x forward, z up)")
    y: float = _f("its position to our left, m, in our horizontal frame")
    z: float = _f("its height minus ours, m, from both latest odometries")
    yaw: float = _f("its heading minus ours, rad, in (-pi, pi]")
    cov: tuple[float, float, float, float, float, float] = _f(
        "covariance of (x, y, yaw) as [xx, xy, xyaw, yy, yyaw, yawyaw], m^2, m rad, rad^2"
    )
    updated: float | None = _f(
        "Unix time of the last distance fused into this estimate, s (null: none yet; "
        "between distances the estimate runs on odometry alone)"
    )


class RelposePayload(_NodePayload):
    """``swarmd/<swarm>/<node>/relpose``: the relative EKF's estimates, at a fixed rate.

    One sample per publishing period with every tracked neighbour, each estimate
    extrapolated to ``t`` with the latest odometry (seed 001 §V).
    """

    peers: list[RelposeEntry] = _f("one entry per tracked neighbour, by address")


class TdmaNeighborEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    peer: int = _f("a node within two hops, 1..254", ge=1, le=254)
    send_slots: list[int] = _f("its send slots as last heard, ascending")
    candidate_slots: list[int] = _f("its candidate slots as last heard (empty: none or unknown)")


class TdmaPayload(_NodePayload):
    """``swarmd/<swarm>/<node>/tdma``: the node's TDMA schedule, at each of its frame starts.

    Seed 003's frame: two cycles (A, B) of ``n_slots`` slots; slot ``s`` of a cycle
    starts ``(s - 1) × slot_s`` into it, and the node transmits ``guard_s`` after the
    start of each of its send slots, in both cycles, at that radio time.
    """

    frame: int = _f("the node's frame count (0: its first transmitting frame)")
    n_slots: int = _f("slots per cycle (the swarm's largest address)", ge=1)
    slot_s: float = _f("slot duration, s", gt=0)
    guard_s: float = _f("TX start after the slot start, s", ge=0)
    frame_s: float = _f("frame duration (two cycles), s", gt=0)
    send_slots: list[int] = _f("own send slots, ascending (always holds the own slot)")
    candidate_slots: list[int] = _f("own candidate slots: free within two hops, still takeable")
    converged: bool = _f("no candidate left and the send slots did not change this frame")
    root: int = _f("the node whose frame timing this node follows (itself: a root)")
    neighbors: list[TdmaNeighborEntry] = _f("the 2-hop schedule view, by address")
    late_tx: int = _f(
        "planned slot transmissions dropped: the loop reached them after their slot", ge=0
    )
    clock_jumps: int = _f(
        "times the radio's clock jumped back (over 0.1 s): the schedule went on from the "
        "last reading",
        ge=0,
        default=0,
    )


class BackendHealthPayload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = _f("backend name: zenoh, serial or crazyflie")
    state: Literal["up", "down", "connecting"] = _f("whether the radio is usable")
    tx_requested: int = _f("transmissions asked of the radio")
    tx_done: int = _f("transmissions the radio confirmed")
    tx_failed: dict[str, int] = _f("transmissions not sent, by reason")
    rx_frames: int = _f("frames the radio delivered")
    dropped: dict[str, int] = _f("unusable input from the radio or medium, by reason")
    reconnects: int = _f("times the radio came back after being down")
    detail: str = _f("human-readable state detail")
    device: dict[str, int] = _f(
        "counters the device reports of its own side (serial module, Crazyflie app), as of "
        "its last report: losses there that the host cannot see; empty for the zenoh medium",
        default_factory=dict,
    )


class HealthPayload(_NodePayload):
    """``swarmd/<swarm>/<node>/health``: counters, about once a second."""

    uptime_s: float = _f("seconds since the node started")
    frames_sent: int = _f("ranging messages transmitted")
    frames_received: int = _f("frames received by the ranging core")
    frames_processed: int = _f("frames the ranging core processed (the rest are in dropped)")
    dropped: dict[str, int] = _f(
        "received frames not processed, by reason (malformed:<reason>, duplicate, table-full, ...)"
    )
    distances: int = _f("distances computed")
    late_tx: int = _f(
        "transmissions handed to the radio more than 5 ms after they were due (the node's "
        "own lateness; see docs/zenoh-api.md)"
    )
    backend: BackendHealthPayload = _f("the radio backend's own counters")
    loop_lag_ms: float = _f("largest event-loop lag over the last interval, ms")


class StatusPayload(_NodePayload):
    """Reply of the ``swarmd/<swarm>/<node>/status`` queryable."""

    version: str = _f("swarmd version")
    uptime_s: float = _f("seconds since the node started")
    config: dict[str, Any] = _f("the node's configuration (secrets redacted)")
    counters: dict[str, Any] = _f("counters, as in health, plus latency figures")


class TruthPayload(_Payload):
    """``swarmd/<swarm>/world/truth``: positions of every node in a virtual world, m."""

    node: Literal["world"] = _f("always 'world'")
    positions: dict[str, tuple[float, float, float]] = _f(
        "node address (decimal string) -> [x, y, z] position, m"
    )
    yaws: dict[str, float] | None = _f(
        "node address (decimal string) -> heading in the world frame, rad (a world that "
        "flies drones; absent otherwise)",
        default=None,
    )


class FormationFollower(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    node: int = _f("the follower, 1..254", ge=1, le=254)
    place: tuple[float, float] = _f(
        "its set place in the leader's horizontal frame (x ahead, y to the left), m"
    )
    state: Literal["initialization", "following", "hovering"] = _f(
        "initialization: still flying the Eq. (10) manoeuvre; following: flying Eq. (13) on "
        "its node's estimate of the leader; hovering: no fresh estimate (none yet, no distance "
        "fused yet, or older than max_age_s)"
    )
    estimate_age_s: float | None = _f(
        "age of the latest usable estimate of the leader from the follower's relpose, s "
        "(null: none yet)"
    )
    error_m: float = _f("distance from its place in the leader's frame now, from the truth, m")


class FormationStats(BaseModel):
    """A world flying a formation (``[drones] then = "formation"``): how each follower does."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    leader: int = _f("the leader's address", ge=1, le=254)
    since_s: float = _f("world time at which the formation starts (the end of init_s), s")
    max_age_s: float = _f("a follower with an older estimate of the leader hovers, s")
    followers: list[FormationFollower] = _f("one entry per follower, by address")
    relpose: dict[str, int] = _f(
        "relpose samples received from the followers and what became of them: received, used "
        "(an estimate of the leader kept), unfused (the leader tracked, no distance fused yet), "
        "no-leader, out-of-order, and malformed ones by reason: bad-json, invalid, "
        "node-mismatch, non-finite"
    )


class WorldStatsPayload(_Payload):
    """Reply of the ``swarmd/<swarm>/world/stats`` queryable: what the medium did so far."""

    node: Literal["world"] = _f("always 'world'")
    version: str = _f("swarmd version")
    uptime_s: float = _f("seconds since the world started")
    members: list[int] = _f("nodes in the world now (they receive), ascending")
    counters: dict[str, int] = _f(
        "requests, transmitted, late, busy, too-long, unknown-node, soft_moved, deliveries, "
        "air_published, bundles_published, publish_errors, joined, left, truth_published, "
        "odometry_published"
    )
    losses: dict[str, int] = _f(
        "receptions lost, by reason: half-duplex, collision, per, random-loss"
    )
    malformed: dict[str, int] = _f("TX requests that could not be parsed, by reason")
    formation: FormationStats | None = _f(
        "the formation's followers (a world flying a formation; null otherwise)", default=None
    )


#: Payload model per key leaf, for schema generation and validation.
PAYLOADS: dict[str, type[BaseModel]] = {
    "range": RangePayload,
    "neighbors": NeighborsPayload,
    "relpose": RelposePayload,
    "tdma": TdmaPayload,
    "health": HealthPayload,
    "status": StatusPayload,
    "truth": TruthPayload,
    "world_stats": WorldStatsPayload,
}


def json_schemas() -> dict[str, dict[str, Any]]:
    """The JSON Schema of every payload, by leaf name."""
    return {name: model.model_json_schema() for name, model in PAYLOADS.items()}
