"""A virtual swarm for the observability tests: ``swarmd demo`` in a process, as a user runs it.

``swarmd demo`` starts the router, the world and the nodes itself; the tests then
point the tool under test (``swarmd record``, ``foxglove``, ``dashboard``) at its
router, exactly as a second terminal would.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from swarmd.daemon import free_port

ROOT = Path(__file__).resolve().parents[1]


def swarmd(*args: str, **kw: object) -> subprocess.Popen[bytes]:
    """``python -m swarmd ARGS`` from this checkout, in a session of its own."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "swarmd", *args], env=env,
                            start_new_session=True, **kw)  # type: ignore[call-overload]  # fmt: skip


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    """Signal a process (its whole session on a timeout) and wait for it."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait()


def wait_port(
    port: int, timeout: float, proc: subprocess.Popen[bytes] | None = None, log: Path | None = None
) -> None:
    """Until something listens on 127.0.0.1:``port``; fails at once if ``proc`` exits."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(log.read_text() if log is not None else f"exit {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on {port}")


@contextlib.contextmanager
def demo_swarm(swarm: str, nodes: int, tmp: Path, duration_s: float = 300.0) -> Iterator[str]:
    """``swarmd demo`` on a free port for the block; yields the router's endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = (tmp / "demo.log").open("wb")
    proc = swarmd("demo", "--nodes", str(nodes), "--duration", str(duration_s), "--listen",
                  endpoint, "--swarm", swarm, "--plot", str(tmp / "demo.png"),
                  stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        wait_port(int(endpoint.rsplit(":", 1)[1]), 30.0, proc, tmp / "demo.log")
        yield endpoint
    finally:
        # SIGINT: the demo stops its router, world and nodes before it exits.
        stop(proc)
        log.close()


def wait_ranging(endpoint: str, swarm: str, nodes: list[int], timeout: float = 45.0) -> None:
    """Until every ordered pair of ``nodes`` has published a distance (a plain zenoh client)."""
    import json
    import threading

    import zenoh

    want = {(a, b) for a in nodes for b in nodes if a != b}
    seen: set[tuple[int, int]] = set()
    done = threading.Event()

    def on_range(sample: zenoh.Sample) -> None:
        r = json.loads(sample.payload.to_bytes())
        seen.add((r["node"], r["peer"]))
        if want <= seen:
            done.set()

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "-1")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(cfg) as session:
        sub = session.declare_subscriber(f"swarmd/{swarm}/*/range", on_range)
        try:
            assert done.wait(timeout), f"pairs never ranged: {sorted(want - seen)}"
        finally:
            sub.undeclare()
