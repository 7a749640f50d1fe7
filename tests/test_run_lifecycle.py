"""`swarmd run`, `world`, `router`, `demo` as processes: start-up failures, SIGTERM, SCHED_RR."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swarmd.daemon import WAITING_NOTE_S, free_port
from tests.demo_swarm import wait_port


def _start(command: str, *flags: str) -> subprocess.Popen[bytes]:
    """``swarmd COMMAND`` whose router does not exist (client mode waits for it forever)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return subprocess.Popen(
        [sys.executable, "-m", "swarmd", command, "--swarm", "t", "--connect", endpoint, *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip


def _start_node(*flags: str) -> subprocess.Popen[bytes]:
    return _start("run", "--address", "1", *flags)


def _start_router(*flags: str) -> subprocess.Popen[bytes]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return subprocess.Popen(
        [sys.executable, "-m", "swarmd", "router", "--listen", endpoint, *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip


def _threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def test_a_node_waiting_for_its_router_says_so_and_stops_at_sigterm() -> None:
    node = _start_node()
    try:
        time.sleep(WAITING_NOTE_S + 1.0)  # well into the wait for the router
        assert node.poll() is None
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=5) == 0
    finally:
        node.kill()
        _, err = node.communicate()
    endpoint = node.args[node.args.index("--connect") + 1]  # type: ignore[union-attr]
    assert err.decode().splitlines() == [f"swarmd run: waiting for a zenoh router at {endpoint}"]


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR needs root (CI runs as root)")
@pytest.mark.parametrize("command", ["run", "router"])
def test_realtime_puts_every_thread_in_sched_rr(command: str) -> None:
    node = _start_node("--realtime", "3") if command == "run" else _start_router("--realtime", "3")
    try:
        deadline = time.monotonic() + 10
        while len(_threads(node.pid)) < 4 and time.monotonic() < deadline:  # zenoh's are up
            assert node.poll() is None, node.communicate()
            time.sleep(0.1)
        threads = _threads(node.pid)
        assert len(threads) >= 4
        policies = {tid: os.sched_getscheduler(tid) for tid in threads}
        assert set(policies.values()) == {os.SCHED_RR}, policies
        assert {os.sched_getparam(tid).sched_priority for tid in threads} == {3}
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=5) == 0
    finally:
        node.kill()
        node.communicate()


@pytest.mark.parametrize("command", ["run", "world", "router"])
@pytest.mark.parametrize("priority", ["0", "100"])
def test_a_realtime_priority_out_of_range_is_a_one_line_error(command: str, priority: str) -> None:
    flags = ("--realtime", priority)
    start = {"run": _start_node, "router": _start_router}.get(command)
    node = start(*flags) if start else _start(command, *flags)
    _, err = node.communicate(timeout=30)
    assert node.returncode == 2
    lines = err.decode().strip().splitlines()  # argparse's usage, then the error
    assert "Traceback" not in err.decode()
    assert "--realtime" in lines[-1] and "1..99" in lines[-1]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may always take SCHED_RR")
def test_a_refused_realtime_class_is_a_one_line_error() -> None:
    node = _start_node("--realtime", "3")
    _, err = node.communicate(timeout=30)
    assert node.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "CAP_SYS_NICE" in lines[0]


@pytest.mark.parametrize("command", ["router", "run", "world"])
def test_an_endpoint_in_use_is_a_one_line_error(command: str) -> None:
    """Another process holds the port to listen on: exit 1 with zenoh's reason, no traceback."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        # The world has no --listen flag: its environment overrides say the same.
        env = dict(os.environ, SWARMD_ZENOH__MODE="peer", SWARMD_ZENOH__LISTEN=f'["{endpoint}"]')
        if command == "router":
            env = dict(os.environ)
        args = {"router": ["--listen", endpoint], "run": ["--address", "1"], "world": []}[command]
        proc = subprocess.run([sys.executable, "-m", "swarmd", command, *args],
                              capture_output=True, timeout=30, env=env)  # fmt: skip
    lines = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 1, lines
    assert len(lines) == 1, lines
    assert "cannot open the zenoh session: " in lines[0]
    assert "Address already in use" in lines[0] and ".rs:" not in lines[0]


def test_sigterm_repeated_while_stopping_still_exits_0() -> None:
    """systemd (or an impatient user) may signal again during the stop; the exit stays clean.
    Without care, a SIGTERM during the interpreter's teardown killed the process (-15)."""
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "swarmd", "router", "--listen",
                               f"tcp/127.0.0.1:{port}"], stderr=subprocess.PIPE)  # fmt: skip
    try:
        wait_port(port, 20.0)
        deadline = time.monotonic() + 20.0
        while router.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(ProcessLookupError):
                router.send_signal(signal.SIGTERM)
            time.sleep(0.003)
    finally:
        if router.poll() is None:
            router.kill()
    assert router.wait(timeout=10) == 0, router.stderr.read().decode() if router.stderr else ""


