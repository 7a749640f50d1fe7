"""Seed 003's TDMA results in the slot-level simulator: Table III, Fig. 13-14, Fig. 16.

``tdma-fairness`` sets Table III's 1000-node schedules beside the central reference
packings of :mod:`swarmd.sim.tdma_packing`: what LN_sS rewards, and who holds the slots.

Every run drives one :class:`~swarmd.mac.tdma.TdmaNode` per node over the
idealised slotted medium of :mod:`swarmd.sim.tdma_slots`, and every final
schedule is checked by :func:`~swarmd.sim.tdma_check.check_schedule` from the
positions alone. Definitions (docs/experiments.md has the discussion):

* ``settled_frame``: the first frame (frame 0 = the first frame the nodes
  transmit in) from which no node's send slots change again, the run ending
  with no candidate slot left at any node;
* ``Avg_Frames`` (the paper's "frames used before all the candidate slots are
  distributed"): ``max(1, settled_frame - 1)``, the scheduling frames counted
  from frame 2, the first frame in which a node can know its 2-hop neighbours'
  candidate sets (frame 0 announces the own slots and neighbour lists, frame 1
  the first candidate sets; a node alone schedules in frame 1). The paper's
  simulator starts with that knowledge; ``frames_from_power_on`` adds the
  listening frame and the two start-up frames;
* Eq. (9): ``T_Frame_cy = t_slot · N``, ``Avg_T_Frame = 2 · Avg_Frames ·
  T_Frame_cy``, ``N_sS = Avg_sS / T_Frame_cy``, ``LN_sS = (1 + N_Neighbors) ·
  N_sS``, ``Total_N_sS = N_sS · N``; Eq. (8): ``Density = N π R² / L²``;
* ``neighborhood_usage``: the mean over nodes of the slots used in the node's
  closed neighbourhood / n (LN_sS multiplies two means; this is the mean of
  the per-neighbourhood figure).
"""

from __future__ import annotations

import itertools
import math
import random
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmd.mac.tdma import Contention, TdmaConfig, slots_of
from swarmd.sim.parallel import run_parallel
from swarmd.sim.tdma_check import check_schedule, unit_disk_links
from swarmd.sim.tdma_packing import PackingRule, greedy_packing, most_users
from swarmd.sim.tdma_slots import FrameSnapshot, SlotRun, SlotSimulation, settled_frame

if TYPE_CHECKING:
    from swarmd.sim.experiments import Outcome, Row

