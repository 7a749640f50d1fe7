"""Fault injection with real processes: a router restart, a node restart, a flooding neighbour,
a radio clock wrapping at 2^40 and a radio clock that jumps.

The swarm is the one of tests/test_e2e_daemon.py (router, world, five nodes as
``python -m swarmd`` processes), observed only through the public zenoh API. The
clock tests drive the world's fault control (``[faults] control``), which only
their fixture turns on.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from swarmd.backends.medium_wire import encode_tx
from swarmd.bench_daemon import node_counters
from swarmd.mac import wire
from swarmd.mac.dstwr import TS_WRAP
from swarmd.mac.ranging import SwarmRanging
from swarmd.sim.clock import TICKS_PER_S
from tests.test_e2e_daemon import NODES, SWARM, Swarm, all_pairs, swarm

__all__ = ["swarm"]  # the fixture

WRAP_S = TS_WRAP / TICKS_PER_S  # 17.2 s
WITH_3 = {(3, a) for a in NODES if a != 3} | {(a, 3) for a in NODES if a != 3}


def _endpoint_up(endpoint: str, timeout: float) -> float:
    """Wait until the router accepts TCP connections; the moment it did."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return time.monotonic()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


def _session(endpoint: str) -> zenoh.Session:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_router_restart_nodes_reconnect_within_3s(swarm: Swarm) -> None:
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0), 5.0)
    swarm.stop("router", signal.SIGKILL)
    time.sleep(1.0)
    swarm.spawn("router", "router", "--listen", swarm.endpoint)
    up = _endpoint_up(swarm.endpoint, 10.0)
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(up), 3.0), all_pairs(
        NODES
    ) - swarm.ranged_pairs(up)
    for name in [f"node{a}" for a in NODES] + ["world"]:
        assert swarm.procs[name].poll() is None, f"{name} exited"


def test_node_restart_resets_its_tables_and_no_distance_is_a_metre_off(swarm: Swarm) -> None:
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0) and bool(swarm.truth), 5.0)
    killed = time.monotonic()
    swarm.stop("node3", signal.SIGKILL)
    swarm.spawn_node(3)  # back at once, its sequence numbers start again at 1
    with_3 = {(3, a) for a in NODES if a != 3} | {(a, 3) for a in NODES if a != 3}
    assert swarm.wait(lambda: with_3 <= swarm.ranged_pairs(killed), 10.0)
    time.sleep(2.0)
    with swarm.lock:
        around = [
            r for r in swarm.ranges if r["_rx"] >= killed - 1.0 and 3 in (r["node"], r["peer"])
        ]
        errors = [abs(r["distance_m"] - swarm.true_distance(r["node"], r["peer"])) for r in around]
    assert len(errors) > 50
    assert max(errors) <= 1.0, max(errors)


def test_a_neighbour_flooding_at_ten_times_the_rate_leaves_nodes_responsive(swarm: Swarm) -> None:
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0), 5.0)
    victim = swarm.procs["node1"].pid
    session = _session(swarm.endpoint)
    try:
        before = _rss_kib(victim)
        flooder = SwarmRanging(9)
        key = f"swarmd/{SWARM}/world/medium/tx/9"
        rate_hz = 10 * 1000 / 60  # ten times the 60 ms mean period
        start = time.monotonic()
        sent, answers, next_query = 0, [], start + 1.0
        while (now := time.monotonic()) < start + 8.0:
            if now >= start + sent / rate_hz:
                frame = wire.encode(flooder.build_message(now))
                session.put(key, encode_tx(sent % 65536, frame))
                sent += 1
            if now >= next_query:
                asked = time.monotonic()
                replies = list(session.get(f"swarmd/{SWARM}/1/status", timeout=2.0))
                answers.append((time.monotonic() - asked, bool(replies and replies[0].ok)))
                next_query = time.monotonic() + 1.0
            time.sleep(0.001)
        after = _rss_kib(victim)
    finally:
        session.close()
    assert sent >= 0.8 * rate_hz * 8
    assert answers and all(ok for _, ok in answers), answers
    assert max(latency for latency, _ in answers) < 1.0, answers
    # It kept ranging with its real neighbours through the flood ...
    others = {(1, a) for a in NODES if a != 1}
    assert others <= swarm.ranged_pairs(start + 1.0)
    # ... heard the flooder ...
    assert swarm.wait(lambda: 9 in {n["peer"] for n in swarm.neighbors[1]["neighbors"]}, 3.0)
    # ... and its memory stayed bounded.
    assert after - before < 30 * 1024, (before, after)