def _demo(endpoint: str, nodes: int, duration_s: float, tmp: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "swarmd", "demo", "--nodes", str(nodes),
                             "--duration", str(duration_s), "--listen", endpoint,
                             "--plot", str(tmp / f"demo-{nodes}.png")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip


def _finish(demo: subprocess.Popen[bytes], timeout: float) -> str:
    """The demo's report (stdout), then why it stopped early if it did (stderr)."""
    try:
        stdout, stderr = demo.communicate(timeout=timeout)
    finally:  # the demo's router, world and nodes too, whatever happened
        with contextlib.suppress(ProcessLookupError):
            os.killpg(demo.pid, signal.SIGKILL)
    return stdout.decode() + (stderr or b"").decode()


def test_a_second_demo_on_a_taken_endpoint_stops_at_once_and_leaves_the_first_alone(
    tmp_path: Path,
) -> None:
    """Two `make demo` at once: the second's router cannot listen, so nothing else of it
    starts (its world would join the first demo's router and publish other truth)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = _demo(endpoint, 3, 10.0, tmp_path)
    try:
        wait_port(int(endpoint.rsplit(":", 1)[1]), 30.0, first)
        started = time.monotonic()
        out = _finish(_demo(endpoint, 2, 30.0, tmp_path), 60.0)
        took = time.monotonic() - started
        assert f"'swarmd router --listen {endpoint}' stopped early" in out, out
        assert "cannot open the zenoh session" in out and "Address already in use" in out
        assert "all pairs:" not in out  # it reported nobody's distances
        assert took < 20  # not the 60 s wait for nodes that never come up
    finally:
        first_out = _finish(first, 60.0)
    assert first.returncode == 0, first_out
    # The first demo's distances are its own world's: centimetres off its truth.
    mae_cm = float(first_out.split("MAE ")[-1].split(" cm")[0])
    assert mae_cm < 10.0, first_out


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError), open(f"/proc/{entry}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(entry))
    return kids


def test_a_killed_demo_takes_its_router_world_and_nodes_with_it() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    demo = subprocess.Popen([sys.executable, "-m", "swarmd", "demo", "--nodes", "2",
                             "--duration", "60", "--listen", endpoint],
                            stdout=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        while len(kids := _children(demo.pid)) < 4 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(kids) == 4  # router, world, two nodes
        demo.kill()
        demo.wait()
        deadline = time.monotonic() + 15
        alive = kids
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [k for k in kids if os.path.exists(f"/proc/{k}") and not _zombie(k)]
        assert not alive
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(demo.pid, signal.SIGKILL)


def _zombie(pid: int) -> bool:
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    return True


@pytest.mark.parametrize(
    "command",
    [["world"], ["watch"], ["record", "--out", "{tmp}/r.mcap"], ["foxglove", "--port", "0"]],
)
def test_a_client_waiting_for_its_router_says_so_and_stops_at_sigint(
    command: list[str], tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    args = [a.format(tmp=tmp_path) for a in command]
    proc = subprocess.Popen([sys.executable, "-m", "swarmd", *args, "--connect", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        time.sleep(WAITING_NOTE_S + 1.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=5)
    finally:
        proc.kill()
        _, err = proc.communicate()
    assert f"swarmd {args[0]}: waiting for a zenoh router at {endpoint}" in err.decode()


def test_a_second_world_of_one_swarm_refuses_to_start() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def swarmd(*args: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen([sys.executable, "-m", "swarmd", *args],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip

    router = swarmd("router", "--listen", endpoint)
    world = swarmd("world", "--swarm", "w", "--connect", endpoint)
    try:
        wait_port(int(endpoint.rsplit(":", 1)[1]), 20.0, router)
        time.sleep(2.0)  # the first world is up and its token declared
        assert world.poll() is None
        second = swarmd("world", "--swarm", "w", "--connect", endpoint)
        try:
            _, err = second.communicate(timeout=30)
        finally:
            second.kill()
        lines = err.decode().strip().splitlines()
        assert second.returncode == 1 and len(lines) == 1, lines
        assert "another world serves swarm 'w'" in lines[0]
        assert world.poll() is None  # the first one goes on
    finally:
        for proc in (world, router):
            proc.kill()
            proc.communicate()


def test_a_demo_run_as_a_service_keeps_systemds_notifications_to_itself(tmp_path: Path) -> None:
    """Under systemd the demo inherits $NOTIFY_SOCKET; its world and nodes must not, or with
    NotifyAccess=all their READY=1 and STATUS= lines would speak for the demo."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as service_socket:
        path = str(tmp_path / "notify")
        service_socket.bind(path)
        service_socket.settimeout(0.2)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="2000000")
        demo = subprocess.Popen(
            [sys.executable, "-m", "swarmd", "demo", "--nodes", "2", "--duration", "2",
             "--listen", endpoint, "--plot", str(tmp_path / "demo.png")],
            stdout=subprocess.PIPE, env=env, start_new_session=True,
        )  # fmt: skip
        received = []
        try:
            while demo.poll() is None:
                with contextlib.suppress(TimeoutError):
                    received.append(service_socket.recv(4096))
        finally:
            out = _finish(demo, 60.0)
    assert demo.returncode == 0, out
    assert "all pairs:" in out  # the nodes did come up and range
    assert received == []
