"""The daemon benchmark (``swarmd bench daemon``): how many real node processes run in real time.

For each swarm size N it starts, on a free loopback port, a ``swarmd router``,
a ``swarmd world`` and N ``swarmd run`` nodes as real processes (the default
schedule: periods U[40,80] ms, mean 60 ms), waits until every node's
liveliness token ``swarmd/<swarm>/<n>/alive`` is seen, lets the swarm settle
for ``settle_s``, and then measures a window of ``duration_s``:

* status snapshots of every node (``swarmd/<swarm>/*/status``; each node replies
  on its own key) at the start and at the end of the window; ``frames_sent``,
  ``late_tx`` (a transmission started > 5 ms after its deadline), ``tx_failed``
  and ``distances`` are the differences, so start-up is excluded;
* RX-to-publish p99 over the window: each node's ``status`` carries its latency
  histogram since start (``rx_to_publish_hist``), so the difference of the two
  snapshots is the window's; the row shows the worst node's p99 and the p99 of
  all nodes' samples pooled. A latency runs from the frame's arrival at the
  node's host (stamped in the zenoh callback) to the ``range`` put returning, so
  the time a frame waits for the node's loop is in it;
* the world's counters (``swarmd/<swarm>/world/stats``) over the window: frames
  on air, receptions delivered and lost in the medium (collisions, half duplex,
  ...), and how many zenoh puts carried the air messages;
* distances per second per ordered pair, counted by a subscriber on
  ``swarmd/<swarm>/*/range`` (the bench process itself, a dashboard's load);
* CPU of every process from ``/proc/<pid>/stat`` (utime + stime deltas), of the
  bench process itself, and of the whole host from ``/proc/stat`` (which shows
  load from anything else running on the machine).

A row meets the bars when at most 1% of transmissions are late (on air more than
5 ms after their deadline: handed over late, or in time but sent late by the
radio) and the p99 is at most 5 ms. Everything is then stopped with SIGTERM
(SIGKILL after a timeout).
Results and the machine they were measured on are in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any, Final, TextIO

from swarmd.config import swarm_size_env
from swarmd.daemon import free_port, stop_processes

#: The bars of the issue: late transmissions (fraction) and RX-to-publish p99 (ms).
MAX_LATE_FRACTION: Final = 0.01
MAX_P99_MS: Final = 5.0
#: Mean transmission period of the default schedule, s (U[40,80] ms).
MEAN_PERIOD_S: Final = 0.060

_CLK_TCK: Final = os.sysconf("SC_CLK_TCK")
_ROOT: Final = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True, slots=True)
class DaemonBenchRow:
    """What one swarm size measured; CPU figures are % of one core."""

    nodes: int
    window_s: float
    frames_sent: int
    late_tx: int
    tx_failed: int
    distances_counted: int
    distances_received: int
    p99_ms: float | None
    world_cpu: float
    router_cpu: float  # all routers
    node_cpu_mean: float
    node_cpu_max: float
    observer_cpu: float
    host_busy: float
    host_steal: float
    cpus: int
    error: str | None = None
    #: p99 of every node's RX-to-publish samples in the window, pooled, ms.
    p99_pooled_ms: float | None = None
    #: The world's counters over the window: frames on air, receptions delivered, lost.
    world_transmitted: int = 0
    world_deliveries: int = 0
    world_losses: dict[str, int] = dataclasses.field(default_factory=dict)
    #: Zenoh puts that carried the air messages (one per bundle).
    world_bundles: int = 0
    #: Frames handed over in time that still went on air > 5 ms after the instant asked for.
    late_on_air: int = 0
    #: Voluntary context switches per second: mean node, world, routers (all threads).
    node_wakeups: float = 0.0
    world_wakeups: float = 0.0
    router_wakeups: float = 0.0

    @property
    def loss_fraction(self) -> float:
        """Receptions the medium destroyed, over receptions it decided."""
        lost = sum(self.world_losses.values())
        decided = lost + self.world_deliveries
        return lost / decided if decided else 0.0

    @property
    def node_cpu_us_per_frame(self) -> float:
        """A node's CPU per frame it received, transmitted frames counted too, µs."""
        frames = self.world_deliveries + self.frames_sent
        if not frames or self.window_s <= 0:
            return 0.0
        return 1e4 * self.node_cpu_mean * self.nodes * self.window_s / frames

    @property
    def late_fraction(self) -> float:
        """Late transmissions over transmissions in the window.

        Late is on air more than 5 ms after the deadline, for either reason: the node
        handed the frame over late (``late_tx``), or in time and its request still
        reached the radio late (``late_on_air``: on a saturated host, the router's
        queue), which is as late for the other nodes.
        """
        late = self.late_tx + self.late_on_air
        return late / self.frames_sent if self.frames_sent else 1.0

    @property
    def tx_hz_per_node(self) -> float:
        """Transmissions per second per node (nominal ``1 / MEAN_PERIOD_S``)."""
        return self.frames_sent / (self.nodes * self.window_s) if self.window_s > 0 else 0.0

    @property
    def distances_per_pair_hz(self) -> float:
        """Distances received by the subscriber per second per ordered pair."""
        pairs = self.nodes * (self.nodes - 1)
        return self.distances_received / (pairs * self.window_s) if pairs and self.window_s else 0.0

    @property
    def swarm_cpu(self) -> float:
        """CPU of router + world + nodes + the bench process, % of one core."""
        return (
            self.world_cpu + self.router_cpu + self.node_cpu_mean * self.nodes + self.observer_cpu
        )

    @property
    def meets(self) -> bool:
        """Both bars met (and the run completed)."""
        return (
            self.error is None
            and self.frames_sent > 0
            and self.late_fraction <= MAX_LATE_FRACTION
            and self.p99_ms is not None
            and self.p99_ms <= MAX_P99_MS
        )


