"""Smoke test of the daemon benchmark: two real nodes for 3 s give one table row, in < 15 s."""

from __future__ import annotations

import io
import time

from swarmd.bench_daemon import run_daemon_bench


def test_daemon_bench_prints_a_row() -> None:
    out = io.StringIO()
    started = time.monotonic()
    assert run_daemon_bench(sizes=[2], duration_s=3.0, out=out) == 0, out.getvalue()
    assert time.monotonic() - started < 15.0
    rows = [line for line in out.getvalue().splitlines() if line.startswith("  2 ")]
    assert len(rows) == 1 and ("meets" in rows[0] or "misses" in rows[0]), out.getvalue()
