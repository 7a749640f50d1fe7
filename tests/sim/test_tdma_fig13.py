"""fig13's SRv2 over TDMA: once the frames are synchronised nothing is lost, so the gain over
random access at the same rate is the share random access loses (seed 000 Fig. 13 setting)."""

from __future__ import annotations

from swarmd.mac.events import DistanceMeasured
from swarmd.sim.engine import Simulation
from swarmd.sim.experiments import FIG13_TDMA_SLOT_MS, scenario

NODES = 25
DURATION_S = 5.0
#: After this the nodes follow node 1's frame (power-on at random phases, one listening
#: frame of 85 ms, then the start-up frames).
STEADY_S = 1.5


def _steady(mac: str) -> tuple[int, int, int]:
    """(frames sent to peers, frames received, distances) from STEADY_S on."""
    period = NODES * FIG13_TDMA_SLOT_MS
    sc = scenario(
        nodes=NODES, duration_s=DURATION_S, mac=mac, ranging={"protocol": "srv2", "k": 4},
        tdma={"slot_ms": FIG13_TDMA_SLOT_MS},
        schedule={"model": "uniform", "min_ms": period * 2 / 3, "max_ms": period * 4 / 3},
    )  # fmt: skip
    distances = 0

    def sink(node: int, event: DistanceMeasured, truth: float) -> None:
        nonlocal distances
        distances += event.t >= STEADY_S

    sim = Simulation(sc, seed=7, on_distance=sink, record_trace=True)
    sim.run()
    records = [r for r in sim.trace_records() if r.t >= STEADY_S]
    return (NODES - 1) * len(records), sum(len(r.rx) for r in records), distances


def test_srv2_over_tdma_turns_every_frame_into_a_distance_and_gains_what_aloha_loses() -> None:
    sent, received, distances = _steady("tdma")
    assert received == sent  # collision-free, nobody's receive queue overflows
    assert distances >= 0.995 * received  # SRv2: one distance per reception at equal rates
    a_sent, _, a_distances = _steady("aloha")
    assert abs(a_sent - sent) <= 0.03 * sent  # the same mean transmission rate
    # Hence the gain is 1 / (random access's ranging rate), here > 1.3.
    gain = (distances / sent) / (a_distances / a_sent)
    assert gain >= 1.3
    assert abs(gain - a_sent / a_distances) <= 0.01 * gain
