"""A virtual-time swarm for ranging-core tests: ideal radio, per-node clocks, chosen losses."""

from __future__ import annotations

from collections.abc import Iterable

from swarmd.mac.dstwr import SPEED_OF_LIGHT, TICK_S, TS_MASK
from swarmd.mac.events import DistanceMeasured
from swarmd.mac.ranging import RangingConfig, SwarmRanging


class Swarm:
    """Static nodes; ``tx`` delivers a message at once to every node not listed as losing it."""

    def __init__(
        self,
        positions: dict[int, tuple[float, float, float]],
        config: RangingConfig,
        *,
        offsets: dict[int, int] | None = None,
        drift_ppm: dict[int, float] | None = None,
    ) -> None:
        self.positions = positions
        self.nodes = {a: SwarmRanging(a, config) for a in positions}
        self.offsets = offsets or dict.fromkeys(positions, 0)
        self.drift = drift_ppm or dict.fromkeys(positions, 0.0)
        self.distances: list[tuple[int, DistanceMeasured]] = []

    def distance(self, a: int, b: int) -> float:
        pa, pb = self.positions[a], self.positions[b]
        return sum((x - y) ** 2 for x, y in zip(pa, pb, strict=True)) ** 0.5

    def clock(self, node: int, true_s: float) -> int:
        ticks = true_s * (1 + self.drift[node] * 1e-6) / TICK_S
        return (round(ticks) + self.offsets[node]) & TS_MASK

    def tx(self, sender: int, t: float, lost_at: Iterable[int] = ()) -> None:
        node = self.nodes[sender]
        msg = node.build_message(t)
        node.tx_done(msg.seq, self.clock(sender, t), t)
        lost = set(lost_at)
        for addr, other in self.nodes.items():
            if addr != sender and addr not in lost:
                arrival = t + self.distance(sender, addr) / SPEED_OF_LIGHT
                other.receive(msg, self.clock(addr, arrival), t)
        for addr, n in self.nodes.items():
            self.distances.extend((addr, e) for e in n.events() if isinstance(e, DistanceMeasured))