# ------------------------------------------------------------------------- radio clocks


@pytest.fixture
def clock_swarm(monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> Swarm:
    """The ``swarm`` fixture's swarm, its world spawned with the fault control on (only here)."""
    spawn_world = Swarm.spawn_world

    def with_control(self: Swarm) -> None:
        with monkeypatch.context() as env:  # the world's environment only, not the nodes'
            env.setenv("SWARMD_FAULTS__CONTROL", "true")
            spawn_world(self)

    monkeypatch.setattr(Swarm, "spawn_world", with_control)
    swarm: Swarm = request.getfixturevalue("swarm")  # after the patch
    return swarm


def _clock_control(session: zenoh.Session, request: dict[str, int]) -> dict[str, Any]:
    """Ask the world to jump or set a clock; its reply (AssertionError on an error reply)."""
    replies = list(session.get(f"swarmd/{SWARM}/world/control/clock",
                               payload=json.dumps(request), timeout=5.0))  # fmt: skip
    assert len(replies) == 1 and replies[0].ok is not None, replies
    reply: dict[str, Any] = json.loads(replies[0].ok.payload.to_bytes())
    return reply


def _status(session: zenoh.Session) -> dict[int, dict[str, Any]]:
    """Every node's ``status`` counters, by address."""
    counters = node_counters(session, SWARM, len(NODES))
    assert sorted(counters) == NODES, sorted(counters)
    return counters


def _refused(counters: dict[int, dict[str, Any]]) -> dict[int, int]:
    """Distances each node's clock check refused so far, by address."""
    return {a: c["distances_refused"]["clock-check"] for a, c in counters.items()}


def _drops(counters: dict[int, dict[str, Any]]) -> dict[int, Any]:
    """Everything a node counts as dropped or failed, by address."""
    return {
        a: (c["dropped"], c["tx_failed"], c["backend"]["dropped"], c["backend"]["tx_failed"])
        for a, c in counters.items()
    }


def _resumed_with_3(swarm: Swarm, since: float, timeout: float) -> bool:
    """Wait until every pair with node 3 (both ways) has ranged since ``since``."""
    return swarm.wait(lambda: swarm.ranged_pairs(since) >= WITH_3, timeout)


def _ranges_with_3(swarm: Swarm, since: float) -> list[dict[str, Any]]:
    with swarm.lock:
        return [r for r in swarm.ranges if r["_rx"] >= since and 3 in (r["node"], r["peer"])]


def _error(swarm: Swarm, r: dict[str, Any]) -> float:
    return abs(float(r["distance_m"]) - swarm.true_distance(r["node"], r["peer"]))


def _largest_gap(ranges: list[dict[str, Any]], start: float, end: float) -> float:
    """The longest time any pair with node 3 went without a distance in [start, end], s."""
    worst = 0.0
    for pair in WITH_3:
        heard = sorted(r["_rx"] for r in ranges if (r["node"], r["peer"]) == pair
                       and start <= r["_rx"] <= end)  # fmt: skip
        times = [start, *heard, end]
        worst = max(worst, max(b - a for a, b in itertools.pairwise(times)))
    return worst


def test_ranging_is_steady_across_a_40_bit_wrap(clock_swarm: Swarm) -> None:
    """Node 3's counter set to 1 s before 2^40: every pair with it ranges on across the wrap."""
    swarm = clock_swarm
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0) and bool(swarm.truth), 5.0)
    session = _session(swarm.endpoint)
    try:
        # Setting the counter is itself a jump (of ~2^39 ticks on average: the ToF filter
        # drops the exchanges that straddle it). Let ranging with node 3 resume, and take
        # the counters, before the wrap; on a slow host, set again.
        for _ in range(3):
            sent = time.monotonic()
            reply = _clock_control(session, {"node": 3, "set_ticks": TS_WRAP - TICKS_PER_S})
            wrap = sent + (TS_WRAP - reply["after_ticks"]) / TICKS_PER_S  # to within the RTT
            resumed = _resumed_with_3(swarm, sent + 0.05, 3.0)
            before = _status(session)
            if resumed and time.monotonic() < wrap - 0.2:
                break
        else:
            pytest.fail("ranging with node 3 did not resume within 0.8 s of a set, thrice")
        time.sleep(max(0.0, wrap + 2.0 - time.monotonic()))
        after = _status(session)
        # The counter did wrap: it now reads about a second past 0.
        reading = _clock_control(session, {"node": 3, "jump_ticks": 0})["before_ticks"]
    finally:
        session.close()
    assert 0 < reading < 3 * TICKS_PER_S, reading
    ranges = _ranges_with_3(swarm, wrap - 0.6)
    assert ranges and min(r["_rx"] for r in ranges) < wrap - 0.3  # both sides of the wrap
    late = [r for r in ranges if r["_rx"] > wrap]
    assert len(late) > 0.5 * len(ranges)
    errors = [_error(swarm, r) for r in ranges]
    assert max(errors) <= 0.3, max(errors)
    assert max(_error(swarm, r) for r in _ranges_with_3(swarm, sent)) <= 1.0
    gap = _largest_gap(ranges, wrap - 0.5, wrap + 1.5)
    assert gap < 1.0, gap
    # Nothing refused, dropped or failed for the wrap, on any node.
    assert _refused(after) == _refused(before)
    assert _drops(after) == _drops(before)