def _cpu_seconds(pid: int | None = None) -> float:
    """utime + stime of a process (all its threads), s; 0 if it is gone."""
    path = f"/proc/{pid}/stat" if pid is not None else "/proc/self/stat"
    try:
        with open(path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _host_times() -> tuple[float, float, float]:
    """(busy, stolen, total) jiffies of all CPUs, from ``/proc/stat``.

    Busy is user + nice + system + irq + softirq; stolen is time the hypervisor
    gave to other guests (this machine is a VM).
    """
    with open("/proc/stat") as f:
        user, nice, system, idle, iowait, irq, softirq, steal = (
            int(v) for v in f.readline().split()[1:9]
        )
    busy = user + nice + system + irq + softirq
    return float(busy), float(steal), float(busy + idle + iowait + steal)


class SwarmProcesses:
    """The swarm's processes, with stderr in temporary files (a full pipe would block them)."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._errs: dict[str, IO[bytes]] = {}
        path = os.environ.get("PYTHONPATH")
        self._env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(_ROOT), path])))

    def spawn(self, name: str, *args: str, env: dict[str, str] | None = None) -> None:
        """``swarmd ARGS`` as ``name``; ``env`` adds to the environment (``SWARMD_*``)."""
        err = tempfile.TemporaryFile()  # noqa: SIM115 (closed in close())
        self._errs[name] = err
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "swarmd", *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
            env=self._env | (env or {}),
        )  # fmt: skip

    def cpu(self) -> dict[str, float]:
        return {name: _cpu_seconds(p.pid) for name, p in self.procs.items()}

    def dead(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is not None]

    def stderr_tail(self, name: str, chars: int = 300) -> str:
        err = self._errs[name]
        err.seek(0)
        return err.read().decode(errors="replace")[-chars:].strip()

    def stop(self, names: list[str], timeout: float = 10.0) -> None:
        """SIGTERM ``names`` together; SIGKILL whatever is still running after ``timeout``."""
        stop_processes([self.procs[n] for n in names if n in self.procs], timeout)

    def close(self) -> None:
        for err in self._errs.values():
            err.close()


def open_client_session(endpoint: str) -> Any:
    import zenoh

    from swarmd.config import ZenohSection, zenoh_config

    return zenoh.open(zenoh_config(ZenohSection(connect=[endpoint])))


def node_counters(session: Any, swarm: str, nodes: int, timeout: float = 10.0) -> dict[int, Any]:
    """The counters of every node that answers ``swarmd/<swarm>/*/status``, by address."""
    import zenoh

    out: dict[int, Any] = {}
    for _ in range(2):  # once more for nodes that did not answer in time
        for reply in session.get(
            f"swarmd/{swarm}/*/status", target=zenoh.QueryTarget.ALL, timeout=timeout
        ):
            if reply.ok is not None:
                payload = json.loads(reply.ok.payload.to_bytes())
                out[int(payload["node"])] = payload["counters"]
        if len(out) >= nodes:
            break
    return out


