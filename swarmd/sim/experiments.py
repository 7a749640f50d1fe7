"""Named experiments that reproduce the papers' tables and figures in the simulator.

Each experiment builds scenarios, runs them (in parallel on the machine's cores,
deterministically: every run has its own seed derived from ``--seed``), and
writes ``DIR/result.json`` as ``{"experiment": NAME, "rows": [...]}`` plus a PNG
``DIR/NAME.png``. Definitions used everywhere:

* ``reception_rate`` = frames received from peers / frames the peers sent (in range);
* ``ranging_rate`` = distances computed / frames the peers sent;
* ``ranging_per_reception`` = distances / frames received.

docs/experiments.md shows every result beside the paper's numbers.
"""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmd.daemon_formation import daemon_formation, plot_daemon_formation
from swarmd.mac.events import DistanceMeasured
from swarmd.sim.engine import Simulation
from swarmd.sim.estimation_experiments import (
    ekf_convergence,
    ekf_unobservable,
    formation_13,
    plot_ekf_convergence,
    plot_ekf_unobservable,
    plot_formation_13,
)
from swarmd.sim.map_experiments import network_map, plot_network_map
from swarmd.sim.mobility import ApproachRetreat
from swarmd.sim.scenario import Scenario, parse_scenario
from swarmd.sim.tdma_experiments import (
    plot_fairness,
    plot_join_leave,
    plot_multihop,
    plot_scalability,
    tdma_fairness,
    tdma_join_leave,
    tdma_multihop,
    tdma_scalability,
)

Row = dict[str, Any]
#: An experiment's rows, and extra series for its picture (also written to result.json).
Outcome = tuple[list[Row], dict[str, Any]]

#: Seed 001 Table I: packet reception rate (%) vs drones, at 40 and 60 ms periods.
PAPER_TABLE1 = {
    40: {3: 98.36, 6: 96.59, 10: 90.74, 14: 87.75, 18: 83.84, 20: 81.24, 22: 78.69, 24: 77.48},
    60: {3: 99.21, 6: 98.69, 10: 96.22, 14: 92.97, 18: 89.56, 20: 88.66, 22: 86.02, 24: 85.49},
}
#: Seed 000 Table I: mean / std (cm) of truth - measured, while B moves away and closes.
PAPER_MOTION = {
    ("away", "regular"): (8.34, 2.57),
    ("away", "compensatory"): (9.23, 3.15),
    ("closing", "regular"): (-6.72, 3.07),
    ("closing", "compensatory"): (-9.25, 3.41),
}

#: A compact static swarm: every drone hears every other (the papers' indoor setups).
COMPACT_BOX = [4.0, 4.0, 0.5]


def scenario(**sections: Any) -> Scenario:
    """A scenario from keyword sections, e.g. ``scenario(nodes=5, ranging={"k": 4})``."""
    data: dict[str, Any] = {"mobility": {"model": "static-random", "box_m": COMPACT_BOX}}
    data.update(sections)
    return parse_scenario(data, "experiment")


@dataclass(frozen=True)
class Run:
    """One simulation of an experiment, picklable for worker processes."""

    key: tuple[Any, ...]
    scenario: Scenario
    seed: int
    #: Collect node 1's distances (with truth) for the motion experiment.
    collect_node: int | None = None


def _execute(
    run: Run,
) -> tuple[tuple[Any, ...], dict[str, Any], list[tuple[float, str, float, float]]]:
    collected: list[tuple[float, str, float, float]] = []

    def sink(node: int, event: DistanceMeasured, truth: float) -> None:
        if node == run.collect_node:
            collected.append((event.t, event.kind.value, event.distance_m, truth))

    sim = Simulation(run.scenario, seed=run.seed, on_distance=sink if run.collect_node else None)
    result = sim.run()
    result.pop("timing", None)
    return run.key, result, collected


