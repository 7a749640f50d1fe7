"""A formation flown by real processes: ``swarmd experiment daemon-formation``.

A router, a world with four virtual drones in formation mode (``[drones] then =
"formation"``, :mod:`swarmd.world_formation`) and four ``swarmd run`` nodes
with estimation, each a ``python -m swarmd`` process on this host. After the
Eq. (10) initialization manoeuvre the leader (node 1) flies a random flight and
the three followers fly seed 001 Eq. (13) towards set places in the leader's
frame on the ``relpose`` their own nodes publish, so the loop runs through the
daemons: estimates → commands → motion → distances and odometry → estimates.

Everything is scored from the public API, as a user would: the world's truth
(positions and yaws) against each follower's place (formation error) and
against each follower's published estimate of the leader (estimation error),
and the world's ``stats`` reply for when the formation starts.
``tests/test_e2e_formation.py`` is the short version with an acceptance bound.
The runs are in real time and one after another (each needs the whole host).
"""

from __future__ import annotations

import bisect
import contextlib
import json
import math
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from swarmd.bench_daemon import SwarmProcesses, open_client_session
from swarmd.daemon import free_port

__all__ = [
    "DRONE_WORLD_TOML",
    "ESTIMATING_NODE_TOML",
    "INIT_S",
    "LEADER",
    "PLACES",
    "FormationSwarm",
    "Recorder",
    "daemon_formation",
    "formation_swarm",
    "plot_daemon_formation",
]

LEADER: Final = 1
#: Set places in the leader's frame (x ahead, y to its left), m: not the take-off layout
#: (a 2 m grid), so the followers fly there first.
PLACES: Final = {2: (0.0, -2.0), 3: (-2.0, 0.0), 4: (0.0, 2.0)}
#: Length of the initialization manoeuvre, s: the nodes' filters start at zero.
INIT_S: Final = 32.0
#: Width of the windows of the error series, s.
WINDOW_S: Final = 10.0

#: A world of drones on a 2 m grid flying the random initialisation flight for
#: ``init_s`` (also the world of tests/test_e2e_estimation.py and the onboard test).
DRONE_WORLD_TOML: Final = """
swarm = "{swarm}"
seed = {seed}
nodes = {nodes}
[zenoh]
connect = ["{endpoint}"]
[mobility]
model = "static-grid"
spacing_m = 2.0
height_m = 1.0
[drones]
enabled = true
init_s = {init_s}
init_v_max_m_s = 1.5
"""

_WORLD_TOML: Final = (
    DRONE_WORLD_TOML
    + """then = "formation"
formation_leader = {leader}
[drones.formation_places]
{places}
"""
)

#: A virtual node that estimates: it ranges every 15-25 ms and publishes relpose at the
#: default 10 Hz (also what tests/test_e2e_estimation.py runs).
ESTIMATING_NODE_TOML: Final = """
swarm = "{swarm}"
[node]
address = {address}
[zenoh]
connect = ["{endpoint}"]
[schedule]
min_ms = 15.0
max_ms = 25.0
[estimation]
enabled = true
"""

_Truth = tuple[float, dict[str, list[float]], dict[str, float]]


class Recorder:
    """The world's truth and the followers' relpose, as a plain zenoh subscriber sees them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        #: (Unix t, positions, yaws), in arrival order.
        self._truth: list[_Truth] = []
        #: (Unix t, node, x, y) of each estimate of the leader.
        self._estimates: list[tuple[float, int, float, float]] = []

    def on_sample(self, sample: Any) -> None:
        payload = json.loads(sample.payload.to_bytes())
        with self._lock:
            if "positions" in payload:
                self._truth.append((payload["t"], payload["positions"], payload["yaws"]))
                return
            for entry in payload["peers"]:
                if entry["peer"] == LEADER:
                    self._estimates.append((payload["t"], payload["node"], entry["x"], entry["y"]))

    def truth(self, since: float, until: float) -> list[_Truth]:
        """Truth samples with ``since <= t <= until``, by time."""
        with self._lock:
            samples = sorted(self._truth, key=lambda s: s[0])
        times = [s[0] for s in samples]
        return samples[bisect.bisect_left(times, since) : bisect.bisect_right(times, until)]

    def formation_errors(self, since: float, until: float) -> dict[int, list[float]]:
        """Each follower's distance from its place at every truth sample in the interval, m."""
        window = self.truth(since, until)
        return {f: [_place_error(p, y, f) for _, p, y in window] for f in PLACES}

    def estimate_errors(self, since: float, until: float) -> dict[int, list[float]]:
        """Each follower's published estimate of the leader minus the truth, m."""
        with self._lock:
            estimates = [e for e in self._estimates if since <= e[0] <= until]
        truth = self.truth(since - 1.0, until + 1.0)
        times = [s[0] for s in truth]
        out: dict[int, list[float]] = {f: [] for f in PLACES}
        for t, node, x, y in estimates:
            k = bisect.bisect_left(times, t)
            if node not in out or k == 0 or k == len(times) or times[k] - times[k - 1] > 0.5:
                continue
            (t0, p0, y0), (t1, p1, y1) = truth[k - 1], truth[k]
            a = (t - t0) / (t1 - t0)
            positions = {n: _lerp(p0[n], p1[n], a) for n in p0}
            yaws = {n: y0[n] + a * (y1[n] - y0[n]) for n in y0}
            tx, ty = _relative(positions, yaws, node, LEADER)
            out[node].append(math.hypot(x - tx, y - ty))
        return out

    def leader_excursion(self, since: float, until: float) -> float:
        """How far the leader got from where it was at ``since``, m: an open-loop error."""
        window = self.truth(since, until)
        if not window:
            return 0.0
        x0, y0, _ = window[0][1][str(LEADER)]
        return max(math.hypot(p[str(LEADER)][0] - x0, p[str(LEADER)][1] - y0) for _, p, _ in window)


