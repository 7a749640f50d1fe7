"""Small, fast versions of every experiment, asserting the direction of each acceptance.

The full experiments (``swarmd experiment NAME``) meet the issue's bars; see
docs/experiments.md. These short runs are noisier, so their bounds are looser.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarmd.sim.experiments import run_experiment


def rows(name: str, tmp_path: Path) -> list[dict[str, object]]:
    path = run_experiment(name, tmp_path, runs=1, seed=1, quick=True, progress=False)
    assert (tmp_path / f"{name}.png").stat().st_size > 10_000
    doc = json.loads(path.read_text())
    assert doc["experiment"] == name
    return list(doc["rows"])


def test_table1_reception(tmp_path: Path) -> None:
    got = rows("table1-reception", tmp_path)
    for r in got:
        assert abs(float(r["reception_rate"]) - float(r["paper_reception_rate"])) <= 0.06, r
    rate = {(r["nodes"], r["period_ms"]): r["reception_rate"] for r in got}
    assert rate[(3, 40)] > rate[(10, 40)] > rate[(24, 40)]
    assert rate[(24, 60)] > rate[(24, 40)]


def test_fig13_density(tmp_path: Path) -> None:
    got = rows("fig13-density", tmp_path)
    at25 = {
        r["protocol"]: r
        for r in got
        if r["nodes"] == 25 and r["mac"] == "aloha" and r["period_ms"] == 60.0
    }
    s2, s1, ie = (float(at25[p]["ranging_rate"]) for p in ("srv2", "srv1", "ieee"))
    assert s2 / s1 >= 1.2 and s2 / ie >= 2.2
    assert float(at25["srv2"]["reception_rate"]) <= float(at25["srv1"]["reception_rate"]) + 0.01
    # SRv2 over TDMA beside SRv2 over random access at the same mean period (5 s runs:
    # the unsynchronised first frames weigh more than in the full run).
    (tdma,) = [r for r in got if r["nodes"] == 25 and r["mac"] == "tdma"]
    (aloha,) = [r for r in got if r["nodes"] == 25 and r["mac"] == "aloha" and r.get("matched")]
    assert tdma["period_ms"] == aloha["period_ms"]
    assert float(tdma["reception_rate"]) >= 0.93
    assert float(tdma["distances_per_s"]) >= 1.2 * float(aloha["distances_per_s"])
    # What it could gain at most: one distance per frame sent (SRv2's ceiling).
    assert float(tdma["vs_aloha"]) <= float(tdma["gain_ceiling"])


def test_fig10_mismatch(tmp_path: Path) -> None:
    got = rows("fig10-mismatch", tmp_path)
    srv2 = {float(r["m"]): r for r in got if r["protocol"] == "srv2"}
    srv1 = {float(r["m"]): r for r in got if r["protocol"] == "srv1"}
    for m, r in srv2.items():
        if m <= 2:
            assert float(r["ranging_per_reception"]) >= 0.95
    assert float(srv2[5.0]["distances"]) <= 1.05 * float(srv2[2.0]["distances"])
    assert abs(float(srv1[5.0]["distances"]) - float(srv1[1.0]["distances"])) <= 0.1 * float(
        srv1[1.0]["distances"]
    )


def test_accuracy_motion(tmp_path: Path) -> None:
    got = {
        (r["direction"], r["kind"]): float(r["mean_cm"]) for r in rows("accuracy-motion", tmp_path)
    }
    assert got[("away", "regular")] > 0 and got[("away", "compensatory")] > 0
    assert got[("closing", "regular")] < 0 and got[("closing", "compensatory")] < 0
    for direction in ("away", "closing"):
        assert abs(got[(direction, "compensatory")]) >= abs(got[(direction, "regular")])


def test_bus_boarding(tmp_path: Path) -> None:
    got = rows("bus-boarding", tmp_path)
    by_id = {r["node"]: float(r["ranging_ratio"]) for r in got if r["selection"] == "address"}
    bus = {r["node"]: float(r["ranging_ratio"]) for r in got if r["selection"] == "bus-boarding"}
    assert max(by_id[n] for n in (9, 10, 11)) < 0.2  # ID order starves the higher IDs
    assert min(bus.values()) >= 0.69


@pytest.mark.parametrize("name", ["no-such-experiment"])
def test_unknown_experiment_is_a_usage_error(name: str, tmp_path: Path) -> None:
    from swarmd.cli import main

    assert main(["experiment", name, "--out", str(tmp_path)]) == 2