#: Seed 003 Table III, by node count.
PAPER_TABLE3: dict[int, dict[str, float]] = {
    10: {"N_Neighbors": 0.28, "Density": 0.31, "Avg_Frames": 1.00, "Std_Frames": 0.0,
         "Avg_sS": 7.89, "Std_sS": 0.89, "T_Frame_cy": 0.03, "Avg_T_Frame": 0.06,
         "N_sS": 263, "LN_sS": 336.4, "Total_N_sS": 2630.0},
    100: {"N_Neighbors": 2.29, "Density": 3.14, "Avg_Frames": 6.41, "Std_Frames": 1.25,
          "Avg_sS": 27.01, "Std_sS": 1.71, "T_Frame_cy": 0.30, "Avg_T_Frame": 3.84,
          "N_sS": 90.03, "LN_sS": 296.2, "Total_N_sS": 9003.33},
    1000: {"N_Neighbors": 28.73, "Density": 31.41, "Avg_Frames": 20.76, "Std_Frames": 9.46,
           "Avg_sS": 28.28, "Std_sS": 8.66, "T_Frame_cy": 3.0, "Avg_T_Frame": 124.8,
           "N_sS": 9.43, "LN_sS": 280.3, "Total_N_sS": 9433.33},
}  # fmt: skip
#: Seed 003 Tables IV and V (own slot first), and Table VI.
PAPER_JOIN = {
    1: ([1, 2, 9, 13, 17, 21, 25, 26, 27, 28, 29], [1, 2, 28, 19], [1, 2, 29]),
    3: ([3, 6, 10, 14, 18, 22], [3, 9, 10, 14, 18, 22], [3, 11, 22]),
    4: ([4, 7, 11, 15, 19, 23], [4, 7, 11, 15, 17, 19, 23], [4, 14, 19]),
    5: ([5, 8, 12, 16, 20, 24], [5, 16, 20, 21, 24], [5, 16, 24]),
    6: ([], [6, 25], [6, 1, 25]),
    8: ([], [8, 26], [8, 20, 26]),
    12: ([], [12, 27], [12, 27, 28]),
    13: ([], [13], [13]),
    7: ([], [], [7, 18]),
    9: ([], [], [9, 21]),
    10: ([], [], [10, 23]),
    15: ([], [], [15]),
}
PAPER_LEAVE = {
    6: ([6, 17, 28], [6, 17, 28], [1, 5, 6, 14, 17, 24, 28, 29]),
    8: ([8, 19], [8, 19], [2, 7, 8, 16, 19, 25]),
    12: ([12, 22], [12, 22], [3, 10, 12, 20, 22, 26]),
    13: ([13, 23], [9, 13, 15, 18, 23], [4, 9, 11, 13, 15, 18, 21, 23, 27]),
    1: ([1, 2, 24, 29], [1, 2, 7, 10, 20, 21, 24, 29], []),
    3: ([3, 11, 25], [3, 11, 25], []),
    4: ([4, 14, 26], [4, 14, 26], []),
    5: ([5, 16, 27], [5, 16, 27], []),
    7: ([7, 18], [], []),
    9: ([9], [], []),
    10: ([10, 20, 21], [], []),
    15: ([15], [], []),
}
PAPER_MULTIHOP = {
    10: ([10, 22], [10, 21, 22]),
    5: ([5, 26, 29], [4, 5, 6, 26, 29]),
    13: ([13, 14, 25], [9, 13, 14, 24, 25]),
    3: ([3, 16, 17], [3, 16, 17]),
    8: ([8, 19], [1, 8, 11, 18, 19, 28]),
    12: ([12, 23], [2, 12, 15, 20, 23]),
    7: ([7, 27], [7, 27]),
    6: ([6, 24], [6, 7, 14, 24, 26]),
    9: ([9, 21], [9, 13, 25, 29]),
    4: ([4, 18, 20], [4, 8, 12, 18, 19, 20, 23]),
    15: ([15, 28], [15, 28]),
    1: ([1, 2, 11], [1, 2, 11]),
}
#: Fig. 16-b as a unit-disk layout (5 m range), reconstructed from the text: 10 hears
#: 5, 13, 3, 8, 12; 5 hears only 10 and 13; 5-6 and 8-1 are three hops apart; and
#: Table VI's stage-2 schedule is conflict-free on it with 21 of 29 slots reused.
MULTIHOP_POSITIONS: dict[int, tuple[float, float]] = {
    1: (3.4, 6.3), 3: (7.5, 4.8), 4: (2.5, 2.1), 5: (14.6, 5.3), 6: (6.4, 3.7),
    7: (13.4, 13.0), 8: (10.2, 11.7), 9: (5.2, 1.0), 10: (11.0, 7.3), 12: (9.7, 10.9),
    13: (13.6, 4.5), 15: (1.0, 2.6),
}  # fmt: skip
HARDWARE_IDS = (1, 3, 4, 5, 6, 8, 12, 13, 7, 9, 10, 15)

ARENA_M = 50.0
RANGE_M = 5.0
SLOT_S = 0.003
MAX_FRAMES = 50
#: The hardware experiments: 30 slots with slot 0 reserved (29 usable), 50 ms slots.
HW_SLOTS = 29
HW_SLOT_S = 0.05
HW_GUARD_S = 0.002
HW_AIRTIME_S = 0.001


def _mean(values: Sequence[float]) -> float:
    return statistics.fmean(values)


def _mean_or_none(values: Sequence[float]) -> float | None:
    """The mean, or None when nothing was measured (a run that did not settle): JSON has no NaN."""
    return statistics.fmean(values) if values else None


def _std(values: Sequence[float]) -> float:
    return statistics.pstdev(values) if len(values) > 1 else 0.0


# -- tdma-scalability ---------------------------------------------------------------------------


PAPER_RULE_1000_RUNS = 10
BIG_PAPER = (1000, Contention.PAPER)


@dataclass(frozen=True)
class ScaleJob:
    nodes: int
    contention: Contention
    seed: int
    frames: int


def layout_seed(seed: int, nodes: int, run: int) -> int:
    """The seed of run ``run``'s layout (and simulation) at ``nodes`` nodes, for a base seed."""
    return seed * 100_000 + nodes * 100 + run


def scale_positions(nodes: int, seed: int) -> dict[int, tuple[float, float]]:
    """``nodes`` uniformly random in the 50 m x 50 m arena (Fig. 8, Fig. 11)."""
    rng = random.Random(seed)
    return {i: (rng.uniform(0, ARENA_M), rng.uniform(0, ARENA_M)) for i in range(1, nodes + 1)}


def run_scale(job: ScaleJob) -> dict[str, Any]:
    """One Table III run: the figures of the final schedule and the per-frame means."""
    positions = scale_positions(job.nodes, job.seed)
    config = TdmaConfig(n_slots=job.nodes, slot_s=SLOT_S, contention=job.contention)
    run = SlotSimulation(config, positions, RANGE_M, seed=job.seed).run(job.frames)
    report = check_schedule(run.positions, RANGE_M, run.schedule(), n_slots=job.nodes)
    settled = settled_frame(run.frames)
    sizes = [len(slots) for slots in run.schedule().values()]
    return {
        "settled_frame": settled,
        "conflicts": len(report.conflicts),
        "missing_own": len(report.missing_own),
        "idle_nodes": report.idle_nodes,
        "neighbors": report.mean_neighbors,
        "send_slots": report.mean_send_slots,
        "send_slots_std_nodes": _std(sizes),
        "usage": report.neighborhood_usage,
        "collisions": len(run.collisions),
        "curve": [
            (
                snap.frame,
                _mean_or_none([m.bit_count() for m in snap.send.values()]),
                _mean_or_none([m.bit_count() for m in snap.candidates.values()]),
            )
            for snap in run.frames
        ],
    }


