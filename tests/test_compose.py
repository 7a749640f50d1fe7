"""The generated docker-compose file: its content, and its services run as compose would run them.

There is no Docker engine here, so the run tests play compose's part: every service gets
its own network namespace with its own address on one bridge (compose's default network),
the service name ``router`` is resolved by substituting its address (compose's DNS), and
each service's ``command`` runs as a real process (the image's entrypoint is ``swarmd``,
so ``python -m swarmd <command...>``) with the service's environment and nothing else.
Without root or ``ip netns`` the same processes run on 127.0.0.1 instead.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import pytest
import yaml

from swarmd.compose import compose_file, write_compose
from swarmd.config import NodeConfig, WorldConfig, env_overrides
from swarmd.daemon import free_port

REPO = Path(__file__).resolve().parent.parent
SUBNET = "10.211.0"  # test-only addresses, inside namespaces this test creates
LIVELINESS_DEADLINE_S = 10.0


# --------------------------------------------------------------------------- the file itself


def _services(text: str) -> dict[str, dict[str, Any]]:
    data = yaml.safe_load(text)
    services: dict[str, dict[str, Any]] = data["services"]
    return services


def test_services_commands_and_environment() -> None:
    services = _services(compose_file(3, swarm="lab", image="reg.example/swarmd:0.1"))
    assert list(services) == ["router", "world", "node1", "node2", "node3"]
    assert all(s["image"] == "reg.example/swarmd:0.1" for s in services.values())

    router = services["router"]
    assert router["command"] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    assert router["ports"] == ["7447:7447"]
    assert "environment" not in router  # RouterConfig has no swarm: SWARMD_SWARM would be an error
    assert "depends_on" not in router

    connect = '["tcp/router:7447"]'
    world = services["world"]
    assert world["command"] == ["world"]
    assert world["environment"] == {
        "SWARMD_SWARM": "lab",
        "SWARMD_ZENOH__MODE": "client",
        "SWARMD_NODES": "3",
        "SWARMD_ZENOH__CONNECT": connect,
    }
    for i in (1, 2, 3):
        node = services[f"node{i}"]
        assert node["command"] == ["run"]
        assert node["environment"] == {
            "SWARMD_NODE__ADDRESS": str(i),
            "SWARMD_SWARM": "lab",
            "SWARMD_ZENOH__MODE": "client",
            "SWARMD_ZENOH__CONNECT": connect,
        }
    for name, service in services.items():
        if name != "router":
            assert service["depends_on"] == ["router"]
            assert "ports" not in service  # only the router's port is published
        assert all(isinstance(v, str) for v in service.get("environment", {}).values())


def test_environment_is_what_the_config_loader_accepts() -> None:
    """Every service's env alone (no config file) must load: that is how the containers start."""
    services = _services(compose_file(4, swarm="s_1", router_port=7500))
    world = WorldConfig.model_validate(env_overrides(services["world"]["environment"]))
    assert (world.swarm, world.nodes, world.zenoh.mode) == ("s_1", 4, "client")
    assert world.zenoh.connect == ["tcp/router:7500"]
    for i in range(1, 5):
        node = NodeConfig.model_validate(env_overrides(services[f"node{i}"]["environment"]))
        assert (node.swarm, node.node.address, node.zenoh.mode) == ("s_1", i, "client")
        assert node.zenoh.connect == ["tcp/router:7500"]
    assert services["router"]["command"][-1] == "tcp/0.0.0.0:7500"
    assert services["router"]["ports"] == ["7500:7500"]


@pytest.mark.parametrize(
    ("nodes", "selection", "tables"),
    [(25, "address", 32), (26, "bus-boarding", 32), (40, "bus-boarding", 39)],
)  # fmt: skip
def test_a_swarm_larger_than_a_message_takes_its_peers_in_turn(
    nodes: int, selection: str, tables: int
) -> None:
    """From 26 nodes a node has more peers than a message's 24 reports: bus boarding; from 34
    more peers than the default 32 neighbour tables: one table per peer."""
    services = _services(compose_file(nodes))
    for i in range(1, nodes + 1):
        node = NodeConfig.model_validate(env_overrides(services[f"node{i}"]["environment"]))
        assert node.ranging.selection == selection
        assert node.ranging.max_neighbors == tables


