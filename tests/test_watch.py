"""``swarmd watch``: the layout (pure), and the live view against a real zenoh router."""

from __future__ import annotations

import asyncio
import io
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any, Literal

import pytest
import zenoh

from swarmd import api
from swarmd.config import ZenohSection, zenoh_config
from swarmd.daemon import free_port
from swarmd.watch import CLEAR_HOME, WatchState, apply, render, run_watch, watch

SWARM = "wt"


def _range(node: int, peer: int, d: float, seq: int = 1) -> bytes:
    p = api.RangePayload(
        node=node, t=1.0, peer=peer, distance_m=d, kind="regular", seq=seq, tof_ticks=600
    )
    return p.model_dump_json().encode()


def _health(
    node: int, sent: int, received: int, state: Literal["up", "down", "connecting"] = "up"
) -> bytes:
    backend = api.BackendHealthPayload(
        name="zenoh", state=state, tx_requested=sent, tx_done=sent, tx_failed={},
        rx_frames=received, dropped={}, reconnects=0, detail="",
    )  # fmt: skip
    p = api.HealthPayload(
        node=node, t=1.0, uptime_s=42.0, frames_sent=sent, frames_received=received,
        frames_processed=received, dropped={}, distances=3, late_tx=0, backend=backend,
        loop_lag_ms=0.1,
    )  # fmt: skip
    return p.model_dump_json().encode()


def _truth(positions: dict[str, tuple[float, float, float]]) -> bytes:
    return api.TruthPayload(t=1.0, node="world", positions=positions).model_dump_json().encode()


def _neighbors(node: int, peer: int, d: float) -> bytes:
    entry = api.NeighborEntry(
        peer=peer, last_heard=1.0, frames_received=5, distances=4, period_s=0.05, distance_m=d
    )
    return api.NeighborsPayload(node=node, t=1.0, neighbors=[entry]).model_dump_json().encode()


def _row(text: str, start: str) -> list[str]:
    for line in text.splitlines():
        if line.strip().startswith(start):
            return line.split()
    raise AssertionError(f"no line starting with {start!r} in:\n{text}")


# --------------------------------------------------------------------------- render (pure)


def test_render_empty() -> None:
    text = render(WatchState("demo"))
    assert "swarm demo: 0 nodes, 0 alive, no truth" in text
    assert "(no node seen yet)" in text and "(no distance yet)" in text
    assert "\x1b" not in text and "world" not in text


def test_render_nodes_pairs_rates_and_errors() -> None:
    s = WatchState(SWARM)
    k = f"swarmd/{SWARM}"
    apply(s, f"{k}/1/alive", b"", deleted=False, now=0.0)
    apply(s, f"{k}/2/alive", b"", deleted=False, now=0.0)
    apply(s, f"{k}/2/alive", b"", deleted=True, now=1.0)
    apply(s, f"{k}/1/health", _health(1, 250, 480), deleted=False, now=1.0)
    apply(s, f"{k}/world/truth", _truth({"1": (0, 0, 0), "2": (3, 4, 0)}), deleted=False, now=9.5)
    for i in range(20):  # 21 distances from node 1 in its first 2.5 s: 8.4 per s
        apply(s, f"{k}/1/range", _range(1, 2, 5.1, seq=i + 1), deleted=False, now=8.0 + i * 0.1)
    apply(s, f"{k}/1/range", _range(1, 2, 4.9, seq=99), deleted=False, now=10.0)
    apply(s, f"{k}/2/neighbors", _neighbors(2, 1, 5.02), deleted=False, now=10.0)
    apply(s, f"{k}/1/neighbors", _neighbors(1, 2, 7.0), deleted=False, now=10.0)  # range wins
    # Ignored: another swarm, the medium's binary traffic, junk, a non-numeric node.
    apply(s, "swarmd/other/3/range", _range(3, 1, 1.0), deleted=False, now=10.0)
    apply(s, f"{k}/world/medium/tx/1", b"\x00\x01", deleted=False, now=10.0)
    apply(s, f"{k}/4/range", b"{not json", deleted=False, now=10.0)
    apply(s, f"{k}/x/range", _range(1, 2, 1.0), deleted=False, now=10.0)
    apply(s, f"{k}/world/alive", b"", deleted=False, now=0.0)
    s.now = 10.5
    text = render(s)

    assert f"swarm {SWARM}: 2 nodes, 1 alive, truth 1.0 s old, world up" in text
    assert _row(text, "1 ") == ["1", "yes", "zenoh", "up", "250", "480", "8.4", "42"]
    assert _row(text, "2 ") == ["2", "LOST", "-", "-", "-", "-", "-"]
    assert "   4  " not in text  # an invalid sample does not make a node
    assert _row(text, "1->2") == ["1->2", "4.900", "5.000", "-0.100", "0.5"]
    assert _row(text, "2->1") == ["2->1", "5.020", "5.000", "+0.020", "0.5"]
    assert "3->" not in text and "1 invalid samples ignored" in text


