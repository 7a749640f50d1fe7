"""Trace replay: run one protocol instance per node on a recorded delivery trace.

Only timing and delivery come from the trace (spec §7): every node builds its
own messages from its own state at each of its TX times, so different protocols
can be compared fairly on the same trace. Records are processed in time order;
a transmission is built first, then delivered at once to every receiver that
heard it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from swarmd.mac.events import DistanceMeasured, RangingKind
from swarmd.mac.ranging import RangingConfig, SwarmRanging
from swarmd.trace import TraceRecord


@dataclass(frozen=True, slots=True)
class ReplayDistance:
    """One distance computed during replay, with the ground truth of that moment if known."""

    #: Trace time of the reception that completed it, s.
    t: float
    #: The computing node.
    node: int
    measurement: DistanceMeasured
    truth_m: float | None

    def to_json(self) -> dict[str, Any]:
        """The ``swarmd replay`` output line (a public contract: keys and types are fixed)."""
        m = self.measurement
        return {
            "t": self.t,
            "node": self.node,
            "peer": m.peer,
            "seq": m.seq,
            "kind": m.kind.value,
            "tof_ticks": m.tof_ticks,
            "distance_m": m.distance_m,
        }


@dataclass(slots=True)
class PairStats:
    """Counts for one ordered pair: ``node`` hearing and ranging with ``peer``."""

    sent: int = 0
    received: int = 0
    regular: int = 0
    compensatory: int = 0
    errors: list[float] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "frames_sent": self.sent,
            "frames_received": self.received,
            "distances": {"regular": self.regular, "compensatory": self.compensatory},
        }
        if self.errors:
            out["error_m"] = error_summary(self.errors)
        return out


def error_summary(errors: list[float]) -> dict[str, float | int]:
    """Statistics of the ranging error, truth - measured (the papers' sign convention), m."""
    n = len(errors)
    mean = math.fsum(errors) / n
    var = math.fsum((e - mean) ** 2 for e in errors) / n
    return {
        "n": n,
        "mean": mean,
        "std": math.sqrt(var),
        "mae": math.fsum(abs(e) for e in errors) / n,
        "rmse": math.sqrt(math.fsum(e * e for e in errors) / n),
        "max_abs": max(abs(e) for e in errors),
    }


class Replay:
    """Feeds trace records to one :class:`SwarmRanging` per node."""

    def __init__(self, config: RangingConfig) -> None:
        self.config = config
        self.nodes: dict[int, SwarmRanging] = {}
        self.pairs: dict[tuple[int, int], PairStats] = {}
        self._sent: dict[int, int] = {}

    def node(self, addr: int) -> SwarmRanging:
        node = self.nodes.get(addr)
        if node is None:
            node = self.nodes[addr] = SwarmRanging(addr, self.config)
        return node

    def _pair(self, node: int, peer: int) -> PairStats:
        stats = self.pairs.get((node, peer))
        if stats is None:
            stats = self.pairs[(node, peer)] = PairStats()
        return stats

    def feed(self, record: TraceRecord) -> list[ReplayDistance]:
        """Process one transmission and its receptions; returns the distances it completed."""
        now = record.t
        sender = self.node(record.src)
        sender.handle_timer(now)
        msg = sender.build_message(now, seq=record.seq)
        if record.tx_ts is not None:
            sender.tx_done(record.seq, record.tx_ts, now)
        self._sent[record.src] = self._sent.get(record.src, 0) + 1
        out: list[ReplayDistance] = []
        truth = record.truth or {}
        for addr in sorted(record.rx):
            receiver = self.node(addr)
            receiver.receive(msg, record.rx[addr], now)
            self._pair(addr, record.src).received += 1
            for event in receiver.events():
                if isinstance(event, DistanceMeasured):
                    true_d = truth.get(addr)
                    out.append(ReplayDistance(now, addr, event, true_d))
                    stats = self._pair(addr, event.peer)
                    if event.kind is RangingKind.REGULAR:
                        stats.regular += 1
                    else:
                        stats.compensatory += 1
                    if true_d is not None:
                        stats.errors.append(true_d - event.distance_m)
        sender.events()  # expiry events of the sender are not part of the output
        return out

    def run(self, records: Iterable[TraceRecord]) -> Iterator[ReplayDistance]:
        for record in records:
            yield from self.feed(record)

    def summary(self) -> dict[str, Any]:
        """Per ordered pair "node<-peer": frames, distances by kind, error vs truth."""
        for (node, peer), stats in self.pairs.items():
            stats.sent = self._sent.get(peer, 0)
        pairs = {
            f"{node}<-{peer}": self.pairs[(node, peer)].to_json()
            for node, peer in sorted(self.pairs)
        }
        return {
            "protocol": self.config.protocol.value,
            "k": self.config.carried_stamps,
            "fidelity": self.config.fidelity.value,
            "nodes": sorted(self.nodes),
            "pairs": pairs,
        }
