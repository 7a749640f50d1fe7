"""The daemon benchmark: a smoke run of two real nodes, and the window arithmetic."""

from __future__ import annotations

import dataclasses
import io
import time

import pytest

from swarmd.bench_daemon import DaemonBenchRow, _window_p99, run_daemon_bench


def test_daemon_bench_prints_a_row() -> None:
    out = io.StringIO()
    started = time.monotonic()
    assert run_daemon_bench(sizes=[2], duration_s=3.0, out=out) == 0, out.getvalue()
    assert time.monotonic() - started < 30.0  # start-up of four processes on a busy host
    lines = [line for line in out.getvalue().splitlines() if line.startswith("  2 ")]
    assert len(lines) == 2, out.getvalue()  # the main table's row, then the detail row
    assert "meets" in lines[0] or "misses" in lines[0]
    assert "--" not in lines[1]


def _counters(counts: dict[int, int]) -> dict[str, object]:
    return {"rx_to_publish_hist": {"bin_ms": 0.1, "counts": {str(k): v for k, v in counts.items()}}}


def test_window_p99_comes_from_histogram_differences() -> None:
    # Node 1: 100 samples in the window, 2 of them in bin 60 (6.0-6.1 ms): p99 6.1 ms.
    # Node 2: its slow samples were all before the window; in it, 100 in bin 9: p99 1.0 ms.
    before = {1: _counters({5: 50}), 2: _counters({5: 10, 80: 40})}
    after = {1: _counters({5: 148, 60: 2}), 2: _counters({5: 10, 9: 100, 80: 40})}
    worst, pooled = _window_p99(before, after)
    assert worst == pytest.approx(0.0061)
    # Pooled: 200 samples, the 2 slowest in bin 60: the 198th is in bin 9.
    assert pooled == pytest.approx(0.0010)
    # A node without a sample in the window: no figure.
    assert _window_p99(before, {1: after[1], 2: before[2]}) == (None, None)


def test_a_frame_sent_late_by_the_radio_is_late_too() -> None:
    """The late bar counts frames on air > 5 ms after their deadline, for either reason."""
    row = DaemonBenchRow(25, 30.0, 1000, 4, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0, 2)
    assert row.late_fraction == pytest.approx(0.004) and row.meets
    # In time at the node, late on air (the request queued on a starved router).
    starved = dataclasses.replace(row, late_on_air=20)
    assert starved.late_fraction == pytest.approx(0.024) and not starved.meets


def test_realtime_routers_needs_a_priority(capsys: pytest.CaptureFixture[str]) -> None:
    from swarmd.cli import main

    assert main(["bench", "daemon", "--realtime-routers"], out=io.StringIO()) == 2
    assert capsys.readouterr().err.strip() == (
        "swarmd bench: error: --realtime-routers needs --realtime PRIO"
    )