def test_slot_grid_shows_send_candidate_and_shared_slots() -> None:
    s = WatchState(SWARM)

    def tdma(node: int, send: list[int], cand: list[int], peer: int, peer_send: list[int]) -> bytes:
        entry = api.TdmaNeighborEntry(peer=peer, send_slots=peer_send, candidate_slots=[])
        return api.TdmaPayload(
            node=node, t=1.0, frame=7, n_slots=6, slot_s=0.01, guard_s=0.0002, frame_s=0.12,
            send_slots=send, candidate_slots=cand, converged=not cand, root=1,
            neighbors=[entry], late_tx=0,
        ).model_dump_json().encode()  # fmt: skip

    apply(s, f"swarmd/{SWARM}/1/tdma", tdma(1, [1, 3], [], 2, [2, 3]), deleted=False, now=0.0)
    apply(s, f"swarmd/{SWARM}/2/tdma", tdma(2, [2, 3], [5], 1, [1, 3]), deleted=False, now=0.0)
    text = render(s)
    assert "TDMA: 6 slots of 10 ms, frames of 120 ms" in text
    assert _row(text, "slot") == ["slot", "123456"]
    grid = [line.split()[:2] for line in text.splitlines() if "frame 7, root 1" in line]
    assert grid == [["1", "#.!..."], ["2", ".#!.+."]]
    assert "1 candidates" in text and "converged" in text


def test_rate_window_forgets_old_distances() -> None:
    s = WatchState(SWARM)
    for i in range(10):
        apply(s, f"swarmd/{SWARM}/5/range", _range(5, 6, 1.0), deleted=False, now=float(i))
    s.now = 9.0
    assert _row(render(s), "5 ")[-2] == "1.2"  # 6 in the last 5 s (4.0 .. 9.0)
    s.now = 100.0
    assert _row(render(s), "5 ")[-2] == "0.0"
    assert _row(render(s), "5->6")[-1] == "91.0"  # age of the pair's last distance


def test_truth_without_the_pair_leaves_error_empty() -> None:
    s = WatchState(SWARM)
    apply(s, f"swarmd/{SWARM}/9/health", b"{}", deleted=False, now=0.0)
    apply(s, f"swarmd/{SWARM}/world/truth", _truth({"1": (0, 0, 0)}), deleted=False, now=0.0)
    apply(s, f"swarmd/{SWARM}/1/range", _range(1, 9, 2.0), deleted=False, now=0.0)
    text = render(s)
    assert _row(text, "1->9") == ["1->9", "2.000", "-", "-", "0.0"]
    assert _row(text, "1 ")[:2] == ["1", "?"]  # never saw its liveliness token
    assert "1 invalid samples ignored" in text


# --------------------------------------------------------------------------- live, over zenoh


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    section = ZenohSection(mode="router", connect=[], listen=[endpoint])
    session: Any = zenoh.open(zenoh_config(section))
    yield endpoint
    session.close()


def _client(endpoint: str) -> Any:
    return zenoh.open(zenoh_config(ZenohSection(mode="client", connect=[endpoint])))


