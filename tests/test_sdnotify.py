"""The systemd notify client against real AF_UNIX datagram sockets, as systemd provides them."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmd.sdnotify import Notifier

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "deploy" / "systemd" / "swarmd@.service"


def _receive(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[socket.socket, str]]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"swarmd-test-{uuid.uuid4().hex}"
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    yield sock, "@" + name
    sock.close()


@pytest.mark.parametrize("which", ["path_socket", "abstract_socket"])
def test_messages_reach_the_socket(which: str, request: pytest.FixtureRequest) -> None:
    sock, address = request.getfixturevalue(which)
    n = Notifier({"NOTIFY_SOCKET": address})
    assert n.enabled
    assert n.ready()
    assert _receive(sock) == "READY=1"
    assert n.watchdog()
    assert _receive(sock) == "WATCHDOG=1"
    assert n.status("3 peers\nranging")
    assert _receive(sock) == "STATUS=3 peers ranging"
    assert n.ready(status="up")
    assert _receive(sock) == "READY=1\nSTATUS=up"
    assert n.stopping()
    assert _receive(sock) == "STOPPING=1"
    n.close()
    assert not n.watchdog()


def test_no_socket_is_a_silent_no_op() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog()
    assert not n.status("x")
    assert not n.stopping()
    assert n.watchdog_interval() is None


def test_missing_socket_file_does_not_raise(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.enabled
    assert not n.ready()


def test_watchdog_interval() -> None:
    me = str(os.getpid())
    assert Notifier({"WATCHDOG_USEC": "10000000"}).watchdog_interval() == 5.0
    assert Notifier({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": me}).watchdog_interval() == 5.0
    other = str(os.getpid() + 1)
    assert (
        Notifier({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": other}).watchdog_interval() is None
    )
    assert Notifier({"WATCHDOG_USEC": "0"}).watchdog_interval() is None
    assert Notifier({"WATCHDOG_USEC": "soon"}).watchdog_interval() is None


def test_unit_file_has_the_required_settings() -> None:
    text = UNIT.read_text()
    for line in (
        "Type=notify",
        "NotifyAccess=main",
        "WatchdogSec=10s",
        "Restart=on-failure",
        "RestartSec=2s",
        "RestartPreventExitStatus=2",
        "TimeoutStartSec=infinity",
        "SystemCallErrorNumber=EPERM",
        "ExecStart=/opt/swarmd/venv/bin/swarmd run --config /etc/swarmd/%i.toml",
        "After=network-online.target",
        "Wants=network-online.target",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "CapabilityBoundingSet=",
    ):
        assert line in text.splitlines(), line


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not found")
def test_unit_file_verifies(tmp_path: Path) -> None:
    # verify needs the ExecStart binary to exist: point it at a stand-in in a copy of the unit.
    fake = tmp_path / "swarmd"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    unit = tmp_path / "swarmd@.service"
    unit.write_text(UNIT.read_text().replace("/opt/swarmd/venv/bin/swarmd", str(fake)))
    instance = tmp_path / "swarmd@node1.service"
    instance.symlink_to(unit)
    result = subprocess.run(
        ["systemd-analyze", "verify", str(instance)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    # Warnings name the unit file (e.g. an unknown key); complaints about other units are not ours.
    ours = [line for line in result.stderr.splitlines() if "swarmd@" in line]
    assert not ours, result.stderr
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not found")
def test_unit_file_security_exposure(tmp_path: Path) -> None:
    fake = tmp_path / "swarmd"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    unit = tmp_path / "swarmd@.service"
    unit.write_text(UNIT.read_text().replace("/opt/swarmd/venv/bin/swarmd", str(fake)))
    instance = tmp_path / "swarmd@node1.service"
    instance.symlink_to(unit)
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--threshold=25", str(instance)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    if "Unknown option" in result.stderr or "unrecognized option" in result.stderr:
        pytest.skip("this systemd-analyze has no --offline")
    match = re.search(r"Overall exposure level for \S+: ([0-9.]+)", result.stdout)
    assert match, result.stdout + result.stderr
    # systemd 252 rates the unit 1.9 ("OK"); anything above 2.5 means hardening was lost.
    assert float(match.group(1)) <= 2.5, result.stdout


_SECCOMP_CHILD = """
import ctypes, os, sys
lib = ctypes.CDLL("libseccomp.so.2")
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
action = int(sys.argv[1])
ctx = lib.seccomp_init(0x7FFF0000)  # allow the rest
for name in sys.argv[2].split(","):
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0:
        assert lib.seccomp_rule_add(ctx, action, nr, 0) == 0, name
assert lib.seccomp_load(ctx) == 0
os.execv(sys.executable, [sys.executable, "-m", "swarmd", *sys.argv[3:]])
"""


def _syscalls(group: str) -> set[str]:
    """The system calls of a systemd syscall group, nested groups expanded."""
    listing = subprocess.run(["systemd-analyze", "syscall-filter", group], capture_output=True,
                             text=True, check=True).stdout  # fmt: skip
    names: set[str] = set()
    for line in listing.splitlines()[1:]:
        name = line.strip()
        if not name or name.startswith("#"):
            continue
        names |= _syscalls(name) if name.startswith("@") else {name}
    return names


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not found")
def test_the_units_syscall_filter_lets_the_daemons_start() -> None:
    """The unit's denied calls, with its action for them, on real processes (not a verify).

    numpy's OpenBLAS calls mbind (in @resources) when it loads: with systemd's default
    action, killing the process, no swarmd command got past its imports.
    """
    try:
        import ctypes

        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        pytest.skip("libseccomp not found")
    lines = UNIT.read_text().splitlines()
    denied: set[str] = set()
    for line in lines:
        if line.startswith("SystemCallFilter=~"):
            for group in line.removeprefix("SystemCallFilter=~").split():
                denied |= _syscalls(group) if group.startswith("@") else {group}
    assert "mbind" in denied
    errno = next((ln.split("=", 1)[1] for ln in lines if ln.startswith("SystemCallErrorNumber=")),
                 None)  # fmt: skip
    action = 0x80000000 if errno is None else 0x00050000 | {"EPERM": 1}[errno]  # kill, or errno
    for argv in (["run", "--address", "1", "--check"], ["router", "--check"], ["world", "--check"]):
        done = subprocess.run(
            [sys.executable, "-c", _SECCOMP_CHILD, str(action), ",".join(sorted(denied)), *argv],
            capture_output=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO)),
        )  # fmt: skip
        assert done.returncode == 0, (argv, done.returncode, done.stderr.decode()[-500:])


def test_a_node_waiting_for_its_router_says_so_to_systemd(
    path_socket: tuple[socket.socket, str], tmp_path: Path
) -> None:
    sock, path = path_socket
    sock.settimeout(10.0)
    env = dict(os.environ, PYTHONPATH=str(REPO), NOTIFY_SOCKET=path)
    node = subprocess.Popen(
        [sys.executable, "-m", "swarmd", "run", "--address", "1", "--connect",
         "tcp/127.0.0.1:9"],  # nobody listens on the discard port
        env=env, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        message = _receive(sock)
    finally:
        node.terminate()
        node.wait(timeout=10)
    assert message == "STATUS=swarmd run: waiting for a zenoh router at tcp/127.0.0.1:9"
    assert node.returncode == 0
