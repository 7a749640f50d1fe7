"""`swarmd run` as a real process before its router exists: SIGTERM, and the real-time class."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.backends import free_port


def _start(command: str, *flags: str) -> subprocess.Popen[bytes]:
    """``swarmd COMMAND`` whose router does not exist (client mode waits for it forever)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return subprocess.Popen(
        [sys.executable, "-m", "swarmd", command, "--swarm", "t", "--connect", endpoint, *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip


def _start_node(*flags: str) -> subprocess.Popen[bytes]:
    return _start("run", "--address", "1", *flags)


def _threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def test_a_node_waiting_for_its_router_stops_at_sigterm() -> None:
    node = _start_node()
    try:
        time.sleep(1.5)  # well into the wait for the router
        assert node.poll() is None
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=5) == 0
    finally:
        node.kill()
        node.communicate()


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR needs root (CI runs as root)")
def test_realtime_puts_every_thread_of_the_node_in_sched_rr() -> None:
    node = _start_node("--realtime", "3")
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


@pytest.mark.parametrize("command", ["run", "world"])
@pytest.mark.parametrize("priority", ["0", "100"])
def test_a_realtime_priority_out_of_range_is_a_one_line_error(command: str, priority: str) -> None:
    flags = ("--realtime", priority)
    node = _start_node(*flags) if command == "run" else _start(command, *flags)
    _, err = node.communicate(timeout=30)
    assert node.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "--realtime" in lines[0] and "1..99" in lines[0]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may always take SCHED_RR")
def test_a_refused_realtime_class_is_a_one_line_error() -> None:
    node = _start_node("--realtime", "3")
    _, err = node.communicate(timeout=30)
    assert node.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "CAP_SYS_NICE" in lines[0]
