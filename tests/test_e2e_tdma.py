"""SRv2 over TDMA end to end: 8 real node processes over the zenoh medium, mac = "tdma".

The nodes start at random moments, follow the lowest ID's frame, and schedule 12
slots between them; the schedule is checked from the published ``tdma`` payloads
and the world's truth alone (tdma_check), and the nodes range in their slots.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from swarmd.api import TdmaPayload
from swarmd.daemon import free_port
from swarmd.sim.tdma_check import check_schedule
from tests.test_e2e_daemon import ROOT, observer_session, shut_down

SWARM = "tdma"
NODES = list(range(1, 9))
N_SLOTS = 12
#: The world's default channel range: its 8 nodes in a 5 m box all hear each other.
RANGE_M = 30.0


class Swarm:
    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.lock = threading.Lock()
        self.tdma: dict[int, TdmaPayload] = {}
        self.ranges: set[tuple[int, int]] = set()
        self.truth: dict[int, list[float]] = {}
        self.session: Any = None

    def delayed_tx(self) -> dict[str, int]:
        """Every node's delayed-TX counters and late refusals (status queryable), summed."""
        total = {"at_time": 0, "moved": 0, "late": 0}
        for addr in NODES:
            replies = list(self.session.get(f"swarmd/{SWARM}/{addr}/status", timeout=5.0))
            assert replies and replies[0].ok, addr
            counters = json.loads(replies[0].ok.payload.to_bytes())["counters"]
            total["at_time"] += counters["delayed_tx"]["at_time"]
            total["moved"] += counters["delayed_tx"]["moved"]
            total["late"] += counters["tx_failed"].get("late", 0)
        return total

    def spawn(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "swarmd", *args],
                env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )

    def on_sample(self, sample: Any) -> None:
        leaf = str(sample.key_expr).rsplit("/", 1)[-1]
        payload = json.loads(sample.payload.to_bytes())
        with self.lock:
            if leaf == "tdma":
                p = TdmaPayload.model_validate(payload)  # the published shape is the model's
                self.tdma[p.node] = p
            elif leaf == "range":
                self.ranges.add((payload["node"], payload["peer"]))
            elif leaf == "truth":
                self.truth = {int(a): list(p) for a, p in payload["positions"].items()}

    def settled(self) -> bool:
        with self.lock:
            return len(self.tdma) == len(NODES) and all(p.converged for p in self.tdma.values())


