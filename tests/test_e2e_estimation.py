"""End to end: relative localization in real processes over the zenoh medium.

A router, a world that flies three virtual drones (seed 001's Eq. 10
initialization manoeuvre, odometry with the §VI-A noise) and three nodes with
``[estimation] enabled`` run as ``python -m swarmd`` processes. The test reads
only the public API: each node's ``relpose`` and the world's ``truth`` (with the
drones' yaws), and checks that every node's estimate of every neighbour comes
within 0.3 m of the truth, in the node's own horizontal frame.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from swarmd.daemon import free_port
from swarmd.daemon_formation import DRONE_WORLD_TOML, ESTIMATING_NODE_TOML
from tests.test_e2e_daemon import observer_session, shut_down

ROOT = Path(__file__).resolve().parents[1]
SWARM = "e2e-est"
NODES = (1, 2, 3)
#: The acceptance of issue 6 item 5, m.
TOLERANCE_M = 0.3
#: Each pair's median error over this last window must be within the tolerance, s.
WINDOW_S = 4.0

NODE_TOML = ESTIMATING_NODE_TOML


class _Observer:
    """Truth history and the relpose samples, as a plain zenoh client sees them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        #: (t, positions, yaws), by t.
        self.truth: list[tuple[float, dict[str, list[float]], dict[str, float]]] = []
        self.relpose: list[dict[str, Any]] = []

    def on_sample(self, sample: Any) -> None:
        payload = json.loads(sample.payload.to_bytes())
        leaf = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if leaf == "truth" and "yaws" in payload:
                self.truth.append((payload["t"], payload["positions"], payload["yaws"]))
            elif leaf == "relpose":
                self.relpose.append(payload)

    def true_relative(self, i: int, j: int, t: float) -> tuple[float, float] | None:
        """Where ``j`` is in ``i``'s horizontal frame at ``t`` (truth interpolated linearly)."""
        times = [s[0] for s in self.truth]
        k = bisect.bisect_left(times, t)
        if k == 0 or k == len(times):
            return None
        (t0, p0, y0), (t1, p1, y1) = self.truth[k - 1], self.truth[k]
        if t1 - t0 > 0.5:
            return None
        a = (t - t0) / (t1 - t0)

        def lerp(u: float, v: float) -> float:
            return u + a * (v - u)

        xi, yi = (lerp(p0[str(i)][n], p1[str(i)][n]) for n in (0, 1))
        xj, yj = (lerp(p0[str(j)][n], p1[str(j)][n]) for n in (0, 1))
        yaw = lerp(y0[str(i)], y1[str(i)])
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = xj - xi, yj - yi
        return (c * dx + s * dy, -s * dx + c * dy)

    def errors(self, since: float) -> dict[tuple[int, int], list[float]]:
        """Estimate errors per (node, peer) of the relpose samples published after ``since``."""
        out: dict[tuple[int, int], list[float]] = {}
        with self.lock:
            for sample in self.relpose:
                if sample["t"] < since:
                    continue
                for entry in sample["peers"]:
                    truth = self.true_relative(sample["node"], entry["peer"], sample["t"])
                    if truth is not None:
                        err = math.hypot(entry["x"] - truth[0], entry["y"] - truth[1])
                        out.setdefault((sample["node"], entry["peer"]), []).append(err)
        return out


def wait_for_convergence(
    observer: _Observer, pairs: set[tuple[int, int]], tolerance_m: float, *, timeout_s: float
) -> dict[tuple[int, int], float]:
    """Wait until every pair's median position error over WINDOW_S is within the tolerance.

    Asserts it did within ``timeout_s``; returns the medians (printed each second: -s).
    """
    deadline = time.monotonic() + timeout_s
    medians: dict[tuple[int, int], float] = {}
    while time.monotonic() < deadline:
        time.sleep(1.0)
        errors = observer.errors(since=time.time() - WINDOW_S)
        medians = {p: statistics.median(e) for p, e in errors.items() if len(e) >= 10}
        print({p: round(m, 2) for p, m in sorted(medians.items())})
        if set(medians) == pairs and max(medians.values()) <= tolerance_m:
            break
    assert set(medians) == pairs, f"estimates of {sorted(medians)} only"
    assert max(medians.values()) <= tolerance_m, medians
    return medians


def test_published_relative_positions_converge_to_the_worlds_truth(tmp_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs: list[subprocess.Popen[bytes]] = []

    def spawn(*args: str) -> None:
        quiet = subprocess.DEVNULL
        procs.append(subprocess.Popen([sys.executable, "-m", "swarmd", *args], env=env,
                                      stdout=quiet, stderr=quiet))  # fmt: skip

    world = tmp_path / "world.toml"
    world.write_text(
        DRONE_WORLD_TOML.format(swarm=SWARM, endpoint=endpoint, seed=7, nodes=3, init_s=600.0)
    )
    observer = _Observer()
    spawn("router", "--listen", endpoint)
    session: Any = observer_session(endpoint)
    subs: list[Any] = [session.declare_subscriber(f"swarmd/{SWARM}/{leaf}", observer.on_sample)
            for leaf in ("*/relpose", "world/truth")]  # fmt: skip
    try:
        spawn("world", "--config", str(world))
        for addr in NODES:
            node = tmp_path / f"node{addr}.toml"
            node.write_text(NODE_TOML.format(swarm=SWARM, endpoint=endpoint, address=addr))
            spawn("run", "--config", str(node))
        pairs = {(a, b) for a in NODES for b in NODES if a != b}
        # Seed 001 reports 20 s to converge at 100 Hz; here 50 Hz, on a shared machine.
        wait_for_convergence(observer, pairs, TOLERANCE_M, timeout_s=75.0)
        schema = json.loads((ROOT / "docs" / "schemas" / "relpose.json").read_text())
        with observer.lock:
            for sample in observer.relpose[-20:]:
                jsonschema.validate(sample, schema)
    finally:
        shut_down(procs, subs, session, graceful=True)
