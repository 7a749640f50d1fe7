"""``swarmd plot``: the figures' numbers on a recording whose answers are known.

The recording is written by the real :class:`~swarmd.record.Recorder` from made-up
samples: three nodes 3, 4 and 5 m apart, distances 1 cm long, health counters that
say each node receives 90 % of its peers' frames and ranges on 80 % of them, and
TDMA slots that change once.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarmd.api import TdmaPayload
from swarmd.cli import main
from swarmd.observe import Sample
from swarmd.plot import RecordingError, load_recording, pair_errors, plot_recording, rates
from swarmd.record import Recorder

T0 = 1_765_600_000.0
POSITIONS = {1: (0.0, 0.0, 1.0), 2: (3.0, 0.0, 1.0), 3: (0.0, 4.0, 1.0)}
SEND_HZ = 15.0


def _sample(key: str, body: dict[str, object], t: float) -> Sample:
    return Sample(key, json.dumps(body).encode(), False, int(t * 1e9))


def _health(node: int, t: float) -> dict[str, object]:
    up = t - T0
    peers = len(POSITIONS) - 1
    return {
        "node": node, "t": t, "uptime_s": up, "frames_sent": round(SEND_HZ * up),
        "frames_received": round(0.9 * SEND_HZ * peers * up), "frames_processed": 0,
        "dropped": {}, "distances": round(0.8 * SEND_HZ * peers * up), "late_tx": 0,
        "loop_lag_ms": 0.1,
        "backend": {"name": "zenoh", "state": "up", "tx_requested": 0, "tx_done": 0,
                    "tx_failed": {}, "rx_frames": 0, "dropped": {}, "reconnects": 0,
                    "detail": ""},
    }  # fmt: skip


def write_recording(path: Path, *, tdma: bool) -> None:
    recorder = Recorder(path, "p")
    for step in range(201):  # 20 s at 10 Hz
        t = T0 + step * 0.1
        truth = {str(a): list(p) for a, p in POSITIONS.items()}
        recorder.submit(_sample("swarmd/p/world/truth", {"node": "world", "t": t,
                                                         "positions": truth}, t))  # fmt: skip
        for a in POSITIONS:
            for b in POSITIONS:
                if a != b:
                    d = ((POSITIONS[a][0] - POSITIONS[b][0]) ** 2
                         + (POSITIONS[a][1] - POSITIONS[b][1]) ** 2) ** 0.5 + 0.01  # fmt: skip
                    recorder.submit(_sample(f"swarmd/p/{a}/range", {
                        "node": a, "t": t + 0.01, "peer": b, "distance_m": d,
                        "kind": "regular", "seq": step + 1, "tof_ticks": 0}, t + 0.01))  # fmt: skip
            if step % 10 == 5:
                recorder.submit(_sample(f"swarmd/p/{a}/health", _health(a, t), t))
                if tdma:
                    slots = [a] if step < 100 else [a, a + 3]
                    body = TdmaPayload(
                        node=a, t=t, frame=step // 10, n_slots=6, slot_s=0.003, guard_s=0.0002,
                        frame_s=0.036, send_slots=slots, candidate_slots=[], converged=True,
                        root=1, neighbors=[], late_tx=0,
                    ).model_dump()  # fmt: skip
                    recorder.submit(_sample(f"swarmd/p/{a}/tdma", body, t))
    stats = recorder.close()
    assert not stats.dropped


def test_the_numbers_behind_the_figures(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_recording(path, tdma=True)
    rec = load_recording(path)
    assert sorted(rec.ranges) == [(a, b) for a in POSITIONS for b in POSITIONS if a != b]
    assert rec.true_distance(2, 3, T0 + 5) == pytest.approx(5.0)
    for a, b in ((1, 2), (1, 3), (2, 3)):
        errors = pair_errors(rec, a, b)
        assert len(errors) == 2 * 201
        assert errors == pytest.approx([0.01] * len(errors))
    series = rates(rec)
    assert sorted(series) == [1, 2, 3]
    for rows in series.values():
        assert len(rows) >= 8
        for _, reception, ranging in rows:
            assert reception == pytest.approx(0.9, abs=0.02)
            assert ranging == pytest.approx(0.8, abs=0.02)
    assert rec.tdma[3][0][1] == (3,) and rec.tdma[3][-1][1] == (3, 6)


def test_a_restarted_node_does_not_make_rates_negative(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    recorder = Recorder(path, "p")
    for i in range(12):
        t = T0 + i
        for node in (1, 2):
            h = _health(node, t if node == 1 or i < 6 else T0 + (i - 6))  # node 2 restarts
            recorder.submit(_sample(f"swarmd/p/{node}/health", {**h, "t": t}, t))
    recorder.close()
    series = rates(load_recording(path))
    assert all(r[1] >= 0 and r[2] >= 0 for rows in series.values() for r in rows)


def test_swarmd_plot_writes_the_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with_tdma, without = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_recording(with_tdma, tdma=True)
    write_recording(without, tdma=False)
    assert main(["plot", str(with_tdma), "--out", str(tmp_path / "a")]) == 0
    written = capsys.readouterr().out.split()
    assert [Path(p).name for p in written] == ["distances.png", "rates.png", "tdma.png"]
    for p in written:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in plot_recording(without, tmp_path / "b")] == [
        "distances.png",
        "rates.png",
    ]


def test_not_a_recording_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(RecordingError):
        load_recording(junk)
    assert main(["plot", str(junk), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("swarmd plot: error:") and err.count("\n") == 1
    assert main(["plot", str(tmp_path / "missing.mcap")]) == 2
