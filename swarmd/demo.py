"""The offline demo: a synthetic swarm trace replayed with SRv2, distances against truth."""

from __future__ import annotations

import statistics
import time
from typing import TextIO

from swarmd.mac.ranging import RangingConfig
from swarmd.replay import Replay
from swarmd.tracegen import TraceGenConfig, generate


def run_offline_demo(*, nodes: int, duration_s: float, seed: int, out: TextIO) -> int:
    """Generate a trace (clock offsets, ±10 ppm drift, 10% loss, 5 cm noise), replay it, report."""
    cfg = TraceGenConfig(
        nodes=nodes,
        duration_s=duration_s,
        loss_prob=0.1,
        max_drift_ppm=10.0,
        tof_noise_m=0.05,
        seed=seed,
    )
    started = time.perf_counter()
    records = generate(cfg)
    replay = Replay(RangingConfig())
    by_pair: dict[tuple[int, int], list[tuple[float, float, str]]] = {}
    for d in replay.run(records):
        if d.truth_m is not None:
            key = (d.node, d.measurement.peer)
            by_pair.setdefault(key, []).append(
                (d.measurement.distance_m, d.truth_m, d.measurement.kind.value)
            )
    elapsed = time.perf_counter() - started
    summary = replay.summary()["pairs"]
    out.write(
        f"swarmd demo: {nodes} static nodes, {duration_s:g} s, periods U[40,80] ms, "
        f"random 40-bit clock offsets, ±10 ppm drift, 10% frame loss, σ = 5 cm ranging noise\n"
        f"{len(records)} transmissions replayed with SRv2 (k = 5) in {elapsed:.2f} s\n\n"
    )
    header = (
        f"{'pair':>7} {'truth m':>8} {'mean m':>8} {'MAE cm':>7} "
        f"{'frames':>7} {'heard':>6} {'regular':>8} {'comp.':>6}"
    )
    out.write(header + "\n" + "-" * len(header) + "\n")
    all_errors: list[float] = []
    for (node, peer), rows in sorted(by_pair.items()):
        measured = [m for m, _, _ in rows]
        errors = [t - m for m, t, _ in rows]
        all_errors.extend(errors)
        stats = summary[f"{node}<-{peer}"]
        out.write(
            f"{node:>3}<-{peer:<3} {rows[0][1]:>8.3f} {statistics.mean(measured):>8.3f} "
            f"{statistics.mean(abs(e) for e in errors) * 100:>7.2f} {stats['frames_sent']:>7} "
            f"{stats['frames_received']:>6} {stats['distances']['regular']:>8} "
            f"{stats['distances']['compensatory']:>6}\n"
        )
    if all_errors:
        out.write(
            f"\nall pairs: {len(all_errors)} distances, mean error "
            f"{statistics.mean(all_errors) * 100:+.2f} cm, MAE "
            f"{statistics.mean(abs(e) for e in all_errors) * 100:.2f} cm "
            f"(error = truth - measured)\n"
        )
    return 0
