"""End to end: a node on the Crazyflie backend ranges with virtual nodes, all real processes.

A router, the virtual world, three ``swarmd run`` nodes on the zenoh medium, a
fake Crazyflie (``swarmd emulate crazyflie``, a virtual radio in the world) and
a ``swarmd run`` node whose backend is that Crazyflie through cflib's udp://
driver. The test sees them only through the public zenoh API.
"""

from __future__ import annotations

import signal
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest

pytest.importorskip("cflib")

from swarmd.daemon import free_port
from swarmd.daemon_formation import DRONE_WORLD_TOML
from tests.test_e2e_daemon import Swarm, all_pairs, observer_session, shut_down

SWARM = "e2e"
VIRTUAL = [1, 2, 3]
CRAZYFLIE = 4


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Swarm]:
    """Router, world, nodes 1-3 (zenoh) and node 4 on a fake Crazyflie, all alive.

    One swarm for the module (start-up is most of the cost); the link-loss test runs last.
    """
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
    cf_port = free_port(socket.SOCK_DGRAM)
    node_toml = tmp_path_factory.mktemp("crazyflie") / "node4.toml"
    node_toml.write_text(
        f'swarm = "{SWARM}"\n[node]\naddress = {CRAZYFLIE}\nbackend = "crazyflie"\n'
        f'[zenoh]\nconnect = ["{sw.endpoint}"]\n'
        f'[backends.crazyflie]\nuri = "udp://127.0.0.1:{cf_port}"\n'
        "link_timeout_s = 1.0\nreconnect_min_s = 0.2\nreconnect_max_s = 1.0\n"
    )
    try:
        sw.spawn("world", "world", "--swarm", SWARM, "--nodes", str(CRAZYFLIE),
                 "--connect", sw.endpoint)  # fmt: skip
        sw.spawn("fake", "emulate", "crazyflie", "--port", str(cf_port), "--address",
                 str(CRAZYFLIE), "--swarm", SWARM, "--connect", sw.endpoint)  # fmt: skip
        for addr in VIRTUAL:
            sw.spawn_node(addr)
        sw.spawn(f"node{CRAZYFLIE}", "run", "--config", str(node_toml))
        nodes = [*VIRTUAL, CRAZYFLIE]
        assert sw.wait(lambda: all(sw.alive.get(str(a)) for a in nodes), timeout=30), sw.alive
        assert sw.wait(
            lambda: sw.health.get(CRAZYFLIE, {}).get("backend", {}).get("state") == "up", 30
        ), sw.health.get(CRAZYFLIE)
        yield sw
    finally:
        shut_down(sw.procs.values(), subs, session)


def test_crazyflie_node_ranges_with_virtual_nodes(mixed: Swarm) -> None:
    nodes = [*VIRTUAL, CRAZYFLIE]
    start = time.monotonic()
    assert mixed.wait(
        lambda: all_pairs(nodes) <= mixed.ranged_pairs(start) and bool(mixed.truth), 10.0
    ), all_pairs(nodes) - mixed.ranged_pairs(start)
    time.sleep(1.0)
    with mixed.lock:
        ours = [
            r for r in mixed.ranges if r["_rx"] >= start and CRAZYFLIE in (r["node"], r["peer"])
        ]
        errors = [abs(r["distance_m"] - mixed.true_distance(r["node"], r["peer"])) for r in ours]
        backend = mixed.health[CRAZYFLIE]["backend"]
    assert len(errors) > 30
    assert max(errors) <= 0.3, max(errors)
    assert backend["name"] == "crazyflie" and backend["tx_done"] > 0 and backend["rx_frames"] > 0