def _lerp(u: list[float], v: list[float], a: float) -> list[float]:
    return [p + a * (q - p) for p, q in zip(u, v, strict=True)]


def _relative(
    positions: dict[str, list[float]], yaws: dict[str, float], i: int, j: int
) -> tuple[float, float]:
    """Where ``j`` is in ``i``'s horizontal frame."""
    xi, yi, _ = positions[str(i)]
    xj, yj, _ = positions[str(j)]
    c, s = math.cos(yaws[str(i)]), math.sin(yaws[str(i)])
    dx, dy = xj - xi, yj - yi
    return (c * dx + s * dy, -s * dx + c * dy)


def _place_error(positions: dict[str, list[float]], yaws: dict[str, float], f: int) -> float:
    """How far follower ``f`` is from its place, in the leader's horizontal frame, m."""
    x, y = _relative(positions, yaws, LEADER, f)
    px, py = PLACES[f]
    return math.hypot(x - px, y - py)


@dataclass
class FormationSwarm:
    """A running swarm: its processes, an observer session and what it recorded."""

    procs: SwarmProcesses
    session: Any
    recorder: Recorder
    swarm: str
    #: Unix time at which the formation starts (the world's start plus INIT_S).
    started: float

    def stats(self, timeout: float = 5.0) -> dict[str, Any] | None:
        """The world's ``stats`` reply, or None if it did not answer."""
        for reply in self.session.get(f"swarmd/{self.swarm}/world/stats", timeout=timeout):
            if reply.ok is not None:
                stats: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                return stats
        return None


