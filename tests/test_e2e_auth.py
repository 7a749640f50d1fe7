"""Frame authentication end to end: real processes, a swarm key, an outsider and a replayer.

Nodes 1 and 2 share the swarm key; node 3 has a key of its own (same id, other
secret). 1 and 2 range with each other and never with 3, whose frames they count
as ``auth-bad-mac``. A client that records node 1's genuine frames off the virtual
medium and transmits them again (as a radio would) gets them counted as
``auth-replay`` and never ranged with.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swarmd.backends.medium_wire import decode_bundle, encode_tx
from swarmd.daemon import free_port
from swarmd.keys import new_key_entry
from tests.test_e2e_daemon import ROOT, observer_session, shut_down

SWARM = "auth"


class Swarm:
    def __init__(self, d: Path) -> None:
        self.dir = d
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.lock = threading.Lock()
        self.ranges: set[tuple[int, int]] = set()
        self.health: dict[int, dict[str, Any]] = {}
        self.frames: list[bytes] = []
        #: The test's own zenoh session (an observer, and the replaying radio).
        self.session: Any = None

    def spawn(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "swarmd", *args],
                env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )

    def node(self, addr: int, keys: Path) -> subprocess.Popen[bytes]:
        env = {
            "SWARMD_AUTH__ENABLED": "true",
            "SWARMD_AUTH__KEY_FILE": str(keys),
            "SWARMD_AUTH__COUNTER_FILE": str(self.dir / f"node{addr}.counter"),
        }
        self.spawn("run", "--address", str(addr), "--swarm", SWARM, "--connect", self.endpoint,
                   env=env)  # fmt: skip
        return self.procs[-1]

    def on_sample(self, sample: Any) -> None:
        leaf = str(sample.key_expr).rsplit("/", 1)[-1]
        payload = sample.payload.to_bytes()
        with self.lock:
            if leaf == "range":
                p = json.loads(payload)
                self.ranges.add((p["node"], p["peer"]))
            elif leaf == "health":
                p = json.loads(payload)
                self.health[p["node"]] = p
            else:  # the medium's air bundles: keep node 1's frames
                self.frames += [m.frame for m in decode_bundle(payload) if m.src == 1]

    def replay(self, frames: list[bytes]) -> None:
        """Transmit ``frames`` again from another radio (address 9)."""
        for i, frame in enumerate(frames):
            self.session.put(f"swarmd/{SWARM}/world/medium/tx/9", encode_tx(i + 1, frame))
            time.sleep(0.01)

    def dropped(self, addr: int) -> dict[str, int]:
        with self.lock:
            return dict(self.health.get(addr, {}).get("dropped", {}))


def wait(what: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(0.05)
    return bool(what())


@pytest.fixture
def swarm(tmp_path: Path) -> Iterator[Swarm]:
    sw = Swarm(tmp_path)
    swarm_keys, other_keys = tmp_path / "swarm.keys", tmp_path / "other.keys"
    swarm_keys.write_text(new_key_entry(1))
    other_keys.write_text(new_key_entry(1))
    sw.spawn("router", "--listen", sw.endpoint)
    session = sw.session = observer_session(sw.endpoint)
    subs = [
        session.declare_subscriber(f"swarmd/{SWARM}/{what}", sw.on_sample)
        for what in ("*/range", "*/health", "world/medium/air")
    ]
    sw.spawn("world", "--swarm", SWARM, "--nodes", "3", "--connect", sw.endpoint)
    sw.node(1, swarm_keys)
    sw.node(2, swarm_keys)
    sw.node(3, other_keys)
    try:
        yield sw
    finally:
        shut_down(sw.procs, subs, session)


def test_only_key_holders_range_and_replays_are_refused(swarm: Swarm) -> None:
    assert wait(lambda: {(1, 2), (2, 1)} <= swarm.ranges, 30), swarm.ranges
    assert wait(lambda: swarm.dropped(1).get("auth-bad-mac", 0) > 10, 10), swarm.dropped(1)
    assert wait(lambda: swarm.dropped(3).get("auth-bad-mac", 0) > 10, 10), swarm.dropped(3)

    # Replay node 1's genuine frames from another radio (address 9) at node 2.
    with swarm.lock:
        captured = list(swarm.frames[-20:])
    assert captured
    swarm.replay(captured)
    assert wait(lambda: swarm.dropped(2).get("auth-replay", 0) >= len(captured) // 2, 10), (
        swarm.dropped(2)
    )
    time.sleep(1.0)
    with swarm.lock:
        ranges = set(swarm.ranges)
        health = {a: dict(h) for a, h in swarm.health.items()}
    assert not {p for p in ranges if 3 in p}, ranges
    for h in health.values():  # every frame processed or dropped with a reason
        assert h["frames_received"] == h["frames_processed"] + sum(h["dropped"].values()), h


def test_a_restarted_node_refuses_frames_it_heard_before_its_restart(swarm: Swarm) -> None:
    """Node 2 restarts; node 1's frames recorded just before are replayed at once.

    They are within the replay window of node 1's live counter, so only the counters
    node 2 saved at its stop (``<counter_file>.heard``) tell them from fresh ones.
    """
    assert wait(lambda: {(1, 2), (2, 1)} <= swarm.ranges, 30), swarm.ranges
    node2 = swarm.procs[-2]
    with swarm.lock:
        captured = list(swarm.frames[-10:])
    time.sleep(0.2)  # node 2 hears the last of them
    node2.terminate()
    node2.wait(timeout=10)
    with swarm.lock:
        swarm.health.pop(2, None)
    heard = json.loads((swarm.dir / "node2.counter.heard").read_text())
    assert heard["1"] >= max(int.from_bytes(f[3:7], "little") for f in captured)
    swarm.node(2, swarm.dir / "swarm.keys")
    assert wait(lambda: 2 in swarm.health, 15)
    swarm.replay(captured)
    assert wait(lambda: swarm.dropped(2).get("auth-replay", 0) >= len(captured) // 2, 10), (
        swarm.dropped(2)
    )
