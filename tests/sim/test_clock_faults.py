"""Clock faults in the simulator: 40-bit wraps over long runs, and a clock that jumps."""

from __future__ import annotations

import dataclasses
import statistics

import pytest

from swarmd.mac.dstwr import TICK_S, TS_MASK, TS_WRAP
from swarmd.mac.events import RangingKind
from swarmd.mac.srv2 import RangingTable, TableOptions
from swarmd.sim.clock import NodeClock
from swarmd.sim.engine import Simulation
from swarmd.sim.scenario import parse_scenario
from tests.sim.test_engine import small


@dataclasses.dataclass(frozen=True)
class JumpingClock(NodeClock):
    """A DW3000 counter that jumps by ``jump_ticks`` at true time ``jump_at`` (a glitch)."""

    jump_at: float = 0.0
    jump_ticks: int = 0

    def ticks_at(self, true_time_s: float, after_s: float = 0.0) -> int:
        ticks = super().ticks_at(true_time_s, after_s)
        jumped = true_time_s + after_s >= self.jump_at
        return (ticks + self.jump_ticks) & TS_MASK if jumped else ticks


Errors = list[tuple[float, float]]
WRAP_S = TS_WRAP * TICK_S


def run(duration_s: float, nodes: int = 5, **scenario: object) -> tuple[Simulation, Errors]:
    errors: Errors = []
    sim = Simulation(
        parse_scenario(small(nodes=nodes, duration_s=duration_s, **scenario)),
        on_distance=lambda node, event, truth: errors.append((event.t, truth - event.distance_m)),
    )
    return sim, errors


def test_ranging_is_steady_across_many_40_bit_wraps() -> None:
    duration = 4 * WRAP_S + 2.0  # every node's counter wraps four times, at its own moments
    sim, errors = run(duration)
    sim.run()
    assert max(abs(e) for _, e in errors) < 0.5
    bins = [0] * int(duration // 2)
    for t, _ in errors:
        if int(t // 2) < len(bins):
            bins[int(t // 2)] += 1
    typical = statistics.median(bins[1:])
    assert min(bins[1:]) >= 0.85 * typical, bins  # no stall at any wrap


@pytest.mark.parametrize("jump", [150, 400, 1_000, 3_000, -2_000, 10**6, 2**39])
def test_a_clock_jump_never_yields_a_distance_a_metre_off(jump: int) -> None:
    sim, errors = run(10.0)
    clock = sim.nodes[3].clock
    sim.nodes[3].clock = JumpingClock(clock.offset_ticks, clock.drift_ppm, 5.0, jump)
    sim.run()
    assert max(abs(e) for _, e in errors) < 1.0
    after = [t for t, _ in errors if t > 6.0]
    assert len(after) > 0.3 * len(errors)  # ranging goes on after the jump


def test_the_core_counts_the_refusals_of_a_jump() -> None:
    """``SwarmRanging.clock_refused`` (in ``status``) sums them over every neighbour."""
    sim, _ = run(10.0)
    clock = sim.nodes[3].clock
    sim.nodes[3].clock = JumpingClock(clock.offset_ticks, clock.drift_ppm, 5.0, 2_000)
    sim.run()
    for addr, node in sim.nodes.items():
        tables = node.core._tables
        assert node.core.clock_refused == sum(t.clock_rejected for t in tables.values())
        if addr != 3:  # only exchanges with the node that jumped are refused
            assert node.core.clock_refused == tables[3].clock_rejected
    assert sim.nodes[3].core.clock_refused > 0
    assert sum(sim.nodes[a].core.clock_refused for a in (1, 2, 4, 5)) > 0


def test_without_the_clock_check_a_jump_does_corrupt_distances() -> None:
    """The check is what keeps the bound above: off, the same jump costs metres."""
    sim, errors = run(10.0, ranging={"max_clock_ppm": None})
    clock = sim.nodes[3].clock
    sim.nodes[3].clock = JumpingClock(clock.offset_ticks, clock.drift_ppm, 5.0, 2_000)
    sim.run()
    assert max(abs(e) for _, e in errors) > 1.0


def test_the_clock_check_refuses_nothing_in_normal_flight() -> None:
    mobility = {"model": "random-waypoint", "box_m": [6.0, 6.0, 1.0],
                "speed_min_m_s": 1.0, "speed_max_m_s": 3.0}  # fmt: skip
    sim, errors = run(10.0, nodes=6, mobility=mobility)
    sim.run()
    refused = sum(t.clock_rejected for n in sim.nodes.values() for t in n.core._tables.values())
    assert refused == 0 and len(errors) > 2000


def _exchange(table: RangingTable, ours: int, ratio: float, error: int) -> bool:
    """One regular exchange whose spans are ``ours`` (our clock) and ours / ratio + error."""
    theirs = round(ours / ratio) + error
    stamps = (1000, 5000, 0, 0, (1000 + ours) & TS_MASK, (5000 + theirs) & TS_MASK)
    return table._distance(200, RangingKind.REGULAR, 1, 0.0, stamps) is not None


def test_the_clock_check_allows_for_a_ratio_taken_over_a_shorter_span() -> None:
    """TDMA pairs alternate a 3 ms span (a neighbour's slot next to ours) and a whole cycle.

    The ratio from the 3 ms span carries its timestamp noise (1e-7 for 20 ticks);
    over a 300 ms span that is some 2000 ticks, which a fixed allowance would refuse as a
    clock jump. The same 2000 ticks over equal spans are a jump, and are refused.
    """
    opts = TableOptions(max_clock_ppm=0.05)
    ratio = 1 + 2e-6  # 2 ppm apart: constant, as crystals are over a second
    short, long = round(0.003 / TICK_S), round(0.3 / TICK_S)
    table = RangingTable(7, opts)
    assert _exchange(table, short, ratio, 20)  # seeds the ratio, 20 ticks of noise in it
    assert _exchange(table, long, ratio, -20)  # noise, not a jump: kept
    jumped = RangingTable(7, opts)
    assert _exchange(jumped, short, ratio, 0)
    assert not _exchange(jumped, short, ratio, 2000)  # a 2000-tick jump inside a 3 ms span
    assert jumped.clock_rejected == 1
