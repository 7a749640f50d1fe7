"""The real DW3000 trace (two Crazyflies, 16.8 s, one 40-bit wrap per clock, final approach).

The data belongs to another project and is read from ../shared/ beside the repository.
"""

from __future__ import annotations

import csv
import statistics
from pathlib import Path

import pytest

from swarmd.mac.dstwr import METRES_PER_TICK, Fidelity
from swarmd.mac.events import RangingKind
from swarmd.mac.ranging import ProtocolName, RangingConfig
from swarmd.replay import Replay, ReplayDistance
from swarmd.trace import load_trace

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_dw3000"
RAW = DATA / "raw_sensor_data.part.csv"
LOG = DATA / "ranging_log.part.csv"
pytestmark = pytest.mark.skipif(not RAW.exists(), reason=f"real trace not found at {DATA}")

#: SR_V2 - VICON while static, from the data's README: an uncalibrated antenna delay.
BIAS_M = -0.156
#: First message whose reception after a wrap uses wrapped stamps (README: file lines 70, 109).
NODE3_WRAP_SEQ, NODE2_WRAP_SEQ = 16824, 642


def _reference() -> dict[float, tuple[float, float]]:
    """Reference SR_V2 and VICON (m) at each node-3 message time (first row of each triple)."""
    node3_times = {
        float(r["system_time"]) for r in csv.DictReader(RAW.open()) if r["src_addr"] == "3"
    }
    ref: dict[float, tuple[float, float]] = {}
    for r in csv.DictReader(LOG.open(newline="")):
        t = float(r["TIME"])
        if t in node3_times and t not in ref:
            ref[t] = (float(r["SR_V2"]) / 100, float(r["VICON"]) / 100)
    return ref


def _replay(config: RangingConfig) -> dict[float, ReplayDistance]:
    """Node 2's distances to node 3, keyed by the sniffer time of node 3's message."""
    records = load_trace(RAW, "sniffer-csv")
    times = {(r.src, r.seq): r.t for r in records}
    out = {}
    for d in Replay(config).run(records):
        if d.node == 2 and d.measurement.peer == 3:
            out[round(times[(3, d.measurement.seq)] * 1000, 3)] = d
    return out


@pytest.mark.parametrize("fidelity", [Fidelity.FIXED, Fidelity.FIRMWARE])
def test_matches_reference_sr_v2(fidelity: Fidelity) -> None:
    ref = _reference()
    mine = _replay(RangingConfig(fidelity=fidelity))
    assert len(ref) == 334
    missing = set(ref) - set(mine)
    if fidelity is Fidelity.FIXED:
        # A distance for every node-3 message that completes an exchange.
        assert not missing
    else:
        # The firmware's raw window comparison loses the one exchange that spans
        # node 2's clock wrap (spec D8): the message right after it.
        assert len(missing) == 1
        assert 1411800 <= min(missing) <= 1411900
    within = [
        t in mine and abs(mine[t].measurement.distance_m - sr) <= 0.02 for t, (sr, _) in ref.items()
    ]
    assert sum(within) / len(ref) >= 0.95


def test_regular_ranging_every_message_no_loss() -> None:
    mine = _replay(RangingConfig())
    # The trace has no losses: every distance is regular, none compensatory.
    assert {d.measurement.kind for d in mine.values()} == {RangingKind.REGULAR}


def test_across_both_wraps() -> None:
    ref = _reference()
    records = load_trace(RAW, "sniffer-csv")
    seq_of = {r.t * 1000: r.seq for r in records if r.src == 3}
    mine = _replay(RangingConfig())
    # Messages around node 3's wrap (seq 16824) and node 2's (node 2 seq 642 ~ node 3 seq 16843).
    near = [t for t in ref if NODE3_WRAP_SEQ - 3 <= seq_of[t] <= NODE3_WRAP_SEQ + 25]
    assert len(near) >= 25
    for t in near:
        assert abs(mine[t].measurement.distance_m - ref[t][0]) <= 0.02


def test_tracks_vicon_minus_bias_through_the_approach() -> None:
    ref = _reference()
    mine = _replay(RangingConfig())
    errors = [
        abs(mine[t].measurement.distance_m - (vicon + BIAS_M)) for t, (_, vicon) in ref.items()
    ]
    assert statistics.mean(errors) <= 0.05
    approach = [t for t in ref if t >= 1424560]  # VICON falls from 87.2 to 77.6 cm
    assert len(approach) >= 20
    approach_err = [abs(mine[t].measurement.distance_m - (ref[t][1] + BIAS_M)) for t in approach]
    assert statistics.mean(approach_err) <= 0.05
    # The measured distance follows the approach: it falls by about as much as VICON does.
    fall = statistics.mean(mine[t].measurement.distance_m for t in approach[-5:])
    start = statistics.mean(mine[t].measurement.distance_m for t in list(ref)[:20])
    assert 0.05 <= start - fall <= 0.15


def test_antenna_delay_calibration_removes_the_bias() -> None:
    ref = _reference()
    correction = round(-BIAS_M / METRES_PER_TICK)  # 33 ticks
    calibrated = _replay(RangingConfig(antenna_delay_correction_ticks=correction))
    errors = [calibrated[t].measurement.distance_m - vicon for t, (_, vicon) in ref.items()]
    assert abs(statistics.mean(errors)) <= 0.01
    assert statistics.mean(abs(e) for e in errors) <= 0.05


@pytest.mark.parametrize(
    "protocol", [ProtocolName.SRV1, ProtocolName.IEEE, ProtocolName.SRV1_PAPER]
)
def test_baselines_run_on_the_real_trace(protocol: ProtocolName) -> None:
    mine = _replay(RangingConfig(protocol=protocol))
    ref = _reference()
    assert len(mine) >= 100
    for t, d in mine.items():
        if t in ref:
            assert abs(d.measurement.distance_m - ref[t][0]) <= 0.03