def _run_all(
    runs: Sequence[Run], progress: bool, desc: str
) -> list[tuple[tuple[Any, ...], dict[str, Any], list[tuple[float, str, float, float]]]]:
    """Run every simulation, in parallel where the machine has cores; results in input order."""
    from tqdm import tqdm

    workers = min(len(runs), os.cpu_count() or 1)
    with tqdm(total=len(runs), desc=desc, unit="run", disable=not progress, leave=False) as bar:
        if workers <= 1:
            out = []
            for run in runs:
                out.append(_execute(run))
                bar.update()
            return out
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_execute, run) for run in runs]
            for future in futures:
                future.add_done_callback(lambda _: bar.update())
            return [f.result() for f in futures]


def _mean(values: Sequence[float]) -> float:
    return statistics.fmean(values) if values else 0.0


# -- table1-reception ---------------------------------------------------------------------------


def table1_reception(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 001 Table I: SRv2 reception rate vs swarm size at 40 and 60 ms mean periods.

    Period model: every interval U[0.75 P, 1.25 P] (the paper does not say how its
    periods were jittered; a fixed period would phase-lock colliding pairs).
    """
    duration = 5.0 if quick else 30.0
    sizes = [3, 10, 24] if quick else sorted(PAPER_TABLE1[40])
    jobs = [
        Run(
            (n, period, r),
            scenario(
                nodes=n,
                duration_s=duration,
                schedule={"model": "uniform", "min_ms": 0.75 * period, "max_ms": 1.25 * period},
            ),
            seed * 1000 + n * 10 + r,
        )
        for period in (40, 60)
        for n in sizes
        for r in range(runs)
    ]
    results = _run_all(jobs, progress, "table1-reception")
    rows = []
    for period in (40, 60):
        for n in sizes:
            rates = [
                res["totals"]["reception_rate"] for key, res, _ in results if key[:2] == (n, period)
            ]
            rows.append(
                {
                    "nodes": n,
                    "period_ms": period,
                    "reception_rate": _mean(rates),
                    "paper_reception_rate": PAPER_TABLE1[period][n] / 100,
                    "runs": len(rates),
                }
            )
    return rows, {}


def plot_table1(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for period, colour in ((40, "tab:red"), (60, "tab:blue")):
        pts = [r for r in rows if r["period_ms"] == period]
        ax.plot([r["nodes"] for r in pts], [100 * r["reception_rate"] for r in pts], "o-",
                color=colour, label=f"swarmd, {period} ms")  # fmt: skip
        ax.plot([r["nodes"] for r in pts], [100 * r["paper_reception_rate"] for r in pts], "s--",
                color=colour, alpha=0.6, mfc="none",
                label=f"seed 001 Table I, {period} ms")  # fmt: skip
    ax.set_xlabel("drones")
    ax.set_ylabel("packet reception rate (%)")
    ax.set_title("Reception rate vs swarm size (SRv2, DW3000 medium)")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, path)


# -- fig13-density --------------------------------------------------------------------------------


#: fig13's TDMA rows: the shortest slot the receive path keeps up with at 25 nodes (one frame
#: per slot against 0.65 ms of processing + 1 ms of task sleep), so n nodes send every n × 1.7 ms.
FIG13_TDMA_SLOT_MS = 1.7
#: And the paper's rate: 25 nodes in 2.4 ms slots send every 60 ms, the mean of U[40, 80] ms.
FIG13_TDMA_PAPER_SLOT_MS = 2.4


def fig13_density(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 000 Fig. 13: SRv2 vs SRv1 vs DS-TWR, 5..25 static drones, U[40, 80] ms, k = 4.

    Then SRv2 over TDMA (seed 003): n fully connected nodes in n slots of
    :data:`FIG13_TDMA_SLOT_MS` (and at 25 nodes of :data:`FIG13_TDMA_PAPER_SLOT_MS`),
    each sending in its own slot of both cycles (two per frame of 2n slots: mean period
    n × slot), beside SRv2 over random access at the same mean period (U[2/3, 4/3] ×
    period), on the same geometry, clocks and seeds. ``gain_ceiling``: the gain if every
    frame TDMA sent to a peer became a distance (SRv2 computes at most one per reception).
    """
    duration = 5.0 if quick else 30.0
    sizes = [5, 25] if quick else [5, 10, 15, 20, 25]
    tdma_runs = [(25, FIG13_TDMA_SLOT_MS)]
    if not quick:
        tdma_runs = [(15, FIG13_TDMA_SLOT_MS), *tdma_runs, (25, FIG13_TDMA_PAPER_SLOT_MS)]
    protocols = ["srv2", "srv1", "ieee"]
    jobs = [
        Run(
            (n, p, r),
            scenario(
                nodes=n,
                duration_s=duration,
                ranging={"protocol": p, "k": 4 if p == "srv2" else None},
                schedule={"model": "uniform", "min_ms": 40.0, "max_ms": 80.0},
            ),
            seed * 1000 + n * 10 + r,  # same seed for every protocol: same geometry and clocks
        )
        for n in sizes
        for p in protocols
        for r in range(runs)
    ]
    for n, slot_ms in tdma_runs:
        period = n * slot_ms
        for mac in ("tdma", "aloha"):
            jobs += [
                Run(
                    (n, f"srv2-{mac}-matched-{slot_ms}", r),
                    scenario(
                        nodes=n,
                        duration_s=duration,
                        mac=mac,
                        ranging={"protocol": "srv2", "k": 4},
                        tdma={"slot_ms": slot_ms},
                        schedule={
                            "model": "uniform",
                            "min_ms": period * 2 / 3,
                            "max_ms": period * 4 / 3,
                        },
                    ),
                    seed * 1000 + n * 10 + r,
                )
                for r in range(runs)
            ]
    results = _run_all(jobs, progress, "fig13-density")

    def row(n: int, key: str, protocol: str, mac: str, period_ms: float) -> Row:
        mine = [res for k, res, _ in results if k[:2] == (n, key)]
        totals = [res["totals"] for res in mine]
        return {
            "nodes": n,
            "protocol": protocol,
            "mac": mac,
            "period_ms": round(period_ms, 3),
            "reception_rate": _mean([t["reception_rate"] for t in totals]),
            "ranging_rate": _mean([t["ranging_rate"] for t in totals]),
            "distances_per_s": _mean(
                [res["totals"]["distances"]["total"] / res["duration_s"] for res in mine]
            ),
            "sent_to_peers_per_s": _mean(
                [res["totals"]["frames_sent_to_peers"] / res["duration_s"] for res in mine]
            ),
            "runs": len(mine),
        }

    rows = [row(n, p, p, "aloha", 60.0) for n in sizes for p in protocols]
    for n, slot_ms in tdma_runs:
        period = n * slot_ms
        tdma = row(n, f"srv2-tdma-matched-{slot_ms}", "srv2", "tdma", period)
        aloha = row(n, f"srv2-aloha-matched-{slot_ms}", "srv2", "aloha", period)
        for r in (tdma, aloha):
            r["matched"] = True
            r["slot_ms"] = slot_ms
        best = aloha["distances_per_s"]
        tdma["vs_aloha"] = tdma["distances_per_s"] / best if best else 0.0
        tdma["gain_ceiling"] = tdma["sent_to_peers_per_s"] / best if best else 0.0
        rows += [tdma, aloha]
    return rows, {}


def plot_fig13(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = {"srv2": "tab:red", "srv1": "tab:blue", "ieee": "tab:gray"}
    names = {"srv2": "SRv2", "srv1": "SRv1", "ieee": "DS-TWR (802.15.4z)"}
    paper_rows = [r for r in rows if r["mac"] == "aloha" and not r.get("matched")]
    for p, colour in colours.items():
        pts = [r for r in paper_rows if r["protocol"] == p]
        xs = [r["nodes"] for r in pts]
        ax.plot(
            xs, [r["ranging_rate"] for r in pts], "o-", color=colour, label=f"{names[p]} ranging"
        )
        ax.plot(xs, [r["reception_rate"] for r in pts], "--", color=colour, alpha=0.7,
                label=f"{names[p]} reception")  # fmt: skip
    ax.set_xlabel("drones")
    ax.set_ylabel("rate")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    for slot_ms, colour, dx in ((FIG13_TDMA_SLOT_MS, "tab:green", 0.0),
                                (FIG13_TDMA_PAPER_SLOT_MS, "tab:purple", 0.5)):  # fmt: skip
        tdma = [r for r in rows if r["mac"] == "tdma" and r.get("slot_ms") == slot_ms]
        if not tdma:
            continue
        label = f"SRv2 over TDMA, {slot_ms} ms slots"
        ax.plot([r["nodes"] + dx for r in tdma], [r["ranging_rate"] for r in tdma], "s",
                color=colour, label=label)  # fmt: skip
        matched = [r for r in rows if r["mac"] == "aloha" and r.get("slot_ms") == slot_ms]
        ax.plot([r["nodes"] + dx for r in matched], [r["ranging_rate"] for r in matched], "s",
                mfc="none", color=colour, label="SRv2 random access at that rate")  # fmt: skip
    srv2 = {r["nodes"]: r["ranging_rate"] for r in paper_rows if r["protocol"] == "srv2"}
    srv1 = {r["nodes"]: r["ranging_rate"] for r in paper_rows if r["protocol"] == "srv1"}
    ax2 = ax.twinx()
    ns = sorted(set(srv2) & set(srv1))
    ax2.plot(ns, [srv2[n] / srv1[n] for n in ns], "^:", color="black", label="SRv2 / SRv1")
    ax2.set_ylabel("SRv2 / SRv1 ranging rate")
    ax2.set_ylim(0.8, 2.0)
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="lower left")
    ax.set_title("Dense swarms: reception and ranging rates (periods U[40,80] ms)")
    _save(fig, path)


# -- fig10-mismatch -------------------------------------------------------------------------------


def fig10_mismatch(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 000 Fig. 10: A at 100 ms, B from 100 to 20 ms; counts at A over 100 s."""
    duration = 20.0 if quick else 100.0
    periods_b = (
        [100, 50, 33.33, 20] if quick else [100, 80, 66.67, 57.14, 50, 40, 33.33, 28.57, 25, 20]
    )
    jobs = [
        Run(
            (pb, p, r),
            scenario(
                nodes=2,
                duration_s=duration,
                ranging={"protocol": p},
                schedule={"model": "fixed", "fixed_ms": {1: 100.0, 2: pb}},
                mobility={"model": "static-grid", "spacing_m": 2.0},
            ),
            seed * 1000 + r,
        )
        for pb in periods_b
        for p in ("srv2", "srv1")
        for r in range(runs)
    ]
    results = _run_all(jobs, progress, "fig10-mismatch")
    rows = []
    for pb in periods_b:
        for p in ("srv2", "srv1"):
            pairs = [res["pairs"]["1<-2"] for key, res, _ in results if key[:2] == (pb, p)]
            received = _mean([x["frames_received"] for x in pairs])
            distances = _mean([sum(x["distances"].values()) for x in pairs])
            rows.append(
                {
                    "m": round(100.0 / pb, 3),
                    "protocol": p,
                    "received": received,
                    "distances": distances,
                    "ranging_per_reception": distances / received if received else 0.0,
                    "runs": len(pairs),
                }
            )
    return rows, {}


def plot_fig10(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for p, colour in (("srv2", "tab:red"), ("srv1", "tab:blue")):
        pts = [r for r in rows if r["protocol"] == p]
        ms = [r["m"] for r in pts]
        ax.plot(
            ms, [r["distances"] for r in pts], "o-", color=colour, label=f"{p.upper()} distances"
        )
        ax2.plot(ms, [r["ranging_per_reception"] for r in pts], "o-", color=colour, label=p.upper())
    pts = [r for r in rows if r["protocol"] == "srv2"]
    ax.plot([r["m"] for r in pts], [r["received"] for r in pts], "k--", label="receptions at A")
    ax.set_xlabel("mismatch degree M = P_A / P_B")
    ax.set_ylabel("count at A")
    ax.legend()
    ax.grid(alpha=0.3)
    ax2.set_xlabel("mismatch degree M")
    ax2.set_ylabel("distances / receptions")
    ax2.set_ylim(0, 1.05)
    ax2.axvline(2.0, color="gray", lw=0.8, ls=":")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.suptitle("Period mismatch: A at 100 ms, B faster (seed 000 Fig. 10)")
    _save(fig, path)


# -- accuracy-motion ------------------------------------------------------------------------------


def accuracy_motion(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 000 Table I / Fig. 11: B moves towards and away from A at 1 m/s (A 100 ms, B 50 ms)."""
    duration = 20.0 if quick else 120.0
    motion = {"model": "approach-retreat", "near_m": 1.0, "far_m": 3.0, "speed_m_s": 1.0}
    jobs = [
        Run(
            (r,),
            scenario(
                nodes=2,
                duration_s=duration,
                schedule={"model": "fixed", "fixed_ms": {1: 100.0, 2: 50.0}},
                mobility=motion,
            ),
            seed * 1000 + r,
            collect_node=1,
        )
        for r in range(runs)
    ]
    results = _run_all(jobs, progress, "accuracy-motion")
    mob = ApproachRetreat(near_m=1.0, far_m=3.0, speed_m_s=1.0)
    errors: dict[tuple[str, str], list[float]] = {key: [] for key in PAPER_MOTION}
    for _, _, collected in results:
        for t, kind, measured, truth in collected:
            direction = "closing" if mob.closing(t) else "away"
            errors[(direction, kind)].append(100.0 * (truth - measured))
    rows = []
    for (direction, kind), values in errors.items():
        paper_mean, paper_std = PAPER_MOTION[(direction, kind)]
        rows.append(
            {
                "direction": direction,
                "kind": kind,
                "n": len(values),
                "mean_cm": _mean(values),
                "std_cm": statistics.pstdev(values) if len(values) > 1 else 0.0,
                "paper_mean_cm": paper_mean,
                "paper_std_cm": paper_std,
            }
        )
    # A few seconds of the first run, for the picture (not part of the acceptance).
    sample = [[t, k, m, tr] for t, k, m, tr in results[0][2] if 4.0 <= t <= 12.0]
    return rows, {"sample": {"columns": ["t", "kind", "measured_m", "truth_m"], "points": sample}}


def plot_accuracy(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]})
    sample = series.get("sample", {}).get("points", [])
    if sample:
        ts = [p[0] for p in sample]
        ax.plot(ts, [p[3] for p in sample], "-", color="black", lw=1, label="ground truth")
        for kind, colour in (("regular", "tab:orange"), ("compensatory", "tab:blue")):
            pts = [p for p in sample if p[1] == kind]
            ax.plot([p[0] for p in pts], [p[2] for p in pts], ".", color=colour, label=kind)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance A-B (m)")
    ax.legend()
    ax.grid(alpha=0.3)
    stats = rows
    labels = [f"{r['direction']}\n{r['kind'][:4]}." for r in stats]
    xs = range(len(stats))
    ax2.bar([x - 0.2 for x in xs], [r["mean_cm"] for r in stats], 0.4,
            yerr=[r["std_cm"] for r in stats], label="swarmd")  # fmt: skip
    ax2.bar([x + 0.2 for x in xs], [r["paper_mean_cm"] for r in stats], 0.4,
            yerr=[r["paper_std_cm"] for r in stats], alpha=0.6,
            label="seed 000 Table I")  # fmt: skip
    ax2.set_xticks(list(xs), labels, fontsize=8)
    ax2.set_ylabel("truth - measured (cm)")
    ax2.axhline(0, color="black", lw=0.8)
    ax2.legend(fontsize=8)
    fig.suptitle("Ranging while B moves at 1 m/s (A 100 ms, B 50 ms)")
    _save(fig, path)


