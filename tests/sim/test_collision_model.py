"""The preamble-lock collision model of the medium (the calibrated default)."""

from __future__ import annotations

from random import Random
from typing import Literal

from swarmd.sim.medium import ChannelConfig, Medium, PhyConfig, RangingErrorConfig

POS = {1: (0.0, 0.0, 0.0), 2: (5.0, 0.0, 0.0), 3: (2.5, 0.5, 0.0)}  # 3 hears both 1 and 2


def fates(
    second_start: float, model: Literal["overlap", "preamble"] = "preamble"
) -> tuple[bool, bool]:
    """Frame A from 1 at t=0 and frame B from 2 at ``second_start``: received at node 3?"""
    medium = Medium(
        PhyConfig(), ChannelConfig(collision_model=model), RangingErrorConfig(sigma_m=0), Random(1)
    )
    a = medium.begin(1, 0.0, 100, POS)
    b = medium.begin(2, second_start, 100, POS)
    got_a = {r.receiver: r.ok for r in medium.complete(a)}
    got_b = {r.receiver: r.ok for r in medium.complete(b)}
    return got_a[3], got_b[3]


def test_frame_during_the_preamble_destroys_both() -> None:
    shr = PhyConfig().shr_s()
    assert fates(0.5 * shr) == (False, False)


def test_frame_after_the_lock_is_lost_the_locked_one_survives() -> None:
    shr = PhyConfig().shr_s()
    # Node 3 is locked on A: A survives, B arrives while the receiver is busy and is lost.
    assert fates(1.5 * shr) == (True, False)


def test_overlap_model_loses_both_whenever_frames_overlap() -> None:
    shr = PhyConfig().shr_s()
    assert fates(1.5 * shr, model="overlap") == (False, False)


def test_no_overlap_no_loss() -> None:
    airtime = PhyConfig().airtime_s(100)
    assert fates(airtime + 1e-6) == (True, True)