def test_crazyflie_link_loss_and_return(mixed: Swarm) -> None:
    nodes = [*VIRTUAL, CRAZYFLIE]
    assert mixed.wait(lambda: all_pairs(nodes) <= mixed.ranged_pairs(0), 10.0)
    mixed.procs["fake"].send_signal(signal.SIGUSR1)  # silent for 3 s
    assert mixed.wait(
        lambda: mixed.health.get(CRAZYFLIE, {}).get("backend", {}).get("state") == "down", 5.0
    )
    assert mixed.procs[f"node{CRAZYFLIE}"].poll() is None  # the node stays up
    assert mixed.wait(lambda: mixed.health[CRAZYFLIE]["backend"]["state"] == "up", 10.0), (
        mixed.health[CRAZYFLIE]
    )
    back = time.monotonic()
    expected = {(CRAZYFLIE, a) for a in VIRTUAL} | {(a, CRAZYFLIE) for a in VIRTUAL}
    assert mixed.wait(lambda: expected <= mixed.ranged_pairs(back), 5.0)
    assert mixed.health[CRAZYFLIE]["backend"]["reconnects"] >= 1


ONBOARD_NODE_TOML = """
swarm = "{swarm}"
[node]
address = {address}
backend = "crazyflie"
[zenoh]
connect = ["{endpoint}"]
[estimation]
enabled = true
[backends.crazyflie]
uri = "udp://127.0.0.1:{port}"
mode = "onboard"
onboard_peers = [1, 2, 3]
"""

#: Each of node 4's estimates, median over the last 4 s (test_e2e_estimation.WINDOW_S), must
#: come within this, m (issue 6's acceptance for the virtual nodes' own estimates).
ONBOARD_TOLERANCE_M = 0.3


def test_onboard_crazyflie_node_publishes_relpose_converging_to_truth(tmp_path: Any) -> None:
    """Onboard mode end to end: the firmware (the fake) ranges and logs its neighbours' states.

    Node 4 sees no frame: its distances and its neighbours' velocity, yaw rate and
    height arrive as log variables through cflib, its own odometry as the odometry
    block, and its relative EKFs must still find where nodes 1-3 are while the world
    flies the initialization manoeuvre.
    """

    from tests.test_e2e_estimation import _Observer, wait_for_convergence

    swarm = "e2e-cf-onboard"
    sw = Swarm(f"tcp/127.0.0.1:{free_port()}")
    observer = _Observer()
    world = tmp_path / "world.toml"
    world.write_text(
        DRONE_WORLD_TOML.format(swarm=swarm, endpoint=sw.endpoint, seed=11, nodes=4, init_s=600.0)
    )
    cf_port = free_port(socket.SOCK_DGRAM)
    node = tmp_path / "node4.toml"
    node.write_text(ONBOARD_NODE_TOML.format(swarm=swarm, endpoint=sw.endpoint,
                                             address=CRAZYFLIE, port=cf_port))  # fmt: skip
    sw.spawn("router", "router", "--listen", sw.endpoint)
    session: Any = observer_session(sw.endpoint)
    subs = [session.declare_subscriber(f"swarmd/{swarm}/{leaf}", observer.on_sample)
            for leaf in ("*/relpose", "world/truth")]  # fmt: skip
    try:
        sw.spawn("world", "world", "--config", str(world))
        sw.spawn("fake", "emulate", "crazyflie", "--onboard", "--port", str(cf_port), "--address",
                 str(CRAZYFLIE), "--swarm", swarm, "--connect", sw.endpoint)  # fmt: skip
        for addr in VIRTUAL:
            sw.spawn(f"node{addr}", "run", "--address", str(addr), "--swarm", swarm,
                     "--connect", sw.endpoint)  # fmt: skip
        sw.spawn(f"node{CRAZYFLIE}", "run", "--config", str(node))
        pairs = {(CRAZYFLIE, a) for a in VIRTUAL}
        # The virtual nodes converge in 20-40 s here (tests/test_e2e_estimation.py).
        wait_for_convergence(observer, pairs, ONBOARD_TOLERANCE_M, timeout_s=55.0)
        for name, proc in sw.procs.items():
            assert proc.poll() is None, f"{name} exited"
    finally:
        shut_down(sw.procs.values(), subs, session, graceful=True)