# -- bus-boarding ---------------------------------------------------------------------------------


def bus_boarding(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 002 Fig. 19-20: 11 drones, at most 7 body units, ID order vs bus boarding.

    A node's expected count is what it computes in the same run (same seed, so the
    same geometry, clocks and schedule) when every neighbour fits in every message.
    """
    duration = 20.0 if quick else 200.0
    variants = {
        "address": ("address", 7),
        "bus-boarding": ("bus-boarding", 7),
        "unlimited": ("address", 24),
    }
    jobs = [
        Run(
            (name, r),
            scenario(
                nodes=11,
                duration_s=duration,
                ranging={"selection": selection, "max_units": units},
                schedule={"model": "fixed", "period_ms": 50.0},
            ),
            seed * 1000 + r,
        )
        for name, (selection, units) in variants.items()
        for r in range(runs)
    ]
    results = _run_all(jobs, progress, "bus-boarding")

    def per_node(name: str) -> dict[int, float]:
        counts: dict[int, list[float]] = {}
        for key, res, _ in results:
            if key[0] != name:
                continue
            totals: dict[int, int] = {}
            for pair, stats in res["pairs"].items():
                node = int(pair.split("<-")[0])
                totals[node] = totals.get(node, 0) + sum(stats["distances"].values())
            for node, total in totals.items():
                counts.setdefault(node, []).append(total / 10)  # per neighbour
        return {node: _mean(v) for node, v in sorted(counts.items())}

    expected = per_node("unlimited")
    rows = []
    for name in ("address", "bus-boarding"):
        for node, count in per_node(name).items():
            rows.append(
                {
                    "selection": name,
                    "node": node,
                    "ranging_count": count,
                    "expected": expected[node],
                    "ranging_ratio": count / expected[node] if expected[node] else 0.0,
                }
            )
    return rows, {}


def plot_bus(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for offset, (name, colour) in zip(
        (-0.2, 0.2), (("address", "tab:gray"), ("bus-boarding", "tab:green")), strict=True
    ):
        pts = [r for r in rows if r["selection"] == name]
        ax.bar([r["node"] + offset for r in pts], [r["ranging_ratio"] for r in pts], 0.4,
               color=colour, label=f"{name} selection")  # fmt: skip
    ax.axhline(0.69, color="black", ls=":", lw=1, label="0.69 (seed 002)")
    ax.set_xlabel("drone ID")
    ax.set_ylabel("ranging count / expected")
    ax.set_xticks(sorted({r["node"] for r in rows}))
    ax.set_ylim(0, 1.1)
    ax.legend()
    ax.set_title("11 drones, 7 body units per message (seed 002 Fig. 19-20)")
    _save(fig, path)


# -- runner ---------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)


@dataclass(frozen=True)
class Experiment:
    run: Callable[[int, int, bool, bool], Outcome]
    plot: Callable[[list[Row], dict[str, Any], Path], None]
    default_runs: int


EXPERIMENTS: dict[str, Experiment] = {
    "table1-reception": Experiment(table1_reception, plot_table1, 2),
    "fig13-density": Experiment(fig13_density, plot_fig13, 2),
    "fig10-mismatch": Experiment(fig10_mismatch, plot_fig10, 1),
    "accuracy-motion": Experiment(accuracy_motion, plot_accuracy, 1),
    "bus-boarding": Experiment(bus_boarding, plot_bus, 1),
    "network-map": Experiment(network_map, plot_network_map, 10),
    "ekf-convergence": Experiment(ekf_convergence, plot_ekf_convergence, 50),
    "ekf-unobservable": Experiment(ekf_unobservable, plot_ekf_unobservable, 50),
    "formation-13": Experiment(formation_13, plot_formation_13, 3),
    "tdma-scalability": Experiment(tdma_scalability, plot_scalability, 30),
    "tdma-join-leave": Experiment(tdma_join_leave, plot_join_leave, 20),
    "tdma-multihop": Experiment(tdma_multihop, plot_multihop, 20),
    "tdma-fairness": Experiment(tdma_fairness, plot_fairness, 10),
    "daemon-formation": Experiment(daemon_formation, plot_daemon_formation, 3),
}


def run_experiment(
    name: str, out: Path, *, runs: int | None, seed: int, quick: bool, progress: bool
) -> Path:
    """Run ``name``, write ``out/result.json`` and ``out/NAME.png``; returns the JSON path."""
    experiment = EXPERIMENTS[name]
    rows, series = experiment.run(runs or experiment.default_runs, seed, quick, progress)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "result.json"
    doc: dict[str, Any] = {"experiment": name, "rows": rows}
    if series:
        doc["series"] = series
    path.write_text(json.dumps(doc, indent=1) + "\n")
    experiment.plot(rows, series, out / f"{name}.png")
    return path