@contextlib.contextmanager
def formation_swarm(
    directory: Path, *, swarm: str = "formation", seed: int = 3, init_s: float = INIT_S
) -> Iterator[FormationSwarm]:
    """Start router, world and nodes (configs in ``directory``); stop them all on exit.

    Returns once the world answers ``stats`` (within 20 s, else RuntimeError).
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    places = "\n".join(f"{f} = [{x}, {y}]" for f, (x, y) in PLACES.items())
    world = directory / "world.toml"
    world.write_text(_WORLD_TOML.format(
        swarm=swarm, seed=seed, nodes=1 + len(PLACES), endpoint=endpoint, init_s=init_s,
        leader=LEADER, places=places,
    ))  # fmt: skip
    procs = SwarmProcesses()
    procs.spawn("router", "router", "--listen", endpoint)
    session: Any = None
    subs: list[Any] = []
    try:
        session = open_client_session(endpoint)
        recorder = Recorder()
        for leaf in ("world/truth", "*/relpose"):
            subs.append(session.declare_subscriber(f"swarmd/{swarm}/{leaf}", recorder.on_sample))
        procs.spawn("world", "world", "--config", str(world))
        for addr in (LEADER, *PLACES):
            node = directory / f"node{addr}.toml"
            text = ESTIMATING_NODE_TOML.format(swarm=swarm, endpoint=endpoint, address=addr)
            node.write_text(text)
            procs.spawn(f"node{addr}", "run", "--config", str(node))
        running = FormationSwarm(procs, session, recorder, swarm, math.nan)
        deadline = time.monotonic() + 20.0
        stats = None
        while stats is None and time.monotonic() < deadline:
            stats = running.stats()
        if stats is None:
            raise RuntimeError(f"the world did not answer: {procs.stderr_tail('world')}")
        running.started = stats["t"] - stats["uptime_s"] + init_s
        yield running
    finally:
        for sub in subs:
            sub.undeclare()
        procs.stop(list(reversed(procs.procs)))
        procs.close()
        if session is not None:
            session.close()


# -- the experiment -----------------------------------------------------------------------------

#: Formation flight per run, s (quick: the test's length).
FLY_S: Final = 120.0
QUICK_FLY_S: Final = 20.0
#: Left out of each run's summary: the followers flying to their places, s.
SETTLE_S: Final = 10.0


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _quantile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _fly(run: int, seed: int, fly_s: float) -> tuple[dict[str, Any], dict[str, Any]]:
    with (
        tempfile.TemporaryDirectory() as tmp,
        formation_swarm(Path(tmp), swarm=f"formation-{run}", seed=seed) as sw,
    ):
        time.sleep(max(0.0, sw.started + fly_s + 1.0 - time.time()))
        dead = sw.procs.dead()
        stats = sw.stats()
        rec = sw.recorder
        start = sw.started
        formation = rec.formation_errors(start + SETTLE_S, start + fly_s)
        estimate = rec.estimate_errors(start + SETTLE_S, start + fly_s)
        windows: dict[str, list[Any]] = {"t": [], "formation": [], "estimate": []}
        for k in range(int(fly_s // WINDOW_S)):
            a, b = start + k * WINDOW_S, start + (k + 1) * WINDOW_S
            windows["t"].append(k * WINDOW_S)
            f_err, e_err = rec.formation_errors(a, b), rec.estimate_errors(a, b)
            windows["formation"].append({str(f): _median(v) for f, v in f_err.items()})
            windows["estimate"].append({str(f): _median(v) for f, v in e_err.items()})
        every_f = [e for v in formation.values() for e in v]
        every_e = [e for v in estimate.values() for e in v]
        relpose = {} if stats is None or stats.get("formation") is None else stats["formation"]
        row = {
            "run": run,
            "seed": seed,
            "fly_s": fly_s,
            "formation_err_median_m": _median(every_f),
            "formation_err_p95_m": _quantile(every_f, 0.95),
            "formation_err_worst_follower_median_m": max(
                (m for m in map(_median, formation.values()) if m is not None), default=None
            ),
            "estimate_err_median_m": _median(every_e),
            "estimate_err_p95_m": _quantile(every_e, 0.95),
            "leader_excursion_m": rec.leader_excursion(start, start + fly_s),
            "relpose_used": relpose.get("relpose", {}).get("used"),
            "dead_processes": dead,
        }
        return row, {"run": run, **windows}


def daemon_formation(
    runs: int, seed: int, quick: bool, progress: bool
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """``runs`` flights in real time, one after another; rows and per-window series."""
    from tqdm import tqdm

    fly_s = QUICK_FLY_S if quick else FLY_S
    rows, windows = [], []
    for run in tqdm(range(runs), desc="daemon-formation", unit="run", disable=not progress):
        row, series = _fly(run, seed * 1000 + run, fly_s)
        rows.append(row)
        windows.append(series)
    return rows, {"init_s": INIT_S, "settle_s": SETTLE_S, "places": PLACES, "windows": windows}


def plot_daemon_formation(rows: list[dict[str, Any]], series: dict[str, Any], path: Path) -> None:
    """Formation and estimation error per window, per follower and run."""
    from swarmd.sim.experiments import _pyplot, _save

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for run in series["windows"]:
        t = [x + WINDOW_S / 2 for x in run["t"]]
        for ax, what in zip(axes, ("formation", "estimate"), strict=True):
            for f in PLACES:
                values = [w[str(f)] for w in run[what]]
                ax.plot(t, values, "o-", lw=0.9, ms=3, label=f"run {run['run']}, node {f}")
    axes[0].set_title("formation error (truth vs. set place in the leader's frame)", fontsize=10)
    axes[1].set_title("followers' published estimate of the leader vs. truth", fontsize=10)
    for ax in axes:
        ax.axhline(0.2, color="k", lw=0.6, ls=":")
        ax.set_xlabel(f"time into the formation, s ({WINDOW_S:.0f} s windows)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("median error in the window, m")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle(f"daemon-formation: {len(rows)} runs of real processes, 4 drones, "
                 f"after {series['init_s']:.0f} s of initialization")  # fmt: skip
    _save(fig, path)
