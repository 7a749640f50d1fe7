"""A short run of the soak harness (the real one: ``make soak``, 25 nodes for 10 minutes)."""

from __future__ import annotations

import io
import json
from pathlib import Path

from swarmd.soak import NodeSeries, _verdict, run_soak


def test_short_soak_samples_every_node_and_passes(tmp_path: Path) -> None:
    out = io.StringIO()
    path = tmp_path / "soak.json"
    code = run_soak(nodes=3, duration_s=12.0, sample_s=2.0, warmup_s=5.0, out=out, json_out=path)
    doc = json.loads(path.read_text())
    assert code == 0, out.getvalue()
    for addr in ("1", "2", "3"):
        s = doc["series"][addr]
        assert len(s["t"]) >= 3
        assert s["received"][-1] > s["received"][0] > 0  # it was ranging all along
        assert min(s["tasks"]) >= 1 and min(s["os_threads"]) >= 1
    assert doc["verdict"]["samples_not_adding_up"] == 0
    assert doc["verdict"]["clock_refused"] == 0 and "clock check: 0" in out.getvalue()


def test_the_verdict_catches_leaks_and_bad_accounting() -> None:
    def node(rss: list[int], tasks: list[int], unbalanced: int = 0) -> NodeSeries:
        n = len(rss)
        return NodeSeries(
            t=[float(i) for i in range(n)], rss_kib=rss, os_threads=[9] * n, tasks=tasks,
            received=list(range(n)), unbalanced=unbalanced,
        )  # fmt: skip

    steady = node([100, 101, 100, 102], [5, 5, 5, 5])
    assert _verdict({1: steady}, warmup_s=1.0)["ok"]
    assert not _verdict({1: node([100, 105, 115, 125], [5] * 4)}, warmup_s=1.0)["rss_ok"]
    assert _verdict({1: node([100, 101, 101, 101], [5, 5, 6, 7])}, 1.0)["nodes_gaining_tasks"]
    assert not _verdict({1: node([100] * 4, [5] * 4, unbalanced=1)}, 1.0)["ok"]
    refusing = node([100] * 4, [5] * 4)
    refusing.clock_refused = [0, 0, 2, 2]
    assert _verdict({1: refusing}, 1.0)["clock_refused"] == 2
    assert not _verdict({1: refusing}, 1.0)["ok"]
    # Growth during warm-up does not count.
    assert _verdict({1: node([50, 100, 101, 100], [3, 5, 5, 5])}, warmup_s=1.0)["ok"]