def _checked_runs(results: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many runs' final schedules passed each of the independent checker's tests."""
    return {
        "runs": len(results),
        "conflict_free_runs": sum(1 for r in results if not r["conflicts"]),
        "own_slot_kept_runs": sum(1 for r in results if not r["missing_own"]),
        "maximal_runs": sum(1 for r in results if not r["idle_nodes"]),
    }


def tdma_scalability(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 003 Table III / Fig. 9-11: 10, 100, 1000 nodes in 50 m x 50 m, 5 m, 3 ms slots."""
    sizes = [10, 100] if quick else [10, 100, 1000]
    runs = 1 if quick else runs
    modes = [Contention.PRIORITY, Contention.FAIR, Contention.PAPER]
    jobs = [
        ScaleJob(n, mode, layout_seed(seed, n, r), MAX_FRAMES)
        for n in sizes
        for mode in modes
        # The literal rule at 1000 nodes is the slowest case and never settles: 10 runs.
        for r in range(min(runs, PAPER_RULE_1000_RUNS) if (n, mode) == BIG_PAPER else runs)
    ]
    results = run_parallel(run_scale, jobs, progress, "tdma-scalability")
    rows: list[Row] = []
    curves: dict[str, Any] = {}
    for n in sizes:
        for mode in modes:
            mine = [res for job, res in zip(jobs, results, strict=True)
                    if job.nodes == n and job.contention is mode]  # fmt: skip
            settled = [r["settled_frame"] for r in mine if r["settled_frame"] is not None]
            frames = [max(1, s - 1) for s in settled]
            neighbours = _mean([r["neighbors"] for r in mine])
            avg_ss = _mean([r["send_slots"] for r in mine])
            t_cycle = SLOT_S * n
            avg_frames = _mean_or_none(frames)
            n_ss = avg_ss / t_cycle
            paper = PAPER_TABLE3[n]
            rows.append(
                {
                    "N_Nodes": n,
                    "contention": mode.value,
                    **_checked_runs(mine),
                    "settled_runs": len(settled),
                    "N_Frame_cy": n,
                    "N_Neighbors": neighbours,
                    "Density": n * math.pi * RANGE_M**2 / ARENA_M**2,
                    "Avg_Frames": avg_frames,
                    "Std_Frames": _std(frames),
                    "Max_Frames": max(frames, default=None),
                    "frames_from_power_on": _mean_or_none([s + 2 for s in settled]),
                    "Avg_sS": avg_ss,
                    "Std_sS": _std([r["send_slots"] for r in mine]),
                    "Std_sS_nodes": _mean([r["send_slots_std_nodes"] for r in mine]),
                    "T_Frame_cy": t_cycle,
                    "Avg_T_Frame": None if avg_frames is None else 2 * avg_frames * t_cycle,
                    "N_sS": n_ss,
                    "LN_sS": (1 + neighbours) * n_ss,
                    "Total_N_sS": n_ss * n,
                    "neighborhood_usage": _mean([r["usage"] for r in mine]),
                    "collisions": _mean([r["collisions"] for r in mine]),
                    "paper": paper,
                    "frames_no_worse_than_paper": (
                        avg_frames is not None and avg_frames <= paper["Avg_Frames"]
                    ),
                    "LN_sS_at_least_90pct": (1 + neighbours) * n_ss >= 0.9 / SLOT_S,
                }
            )
            curves[f"{n}/{mode.value}"] = mine[0]["curve"]
    return rows, {"curves": curves}


def plot_scalability(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    from swarmd.sim.experiments import _pyplot, _save

    plt = _pyplot()
    fig, (ax, ax2, ax3) = plt.subplots(1, 3, figsize=(14, 4.2))
    curve = series.get("curves", {}).get("100/priority")
    if curve:
        frames = [c[0] for c in curve]
        ax.plot(frames, [c[1] for c in curve], "o-", color="tab:red", ms=3, label="send slots")
        ax.plot(frames, [c[2] for c in curve], "s-", color="tab:blue", ms=3,
                label="candidate slots")  # fmt: skip
        ax.set_xlim(0, 20)
    ax.set_xlabel("frame")
    ax.set_ylabel("mean per node")
    ax.set_title("100 nodes, one run (cf. Fig. 9)")
    ax.grid(alpha=0.3)
    ax.legend()
    sizes = sorted({r["N_Nodes"] for r in rows})
    xs = range(len(sizes))
    width = 0.2
    bars = ((-0.3, "priority", "tab:red"), (-0.1, "fair", "gold"), (0.1, "paper", "tab:orange"))
    for offset, mode, colour in bars:
        pts = {r["N_Nodes"]: r for r in rows if r["contention"] == mode}
        ax2.bar([x + offset for x in xs], [pts[n]["Avg_Frames"] or 0.0 for n in sizes], width,
                yerr=[pts[n]["Std_Frames"] for n in sizes], color=colour,
                label=f"swarmd, {mode} contention")  # fmt: skip
        ax3.bar([x + offset for x in xs], [pts[n]["LN_sS"] for n in sizes], width, color=colour,
                label=f"swarmd, {mode} contention")  # fmt: skip
        for x, n in zip(xs, sizes, strict=True):
            if pts[n]["Avg_Frames"] is None:
                ax2.annotate("did not settle", (x + offset, 0.5), rotation=90, ha="center",
                             va="bottom", fontsize=7)  # fmt: skip
    paper = {r["N_Nodes"]: r["paper"] for r in rows}
    ax2.bar([x + 0.3 for x in xs], [paper[n]["Avg_Frames"] for n in sizes], width,
            yerr=[paper[n]["Std_Frames"] for n in sizes], color="tab:gray",
            label="seed 003 Table III")  # fmt: skip
    ax3.bar([x + 0.3 for x in xs], [paper[n]["LN_sS"] for n in sizes], width, color="tab:gray",
            label="seed 003 Table III")  # fmt: skip
    ax3.axhline(0.9 / SLOT_S, color="black", ls=":", lw=1, label="90 % of 1/t_slot")
    for a, title in ((ax2, "frames to converge (Avg_Frames)"), (ax3, "LN_sS (slots/s)")):
        a.set_xticks(list(xs), [str(n) for n in sizes])
        a.set_xlabel("nodes")
        a.set_title(title)
        a.grid(alpha=0.3, axis="y")
        a.legend(fontsize=7)
    fig.suptitle("Distributed TDMA scalability: 50 m x 50 m, 5 m range, 3 ms slots")
    _save(fig, path)


# -- tdma-fairness ------------------------------------------------------------------------------

#: The central references of :mod:`swarmd.sim.tdma_packing`: fixed orders from fewest 2-hop
#: neighbours first through noisier ones to a random one; the dynamic order (fewest free
#: competitors first, re-counted) from the most slots to the most even share; and three held
#: to §V-E.
FAIRNESS_RULES = (
    PackingRule("degree"),
    PackingRule("degree", noise=2),
    PackingRule("degree", noise=5),
    PackingRule("degree", noise=10),
    PackingRule("degree", noise=20),
    PackingRule("random"),
    PackingRule("degree", capped=True),
    PackingRule("random", capped=True),
    PackingRule("dynamic"),
    PackingRule("dynamic", held_weight=0.15),
    PackingRule("dynamic", held_weight=0.4),
    PackingRule("dynamic", held_weight=1.0),
    PackingRule("dynamic", capped=True),
)
#: The distributed scheduler's rows: its default rule, and the one that puts fewer send
#: slots first.
DISTRIBUTED = (Contention.PRIORITY, Contention.FAIR)
FAIRNESS_NODES = 1000
#: The per-run figures of how evenly the slots are shared, averaged over the runs.
SHARE_FIGURES = ("median", "p10", "p90", "max", "jain", "top5_share", "above_fair_share")
#: Points of the Lorenz curves kept in the result (share of nodes 0..1).
LORENZ_POINTS = 101


Scheduler = PackingRule | Contention


def scheduler_name(scheduler: Scheduler) -> str:
    if isinstance(scheduler, Contention):
        return f"swarmd, {scheduler.value} contention"
    return scheduler.name


@dataclass(frozen=True)
class FairnessJob:
    nodes: int
    seed: int
    #: A contention rule: the distributed scheduler with it (as in tdma-scalability).
    scheduler: Scheduler


def run_fairness(job: FairnessJob) -> dict[str, Any]:
    """One layout, one scheduler: the final schedule's totals and how evenly it shares them."""
    positions = scale_positions(job.nodes, job.seed)
    if isinstance(job.scheduler, Contention):
        config = TdmaConfig(n_slots=job.nodes, slot_s=SLOT_S, contention=job.scheduler)
        run = SlotSimulation(config, positions, RANGE_M, seed=job.seed).run(MAX_FRAMES)
        schedule = run.schedule()
        settled = settled_frame(run.frames)
    else:
        links = unit_disk_links(positions, RANGE_M)
        rng = np.random.default_rng(job.seed)
        schedule = greedy_packing(links, job.nodes, job.scheduler, rng)
        settled = None
    report = check_schedule(positions, RANGE_M, schedule, n_slots=job.nodes)
    shares = report.shares
    return {
        "conflicts": len(report.conflicts),
        "missing_own": len(report.missing_own),
        "idle_nodes": report.idle_nodes,
        "neighbors": report.mean_neighbors,
        "send_slots": report.mean_send_slots,
        "usage": report.neighborhood_usage,
        "above_fair_share": len(report.above_fair_share) / report.nodes,
        "median": shares.median,
        "p10": shares.p10,
        "p90": shares.p90,
        "max": shares.max,
        "jain": shares.jain,
        "top5_share": shares.top5_share,
        "counts": sorted(len(slots) for slots in schedule.values()),
        "settled_frame": settled,
    }


def lorenz(counts: Sequence[int], points: int = LORENZ_POINTS) -> list[float]:
    """The share of all slots held by the poorest fraction k/(points-1) of the nodes."""
    ranked = sorted(counts)
    total = sum(ranked) or 1
    cumulative = [0, *itertools.accumulate(ranked)]
    return [cumulative[round(k * len(ranked) / (points - 1))] / total for k in range(points)]


def tdma_fairness(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """What Eq. (9)'s LN_sS rewards at 1000 nodes: totals against how evenly slots are shared.

    The layouts are tdma-scalability's (the same seeds), so the distributed rows are its
    first runs; every schedule, central or distributed, goes through the same checker.
    """
    nodes = 100 if quick else FAIRNESS_NODES
    runs = 1 if quick else runs
    schedulers: list[Scheduler] = [*DISTRIBUTED, *FAIRNESS_RULES]
    jobs = [
        FairnessJob(nodes, layout_seed(seed, nodes, r), scheduler)
        for scheduler in schedulers
        for r in range(runs)
    ]
    results = run_parallel(run_fairness, jobs, progress, "tdma-fairness")
    rows: list[Row] = []
    lorenz_curves: dict[str, list[float]] = {}
    t_cycle = SLOT_S * nodes
    for scheduler in schedulers:
        name = scheduler_name(scheduler)
        mine = [res for job, res in zip(jobs, results, strict=True) if job.scheduler == scheduler]
        settled = [r["settled_frame"] for r in mine if r["settled_frame"] is not None]
        neighbours = _mean([r["neighbors"] for r in mine])
        avg_ss = _mean([r["send_slots"] for r in mine])
        ln_ss = (1 + neighbours) * avg_ss / t_cycle
        rows.append(
            {
                "scheduler": name,
                "N_Nodes": nodes,
                **_checked_runs(mine),
                "N_Neighbors": neighbours,
                "Avg_sS": avg_ss,
                "LN_sS": ln_ss,
                "LN_sS_at_least_90pct": ln_ss >= 0.9 / SLOT_S,
                "neighborhood_usage": _mean([r["usage"] for r in mine]),
                **{key: _mean([r[key] for r in mine]) for key in SHARE_FIGURES},
                # The distributed rows: Table III's Avg_Frames, as in tdma-scalability.
                "Avg_Frames": _mean_or_none([max(1, f - 1) for f in settled]),
            }
        )
        lorenz_curves[name] = lorenz(mine[0]["counts"])
    paper = PAPER_TABLE3.get(nodes, {})
    exact = _exact_reference(nodes, layout_seed(seed, nodes, 0))
    return rows, {"lorenz_run0": lorenz_curves, "paper": paper, "exact_run0": exact}


#: Slots of the first layout whose users the exact solver counts (a few seconds each).
EXACT_SLOTS = 10


def _exact_reference(nodes: int, layout: int) -> dict[str, list[int]]:
    """Users of the first slots of a layout: the exact optimum beside two greedy packings."""
    links = unit_disk_links(scale_positions(nodes, layout), RANGE_M)
    slots = list(range(1, EXACT_SLOTS + 1))
    out: dict[str, list[int]] = {"slots": slots, "exact": [most_users(links, s) for s in slots]}
    for rule in (PackingRule("dynamic"), PackingRule("degree")):
        schedule = greedy_packing(links, nodes, rule, np.random.default_rng(layout))
        out[rule.name] = [sum(s in held for held in schedule.values()) for s in slots]
    return out


def plot_fairness(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    from swarmd.sim.experiments import _pyplot, _save

    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6.5))
    by_name = {r["scheduler"]: r for r in rows}
    static = [r for r in FAIRNESS_RULES if r.order != "dynamic"]
    chain = [by_name[rule.name] for rule in static if not rule.capped]
    ax.plot([r["jain"] for r in chain], [r["LN_sS"] for r in chain], "o-", color="tab:blue",
            label="central greedy, fixed order: 2-hop degree first, + noise, random")  # fmt: skip
    dynamic = [by_name[r.name] for r in FAIRNESS_RULES if r.order == "dynamic" and not r.capped]
    ax.plot([r["jain"] for r in dynamic], [r["LN_sS"] for r in dynamic], "D-", color="tab:cyan",
            label="central greedy, fewest free competitors (+ w × slots held) first")  # fmt: skip
    capped = [by_name[rule.name] for rule in FAIRNESS_RULES if rule.capped]
    ax.plot([r["jain"] for r in capped], [r["LN_sS"] for r in capped], "s", color="tab:green",
            label="central greedy held to §V-E's fair share")  # fmt: skip
    for k, r in [*enumerate(chain), *enumerate(dynamic), *enumerate(capped, start=1)]:
        label = str(r["scheduler"]).replace("degree + noise ", "noise σ ")
        label = label.replace("dynamic + ", "w ").replace(" x held", "")
        ax.annotate(f"{label}, median {r['median']:.2g}", (r["jain"], r["LN_sS"]),
                    textcoords="offset points", xytext=(7, -11 if k % 2 else 4),
                    fontsize=7)  # fmt: skip
    for contention, colour in zip(DISTRIBUTED, ("tab:red", "tab:orange"), strict=True):
        ours = by_name[scheduler_name(contention)]
        ax.plot(ours["jain"], ours["LN_sS"], "*", ms=16, color=colour,
                label=f"{ours['scheduler']} (median {ours['median']:.2g})")  # fmt: skip
    ax.axhline(0.9 / SLOT_S, color="black", ls=":", lw=1, label="acceptance: 90 % of 1/t_slot")
    paper = series.get("paper", {})
    if "LN_sS" in paper:
        ax.axhline(paper["LN_sS"], color="tab:gray", ls="--", lw=1,
                   label=f"seed 003 Table III ({paper['LN_sS']})")  # fmt: skip
    ax.set_xlabel("Jain's fairness index of the send slots (1 = all equal)")
    ax.set_ylabel("LN_sS (slots/s, Eq. 9)")
    nodes = rows[0]["N_Nodes"]
    ax.set_title(f"{nodes} nodes: channel use against fairness (mean of {rows[0]['runs']} layouts)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    share = [k / (LORENZ_POINTS - 1) for k in range(LORENZ_POINTS)]
    curves = series["lorenz_run0"]
    for name, colour in ((scheduler_name(Contention.PRIORITY), "tab:red"),
                         (scheduler_name(Contention.FAIR), "tab:orange"),
                         (PackingRule("degree").name, "tab:blue"),
                         (PackingRule("dynamic", held_weight=0.15).name, "tab:cyan"),
                         (PackingRule("random").name, "tab:purple"),
                         (PackingRule("degree", capped=True).name, "tab:green")):  # fmt: skip
        ax2.plot(share, curves[name], "-", color=colour, label=name)
    ax2.plot([0, 1], [0, 1], ":", color="black", lw=1, label="every node as many")
    ax2.set_xlabel("share of the nodes, fewest slots first")
    ax2.set_ylabel("share of all send slots")
    ax2.set_title("who holds the slots (Lorenz curve, first layout)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    _save(fig, path)


# -- tdma-join-leave ----------------------------------------------------------------------------

#: Fig. 13: groups start at frames 0, 35, 53. Fig. 14: groups leave at frames 10 and 30.
JOIN_GROUPS = ((1, 3, 4, 5), (6, 8, 12, 13), (7, 9, 10, 15))
JOIN_FRAMES = (0, 35, 53)
JOIN_END = 75
LEAVE_GROUPS = ((7, 9, 10, 15), (1, 3, 4, 5))
LEAVE_FRAMES = (10, 30)
LEAVE_END = 50


@dataclass(frozen=True)
class HardwareJob:
    scenario: str
    seed: int


def _desk(seed: int) -> dict[int, tuple[float, float]]:
    """The twelve modules on a desk: everyone hears everyone."""
    rng = random.Random(seed)
    return {i: (rng.uniform(0, 1.5), rng.uniform(0, 1.0)) for i in HARDWARE_IDS}


def _hw_config() -> TdmaConfig:
    return TdmaConfig(n_slots=HW_SLOTS, slot_s=HW_SLOT_S, guard_s=HW_GUARD_S)


def _grid(run: SlotRun) -> list[dict[int, list[int]]]:
    """Per frame: slot -> the nodes sending in it (both cycles carry the same schedule)."""
    out = []
    for snap in run.frames:
        cells: dict[int, list[int]] = {}
        for node, mask in snap.send.items():
            for s in slots_of(mask):
                cells.setdefault(s, []).append(node)
        out.append(cells)
    return out


def _reconverge(frames: Sequence[FrameSnapshot], event: int, end: int) -> int | None:
    """Frames after ``event`` until the schedule settles, within [event, end)."""
    window = [snap for snap in frames if event <= snap.frame < end]
    settled = settled_frame(window)
    return None if settled is None else settled - event


def run_hardware(job: HardwareJob) -> dict[str, Any]:
    """One run of the join, leave or multi-hop experiment."""
    config = _hw_config()
    events: tuple[int, ...]
    if job.scenario == "join":
        positions = _desk(job.seed)
        joins = {node: f for group, f in zip(JOIN_GROUPS, JOIN_FRAMES, strict=True)
                 for node in group if f}  # fmt: skip
        sim = SlotSimulation(config, positions, RANGE_M, airtime_s=HW_AIRTIME_S, seed=job.seed,
                             joins=joins)  # fmt: skip
        run = sim.run(JOIN_END)
        events, end = JOIN_FRAMES, JOIN_END
    elif job.scenario == "leave":
        positions = _desk(job.seed)
        leaves = {node: f for group, f in zip(LEAVE_GROUPS, LEAVE_FRAMES, strict=True)
                  for node in group}  # fmt: skip
        sim = SlotSimulation(config, positions, RANGE_M, airtime_s=HW_AIRTIME_S, seed=job.seed,
                             leaves=leaves)  # fmt: skip
        run = sim.run(LEAVE_END)
        events, end = (0, *LEAVE_FRAMES), LEAVE_END
    else:
        positions = _desk(job.seed)
        sim = SlotSimulation(config, positions, RANGE_M, airtime_s=HW_AIRTIME_S, seed=job.seed,
                             moves={MOVE_FRAME: MULTIHOP_POSITIONS})  # fmt: skip
        run = sim.run(MULTIHOP_END)
        events, end = (0, MOVE_FRAME), MULTIHOP_END
    bounds = [*events[1:], end]
    stages = []
    for event, stop in zip(events, bounds, strict=True):
        snap = next((s for s in run.frames if s.frame == stop - 1), None)
        schedule = {n: slots_of(m) for n, m in sorted(snap.send.items())} if snap else {}
        where = MULTIHOP_POSITIONS if job.scenario == "multihop" and event else positions
        report = check_schedule({n: where[n] for n in schedule}, RANGE_M, schedule,
                                n_slots=HW_SLOTS)  # fmt: skip
        stages.append(
            {
                "start": event,
                "reconverge_frames": _reconverge(run.frames, event, stop),
                "schedule": {str(n): list(s) for n, s in schedule.items()},
                "conflicts": len(report.conflicts),
                "idle_nodes": report.idle_nodes,
                "multiplexed": report.multiplexed,
                "used_slots": len({s for slots in schedule.values() for s in slots}),
                "collisions": sum(1 for c in run.collisions if event <= c.frame < stop),
            }
        )
    collisions = [(c.frame, c.slot) for c in run.collisions]
    return {"stages": stages, "grid": _grid(run), "collisions": collisions,
            "frames": [s.frame for s in run.frames]}  # fmt: skip


def _hardware_rows(
    name: str, results: list[dict[str, Any]], paper: Mapping[int, Sequence[list[int]]]
) -> list[Row]:
    rows: list[Row] = []
    stages = len(results[0]["stages"])
    first = results[0]["stages"]
    for k in range(stages):
        reconverge = [r["stages"][k]["reconverge_frames"] for r in results]
        done = [x for x in reconverge if x is not None]
        rows.append(
            {
                "scenario": name,
                "stage": k + 1,
                "start_frame": first[k]["start"],
                "runs": len(results),
                "settled_runs": len(done),
                "reconverge_frames_mean": _mean_or_none(done),
                "reconverge_frames_max": max(done, default=None),
                "conflict_free_runs": sum(1 for r in results if not r["stages"][k]["conflicts"]),
                "maximal_runs": sum(1 for r in results if not r["stages"][k]["idle_nodes"]),
                "used_slots_mean": _mean([r["stages"][k]["used_slots"] for r in results]),
                "multiplexed_mean": _mean([r["stages"][k]["multiplexed"] for r in results]),
                "collisions_mean": _mean([r["stages"][k]["collisions"] for r in results]),
                "schedule_run0": first[k]["schedule"],
                "paper_schedule": {str(n): s[k] for n, s in paper.items() if s[k]},
            }
        )
    return rows


def tdma_join_leave(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 003 Fig. 13-14, Tables IV-V: 12 fully connected nodes joining, then leaving."""
    runs = 1 if quick else runs
    jobs = [HardwareJob(s, seed * 1000 + r) for s in ("join", "leave") for r in range(runs)]
    results = run_parallel(run_hardware, jobs, progress, "tdma-join-leave")
    join = [res for job, res in zip(jobs, results, strict=True) if job.scenario == "join"]
    leave = [res for job, res in zip(jobs, results, strict=True) if job.scenario == "leave"]
    rows = _hardware_rows("join", join, PAPER_JOIN) + _hardware_rows("leave", leave, PAPER_LEAVE)
    series = {
        "join": {k: join[0][k] for k in ("grid", "collisions", "frames")},
        "leave": {k: leave[0][k] for k in ("grid", "collisions", "frames")},
    }
    return rows, series


def _plot_grid(
    ax: Any,
    data: dict[str, Any],
    title: str,
    events: Sequence[int],
    *,
    legend_ax: Any = None,
    legend_loc: str = "center left",
) -> None:
    """Slot x frame, each cell in its owner's colour (one stripe per owner where reused)."""
    import matplotlib.colors as mcolors
    from matplotlib.patches import Patch, Rectangle

    palette = [*mcolors.TABLEAU_COLORS.values(), "black", "gold"]
    colour = {node: palette[i % len(palette)] for i, node in enumerate(sorted(HARDWARE_IDS))}
    for frame, cells in zip(data["frames"], data["grid"], strict=True):
        for slot, owners in cells.items():
            width = 1 / len(owners)
            for k, owner in enumerate(sorted(int(o) for o in owners)):
                ax.add_patch(Rectangle((int(slot) - 0.5 + k * width, frame - 0.5), width, 1,
                                       color=colour[owner], lw=0))  # fmt: skip
    hits = {(f, s) for f, s in data["collisions"]}
    if hits:
        ax.plot([s + 0.4 for _, s in hits], [f for f, _ in hits], "o", mfc="red", mec="white",
                ms=3, mew=0.5, ls="", label="frames lost to collisions")  # fmt: skip
        ax.legend(loc="upper right", fontsize=7)
    for e in events:
        ax.axhline(e - 0.5, color="black", lw=1, ls="--")
    ax.set_xlim(0.5, HW_SLOTS + 0.5)
    ax.set_ylim(max(data["frames"], default=0) + 0.5, -0.5)
    ax.set_xlabel("slot")
    ax.set_ylabel("frame")
    ax.set_title(title)
    if legend_ax is not None:
        handles = [Patch(color=colour[n], label=str(n)) for n in sorted(HARDWARE_IDS)]
        legend_ax.add_artist(legend_ax.legend(handles=handles, loc=legend_loc, fontsize=8,
                                              title="owner"))  # fmt: skip


def plot_join_leave(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    from swarmd.sim.experiments import _pyplot, _save

    plt = _pyplot()
    fig, (ax, ax2, key) = plt.subplots(
        1, 3, figsize=(14, 7), gridspec_kw={"width_ratios": [1, 1, 0.12]}
    )
    key.axis("off")
    _plot_grid(ax, series["join"], "nodes joining (cf. Fig. 13)", JOIN_FRAMES[1:])
    _plot_grid(ax2, series["leave"], "nodes leaving (cf. Fig. 14)", LEAVE_FRAMES, legend_ax=key)
    _save(fig, path)


# -- tdma-multihop ------------------------------------------------------------------------------

MOVE_FRAME = 20
MULTIHOP_END = 45


def tdma_multihop(runs: int, seed: int, quick: bool, progress: bool) -> Outcome:
    """Seed 003 Fig. 16, Table VI: 12 nodes fully connected, then moved to a multi-hop layout."""
    runs = 1 if quick else runs
    jobs = [HardwareJob("multihop", seed * 1000 + r) for r in range(runs)]
    results = run_parallel(run_hardware, jobs, progress, "tdma-multihop")
    rows = _hardware_rows("multihop", results, PAPER_MULTIHOP)
    paper2 = {n: s[1] for n, s in PAPER_MULTIHOP.items()}
    paper_report = check_schedule(MULTIHOP_POSITIONS, RANGE_M, paper2, n_slots=HW_SLOTS)
    rows[-1]["paper_multiplexed"] = paper_report.multiplexed
    rows[-1]["paper_conflicts_on_layout"] = len(paper_report.conflicts)
    series = {"multihop": {k: results[0][k] for k in ("grid", "collisions", "frames")}}
    return rows, series


def plot_multihop(rows: list[Row], series: dict[str, Any], path: Path) -> None:
    from swarmd.sim.experiments import _pyplot, _save
    from swarmd.sim.tdma_check import unit_disk_links

    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1, 1.3]})
    links = unit_disk_links(MULTIHOP_POSITIONS, RANGE_M)
    for a, peers in links.items():
        for b in peers:
            if a < b:
                (xa, ya), (xb, yb) = MULTIHOP_POSITIONS[a], MULTIHOP_POSITIONS[b]
                ax.plot([xa, xb], [ya, yb], "-", color="gray", lw=1)
    final = rows[-1]["schedule_run0"]
    for node, (x, y) in MULTIHOP_POSITIONS.items():
        ax.plot(x, y, "o", ms=18, color="white", mec="black")
        ax.annotate(str(node), (x, y), ha="center", va="center", fontsize=9)
        ax.annotate(",".join(str(s) for s in final.get(str(node), [])), (x, y - 1.0),
                    ha="center", va="top", fontsize=7, color="tab:blue")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_title(f"stage 2 layout (5 m range): {rows[-1]['multiplexed_mean']:.0f} of "
                 f"{HW_SLOTS} slots reused (paper: 21)")  # fmt: skip
    ax.axis("off")
    _plot_grid(ax2, series["multihop"], "slot grid (moved at the dashed line)", [MOVE_FRAME],
               legend_ax=ax, legend_loc="upper left")  # fmt: skip
    _save(fig, path)
