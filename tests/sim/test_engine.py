"""The simulator end to end: determinism, the trace round trip, scenario validation."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import pytest

from swarmd.cli import main
from swarmd.mac.events import DistanceMeasured
from swarmd.replay import Replay
from swarmd.sim.engine import Simulation
from swarmd.sim.scenario import ScenarioError, load_scenario, parse_scenario
from swarmd.trace import read_jsonl, write_jsonl

ROOT = Path(__file__).resolve().parents[2]


def small(**overrides: object) -> dict[str, object]:
    data: dict[str, object] = {
        "nodes": 6,
        "duration_s": 4.0,
        "seed": 7,
        "mobility": {"model": "static-random", "box_m": [4.0, 4.0, 0.5]},
        "schedule": {"model": "uniform", "min_ms": 40.0, "max_ms": 80.0},
    }
    data.update(overrides)
    return data


def test_same_seed_same_result() -> None:
    a = Simulation(parse_scenario(small())).run()
    b = Simulation(parse_scenario(small())).run()
    a.pop("timing")
    b.pop("timing")
    assert a == b
    c = Simulation(parse_scenario(small()), seed=8).run()
    c.pop("timing")
    assert c["totals"] != a["totals"]


def test_cli_result_is_byte_identical(tmp_path: Path) -> None:
    scenario = ROOT / "configs" / "scenarios" / "dense-25.toml"
    outs = []
    for name in ("a.json", "b.json"):
        out = tmp_path / name
        code = main(
            [
                "sim", str(scenario), "--out", str(out), "--duration", "2", "--no-timing",
                "--quiet",
            ],
            out=io.StringIO(),
        )  # fmt: skip
        assert code == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    result = json.loads(outs[0])
    assert result["nodes"] == 25 and "timing" not in result
    assert 0.5 < result["totals"]["reception_rate"] <= 1.0


def test_trace_round_trip_gives_identical_distances(tmp_path: Path) -> None:
    """sim => trace => replay => the same distances, with the same processing times."""
    scenario = parse_scenario(small(nodes=8, duration_s=5.0))
    from_sim: list[tuple[float, int, int, int, str, int]] = []

    def sink(node: int, e: DistanceMeasured, truth: float) -> None:
        from_sim.append((e.t, node, e.peer, e.seq, e.kind.value, e.tof_ticks))

    sim = Simulation(scenario, record_trace=True, on_distance=sink)
    sim.run()
    path = tmp_path / "trace.jsonl"
    write_jsonl(sim.trace_records(), path)
    replay = Replay(scenario.ranging.to_config())
    from_replay = [
        (d.t, d.node, d.measurement.peer, d.measurement.seq, d.measurement.kind.value,
         d.measurement.tof_ticks)
        for d in replay.run(read_jsonl(path))
    ]  # fmt: skip
    assert len(from_sim) > 500
    assert sorted(from_replay) == sorted(from_sim)


def test_replay_with_the_scenario_computes_the_simulations_distances(tmp_path: Path) -> None:
    """swarmd sim --trace, then swarmd replay --scenario: every ranging setting carried over."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        'name = "settings"\nnodes = 10\nduration_s = 4.0\nseed = 3\n'
        '[mobility]\nmodel = "static-random"\nbox_m = [4.0, 4.0, 0.5]\n'
        '[ranging]\nk = 3\nmax_units = 4\nselection = "bus-boarding"\nmax_clock_ppm = 0.2\n'
        "antenna_delay_correction_ticks = 7\n"
    )
    result, trace = tmp_path / "r.json", tmp_path / "t.jsonl"
    args = ["sim", str(scenario), "--out", str(result), "--trace", str(trace), "--quiet"]
    assert main(args, out=io.StringIO()) == 0
    sim_distances = json.loads(result.read_text())["totals"]["distances"]["total"]

    def replay(*extra: str) -> list[dict[str, Any]]:
        out = io.StringIO()
        assert main(["replay", str(trace), *extra], out=out) == 0
        return [json.loads(line) for line in out.getvalue().splitlines()]

    carried = replay("--scenario", str(scenario))
    assert len(carried) == sim_distances > 100
    assert len(replay()) != sim_distances  # replay's defaults are other settings
    # A flag still overrides the scenario: here the antenna-delay correction (7 ticks).
    corrected = replay("--scenario", str(scenario), "--antenna-delay-correction", "0")
    assert [d["tof_ticks"] + 7 for d in corrected] == [d["tof_ticks"] for d in carried]
    assert len(replay("--scenario", str(scenario), "--k", "8")) > 100  # more than 6 stamps


def test_receptions_are_processed_after_airtime_and_service() -> None:
    """A frame reaches the core only after its airtime and the ranging task's service time."""
    sim = Simulation(parse_scenario(small()), record_trace=True)
    sim.run()
    delays = [rec.processed_at(addr) - rec.t for rec in sim.trace_records() for addr in rec.rx]
    assert delays
    # Airtime of the smallest frame >= 0.18 ms, service >= 0.3 ms (seed 001 Table II,
    # extrapolated down to a node that has no neighbours yet).
    assert min(delays) >= 0.18e-3 + 0.3e-3
    # The queue delays some frames behind others (1 ms task sleep after each).
    assert max(delays) > 1.5e-3


def test_overloaded_receive_queue_drops_frames() -> None:
    """A slow ranging task (cpu_scale 20) overflows the 10-frame queue: counted, not silent."""
    data = small(nodes=12, duration_s=3.0)
    data["medium"] = {"rx": {"cpu_scale": 20.0}}
    result = Simulation(parse_scenario(data)).run()
    losses = result["totals"]["losses"]
    assert losses.get("queue-overflow", 0) > 0
    totals = result["totals"]
    lost = sum(losses.values())
    assert totals["frames_received"] + lost == totals["frames_sent_to_peers"]


def test_every_frame_in_range_is_received_or_lost_with_a_reason() -> None:
    result = Simulation(parse_scenario(small(nodes=15))).run()
    totals = result["totals"]
    assert (
        totals["frames_received"] + sum(totals["losses"].values()) == totals["frames_sent_to_peers"]
    )
    assert set(totals["losses"]) <= {
        "collision",
        "half-duplex",
        "per",
        "random-loss",
        "queue-overflow",
    }


def test_scenario_typo_is_one_line_error_naming_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('nodes = 5\n[ranging]\nprotocl = "srv2"\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    assert "ranging.protocl" in str(err.value) and "\n" not in str(err.value)


def test_cli_bad_scenario_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("nodes = -3\n")
    code = main(["sim", str(bad), "--out", str(tmp_path / "r.json")])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nodes" in err
    assert not (tmp_path / "r.json").exists()


def test_shipped_scenarios_validate() -> None:
    files = sorted((ROOT / "configs" / "scenarios").glob("*.toml"))
    assert files
    for path in files:
        load_scenario(path)
