"""End to end, with real processes and real zenoh sessions on loopback.

A router, the virtual world and five nodes run as ``python -m swarmd`` processes;
the test observes them only through the public zenoh API, as a dashboard
would, with a plain zenoh subscriber and the published JSON Schemas.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from swarmd.daemon import free_port

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "docs" / "schemas"
SWARM = "e2e"
NODES = [1, 2, 3, 4, 5]


def observer_session(endpoint: str) -> zenoh.Session:
    """A plain zenoh client of the router at ``endpoint``, as any dashboard would open one.

    Plain zenoh on purpose (not swarmd's config helpers): these tests see the swarm only
    through the public API. It waits for the router like every client does.
    """
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "-1")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def shut_down(
    procs: Iterable[subprocess.Popen[bytes]], subs: Iterable[Any], session: Any, *,
    graceful: bool = False,
) -> None:  # fmt: skip
    """End a test swarm: undeclare the observer's subscribers, stop every process, close.

    ``graceful``: SIGTERM and 10 s to stop (so a process's own clean-up runs), then kill;
    otherwise kill at once (the fastest; every process is throw-away).
    """
    for sub in subs:
        sub.undeclare()
    procs = list(procs)
    for proc in reversed(procs):  # the last started first: nodes before their router
        if proc.poll() is None:
            proc.terminate() if graceful else proc.kill()
    for proc in procs:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    session.close()


class Swarm:
    """The processes of a virtual swarm, and what a plain zenoh client sees of them."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()
        self.ranges: list[dict[str, Any]] = []
        self.neighbors: dict[int, dict[str, Any]] = {}
        self.health: dict[int, dict[str, Any]] = {}
        self.truth: dict[str, list[float]] = {}
        self.alive: dict[str, bool] = {}
        self.payloads: dict[str, list[dict[str, Any]]] = {}

    def spawn(self, name: str, *args: str, env: dict[str, str] | None = None) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "swarmd", *args],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )

    def spawn_node(self, addr: int) -> None:
        self.spawn(f"node{addr}", "run", "--address", str(addr), "--swarm", SWARM,
                   "--connect", self.endpoint)  # fmt: skip

    def spawn_world(self) -> None:
        self.spawn("world", "world", "--swarm", SWARM, "--nodes", str(len(NODES)),
                   "--connect", self.endpoint)  # fmt: skip

    def stop(self, name: str, sig: int = signal.SIGTERM) -> int:
        proc = self.procs.pop(name)
        proc.send_signal(sig)
        return proc.wait(timeout=15)

    def on_sample(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        payload = json.loads(sample.payload.to_bytes())
        leaf = parts[-1]
        with self.lock:
            self.payloads.setdefault(leaf, []).append(payload)
            if leaf == "range":
                self.ranges.append(payload | {"_rx": time.monotonic()})
            elif leaf == "neighbors":
                self.neighbors[payload["node"]] = payload
            elif leaf == "health":
                self.health[payload["node"]] = payload
            elif leaf == "truth":
                self.truth = payload["positions"]

    def on_alive(self, sample: Any) -> None:
        node = str(sample.key_expr).split("/")[2]
        with self.lock:
            self.alive[node] = sample.kind == zenoh.SampleKind.PUT

    def wait(self, what: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if what():
                    return True
            time.sleep(step)
        with self.lock:
            return what()

    def true_distance(self, a: int, b: int) -> float:
        return math.dist(self.truth[str(a)], self.truth[str(b)])

    def ranged_pairs(self, since: float) -> set[tuple[int, int]]:
        return {(r["node"], r["peer"]) for r in self.ranges if r["_rx"] >= since}


@pytest.fixture
def swarm() -> Iterator[Swarm]:
    port = free_port()
    sw = Swarm(f"tcp/127.0.0.1:{port}")
    sw.spawn("router", "router", "--listen", sw.endpoint)
    session = observer_session(sw.endpoint)
    subs = [
        session.declare_subscriber(f"swarmd/{SWARM}/{what}", sw.on_sample)
        for what in ("*/range", "*/neighbors", "*/health", "world/truth")
    ] + [
        session.liveliness().declare_subscriber(
            f"swarmd/{SWARM}/*/alive", sw.on_alive, history=True
        ),
    ]
    try:
        sw.spawn_world()
        for addr in NODES:
            sw.spawn_node(addr)
        # Every node and the world (whose start-up is the slowest) are up.
        up = [*map(str, NODES), "world"]
        assert sw.wait(lambda: all(sw.alive.get(name) for name in up), timeout=30), sw.alive
        yield sw
    finally:
        shut_down(sw.procs.values(), subs, session)


def all_pairs(nodes: list[int]) -> set[tuple[int, int]]:
    return {(a, b) for a in nodes for b in nodes if a != b}


def test_every_node_ranges_with_every_neighbour_within_3s(swarm: Swarm) -> None:
    start = time.monotonic()
    assert swarm.wait(
        lambda: all_pairs(NODES) <= swarm.ranged_pairs(start) and bool(swarm.truth), 3.0
    ), all_pairs(NODES) - swarm.ranged_pairs(start)
    time.sleep(1.0)
    with swarm.lock:
        recent = [r for r in swarm.ranges if r["_rx"] >= start]
        errors = [abs(r["distance_m"] - swarm.true_distance(r["node"], r["peer"])) for r in recent]
    assert len(errors) > 100
    assert max(errors) <= 0.3, max(errors)


def test_payloads_validate_against_the_published_schemas(swarm: Swarm) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    assert swarm.wait(lambda: {"range", "neighbors", "health", "truth"} <= set(swarm.payloads), 5.0)
    with swarm.lock:
        payloads = {k: list(v) for k, v in swarm.payloads.items()}
    for leaf in ("range", "neighbors", "health", "truth"):
        schema = json.loads((SCHEMAS / f"{leaf}.json").read_text())
        for payload in payloads[leaf][:50]:
            jsonschema.validate(payload, schema)
            assert "node" in payload and "t" in payload
            assert abs(payload["t"] - time.time()) < 60


def test_status_queryable_answers(swarm: Swarm) -> None:
    # Query once node 3 has been transmitting (its health says so), not just alive.
    assert swarm.wait(lambda: swarm.health.get(3, {}).get("frames_sent", 0) > 0, 10.0)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([swarm.endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(cfg) as session:
        replies = list(session.get(f"swarmd/{SWARM}/3/status", timeout=3.0))
    assert replies and replies[0].ok is not None
    assert str(replies[0].ok.encoding) == "application/json"  # as every payload (zenoh-api.md)
    status = json.loads(replies[0].ok.payload.to_bytes())
    assert status["node"] == 3 and status["config"]["node"]["address"] == 3
    assert status["counters"]["frames_sent"] > 0


def test_killed_node_disappears_and_rejoins(swarm: Swarm) -> None:
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0), 5.0)
    swarm.stop("node5", signal.SIGKILL)
    assert swarm.wait(lambda: swarm.alive.get("5") is False, 5.0)
    # Neighbours expire it after the 3 s hold time.
    assert swarm.wait(
        lambda: all(
            a in swarm.neighbors and 5 not in {n["peer"] for n in swarm.neighbors[a]["neighbors"]}
            for a in (1, 2, 3, 4)
        ),
        8.0,
    )
    swarm.spawn_node(5)
    assert swarm.wait(lambda: swarm.alive.get("5") is True, 10.0)
    back = time.monotonic()
    expected = {(5, a) for a in (1, 2, 3, 4)} | {(a, 5) for a in (1, 2, 3, 4)}
    assert swarm.wait(lambda: expected <= swarm.ranged_pairs(back), 2.0)


def test_sigterm_withdraws_liveliness_and_exits_0(swarm: Swarm) -> None:
    assert swarm.stop("node4") == 0
    assert swarm.wait(lambda: swarm.alive.get("4") is False, 3.0)


def test_world_restart_nodes_recover(swarm: Swarm) -> None:
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0), 5.0)
    assert swarm.stop("world") == 0
    time.sleep(1.0)
    swarm.spawn_world()
    back = time.monotonic()
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(back), 10.0)
    assert all(name in swarm.procs and swarm.procs[name].poll() is None for name in
               [f"node{a}" for a in NODES])  # fmt: skip