def _world_stats(session: Any, swarm: str, timeout: float = 10.0) -> dict[str, Any] | None:
    """The world's ``stats`` reply (counters and losses), or None if it did not answer."""
    for reply in session.get(f"swarmd/{swarm}/world/stats", timeout=timeout):
        if reply.ok is not None:
            stats: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return stats
    return None


def _voluntary_switches(pid: int) -> int:
    """Voluntary context switches of every thread of a process (0 if it is gone)."""
    total = 0
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/status") as f:
                for line in f:
                    if line.startswith("voluntary_ctxt_switches:"):
                        total += int(line.split()[1])
        except OSError:
            continue
    return total


def _latency_counts(counters: Any) -> tuple[float, dict[int, int]]:
    """(bin width in s, counts by bin) of a node's RX-to-publish histogram."""
    hist = counters["rx_to_publish_hist"]
    return float(hist["bin_ms"]) / 1000, {int(k): int(v) for k, v in hist["counts"].items()}


def _window_p99(before: dict[int, Any], after: dict[int, Any]) -> tuple[float | None, float | None]:
    """(worst node's, pooled) RX-to-publish p99 over the window, s, from histogram differences."""
    from swarmd.node import quantile_s

    worst: float | None = None
    pooled: dict[int, int] = {}
    bin_s = 0.0001
    for addr, counters in after.items():
        if addr not in before:
            continue
        bin_s, now = _latency_counts(counters)
        _, then = _latency_counts(before[addr])
        diff = {i: c - then.get(i, 0) for i, c in now.items() if c > then.get(i, 0)}
        if not diff:
            return None, None  # a node without a single sample: no figure
        for i, c in diff.items():
            pooled[i] = pooled.get(i, 0) + c
        dense = [diff.get(i, 0) for i in range(max(diff) + 1)]
        p99 = quantile_s(dense, 0.99, bin_s)
        if p99 is not None and (worst is None or p99 > worst):
            worst = p99
    if not pooled:
        return None, None
    return worst, quantile_s([pooled.get(i, 0) for i in range(max(pooled) + 1)], 0.99, bin_s)


def _sum(before: dict[int, Any], after: dict[int, Any], field: str) -> int:
    return sum(int(after[a][field]) - int(before[a][field]) for a in after if a in before)


def _failed(counters: Any) -> int:
    return sum(int(v) for v in counters["tx_failed"].values())


