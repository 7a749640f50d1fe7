"""Zenoh security end to end: TLS, user/password and access control on a real router.

Test certificates are made here with openssl. A router, the world and two
nodes run as real processes with the configuration docs/security.md describes;
the test then acts as a dashboard, as a forging node and as an intruder.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from swarmd.config import TlsSection, ZenohSection, zenoh_config
from swarmd.daemon import free_port

ROOT = Path(__file__).resolve().parents[1]
SWARM = "sec"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def make_certificates(d: Path) -> tuple[Path, Path, Path]:
    """A throw-away CA and a router certificate for localhost signed by it."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=swarmd test CA")  # fmt: skip
    run("req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n"
    )
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")  # fmt: skip
    return d / "ca.pem", d / "router.pem", d / "router.key"


PASSWORDS = {"node-1": "p1", "node-2": "p2", "world": "pw", "dash": "pd"}


class Secured:
    def __init__(self, d: Path) -> None:
        self.dir = d
        self.ca, cert, key = make_certificates(d)
        self.endpoint = f"tls/localhost:{free_port()}"
        users = d / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
        (d / "router.toml").write_text(
            f'[zenoh]\nlisten = ["{self.endpoint}"]\nusers_file = "{users}"\n'
            f'[zenoh.tls]\ncertificate = "{cert}"\nprivate_key = "{key}"\n'
            f'[zenoh.access]\nswarm = "{SWARM}"\ndashboard_users = ["dash"]\n'
        )
        for user, password in PASSWORDS.items():
            (d / f"{user}.password").write_text(password + "\n")
        client = (
            '[zenoh]\nconnect = ["{endpoint}"]\nuser = "{user}"\npassword_file = "{pw}"\n'
            '[zenoh.tls]\nroot_ca_certificate = "{ca}"\n'
        )
        for user, head in (
            ("world", f'swarm = "{SWARM}"\nnodes = 2\n'),
            ("node-1", f'swarm = "{SWARM}"\n[node]\naddress = 1\n'),
            ("node-2", f'swarm = "{SWARM}"\n[node]\naddress = 2\n'),
            ("dash", f'swarm = "{SWARM}"\n'),
        ):
            pw = d / f"{user}.password"
            body = client.format(endpoint=self.endpoint, user=user, pw=pw, ca=self.ca)
            (d / f"{user}.toml").write_text(head + body)
        self.procs: list[subprocess.Popen[bytes]] = []

    def spawn(self, command: str, config: str) -> None:
        self.procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "swarmd", command, "--config", str(self.dir / config)],
                env=dict(os.environ, PYTHONPATH=str(ROOT)),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
        )

    def session(self, user: str | None, password: str | None = None, *, ca: bool = True) -> Any:
        pw_file = None
        if user is not None:
            pw_file = self.dir / f"{user}.try"
            pw_file.write_text(password if password is not None else PASSWORDS[user])
        section = ZenohSection(
            connect=[self.endpoint],
            tls=TlsSection(root_ca_certificate=self.ca) if ca else None,
            user=user,
            password_file=pw_file,
        )
        cfg = zenoh_config(section)
        cfg.insert_json5("connect/timeout_ms", "3000")  # fail, do not wait forever
        return zenoh.open(cfg)


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[Secured]:
    s = Secured(tmp_path)
    s.spawn("router", "router.toml")
    yield s
    for proc in s.procs:
        proc.terminate()
    for proc in s.procs:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def wait_for(what: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(0.05)
    return what()


def test_router_enforces_who_writes_where(secured: Secured) -> None:
    lock = threading.Lock()
    seen: list[tuple[str, Any]] = []

    def record(sample: Any) -> None:
        raw = sample.payload.to_bytes()
        try:
            value: Any = json.loads(raw)
        except ValueError:
            value = raw
        with lock:
            seen.append((str(sample.key_expr), value))

    dash = wait_session(lambda: secured.session("dash"))
    subs = [
        dash.declare_subscriber(f"swarmd/{SWARM}/*/range", record),
        dash.declare_subscriber(f"swarmd/{SWARM}/world/medium/tx/1", record),
    ]
    secured.spawn("world", "world.toml")
    secured.spawn("run", "node-1.toml")
    secured.spawn("run", "node-2.toml")

    def ranging() -> bool:
        with lock:
            nodes = {v["node"] for k, v in seen if k.endswith("/range") and isinstance(v, dict)}
        return nodes == {1, 2}

    assert wait_for(ranging, 30), "authenticated nodes over TLS did not range"

    # Node 2 forges node 1's range and node 1's radio transmissions; the dashboard writes.
    node2 = secured.session("node-2")
    node2.put(f"swarmd/{SWARM}/1/range", json.dumps({"node": 1, "distance_m": 99.0}))
    node2.put(f"swarmd/{SWARM}/world/medium/tx/1", b"\x01forged")
    node2.put(f"swarmd/{SWARM}/2/range", json.dumps({"node": 2, "distance_m": 77.0}))
    dash_writer = secured.session("dash")
    dash_writer.put(f"swarmd/{SWARM}/1/range", json.dumps({"node": 1, "distance_m": 55.0}))

    def own_key_delivered() -> bool:
        with lock:
            return any(isinstance(v, dict) and v.get("distance_m") == 77.0 for _, v in seen)

    assert wait_for(own_key_delivered, 5), "a node's put under its own key must pass"
    time.sleep(0.5)
    with lock:
        forged = [v for _, v in seen if isinstance(v, dict) and v.get("distance_m") in (99.0, 55.0)]
        injected = [v for k, v in seen if k.endswith("/medium/tx/1") and v == b"\x01forged"]
    assert forged == [], "the router let a forged range through"
    assert injected == [], "the router let a forged transmission through"
    for sub in subs:
        sub.undeclare()
    for s in (dash, node2, dash_writer):
        s.close()


def test_swarmds_own_viewer_logs_in_with_a_config_file(secured: Secured) -> None:
    """``swarmd watch --config``: the dashboard user's TLS and password, from its file."""
    secured.spawn("world", "world.toml")
    secured.spawn("run", "node-1.toml")
    secured.spawn("run", "node-2.toml")
    watch = [sys.executable, "-m", "swarmd", "watch", "--config", str(secured.dir / "dash.toml")]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    table = ""
    for _ in range(3):  # the router and the nodes are still starting
        done = subprocess.run([*watch, "--once", "4"], env=env, capture_output=True, timeout=60)
        assert done.returncode == 0, done.stderr.decode()
        table = done.stdout.decode()
        if f"swarm {SWARM}: 2 nodes, 2 alive" in table and "1->2" in table:
            break
    assert f"swarm {SWARM}: 2 nodes, 2 alive" in table and "1->2" in table, table


def test_wrong_password_unknown_user_and_untrusted_server_are_refused(secured: Secured) -> None:
    good = wait_session(lambda: secured.session("dash"))  # the router is up
    good.close()
    with pytest.raises(zenoh.ZError):
        secured.session("node-1", "not-the-password")
    with pytest.raises(zenoh.ZError):
        secured.session("mallory", "anything")
    with pytest.raises(zenoh.ZError):
        secured.session(None)  # no credentials at all
    with pytest.raises(zenoh.ZError):
        secured.session("dash", ca=False)  # without the CA the router's certificate is not trusted


def wait_session(open_session: Callable[[], Any], timeout: float = 20) -> Any:
    """A session, once the router accepts them (it is still starting)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session()
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
