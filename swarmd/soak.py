"""The soak test (``swarmd soak``): a swarm of real processes for a long time, watched for leaks.

It starts a router, the world and N nodes as real processes (as ``swarmd bench
daemon`` does), and every ``sample_s`` takes, for every node, its resident
memory and thread count from ``/proc`` and its counters, asyncio task and
thread counts from its ``status`` queryable. At the end it judges, over the
time after warm-up (the first ``warmup_s``):

* **memory**: every node's RSS stays within 10 % of its value at the end of
  warm-up;
* **tasks and threads**: no node gains any after warm-up;
* **accounting**: at every sample, every node's counters add up (frames
  received = processed + dropped by reason) and never go backwards;
* **clocks**: no distance refused by the clock check (``status``
  ``distances_refused``), over every node's 40-bit wraps (one per 17.2 s, ~35
  per node in 10 minutes): wrap-unsafe arithmetic anywhere on the path shows as
  refusals at the wraps (tests/test_faults.py; static nodes refuse nothing else).

Not part of ``make test`` (10 minutes); docs/reliability.md has the command and
the last result.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

from swarmd.bench_daemon import SwarmProcesses, node_counters, open_client_session
from swarmd.daemon import free_port
from swarmd.mac.dstwr import TS_WRAP
from swarmd.progress import progress_bar
from swarmd.sim.clock import TICKS_PER_S

#: Memory may move this much (fraction) after warm-up.
MAX_RSS_GROWTH: Final = 0.10
#: A DW3000 counter's wrap period, s (2^40 ticks).
WRAP_S: Final = TS_WRAP / TICKS_PER_S


def _proc_status(pid: int) -> tuple[int, int]:
    """(VmRSS in KiB, threads) of a process; (0, 0) if it is gone."""
    rss = threads = 0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
    except OSError:
        pass
    return rss, threads


@dataclass
class NodeSeries:
    """What one node looked like at each sample."""

    t: list[float] = field(default_factory=list)
    rss_kib: list[int] = field(default_factory=list)
    os_threads: list[int] = field(default_factory=list)
    tasks: list[int] = field(default_factory=list)
    received: list[int] = field(default_factory=list)
    #: Distances its clock check refused so far, at each sample.
    clock_refused: list[int] = field(default_factory=list)
    unbalanced: int = 0
    backwards: int = 0


def _verdict(series: dict[int, NodeSeries], warmup_s: float) -> dict[str, Any]:
    worst_growth, grew_tasks, grew_threads, unbalanced, backwards = 0.0, [], [], 0, 0
    clock_refused = 0
    for addr, s in series.items():
        after = [i for i, t in enumerate(s.t) if t >= warmup_s]
        unbalanced += s.unbalanced
        backwards += s.backwards
        clock_refused += s.clock_refused[-1] if s.clock_refused else 0
        if len(after) < 2:
            continue
        base = s.rss_kib[after[0]]
        growth = max(abs(s.rss_kib[i] - base) / base for i in after) if base else 0.0
        worst_growth = max(worst_growth, growth)
        if max(s.tasks[i] for i in after) > s.tasks[after[0]]:
            grew_tasks.append(addr)
        if max(s.os_threads[i] for i in after) > s.os_threads[after[0]]:
            grew_threads.append(addr)
    return {
        "worst_rss_change": worst_growth,
        "rss_ok": worst_growth <= MAX_RSS_GROWTH,
        "nodes_gaining_tasks": grew_tasks,
        "nodes_gaining_threads": grew_threads,
        "samples_not_adding_up": unbalanced,
        "counters_going_backwards": backwards,
        "clock_refused": clock_refused,
        "ok": worst_growth <= MAX_RSS_GROWTH
        and not grew_tasks
        and not grew_threads
        and unbalanced == 0
        and backwards == 0
        and clock_refused == 0,
    }


def _sample(
    procs: SwarmProcesses,
    session: Any,
    swarm: str,
    nodes: int,
    series: dict[int, NodeSeries],
    world_rss: list[int],
    elapsed: float,
) -> None:
    """One sample of every node (and the world); raises if a process died."""
    dead = procs.dead()
    if dead:
        raise RuntimeError(f"exited: {dead}: {procs.stderr_tail(dead[0])}")
    counters = node_counters(session, swarm, nodes, timeout=5.0)
    for addr, s in series.items():
        c = counters.get(addr)
        if c is None:
            continue
        rss, threads = _proc_status(procs.procs[f"node{addr}"].pid)
        s.t.append(elapsed)
        s.rss_kib.append(rss)
        s.os_threads.append(threads)
        s.tasks.append(int(c.get("asyncio_tasks", 0)))
        received = int(c["frames_received"])
        if received != int(c["frames_processed"]) + sum(c["dropped"].values()):
            s.unbalanced += 1
        if s.received and received < s.received[-1]:
            s.backwards += 1
        s.received.append(received)
        s.clock_refused.append(int(c.get("distances_refused", {}).get("clock-check", 0)))
    world_rss.append(_proc_status(procs.procs["world"].pid)[0])


def run_soak(
    *,
    nodes: int,
    duration_s: float,
    sample_s: float = 10.0,
    warmup_s: float = 60.0,
    out: TextIO,
    json_out: Path | None = None,
) -> int:
    """``swarmd soak``: run, sample, judge; 0 when every check holds."""
    swarm = "soak"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = SwarmProcesses()
    session = None
    series: dict[int, NodeSeries] = {a: NodeSeries() for a in range(1, nodes + 1)}
    world_rss: list[int] = []
    try:
        procs.spawn("router", "router", "--listen", endpoint)
        session = open_client_session(endpoint)
        procs.spawn("world", "world", "--swarm", swarm, "--nodes", str(nodes),
                    "--connect", endpoint)  # fmt: skip
        for addr in range(1, nodes + 1):
            procs.spawn(f"node{addr}", "run", "--address", str(addr), "--swarm", swarm,
                        "--connect", endpoint)  # fmt: skip
        out.write(f"soak: router + world + {nodes} nodes for {duration_s:g} s, "
                  f"sampling every {sample_s:g} s, warm-up {warmup_s:g} s\n")  # fmt: skip
        start = time.monotonic()
        with progress_bar(duration_s, "soak", unit="s") as advance:
            while (elapsed := time.monotonic() - start) < duration_s:
                _sample(procs, session, swarm, nodes, series, world_rss, elapsed)
                advance(min(duration_s, time.monotonic() - start))
                time.sleep(max(0.0, sample_s - (time.monotonic() - start - elapsed)))
    finally:
        if session is not None:
            session.close()
        procs.stop(list(procs.procs))
        procs.close()
    verdict = _verdict(series, warmup_s)
    rss = [s.rss_kib[-1] for s in series.values() if s.rss_kib]
    out.write(
        f"  node RSS at the end: {min(rss) / 1024:.1f}-{max(rss) / 1024:.1f} MiB; "
        f"worst change after warm-up {100 * verdict['worst_rss_change']:.1f} % "
        f"(bar {100 * MAX_RSS_GROWTH:.0f} %)\n"
        f"  world RSS: {world_rss[0] / 1024 if world_rss else 0:.1f} -> "
        f"{world_rss[-1] / 1024 if world_rss else 0:.1f} MiB\n"
        f"  nodes gaining tasks: {verdict['nodes_gaining_tasks'] or 'none'}; "
        f"gaining threads: {verdict['nodes_gaining_threads'] or 'none'}\n"
        f"  samples whose counters did not add up: {verdict['samples_not_adding_up']}; "
        f"counters going backwards: {verdict['counters_going_backwards']}\n"
        f"  distances refused by the clock check: {verdict['clock_refused']} "
        f"(each node's 40-bit clock wrapped ~{duration_s / WRAP_S:.0f} times)\n"
        f"  verdict: {'PASS' if verdict['ok'] else 'FAIL'}\n"
    )
    if json_out is not None:
        doc = {
            "nodes": nodes, "duration_s": duration_s, "sample_s": sample_s,
            "warmup_s": warmup_s, "verdict": verdict, "world_rss_kib": world_rss,
            "series": {str(a): s.__dict__ for a, s in series.items()},
        }  # fmt: skip
        json_out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0 if verdict["ok"] else 1
