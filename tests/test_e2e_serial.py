"""End to end: a node on the serial backend, through the DW3000 emulator, in a virtual swarm.

Real processes on loopback: a router, the world, two nodes on the zenoh backend,
``swarmd emulate dw3000`` (a pty, with a symlink as its stable port) and a node
with ``backend = "serial"`` on that port. The test sees them only through the
public zenoh API, as in ``test_e2e_daemon``.
"""

from __future__ import annotations

import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmd.daemon import free_port
from tests.test_e2e_daemon import Swarm, all_pairs, observer_session, shut_down

SWARM = "e2e-serial"
VIRTUAL = [1, 2]
SERIAL = 3
NODES = [*VIRTUAL, SERIAL]


def node_config(path: Path, endpoint: str, port: Path) -> Path:
    path.write_text(
        f'swarm = "{SWARM}"\n'
        f'[node]\naddress = {SERIAL}\nbackend = "serial"\n'
        f'[zenoh]\nconnect = ["{endpoint}"]\n'
        f'[backends.serial]\nport = "{port}"\nheartbeat_interval_s = 0.2\n'
        "heartbeat_misses = 5\nreconnect_max_s = 1.0\n"
    )
    return path


class SerialSwarm(Swarm):
    def __init__(self, endpoint: str, port: Path) -> None:
        super().__init__(endpoint)
        self.port = port
        #: The serial node's systemd notify socket (it runs as if under Type=notify).
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(port.with_name("notify")))
        self.notify.settimeout(0.1)
        self.statuses: list[str] = []

    def status(self) -> str:
        """The serial node's latest STATUS= (reading what arrived since the last call)."""
        while True:
            try:
                message = self.notify.recv(4096).decode()
            except TimeoutError:
                break
            self.statuses += [f[7:] for f in message.split("\n") if f.startswith("STATUS=")]
        return self.statuses[-1] if self.statuses else ""

    def spawn_emulator(self) -> None:
        self.spawn(
            "emulator",
            "emulate",
            "dw3000",
            "--link",
            str(self.port),
            "--swarm",
            SWARM,
            "--connect",
            self.endpoint,
        )

    def backend(self, node: int) -> dict[str, object]:
        backend: dict[str, object] = self.health.get(node, {}).get("backend", {})
        return backend


@pytest.fixture
def swarm(tmp_path: Path) -> Iterator[SerialSwarm]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sw = SerialSwarm(endpoint, tmp_path / "dw3000")
    sw.spawn("router", "router", "--listen", endpoint)
    session = observer_session(endpoint)
    subs = [
        session.declare_subscriber(f"swarmd/{SWARM}/{what}", sw.on_sample)
        for what in ("*/range", "*/health", "world/truth")
    ] + [
        session.liveliness().declare_subscriber(
            f"swarmd/{SWARM}/*/alive", sw.on_alive, history=True
        ),
    ]
    try:
        sw.spawn(
            "world", "world", "--swarm", SWARM, "--nodes", str(len(NODES)), "--connect", endpoint
        )
        sw.spawn_emulator()
        for addr in VIRTUAL:
            sw.spawn(
                f"node{addr}",
                "run",
                "--address",
                str(addr),
                "--swarm",
                SWARM,
                "--connect",
                endpoint,
            )
        sw.spawn(
            f"node{SERIAL}",
            "run",
            "--config",
            str(node_config(tmp_path / "node.toml", endpoint, sw.port)),
            env={"NOTIFY_SOCKET": str(sw.port.with_name("notify"))},
        )
        assert sw.wait(lambda: all(sw.alive.get(str(a)) for a in NODES), timeout=30), sw.alive
        yield sw
    finally:
        shut_down(sw.procs.values(), subs, session)
        sw.notify.close()


def test_a_serial_node_ranges_with_virtual_nodes_and_survives_its_module_going_away(
    swarm: SerialSwarm,
) -> None:
    # Everyone ranges with everyone, the serial node included, as accurately as the others.
    start = time.monotonic()
    assert swarm.wait(
        lambda: all_pairs(NODES) <= swarm.ranged_pairs(start) and bool(swarm.truth), 15.0
    ), all_pairs(NODES) - swarm.ranged_pairs(start)
    time.sleep(1.0)
    with swarm.lock:
        serial = [r for r in swarm.ranges if r["_rx"] >= start and SERIAL in (r["node"], r["peer"])]
        errors = [abs(r["distance_m"] - swarm.true_distance(r["node"], r["peer"])) for r in serial]
    assert len(errors) > 30
    assert max(errors) <= 0.3, max(errors)
    assert swarm.wait(lambda: swarm.backend(SERIAL).get("state") == "up", 3.0)
    backend = swarm.backend(SERIAL)
    assert backend["name"] == "serial" and backend["dropped"] == {}
    assert backend["tx_done"] > 0 and backend["rx_frames"] > 0

    assert swarm.status() == f"node {SERIAL} ranging"  # READY's, in systemctl status

    # The module goes away: the node stays up and says so, then picks the module up again.
    assert swarm.stop("emulator") == 0
    assert swarm.wait(lambda: swarm.backend(SERIAL).get("state") == "down", 5.0)
    assert swarm.procs[f"node{SERIAL}"].poll() is None and swarm.alive[str(SERIAL)]
    assert swarm.wait(lambda: swarm.status().startswith(f"node {SERIAL}: radio down"), 3.0)
    swarm.spawn_emulator()
    assert swarm.wait(lambda: swarm.backend(SERIAL).get("state") == "up", 10.0)
    assert swarm.wait(lambda: swarm.status() == f"node {SERIAL} ranging", 3.0), swarm.statuses
    back = time.monotonic()
    expected = {(SERIAL, a) for a in VIRTUAL} | {(a, SERIAL) for a in VIRTUAL}
    assert swarm.wait(lambda: expected <= swarm.ranged_pairs(back), 5.0)
    assert swarm.wait(lambda: swarm.backend(SERIAL).get("reconnects") == 1, 3.0)
    assert swarm.stop(f"node{SERIAL}", signal.SIGTERM) == 0