async def _publish(session: Any, stop: asyncio.Event) -> None:
    """Two nodes ranging each other, with health, truth and liveliness, every 50 ms."""
    k = f"swarmd/{SWARM}"
    tokens = [session.liveliness().declare_token(f"{k}/{n}/alive") for n in ("1", "2", "world")]
    seq = 0
    try:
        while not stop.is_set():
            seq += 1
            session.put(f"{k}/1/range", _range(1, 2, 3.05, seq))
            session.put(f"{k}/2/range", _range(2, 1, 2.97, seq))
            session.put(f"{k}/1/health", _health(1, 10 + seq, 20 + seq))
            session.put(f"{k}/2/health", _health(2, 30, 40, state="connecting"))
            session.put(f"{k}/world/truth", _truth({"1": (0, 0, 0), "2": (3, 0, 0)}))
            session.put(f"{k}/world/medium/tx/1", b"\x01\x02")  # not for dashboards
            await asyncio.sleep(0.05)
    finally:
        for t in tokens:
            t.undeclare()


async def test_watch_shows_a_live_swarm(router: str) -> None:
    publisher, viewer = _client(router), _client(router)
    stop = asyncio.Event()
    try:
        task = asyncio.create_task(_publish(publisher, stop))
        out = io.StringIO()
        rc = await watch(viewer, SWARM, out=out, refresh_s=0.1, once_after_s=1.2)
        stop.set()
        await task
    finally:
        publisher.close()
        viewer.close()
    assert rc == 0
    text = out.getvalue()
    assert text.count("swarmd watch:") == 1 and "\x1b" not in text
    assert f"swarm {SWARM}: 2 nodes, 2 alive, truth" in text and text.count(", world up") == 1
    row1, row2 = _row(text, "1 "), _row(text, "2 ")
    assert row1[:4] == ["1", "yes", "zenoh", "up"] and int(row1[4]) > 10
    assert row2[:6] == ["2", "yes", "zenoh", "connecting", "30", "40"]
    assert float(row1[6]) > 3  # ~20 distances per second
    assert _row(text, "1->2")[1:4] == ["3.050", "3.000", "+0.050"]
    assert _row(text, "2->1")[1:4] == ["2.970", "3.000", "-0.030"]
    assert "invalid" not in text


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


async def test_watch_refreshes_in_place_on_a_tty(router: str) -> None:
    viewer = _client(router)
    out = _Tty()
    try:
        task = asyncio.create_task(watch(viewer, SWARM, out=out, refresh_s=0.05))
        await asyncio.sleep(0.4)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    finally:
        viewer.close()
    frames = out.getvalue().split(CLEAR_HOME)
    assert frames[0] == "" and len(frames) >= 4
    assert all(f.startswith("swarmd watch:") for f in frames[1:])


async def test_run_watch_opens_and_closes_its_session(router: str) -> None:
    publisher = _client(router)
    token = publisher.liveliness().declare_token(f"swarmd/{SWARM}/7/alive")
    out = io.StringIO()
    try:
        rc = await run_watch([router], SWARM, out=out, once_after_s=0.5)
    finally:
        token.undeclare()
        publisher.close()
    assert rc == 0
    assert _row(out.getvalue(), "7 ")[:2] == ["7", "yes"]


def _watch_process(*flags: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "swarmd", "watch", "--swarm", SWARM, *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_watch_once_without_a_router_gives_up_in_time() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    viewer = _watch_process("--connect", endpoint, "--once", "1")
    try:
        _, err = viewer.communicate(timeout=30)
    finally:
        viewer.kill()
    assert time.monotonic() - started < 15
    assert viewer.returncode == 1
    assert err == f"swarmd watch: error: no zenoh router at {endpoint} within 1 s\n"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("where", ["watching", "waiting for a router"])
def test_watch_exits_0_at_sigint_and_sigterm(router: str, sig: signal.Signals, where: str) -> None:
    endpoint = router if where == "watching" else f"tcp/127.0.0.1:{free_port()}"
    viewer = _watch_process("--connect", endpoint, "--refresh", "0.1")
    try:
        assert viewer.stdout is not None and viewer.stderr is not None
        if where == "watching":
            assert viewer.stdout.readline().startswith("swarmd watch:")  # a frame: it is up
        else:
            assert "waiting for a zenoh router" in viewer.stderr.readline()
        viewer.send_signal(sig)
        _, err = viewer.communicate(timeout=10)
    finally:
        viewer.kill()
    assert viewer.returncode == 0, err
    assert "Traceback" not in err
