"""Several nodes of a virtual swarm in one ``swarmd run`` process (``--address 1-3``).

Real processes on loopback: a router, the world, one process hosting nodes 1-3 and
one hosting node 4 alone. To a zenoh client they must look exactly like four
one-node processes: four liveliness tokens, four status queryables, every pair
ranging with true distances; and SIGTERM on the shared process withdraws its three
tokens and exits 0.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from tests.test_e2e_daemon import (
    ROOT,
    SWARM,
    Swarm,
    all_pairs,
    free_port,
    observer_session,
    shut_down,
)  # fmt: skip

NODES = [1, 2, 3, 4]
SHARED = [1, 2, 3]


@pytest.fixture
def shared() -> Iterator[Swarm]:
    sw = Swarm(f"tcp/127.0.0.1:{free_port()}")
    sw.spawn("router", "router", "--listen", sw.endpoint)
    session = observer_session(sw.endpoint)
    subs = [
        session.declare_subscriber(f"swarmd/{SWARM}/{what}", sw.on_sample)
        for what in ("*/range", "world/truth")
    ] + [
        session.liveliness().declare_subscriber(
            f"swarmd/{SWARM}/*/alive", sw.on_alive, history=True
        ),
    ]
    sw.session = session  # type: ignore[attr-defined]
    try:
        sw.spawn("world", "world", "--swarm", SWARM, "--nodes", str(len(NODES)),
                 "--connect", sw.endpoint)  # fmt: skip
        sw.spawn("nodes1-3", "run", "--address", "1-3", "--swarm", SWARM,
                 "--connect", sw.endpoint)  # fmt: skip
        sw.spawn_node(4)
        assert sw.wait(lambda: all(sw.alive.get(str(a)) for a in NODES), timeout=30), sw.alive
        yield sw
    finally:
        shut_down(sw.procs.values(), subs, session)


def test_nodes_sharing_a_process_range_like_separate_ones(shared: Swarm) -> None:
    start = time.monotonic()
    assert shared.wait(
        lambda: all_pairs(NODES) <= shared.ranged_pairs(start) and bool(shared.truth), 5.0
    ), all_pairs(NODES) - shared.ranged_pairs(start)
    time.sleep(1.0)
    with shared.lock:
        recent = [r for r in shared.ranges if r["_rx"] >= start]
        errors = [abs(r["distance_m"] - shared.true_distance(r["node"], r["peer"])) for r in recent]
    assert len(errors) > 50
    assert max(errors) <= 0.3, max(errors)
    # Each hosted node answers its own status queryable, with its own address.
    session = shared.session  # type: ignore[attr-defined]
    for addr in SHARED:
        replies = list(session.get(f"swarmd/{SWARM}/{addr}/status", timeout=5.0))
        assert replies and replies[0].ok, addr
        status = json.loads(replies[0].ok.payload.to_bytes())
        assert status["node"] == addr
        assert status["counters"]["frames_sent"] > 0


def test_sigterm_on_a_shared_process_withdraws_all_its_nodes(shared: Swarm) -> None:
    assert shared.stop("nodes1-3") == 0
    assert shared.wait(lambda: not any(shared.alive.get(str(a)) for a in SHARED), 3.0)
    assert shared.alive.get("4") is True


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--address", "1-2", "--config", "configs/node.serial.example.toml"], "node.backend"),
        (["--address", "2-1"], "--address"),
        (["--address", "1,2,1"], "--address"),
    ],
)
def test_nodes_that_cannot_share_a_process_are_refused(args: list[str], field: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "swarmd", "run", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert field in lines[-1], done.stderr