def bench_swarm(
    nodes: int,
    *,
    duration_s: float = 30.0,
    settle_s: float = 2.0,
    swarm: str = "bench",
    routers: int = 1,
    per_process: int = 1,
    realtime: int | None = None,
    realtime_routers: bool = False,
    startup_timeout_s: float | None = None,
) -> DaemonBenchRow:
    """Start router(s) + world + ``nodes`` nodes, measure a ``duration_s`` window, stop them.

    ``per_process`` nodes share a process (``swarmd run --address 1-5``), the last
    process taking what is left; node CPU and wake-ups are then per node, each
    process's shared among its nodes.

    With ``routers`` > 1, routers 2.. connect to router 1 and the nodes are dealt out
    to the routers in turn (node a to router (a - 1) mod ``routers``); the world and the
    bench's subscriber use router 1. All of it still runs on this host.

    ``realtime``: the world and the node processes run in the SCHED_RR class at that
    priority (``--realtime``); the routers too with ``realtime_routers``. The bench's
    subscriber (the dashboard) stays in the normal class.
    """
    from swarmd.backends.zenoh_medium import direct_callback

    if nodes < 1 or routers < 1 or per_process < 1:
        raise ValueError(
            f"need nodes, routers and per_process >= 1, got {nodes}, {routers}, {per_process}"
        )
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(routers)]
    endpoint = endpoints[0]
    router_names = ["router"] + [f"router{k}" for k in range(2, routers + 1)]
    procs = SwarmProcesses()
    lock = threading.Lock()
    alive: set[str] = set()
    ranges = [0]
    error: str | None = None
    session: Any = None
    entities: list[Any] = []
    groups = [
        list(range(first, min(first + per_process, nodes + 1)))
        for first in range(1, nodes + 1, per_process)
    ]

    def group_name(group: list[int]) -> str:
        return f"node{group[0]}" if len(group) == 1 else f"nodes{group[0]}-{group[-1]}"

    node_names = [group_name(g) for g in groups]
    zero = DaemonBenchRow(nodes, 0.0, 0, 0, 0, 0, 0, None, 0, 0, 0, 0, 0, 0, 0, os.cpu_count() or 1)

    def on_alive(sample: Any) -> None:
        import zenoh

        name = str(sample.key_expr).split("/")[2]
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(name)
            else:
                alive.discard(name)

    def on_range(_sample: Any) -> None:
        with lock:
            ranges[0] += 1

    rt = ("--realtime", str(realtime)) if realtime is not None else ()
    router_rt = rt if realtime_routers else ()
    try:
        procs.spawn("router", "router", "--listen", endpoint, *router_rt)
        for name, listen in zip(router_names[1:], endpoints[1:], strict=True):
            procs.spawn(name, "router", "--listen", listen, "--connect", endpoint, *router_rt)
        session = open_client_session(endpoint)
        entities.append(
            session.liveliness().declare_subscriber(
                f"swarmd/{swarm}/*/alive", on_alive, history=True
            )
        )
        # Counted on zenoh's own thread: the dashboard's load, without a thread hand-off
        # per sample on top.
        entities.append(
            session.declare_subscriber(f"swarmd/{swarm}/*/range", direct_callback(on_range))
        )
        procs.spawn("world", "world", "--swarm", swarm, "--nodes", str(nodes),
                    "--connect", endpoint, *rt)  # fmt: skip
        node_env = swarm_size_env(nodes)  # as `swarmd demo` and `compose` set them
        for k, group in enumerate(groups):
            addresses = str(group[0]) if len(group) == 1 else f"{group[0]}-{group[-1]}"
            procs.spawn(group_name(group), "run", "--address", addresses, "--swarm", swarm,
                        "--connect", endpoints[k % routers], *rt, env=node_env)  # fmt: skip
        wanted = {str(a) for a in range(1, nodes + 1)}
        deadline = time.monotonic() + (startup_timeout_s or 60.0 + 2.0 * nodes)
        while time.monotonic() < deadline and not procs.dead():
            with lock:
                if wanted <= alive:
                    break
            time.sleep(0.1)
        with lock:
            missing = sorted(wanted - alive, key=int)
        if missing or procs.dead():
            dead = procs.dead()
            detail = "; ".join(f"{n}: {procs.stderr_tail(n)}" for n in dead[:2])
            raise RuntimeError(f"not up: nodes {missing}, exited {dead} {detail}".strip())
        time.sleep(settle_s)

        # Counters are read right after the clocks at both ends, so the delays of the
        # queries (the same at both ends, roughly) do not stretch the window.
        wake0 = {name: _voluntary_switches(p.pid) for name, p in procs.procs.items()}
        cpu0, host0, self0 = procs.cpu(), _host_times(), _cpu_seconds()
        t0 = time.monotonic()
        with lock:
            ranges0 = ranges[0]
        before = node_counters(session, swarm, nodes)
        world0 = _world_stats(session, swarm)
        time.sleep(max(0.0, duration_s - (time.monotonic() - t0)))
        wake1 = {name: _voluntary_switches(p.pid) for name, p in procs.procs.items()}
        cpu1, host1, self1 = procs.cpu(), _host_times(), _cpu_seconds()
        t1 = time.monotonic()
        with lock:
            ranges1 = ranges[0]
        after = node_counters(session, swarm, nodes)
        world1 = _world_stats(session, swarm)
        crashed = procs.dead()
        why = "; ".join(f"{n}: {procs.stderr_tail(n)}" for n in crashed[:1])
    except Exception as exc:  # a failed size is a row with its error, not the end of a series
        return dataclasses.replace(zero, error=f"{type(exc).__name__}: {exc}")
    finally:
        for entity in entities:
            entity.undeclare()
        if session is not None:
            session.close()
        procs.stop(node_names)
        procs.stop(["world"])
        procs.stop(router_names)
        procs.close()

    window = t1 - t0
    if len(before) < nodes or len(after) < nodes:
        error = f"status from {len(before)} / {len(after)} of {nodes} nodes"
    if crashed:
        error = f"exited during the window: {', '.join(crashed)} ({why})"
    if procs.dead() != list(procs.procs) and error is None:
        error = "a process did not stop"

    def pct(name: str) -> float:
        return 100.0 * (cpu1[name] - cpu0[name]) / window

    node_cpu = [pct(n) / len(g) for n, g in zip(node_names, groups, strict=True)]
    p99, p99_pooled = _window_p99(before, after)
    busy, stolen, total = (b - a for a, b in zip(host0, host1, strict=True))

    def wakeups(names: list[str]) -> float:
        return sum(wake1[n] - wake0[n] for n in names) / window

    world: dict[str, Any] = {"counters": {}, "losses": {}}
    if world0 is not None and world1 is not None:
        world = {
            part: {k: v - world0[part].get(k, 0) for k, v in world1[part].items()}
            for part in ("counters", "losses")
        }
    elif error is None:
        error = "no world stats"
    counters = world["counters"]
    cpus = os.cpu_count() or 1
    return DaemonBenchRow(
        nodes=nodes,
        window_s=window,
        frames_sent=_sum(before, after, "frames_sent"),
        late_tx=_sum(before, after, "late_tx"),
        late_on_air=_sum(before, after, "late_on_air"),
        tx_failed=sum(_failed(after[a]) - _failed(before[a]) for a in after if a in before),
        distances_counted=_sum(before, after, "distances"),
        distances_received=ranges1 - ranges0,
        p99_ms=None if p99 is None else p99 * 1000,
        world_cpu=pct("world"),
        router_cpu=sum(pct(name) for name in router_names),
        node_cpu_mean=sum(pct(n) for n in node_names) / nodes,
        node_cpu_max=max(node_cpu),
        observer_cpu=100.0 * (self1 - self0) / window,
        host_busy=100.0 * cpus * busy / total if total else 0.0,
        host_steal=100.0 * cpus * stolen / total if total else 0.0,
        cpus=cpus,
        error=error,
        p99_pooled_ms=None if p99_pooled is None else p99_pooled * 1000,
        world_transmitted=int(counters.get("transmitted", 0)),
        world_deliveries=int(counters.get("deliveries", 0)),
        world_losses={k: int(v) for k, v in world["losses"].items()},
        world_bundles=int(counters.get("bundles_published", 0)),
        node_wakeups=wakeups(node_names) / nodes,
        world_wakeups=wakeups(["world"]),
        router_wakeups=wakeups(router_names),
    )