#: Jumps of node 3's counter, ticks: +-2000 ticks (31 ns) move a DS-TWR distance by metres
#: yet pass every range filter, so only the clock check stands between them and a published
#: distance; +-0.25 s (16e9 ticks) give ToFs far outside the range filter, and make node 3's
#: backend throw away its estimate of its own clock (its next stamp is 0.25 s off).
JUMPS = (2_000, -2_000, TICKS_PER_S // 4, -(TICKS_PER_S // 4))


def _world_counters(session: zenoh.Session) -> dict[str, int]:
    replies = list(session.get(f"swarmd/{SWARM}/world/stats", timeout=5.0))
    assert replies and replies[0].ok is not None, replies
    assert str(replies[0].ok.encoding) == "application/json"
    counters: dict[str, int] = json.loads(replies[0].ok.payload.to_bytes())["counters"]
    return counters


def test_a_clock_jump_is_refused_by_the_clock_check_and_ranging_resumes(
    clock_swarm: Swarm,
) -> None:
    """Node 3's counter jumps four times; no distance with it is a metre off, none stalls.

    Ranging with node 3 resumes within about two of its periods (measured 0.20-0.26 s):
    only the exchanges whose span (first to third transmission, two periods) straddles
    the jump are refused, and a table trusts a new rate ratio after CLOCK_RESEED (3)
    refusals in a row at most. The bound asserted, 3 s, is for a loaded host.
    """
    swarm = clock_swarm
    assert swarm.wait(lambda: all_pairs(NODES) <= swarm.ranged_pairs(0) and bool(swarm.truth), 5.0)
    session = _session(swarm.endpoint)
    try:
        time.sleep(1.0)
        start = time.monotonic()
        # Normal ranging refuses nothing.
        assert _refused(_status(session)) == dict.fromkeys(NODES, 0)
        resumed_after: list[float] = []
        refusals: list[dict[int, int]] = []
        for jump in JUMPS:
            counters, world = _refused(_status(session)), _world_counters(session)
            at = time.monotonic()
            reply = _clock_control(session, {"node": 3, "jump_ticks": jump})
            assert reply["jump_ticks"] == jump
            assert _resumed_with_3(swarm, at + 0.05, 3.0), jump
            resumed_after.append(time.monotonic() - at)
            time.sleep(1.0)
            now, world_now = _refused(_status(session)), _world_counters(session)
            refusals.append({a: now[a] - counters[a] for a in NODES})
            # A TX asked for before node 3 learnt of the jump is soft: sent at once, not late.
            assert world_now["late"] == world["late"]
    finally:
        session.close()
    ranges = _ranges_with_3(swarm, start)
    assert len(ranges) > 300
    errors = [_error(swarm, r) for r in ranges]
    assert max(errors) <= 1.0, max(errors)
    assert max(resumed_after) < 3.0, resumed_after
    for jump, refused in zip(JUMPS[:2], refusals[:2], strict=True):
        # Only the clock check can stop these: it did, on both sides, and counted it.
        assert refused[3] > 0 and sum(refused.values()) > refused[3], (jump, refused)
