"""End to end: the zenoh world flies a formation on the nodes' own relative estimates.

A router, a world with four virtual drones in formation mode (``[drones] then =
"formation"``) and four ``swarmd run`` nodes with estimation run as real
processes. After the Eq. (10) initialization manoeuvre the leader (node 1)
flies a random flight and the three followers fly seed 001 Eq. (13) towards set
places in the leader's frame, on the ``relpose`` their own nodes publish; so the
loop runs through the daemons (estimates → commands → motion → distances and
odometry → estimates). The test reads the public API only: the world's truth
(positions and yaws) scores each follower against its place, and the world's
``stats`` reply says when the formation starts.
"""

from __future__ import annotations

import bisect
import json
import math
import statistics
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from swarmd.bench_daemon import SwarmProcesses, open_client_session

ROOT = Path(__file__).resolve().parents[1]
SWARM = "e2e-formation"
LEADER = 1
#: Set places in the leader's frame (x ahead, y left), m: not the take-off layout, so the
#: followers must fly there.
PLACES = {2: (0.0, -2.0), 3: (-2.0, 0.0), 4: (0.0, 2.0)}
INIT_S = 32.0
#: Each follower's median formation error over the window must be within this, m.
BOUND_M = 0.5
#: The window is the last WINDOW_S, starting at least SETTLE_S into the formation, s.
WINDOW_S = 8.0
SETTLE_S = 8.0

WORLD_TOML = """
swarm = "{swarm}"
seed = 3
nodes = 4
[zenoh]
connect = ["{endpoint}"]
[mobility]
model = "static-grid"
spacing_m = 2.0
height_m = 1.0
[drones]
enabled = true
init_s = {init_s}
init_v_max_m_s = 1.5
then = "formation"
formation_leader = {leader}
[drones.formation_places]
{places}
"""

NODE_TOML = """
swarm = "{swarm}"
[node]
address = {address}
[zenoh]
connect = ["{endpoint}"]
[schedule]
min_ms = 15.0
max_ms = 25.0
[estimation]
enabled = true
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Truth:
    """The world's truth samples: (Unix t, positions, yaws), in arrival order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[float, dict[str, list[float]], dict[str, float]]] = []

    def on_sample(self, sample: Any) -> None:
        payload = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.samples.append((payload["t"], payload["positions"], payload["yaws"]))

    def between(
        self, since: float, until: float
    ) -> list[tuple[float, dict[str, list[float]], dict[str, float]]]:
        with self.lock:
            samples = sorted(self.samples, key=lambda s: s[0])
        times = [s[0] for s in samples]
        return samples[bisect.bisect_left(times, since) : bisect.bisect_right(times, until)]


def _place_error(positions: dict[str, list[float]], yaws: dict[str, float], f: int) -> float:
    """How far follower ``f`` is from its place, in the leader's horizontal frame."""
    lx, ly, _ = positions[str(LEADER)]
    fx, fy, _ = positions[str(f)]
    yaw = yaws[str(LEADER)]
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = fx - lx, fy - ly
    px, py = PLACES[f]
    return math.hypot(c * dx + s * dy - px, -s * dx + c * dy - py)


def _world_stats(session: Any) -> dict[str, Any] | None:
    for reply in session.get(f"swarmd/{SWARM}/world/stats", timeout=5.0):
        if reply.ok is not None:
            stats: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return stats
    return None


def test_followers_hold_their_places_in_the_leaders_frame_on_their_nodes_estimates(
    tmp_path: Path,
) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    places = "\n".join(f"{f} = [{x}, {y}]" for f, (x, y) in PLACES.items())
    world = tmp_path / "world.toml"
    world.write_text(WORLD_TOML.format(swarm=SWARM, endpoint=endpoint, init_s=INIT_S,
                                       leader=LEADER, places=places))  # fmt: skip
    procs = SwarmProcesses()
    procs.spawn("router", "router", "--listen", endpoint)
    session: Any = open_client_session(endpoint)
    truth = _Truth()
    sub = session.declare_subscriber(f"swarmd/{SWARM}/world/truth", truth.on_sample)
    try:
        procs.spawn("world", "world", "--config", str(world))
        for addr in (LEADER, *PLACES):
            node = tmp_path / f"node{addr}.toml"
            node.write_text(NODE_TOML.format(swarm=SWARM, endpoint=endpoint, address=addr))
            procs.spawn(f"node{addr}", "run", "--config", str(node))
        stats = None
        deadline = time.monotonic() + 20.0
        while stats is None and time.monotonic() < deadline:
            stats = _world_stats(session)
        assert stats is not None, procs.stderr_tail("world")
        formation = stats["formation"]
        assert formation["leader"] == LEADER and formation["since_s"] == INIT_S
        assert {f["node"]: tuple(f["place"]) for f in formation["followers"]} == PLACES
        started = stats["t"] - stats["uptime_s"] + INIT_S  # Unix time of the formation start
        # Seed 001 holds its formation within 0.2 m of estimation error (Fig. 14); here 50 Hz
        # ranging, estimates converged from zero in INIT_S, on a loaded shared host.
        earliest = started + SETTLE_S + WINDOW_S
        deadline = time.monotonic() + max(0.0, earliest - time.time()) + 20.0
        medians: dict[int, float] = {}
        excursion = 0.0
        while time.monotonic() < deadline:
            time.sleep(1.0)
            now = time.time()
            if now < earliest:
                continue
            assert not procs.dead(), {n: procs.stderr_tail(n) for n in procs.dead()}
            window = truth.between(now - WINDOW_S, now)
            errors = {f: [_place_error(p, y, f) for _, p, y in window] for f in PLACES}
            medians = {f: statistics.median(e) for f, e in errors.items() if len(e) >= 20}
            # Open loop, a follower's error would grow with the leader's excursion.
            since_start = truth.between(started, now)
            x0, y0, _ = since_start[0][1][str(LEADER)]
            excursion = max(math.dist(p[str(LEADER)][:2], (x0, y0)) for _, p, _ in since_start)
            print({f: round(m, 2) for f, m in medians.items()}, round(excursion, 2))  # with -s
            if len(medians) == len(PLACES) and max(medians.values()) <= BOUND_M:
                break
        assert len(medians) == len(PLACES), f"truth for {sorted(medians)} only"
        assert max(medians.values()) <= BOUND_M, medians
        assert excursion > 2 * BOUND_M, f"the leader moved only {excursion:.2f} m"
        stats = _world_stats(session)
        assert stats is not None
        schema = json.loads((ROOT / "docs" / "schemas" / "world_stats.json").read_text())
        jsonschema.validate(stats, schema)
        states = {f["node"]: f["state"] for f in stats["formation"]["followers"]}
        assert states == dict.fromkeys(PLACES, "following")
        assert stats["formation"]["relpose"]["used"] > 0
    finally:
        sub.undeclare()
        procs.stop(list(reversed(procs.procs)))
        procs.close()
        session.close()