HEADER: Final = (
    f"{'N':>3} {'TX Hz':>6} {'late %':>7} {'p99 ms':>7} {'pool99':>6} {'dist/s':>7} "
    f"{'loss %':>6} {'world':>6} {'router':>6} {'node':>5} {'bench':>6} {'swarm':>6} "
    f"{'host':>6} {'steal':>5}  verdict"
)
#: The second table: where a node's CPU goes, and the messages behind it.
DETAIL_HEADER: Final = (
    f"{'N':>3} {'air late %':>10} {'node us/frame':>13} {'node wake/s':>11} "
    f"{'world wake/s':>12} {'router wake/s':>13} {'bundles/s':>9} {'frames/bundle':>13}  "
    "losses by reason"
)


def format_row(row: DaemonBenchRow) -> str:
    """One table line (CPU in % of one core; swarm and host out of ``100 × cpus``)."""
    if row.error is not None:
        return f"{row.nodes:>3} -- {row.error}"
    p99 = f"{row.p99_ms:>7.2f}" if row.p99_ms is not None else f"{'-':>7}"
    pooled = f"{row.p99_pooled_ms:>6.2f}" if row.p99_pooled_ms is not None else f"{'-':>6}"
    verdict = "meets" if row.meets else "misses"
    why = []
    if row.late_fraction > MAX_LATE_FRACTION:
        why.append("late")
    if row.p99_ms is None or row.p99_ms > MAX_P99_MS:
        why.append("p99")
    return (
        f"{row.nodes:>3} {row.tx_hz_per_node:>6.2f} {100 * row.late_fraction:>7.2f} {p99} "
        f"{pooled} {row.distances_per_pair_hz:>7.2f} {100 * row.loss_fraction:>6.1f} "
        f"{row.world_cpu:>6.1f} {row.router_cpu:>6.1f} "
        f"{row.node_cpu_mean:>5.1f} {row.observer_cpu:>6.1f} {row.swarm_cpu:>6.1f} "
        f"{row.host_busy:>6.1f} {row.host_steal:>5.1f}  {verdict}"
        + (f" ({', '.join(why)})" if why else "")
    )