def test_deterministic_and_written(tmp_path: Path) -> None:
    assert compose_file(5) == compose_file(5)
    path = write_compose(tmp_path / "docker-compose.yml", 2, swarm="x")
    assert path.read_text() == compose_file(2, swarm="x")
    assert _services(path.read_text())["node2"]["environment"]["SWARMD_SWARM"] == "x"
    assert yaml.safe_load(compose_file(254))["services"]["node254"]["command"] == ["run"]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"nodes": 0},
        {"nodes": 255},
        {"nodes": 2, "swarm": "a/b"},
        {"nodes": 2, "swarm": ""},
        {"nodes": 2, "swarm": "123"},
        {"nodes": 2, "router_port": 0},
        {"nodes": 2, "image": "bad image"},
    ],
)
def test_bad_arguments(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        compose_file(**kwargs)


# --------------------------------------------------------------------------- running it


def _netns_unavailable() -> str | None:
    """Why per-service network namespaces cannot be made here (None: they can)."""
    if os.environ.get("SWARMD_TEST_NETNS") == "0":
        return "SWARMD_TEST_NETNS=0"
    if os.geteuid() != 0:
        return "not root"
    if shutil.which("ip") is None:
        return "no ip command"
    probe = f"swarmd-probe-{uuid.uuid4().hex[:8]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


class Network:
    """Where each service runs: its own namespace on a bridge, or the host's loopback."""

    def __init__(self, names: list[str], *, namespaces: bool) -> None:
        self.namespaces = namespaces
        tag = uuid.uuid4().hex[:6]  # unique names: several test runs may share the machine
        self.bridge = f"brsw{tag}"
        self.ns = {n: f"swarmd-{tag}-{n}" for n in names}
        self.veth = {n: f"vsw{tag}{i}" for i, n in enumerate(names)}
        self.address = {
            n: f"{SUBNET}.{i + 2}" if namespaces else "127.0.0.1" for i, n in enumerate(names)
        }

    def up(self) -> None:
        if not self.namespaces:
            return
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("link", "set", self.bridge, "up")
        for name, ns in self.ns.items():
            _ip("netns", "add", ns)
            _ip("link", "add", self.veth[name], "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("link", "set", self.veth[name], "master", self.bridge, "up")
            _ip("-n", ns, "addr", "add", f"{self.address[name]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def down(self) -> None:
        if not self.namespaces:
            return
        for name, ns in self.ns.items():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            subprocess.run(["ip", "link", "del", self.veth[name]], capture_output=True)
        subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)

    def prefix(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name]] if self.namespaces else []

    def resolve(self, value: str) -> str:
        """compose's DNS: ``tcp/<service>:port`` -> ``tcp/<address>:port``."""
        for name, address in self.address.items():
            value = value.replace(f"tcp/{name}:", f"tcp/{address}:")
        if not self.namespaces:  # sharing the host: listen on loopback only
            value = value.replace("tcp/0.0.0.0:", "tcp/127.0.0.1:")
        return value


PROBE = textwrap.dedent(
    """
    import json, sys, threading, zenoh
    endpoint, pattern, deadline = sys.argv[1], sys.argv[2], float(sys.argv[3])
    expected = set(sys.argv[4:])
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "-1")  # wait for the router, like every client
    cfg.insert_json5("scouting/multicast/enabled", "false")
    seen, done = set(), threading.Event()
    def on_token(sample):
        if sample.kind == zenoh.SampleKind.PUT:
            seen.add(str(sample.key_expr))
            if expected <= seen:
                done.set()
    with zenoh.open(cfg) as session:
        sub = session.liveliness().declare_subscriber(pattern, on_token, history=True)
        ok = done.wait(deadline)
        sub.undeclare()
    print(json.dumps(sorted(seen)))
    sys.exit(0 if ok else 1)
    """
)

STAND_IN = textwrap.dedent(
    '''
    """Stand-in for `swarmd router|world|run`: the same config loading, then zenoh only."""
    import signal, sys, threading, zenoh
    from swarmd.api import key, world_key
    from swarmd.config import NodeConfig, RouterConfig, WorldConfig, load, zenoh_config
    command, args = sys.argv[1], sys.argv[2:]
    if command == "router":
        assert args[0] == "--listen", args
        # As `swarmd router` does: a zenoh section given in full (a partial one is a client's).
        zenoh_section = {"mode": "router", "connect": [], "listen": [args[1]]}
        cfg = load(RouterConfig, None, overrides={"zenoh": zenoh_section})
    else:
        cfg = load(NodeConfig if command == "run" else WorldConfig, None)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(zenoh_config(cfg.zenoh))
    token = None
    if command == "run":
        token = session.liveliness().declare_token(key(cfg.swarm, cfg.node.address, "alive"))
    elif command == "world":  # as swarmd world does: nodes' backends wait for it
        token = session.liveliness().declare_token(world_key(cfg.swarm, "alive"))
    print("started", command, flush=True)
    while not stop.wait(0.2):
        pass
    if token is not None:
        token.undeclare()
    session.close()
    '''
)


#: Kill a service if this test process dies without its ``finally`` (e.g. a CI timeout).
_ORPHAN_GUARD = ["setpriv", "--pdeathsig", "KILL"] if shutil.which("setpriv") else []


@contextmanager
def _running(
    services: dict[str, dict[str, Any]], net: Network, program: list[str], logs: Path
) -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    """Start every service's command (router first, as depends_on orders them); stop them all."""
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        net.up()
        for name, service in services.items():
            env = {
                "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
                "PYTHONPATH": str(REPO),
                "PYTHONUNBUFFERED": "1",
                **{k: net.resolve(str(v)) for k, v in service.get("environment", {}).items()},
            }
            argv = [*net.prefix(name), *_ORPHAN_GUARD, sys.executable, *program]
            argv += [net.resolve(str(a)) for a in service["command"]]
            with (logs / f"{name}.log").open("wb") as log:
                procs[name] = subprocess.Popen(
                    argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
                )
        yield procs
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for proc in procs.values():
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        net.down()


def _run_swarm(
    tmp_path: Path, program: list[str], *, nodes: int, swarm: str, expect_world_token: bool
) -> None:
    reason = _netns_unavailable()
    namespaces = reason is None
    port = 7447 if namespaces else free_port()  # own namespaces: the default port is free
    text = compose_file(nodes, swarm=swarm, router_port=port)
    (tmp_path / "docker-compose.yml").write_text(text)
    services = _services(text)
    net = Network([*services, "probe"], namespaces=namespaces)
    expected = [f"swarmd/{swarm}/{i}/alive" for i in range(1, nodes + 1)]
    if expect_world_token:
        expected.append(f"swarmd/{swarm}/world/alive")

    with _running(services, net, program, tmp_path) as procs:
        # A plain zenoh client, like a dashboard on the compose network (its own namespace).
        probe_argv = [
            *net.prefix("probe"), *_ORPHAN_GUARD, sys.executable, "-c", PROBE,
            f"tcp/{net.address['router']}:{port}", f"swarmd/{swarm}/*/alive",
            str(LIVELINESS_DEADLINE_S), *expected,
        ]  # fmt: skip
        try:
            result = subprocess.run(
                probe_argv, capture_output=True, text=True, timeout=LIVELINESS_DEADLINE_S + 10
            )
            seen, probe_log = result.stdout, result.stderr
            ok = result.returncode == 0
        except subprocess.TimeoutExpired as exc:
            ok, seen, probe_log = False, "(probe never connected)", str(exc.stderr)
        exited = {n: p.returncode for n, p in procs.items() if p.poll() is not None}

    mode = "namespaces" if namespaces else f"loopback ({reason})"
    logs = "\n".join(
        f"--- {n}:\n{(tmp_path / f'{n}.log').read_text(errors='replace')[-2000:]}" for n in procs
    )
    assert ok, f"[{mode}] liveliness seen: {seen}\nprobe: {probe_log[-2000:]}\n{logs}"
    assert not exited, f"[{mode}] exited early: {exited}\n{logs}"


def test_compose_plumbing_with_stand_in_services(tmp_path: Path) -> None:
    """The harness itself, today: stand-in services load their config from the compose env
    exactly as swarmd does, join zenoh across namespaces, and show a liveliness token."""
    stand_in = tmp_path / "stand_in.py"
    stand_in.write_text(STAND_IN)
    _run_swarm(tmp_path, [str(stand_in)], nodes=3, swarm="demo", expect_world_token=True)


def _swarmd_services_missing() -> str | None:
    for module in ("swarmd.daemon", "swarmd.world"):
        if find_spec(module) is None:
            return f"{module} is not written yet"
    help_text = subprocess.run(
        [sys.executable, "-m", "swarmd", "--help"],
        capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=30,
    ).stdout  # fmt: skip
    missing = [c for c in ("router", "world", "run") if c not in help_text]
    return f"swarmd has no {', '.join(missing)} command yet" if missing else None


def test_compose_swarm_runs(tmp_path: Path) -> None:
    """The real thing: router, world and 3 nodes as compose runs them; all are alive."""
    missing = _swarmd_services_missing()
    if missing:
        pytest.skip(missing)
    _run_swarm(tmp_path, ["-m", "swarmd"], nodes=3, swarm="demo", expect_world_token=True)


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--port", "0"], "--port: must be 1..65535, got 0"),
        (["--image", "bad image"], "--image: must be a non-empty image reference"),
        (["--out", "/nonexistent-swarmd/dc.yml"], "--out: no directory '/nonexistent-swarmd'"),
        (["--out", "/proc/swarmd-dc.yml"], "--out: /proc/swarmd-dc.yml: "),
    ],
)
def test_swarmd_compose_bad_flags_are_one_line_naming_the_flag(
    capsys: pytest.CaptureFixture[str], flags: list[str], says: str
) -> None:
    from swarmd.cli import main

    assert main(["compose", "--nodes", "3", *flags]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"swarmd compose: error: {says}")
