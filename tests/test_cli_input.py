"""Bad flags, paths and scenarios: one line on stderr, exit code 2, before anything runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarmd.cli import main


def _exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse refuses a flag's value itself
        return int(exc.code or 0)


@pytest.mark.parametrize(
    "argv",
    [
        ["keygen", "--days", "-1"],
        ["keygen", "--days", "0"],
        ["keygen", "--days", "nan"],
        ["bench", "ranging", "--repeat", "0"],
        ["bench", "ranging", "--neighbours", "0"],
        ["bench", "sim", "--nodes", "300"],
        ["bench", "sim", "--duration", "-1"],
        ["bench", "daemon", "--duration", "0"],
        ["fuzz", "wire", "--runs", "-5"],
        ["experiment", "fig10-mismatch", "--runs", "0", "--out", "x"],
        ["watch", "--swarm", "**", "--once", "1"],
        ["record", "--swarm", "a b", "--out", "x.mcap"],
        ["emulate", "dw3000", "--corrupt", "1.5"],
        ["run", "--address", "1", "--realtime", "200", "--check"],
        ["router", "--realtime", "0", "--check"],
        ["world", "--realtime", "100", "--check"],
        ["bench", "daemon", "--realtime", "200"],
    ],
    ids=" ".join,
)
def test_a_bad_flag_value_is_one_line_and_exit_2(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert _exit_code(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "error" in err[-1] and "Traceback" not in "".join(err)


def test_an_output_file_in_a_missing_directory_is_refused_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text("nodes = 3\nduration_s = 1000\n")  # would take a while to simulate
    missing = str(tmp_path / "none" / "o.json")
    assert main(["sim", str(scenario), "--out", missing, "--quiet"]) == 2
    assert main(["sim", str(scenario), "--out", str(tmp_path / "o.json"), "--trace", missing]) == 2
    assert main(["schemas", "--dir", "/proc/swarmd-schemas"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all("swarmd" in line for line in err)
    assert not (tmp_path / "o.json").exists()


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ('[mobility]\nmodel = "trajectory"\n', "mobility.file is required"),
        ('[mobility]\nmodel = "trajectory"\nfile = "gone.csv"\n', "gone.csv"),
        ('nodes = 3\nmac = "tdma"\n[tdma]\nn_slots = 2\n', "n_slots (2) must be at least nodes"),
        (
            'nodes = 5\n[mobility]\nmodel = "approach-retreat"\n',
            "nodes: mobility model 'approach-retreat' moves exactly 2 nodes, got 5",
        ),
    ],
)
def test_a_scenario_the_simulator_cannot_run_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, says: str
) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(text)
    assert main(["sim", str(scenario), "--out", str(tmp_path / "o.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("content", "flags", "says"),
    [
        (b"\x89MCAP0\r\n\x00\x01\x02", [], "line 1: not UTF-8 text: byte 0x89 at column 1 "
         "(an MCAP file: --format mcap?)"),
        ("# caf\u00e9\n".encode(), ["--format", "sniffer-csv"],
         "line 1: not ASCII text: byte 0xc3 at column 6"),
        (b"hello\n", ["--format", "mcap"], "t.trace: not an MCAP file"),
    ],
)  # fmt: skip
def test_a_trace_that_is_not_text_or_not_its_format_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes, flags: list[str],
    says: str,
) -> None:  # fmt: skip
    trace = tmp_path / "t.trace"
    trace.write_bytes(content)
    assert main(["replay", str(trace), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.rstrip().endswith(says) and str(trace) in err


@pytest.mark.parametrize("command", ["experiment", "plot"])
def test_an_output_directory_that_cannot_be_made_is_refused_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    taken = tmp_path / "rates.png"
    taken.write_text("a file, not a directory")
    first = ["experiment", "table1-reception", "--quick", "--quiet"]
    if command == "plot":
        first = ["plot", str(tmp_path / "run.mcap")]
    assert main([*first, "--out", str(taken)]) == 2
    assert main([*first, "--out", "/proc/swarmd-nope"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"swarmd {command}: error: --out: {str(taken)!r} is not a directory",
        f"swarmd {command}: error: --out: cannot make directory '/proc/swarmd-nope': "
        "No such file or directory",
    ]


def test_a_trajectory_file_is_relative_to_its_scenario(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    (scenarios / "paths.csv").write_text("t,node,x,y,z\n0,1,0,0,1\n0,2,2,0,1\n")
    (scenarios / "s.toml").write_text(
        'duration_s = 0.5\n[mobility]\nmodel = "trajectory"\nfile = "paths.csv"\n'
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["sim", "../scenarios/s.toml", "--out", "o.json", "--quiet"]) == 0
    assert json.loads((elsewhere / "o.json").read_text())["nodes"] == 2
    # The replay's --scenario reads the same file (its [ranging]) from anywhere too.
    trace = elsewhere / "t.jsonl"
    trace.write_text("")
    assert main(["replay", str(trace), "--scenario", "../scenarios/s.toml"]) == 0
    # And a world's configuration file.
    (scenarios / "world.toml").write_text(
        'nodes = 2\n[mobility]\nmodel = "trajectory"\nfile = "paths.csv"\n'
    )
    assert main(["world", "--config", "../scenarios/world.toml", "--check"]) == 0
    assert capsys.readouterr().err == ""


def test_a_world_with_approach_retreat_for_more_than_2_nodes_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "world.toml"
    config.write_text('nodes = 5\n[mobility]\nmodel = "approach-retreat"\n')
    assert main(["world", "--config", str(config), "--check"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nodes: mobility model 'approach-retreat'" in err