def format_detail(row: DaemonBenchRow) -> str:
    """One line of the second table (nothing for a failed row)."""
    if row.error is not None:
        return f"{row.nodes:>3} --"
    window = row.window_s or 1.0
    bundles = row.world_bundles / window
    per_bundle = row.world_transmitted / row.world_bundles if row.world_bundles else 0.0
    losses = ", ".join(f"{k} {v}" for k, v in sorted(row.world_losses.items()) if v) or "none"
    air_late = 100 * row.late_on_air / row.frames_sent if row.frames_sent else 0.0
    return (
        f"{row.nodes:>3} {air_late:>10.2f} {row.node_cpu_us_per_frame:>13.0f} "
        f"{row.node_wakeups:>11.0f} {row.world_wakeups:>12.0f} {row.router_wakeups:>13.0f} "
        f"{bundles:>9.1f} {per_bundle:>13.2f}  {losses}"
    )


def run_daemon_bench(
    *,
    sizes: list[int],
    duration_s: float,
    out: TextIO,
    routers: int = 1,
    per_process: int = 1,
    realtime: int | None = None,
    realtime_routers: bool = False,
) -> int:
    """Benchmark each swarm size in ``sizes`` for ``duration_s``; print a table.

    Returns 0 when every size was measured (whatever the verdicts), 1 otherwise.
    """
    cpus = os.cpu_count() or 1
    out.write(
        f"swarmd bench daemon: {routers} router(s) + world + N nodes, {per_process} per "
        "process, "
        + (
            ""
            if realtime is None
            else f"world, nodes{' and routers' if realtime_routers else ''} at SCHED_RR "
            f"{realtime}, "
        )
        + "on loopback, periods "
        f"U[40,80] ms (nominal {1 / MEAN_PERIOD_S:.2f} TX/s per node), {duration_s:g} s "
        f"per size after all are up, {cpus} CPUs\n"
        f"bars: late (> 5 ms) <= {100 * MAX_LATE_FRACTION:g}% of transmissions, "
        f"RX->publish p99 <= {MAX_P99_MS:g} ms\n\n"
        f"{HEADER}\n{'-' * len(HEADER)}\n"
    )
    out.flush()
    rows = []
    for n in sizes:
        row = bench_swarm(
            n,
            duration_s=duration_s,
            routers=routers,
            per_process=per_process,
            realtime=realtime,
            realtime_routers=realtime_routers,
        )
        rows.append(row)
        out.write(format_row(row) + "\n")
        out.flush()
    out.write(
        "\nTX Hz: transmissions per second per node; late %: on air > 5 ms after the deadline "
        "(handed over late, or air late below);\ndist/s: distances received per second "
        "per ordered pair; loss %: receptions the medium destroyed (collisions, half "
        "duplex, ...); CPU in % of one core: world, router, mean node,\nthe bench process "
        f"(subscriber), swarm = all of them (of {100 * cpus}%), host = the whole machine "
        f"(of {100 * cpus}%, anything else\nrunning included), steal = CPU the hypervisor "
        "gave to others. Everything is over the window; p99 is the worst\nnode's "
        "RX->publish p99 (from arrival at the host), pool99 that of all nodes' samples.\n\n"
        f"{DETAIL_HEADER}\n{'-' * len(DETAIL_HEADER)}\n"
    )
    for row in rows:
        out.write(format_detail(row) + "\n")
    out.write(
        "\nair late %: frames handed to the radio in time (5 ms ahead) that went on air > 5 ms "
        "late all the same\n(their requests queued on the way to the world; counted in late %); "
        "node us/frame: a node's CPU per frame it received or sent; wake/s: voluntary "
        "context switches per second,\nall threads (mean node, world, routers); bundles/s: "
        "zenoh puts carrying the world's air messages.\n"
    )
    passing = [r.nodes for r in rows if r.meets]
    out.write(
        f"largest N meeting both bars: {max(passing)}\n" if passing else "no size met both bars\n"
    )
    return 0 if all(r.error is None for r in rows) else 1
