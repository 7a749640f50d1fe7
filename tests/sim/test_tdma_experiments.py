"""The TDMA experiments in quick mode: rows, acceptance figures and pictures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarmd.sim.experiments import run_experiment


def _rows(name: str, out: Path) -> list[dict[str, object]]:
    path = run_experiment(name, out, runs=None, seed=1, quick=True, progress=False)
    assert (out / f"{name}.png").stat().st_size > 10_000
    rows: list[dict[str, object]] = json.loads(path.read_text())["rows"]
    return rows


def test_scalability_quick(tmp_path: Path) -> None:
    rows = _rows("tdma-scalability", tmp_path)
    assert {(r["N_Nodes"], r["contention"]) for r in rows} == {
        (10, "priority"), (10, "fair"), (10, "paper"),
        (100, "priority"), (100, "fair"), (100, "paper"),
    }  # fmt: skip
    for row in rows:
        assert row["conflict_free_runs"] == row["own_slot_kept_runs"] == row["runs"] == 1
        assert row["settled_runs"] == 1
    default = {r["N_Nodes"]: r for r in rows if r["contention"] == "priority"}
    assert default[10]["Avg_Frames"] == 1.0
    assert default[100]["frames_no_worse_than_paper"]
    assert default[100]["LN_sS_at_least_90pct"]


def test_join_leave_quick(tmp_path: Path) -> None:
    rows = _rows("tdma-join-leave", tmp_path)
    assert [(r["scenario"], r["stage"]) for r in rows] == [
        ("join", 1), ("join", 2), ("join", 3), ("leave", 1), ("leave", 2), ("leave", 3),
    ]  # fmt: skip
    for row in rows:
        assert row["conflict_free_runs"] == row["settled_runs"] == row["runs"]
        assert row["used_slots_mean"] == 29  # every slot in use once settled
    join3 = rows[2]["schedule_run0"]
    assert isinstance(join3, dict) and len(join3) == 12


def test_multihop_quick(tmp_path: Path) -> None:
    rows = _rows("tdma-multihop", tmp_path)
    stage2 = rows[-1]
    assert stage2["conflict_free_runs"] == stage2["settled_runs"] == stage2["runs"]
    assert stage2["paper_conflicts_on_layout"] == 0 and stage2["paper_multiplexed"] == 21
    assert isinstance(stage2["multiplexed_mean"], float) and stage2["multiplexed_mean"] >= 21


def test_fairness_quick(tmp_path: Path) -> None:
    rows = {str(r["scheduler"]): r for r in _rows("tdma-fairness", tmp_path)}
    assert list(rows)[:2] == ["swarmd, priority contention", "swarmd, fair contention"]
    assert len(rows) == 15
    for row in rows.values():
        assert row["conflict_free_runs"] == row["own_slot_kept_runs"] == row["runs"] == 1
        assert 0 < float(row["jain"]) <= 1  # type: ignore[arg-type]
    # Re-counting packs tighter than a fixed order, which beats a random one; the capped
    # ones keep §V-E.
    ln = {name: float(row["LN_sS"]) for name, row in rows.items()}  # type: ignore[arg-type]
    assert ln["dynamic"] >= ln["degree"] >= ln["random"]
    for name in ("degree, capped", "random, capped", "dynamic, capped"):
        assert rows[name]["above_fair_share"] == 0
    doc = json.loads((tmp_path / "result.json").read_text())
    curve = doc["series"]["lorenz_run0"]["swarmd, fair contention"]
    assert len(curve) == 101 and curve[0] == 0 and curve[-1] == 1
    exact = doc["series"]["exact_run0"]
    assert all(g <= e for g, e in zip(exact["dynamic"], exact["exact"], strict=True))


def test_bench_tdma_command() -> None:
    import io

    from swarmd.cli import main

    out = io.StringIO()
    assert main(["bench", "tdma", "--nodes", "40"], out=out) == 0
    text = out.getvalue()
    assert "40 nodes" in text and "0 conflicts" in text and "us per frame and node" in text
    assert main(["bench", "tdma", "--nodes", "1"], out=out) == 2
    assert main(["bench", "tdma", "--nodes", "many"], out=out) == 2


def test_scalability_run_that_does_not_settle_writes_null(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """JSON has no NaN: what was not measured is null, and the picture still draws."""
    from swarmd.sim import tdma_experiments

    monkeypatch.setattr(tdma_experiments, "MAX_FRAMES", 2)  # too few for 100 nodes to settle
    path = run_experiment("tdma-scalability", tmp_path, runs=None, seed=1, quick=True,
                          progress=False)  # fmt: skip

    def no_constants(name: str) -> None:
        raise AssertionError(f"{name} in result.json")

    rows = json.loads(path.read_text(), parse_constant=no_constants)["rows"]
    unsettled = [r for r in rows if r["N_Nodes"] == 100]
    assert unsettled and all(r["settled_runs"] == 0 for r in unsettled)
    for row in unsettled:
        assert row["Avg_Frames"] is None and row["Max_Frames"] is None
        assert row["Avg_T_Frame"] is None and row["frames_from_power_on"] is None
        assert row["frames_no_worse_than_paper"] is False
    assert (tmp_path / "tdma-scalability.png").stat().st_size > 10_000
