"""When a node transmits: the period models of the papers, shared by the simulator and the daemon.

Random access ("aloha") ranging relies on every node drawing its next interval
afresh, so that two nodes that collided once do not collide forever. The models:

* ``fixed``: every interval is ``period_s`` (the reference firmware; it gets its
  only jitter from processing time);
* ``uniform``: U[min_s, max_s] (seed 000: 40-80 ms);
* ``jitter``: p + U(0, W) (seed 002 §V: e.g. p = 30, W = 40 ms);
* ``adaptive``: the protocol's own Eq. (8) period (seed 002), see
  :meth:`swarmd.mac.ranging.SwarmRanging.period`, with ``period_s`` until it has one.

Callers keep absolute deadlines (next = previous deadline + interval), so no
drift accumulates however late a transmission was actually served.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from enum import StrEnum


class PeriodKind(StrEnum):
    FIXED = "fixed"
    UNIFORM = "uniform"
    JITTER = "jitter"
    ADAPTIVE = "adaptive"


@dataclass(frozen=True, slots=True)
class PeriodModel:
    """How long a node waits between two of its transmissions."""

    kind: PeriodKind = PeriodKind.UNIFORM
    #: ``fixed`` and ``adaptive`` (before the protocol has a period), s.
    period_s: float = 0.06
    #: ``uniform`` bounds, s.
    min_s: float = 0.04
    max_s: float = 0.08
    #: ``jitter``: base p and window W, s.
    base_s: float = 0.03
    window_s: float = 0.04

    def __post_init__(self) -> None:
        if min(self.period_s, self.min_s, self.base_s) <= 0 or self.window_s < 0:
            raise ValueError("periods must be positive")
        if self.max_s < self.min_s:
            raise ValueError("max_s must be >= min_s")

    @property
    def mean_s(self) -> float:
        """Mean interval (``adaptive``: its starting period)."""
        if self.kind is PeriodKind.UNIFORM:
            return (self.min_s + self.max_s) / 2
        if self.kind is PeriodKind.JITTER:
            return self.base_s + self.window_s / 2
        return self.period_s

    def next_interval(self, rng: random.Random, protocol_period_s: float | None = None) -> float:
        """The next interval; ``protocol_period_s`` is the protocol's wish (``adaptive`` only)."""
        kind = self.kind
        if kind is PeriodKind.UNIFORM:
            return rng.uniform(self.min_s, self.max_s)
        if kind is PeriodKind.JITTER:
            return self.base_s + rng.uniform(0.0, self.window_s)
        if kind is PeriodKind.ADAPTIVE and protocol_period_s is not None:
            return protocol_period_s
        return self.period_s

    def first_offset(self, rng: random.Random) -> float:
        """A random phase for a node's first transmission, within one mean period."""
        return rng.uniform(0.0, self.mean_s)
