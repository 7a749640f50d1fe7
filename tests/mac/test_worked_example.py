"""Spec §8: the worked example, step by step, in every mode, with the clock-wrap variants."""

from __future__ import annotations

import pytest

from swarmd.mac.dstwr import TS_MASK, Fidelity
from swarmd.mac.events import DistanceMeasured, RangingKind
from swarmd.mac.ranging import ProtocolName, RangingConfig, SwarmRanging

A, Y = 1, 2
TOF = 640
# (sender, true time in ticks, lost at the receiver?) in the order of the spec's table.
STEPS = [
    (Y, 0, False), (A, 1, False), (Y, 2, False), (A, 3, False), (Y, 4, False),
    (A, 5, False), (Y, 6, False), (A, 7, True), (Y, 8, False), (A, 9, False),
    (Y, 10, False), (A, 11, False), (Y, 12, True), (A, 13, False), (Y, 14, False),
    (Y, 15, False), (Y, 16, False), (Y, 17, False), (A, 18, False), (Y, 19, False),
    (A, 20, False), (Y, 21, False),
]  # fmt: skip
STEP = 1_000_000


def run(
    protocol: ProtocolName,
    *,
    a_offset: int = 1_000_000,
    y_offset: int = 5_000_000_000,
    fidelity: Fidelity = Fidelity.FIXED,
    k: int | None = None,
) -> dict[int, list[DistanceMeasured]]:
    """Replays the example; returns each node's distances."""
    offsets = {A: a_offset, Y: y_offset}
    config = RangingConfig(protocol=protocol, fidelity=fidelity, k=k)
    nodes = {A: SwarmRanging(A, config), Y: SwarmRanging(Y, config)}
    out: dict[int, list[DistanceMeasured]] = {A: [], Y: []}
    for sender, step, lost in STEPS:
        true_tx = step * STEP
        now = true_tx * 1e-9
        node = nodes[sender]
        msg = node.build_message(now)
        node.tx_done(msg.seq, (true_tx + offsets[sender]) & TS_MASK, now)
        receiver = Y if sender == A else A
        if not lost:
            rx_ts = (true_tx + TOF + offsets[receiver]) & TS_MASK
            nodes[receiver].receive(msg, rx_ts, now)
        for n, x in nodes.items():
            out[n].extend(e for e in x.events() if isinstance(e, DistanceMeasured))
    return out


def summary(distances: list[DistanceMeasured]) -> list[tuple[int, str]]:
    return [(d.seq, d.kind.value) for d in distances]


REG, COMP = RangingKind.REGULAR.value, RangingKind.COMPENSATORY.value


def test_srv2_at_a() -> None:
    got = run(ProtocolName.SRV2)[A]
    assert summary(got) == [
        (3, REG), (4, REG), (5, COMP), (6, REG), (8, REG), (9, COMP), (12, REG), (13, REG),
    ]  # fmt: skip
    assert all(d.tof_ticks == TOF for d in got)
    assert all(abs(d.distance_m - 3.0027) < 1e-3 for d in got)


def test_srv2_six_timestamps_of_step_4() -> None:
    first = run(ProtocolName.SRV2)[A][0]
    # reg (A1, Y2, A2): Tp, Rp, Tr, Rr, Tf, Rf.
    ts = first.timestamps
    assert (ts.first_tx, ts.first_rx) == (2_000_000, 5_001_000_640)
    assert (ts.second_tx, ts.second_rx) == (5_002_000_000, 3_000_640)
    assert (ts.third_tx, ts.third_rx) == (4_000_000, 5_003_000_640)


def test_srv2_k3_same_result() -> None:
    assert summary(run(ProtocolName.SRV2, k=3)[A]) == summary(run(ProtocolName.SRV2)[A])


def test_srv2_at_y() -> None:
    got = run(ProtocolName.SRV2)[Y]
    # Regular at A3, A5, A6, A8, A9; compensatory at A7.
    assert summary(got) == [(3, REG), (5, REG), (6, REG), (7, COMP), (8, REG), (9, REG)]


@pytest.mark.parametrize(
    ("protocol", "expected"),
    [
        (ProtocolName.SRV1, [3, 4, 6, 12, 13]),
        (ProtocolName.IEEE, [3, 6, 12]),
        (ProtocolName.SRV1_PAPER, [4, 6, 12, 13]),
    ],
)
def test_baselines_at_a(protocol: ProtocolName, expected: list[int]) -> None:
    got = run(protocol)[A]
    assert [d.seq for d in got] == expected
    assert all(d.kind is RangingKind.REGULAR and d.tof_ticks == TOF for d in got)


WRAP_OFFSET = (1 << 40) - 8_000_500


@pytest.mark.parametrize("fidelity", [Fidelity.FIXED, Fidelity.FIRMWARE])
def test_y_clock_wrap_changes_nothing(fidelity: Fidelity) -> None:
    base = run(ProtocolName.SRV2, fidelity=fidelity)[A]
    wrapped = run(ProtocolName.SRV2, y_offset=WRAP_OFFSET, fidelity=fidelity)[A]
    assert summary(wrapped) == summary(base)
    assert [d.tof_ticks for d in wrapped] == [TOF] * 8


def test_a_clock_wrap_firmware_window_loses_one() -> None:
    got = run(ProtocolName.SRV2, a_offset=WRAP_OFFSET, fidelity=Fidelity.FIRMWARE)[A]
    assert len(got) == 7
    assert 6 not in [d.seq for d in got]  # the regular at Y6 is lost


def test_a_clock_wrap_fixed_window_keeps_all() -> None:
    got = run(ProtocolName.SRV2, a_offset=WRAP_OFFSET)[A]
    assert summary(got) == summary(run(ProtocolName.SRV2)[A])


def test_firmware_fidelity_whole_cm() -> None:
    got = run(ProtocolName.SRV2, fidelity=Fidelity.FIRMWARE)[A]
    assert [d.distance_m for d in got] == [3.0] * 8


def test_docs_state_machine_matches_the_code() -> None:
    import re
    from pathlib import Path

    from swarmd.mac.srv2 import Mode, transition_table_markdown

    doc = (Path(__file__).resolve().parents[2] / "docs" / "state-machine.md").read_text()
    for mode in Mode:
        block = re.search(rf"<!-- generated: {mode.value} -->\n(.*?)\n<!-- end -->", doc, re.S)
        assert block is not None, mode
        assert block.group(1) == transition_table_markdown(mode)