def wait(what: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(0.05)
    return bool(what())


@pytest.fixture
def swarm() -> Iterator[Swarm]:
    sw = Swarm()
    sw.spawn("router", "--listen", sw.endpoint)
    session = sw.session = observer_session(sw.endpoint)
    subs = [
        session.declare_subscriber(f"swarmd/{SWARM}/{what}", sw.on_sample)
        for what in ("*/tdma", "*/range", "world/truth")
    ]
    sw.spawn("world", "--swarm", SWARM, "--nodes", str(len(NODES)), "--connect", sw.endpoint,
             env={"SWARMD_FAULTS__CONTROL": "true"})  # fmt: skip
    # Each slot's frame is handed to the backend 20 ms ahead (two slots), not the default 5:
    # a request crosses the router to the world, and on a loaded host that takes more than
    # 5 ms now and then (docs/benchmarks.md § Slots on air).
    env = {"SWARMD_MAC": "tdma", "SWARMD_TDMA__N_SLOTS": str(N_SLOTS),
           "SWARMD_TDMA__SLOT_MS": "10", "SWARMD_BACKENDS__ZENOH__TX_LEAD_S": "0.02"}  # fmt: skip
    for addr in NODES:
        sw.spawn("run", "--address", str(addr), "--swarm", SWARM, "--connect", sw.endpoint,
                 env=env)  # fmt: skip
    try:
        yield sw
    finally:
        shut_down(sw.procs, subs, session)


def test_eight_nodes_converge_to_a_conflict_free_schedule_and_range_in_it(swarm: Swarm) -> None:
    assert wait(swarm.settled, 60), {a: (p.send_slots, p.converged) for a, p in swarm.tdma.items()}
    before = swarm.delayed_tx()
    time.sleep(1.0)  # a few more frames: the schedule must hold
    with swarm.lock:
        tdma = dict(swarm.tdma)
        truth = dict(swarm.truth)
    assert set(truth) >= set(NODES)
    schedule = {a: p.send_slots for a, p in tdma.items()}
    report = check_schedule(truth, RANGE_M, schedule, n_slots=N_SLOTS)
    assert report.ok, (report.conflicts, schedule)
    assert report.idle_nodes == 0  # all 12 slots in use
    assert sum(len(s) for s in schedule.values()) == N_SLOTS
    for p in tdma.values():
        assert p.root == 1 and p.frame_s == pytest.approx(2 * N_SLOTS * 0.010)
        # Each node's view of the others is what they publish themselves.
        for entry in p.neighbors:
            assert entry.send_slots == tdma[entry.peer].send_slots
    # They range, in their slots, with everyone.
    want = {(a, b) for a in NODES for b in NODES if a != b}
    assert wait(lambda: want <= swarm.ranges, 10), want - swarm.ranges
    # swarmd watch shows the slot grid: one row per node, its own slots marked.
    shown = subprocess.run(
        [sys.executable, "-m", "swarmd", "watch", "--connect", swarm.endpoint, "--swarm", SWARM,
         "--once", "2"],
        env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60,
    ).stdout  # fmt: skip
    assert f"TDMA: {N_SLOTS} slots of 10 ms" in shown, shown
    rows = {
        int(line.split()[0]): line.split()[1] for line in shown.splitlines() if ", root 1," in line
    }
    assert set(rows) == set(NODES), shown
    for addr, cells in rows.items():
        assert [s + 1 for s, c in enumerate(cells) if c == "#"] == schedule[addr], shown
    # Slots are met by the radio's delayed TX: on air at the radio time asked for (to the
    # DW3000's 8 ns). A frame the loop handed over too late is refused, and only the one
    # after such a refusal may be moved (soft, so the radio clock estimate recovers).
    after = swarm.delayed_tx()
    at_time, moved, late = (after[k] - before[k] for k in ("at_time", "moved", "late"))
    assert at_time > 8 * 2 * 3  # every node, both cycles, several frames
    assert late <= 0.05 * (at_time + late), (at_time, moved, late)
    assert moved <= late + 1, (at_time, moved, late)  # + 1: a refusal just before the window


def test_a_node_whose_radio_clock_jumps_back_keeps_its_slots(swarm: Swarm) -> None:
    """Node 3's counter jumps 2 s back: it goes on in its slots (it used to fall silent for
    the 2 s, and its neighbours released its slots), and its ``tdma`` payload counts it."""
    assert wait(swarm.settled, 60), {a: (p.send_slots, p.converged) for a, p in swarm.tdma.items()}
    replies = list(swarm.session.get(
        f"swarmd/{SWARM}/world/control/clock", payload=json.dumps({"node": 3, "jump_ticks":
        -2 * 499_200_000 * 128}), timeout=5.0))  # fmt: skip
    assert len(replies) == 1 and replies[0].ok is not None, replies
    with swarm.lock:
        slots = {a: p.send_slots for a, p in swarm.tdma.items()}
        swarm.ranges.clear()
    jumped = lambda: swarm.tdma[3].clock_jumps == 1  # noqa: E731
    assert wait(jumped, 5.0), swarm.tdma[3]
    time.sleep(1.0)  # 4 frames of 240 ms: a silent node's slots would be released by now
    with swarm.lock:
        tdma = dict(swarm.tdma)
        ranges = set(swarm.ranges)
    assert {a: p.send_slots for a, p in tdma.items()} == slots
    assert all(p.converged for p in tdma.values())
    assert {(a, 3) for a in NODES if a != 3} <= ranges, ranges  # everyone still hears 3
