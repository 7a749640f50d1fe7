"""Per-node DW3000 clock model: a 40-bit tick counter with its own offset and drift.

Every node timestamps with its own free-running counter, so synthetic traces need
one clock per node to produce realistic stamps: an arbitrary offset (the counter
value at true time 0) and a constant frequency error of a few ppm (crystal
tolerance; the real trace in shared/data shows ~3 ppm between two nodes).

Precision: the tick rate is exactly 63 897 600 000 ticks/s, so whole seconds are
converted in exact integer arithmetic and only the sub-second part and the drift
correction use floats. The unrounded local time is therefore known to about 1e-5
tick for any true time up to days, and :meth:`NodeClock.ticks_at` returns the
correctly rounded tick except within ~1e-5 tick of a half-tick boundary. (A plain
``t / TICK_S`` in floats would lose ~0.03 tick per hour of true time.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from random import Random

from swarmd.mac.dstwr import TICK_S, TS_MASK, TS_WRAP, signed_delta

__all__ = ["TICKS_PER_S", "TICK_S", "NodeClock"]

#: DW3000 ticks per second (499.2 MHz * 128), an exact integer.
TICKS_PER_S = 499_200_000 * 128
assert abs(TICKS_PER_S * TICK_S - 1.0) < 1e-12


@dataclass(frozen=True, slots=True)
class NodeClock:
    """A node's timestamp counter: ``local = offset + round(rate * t / TICK_S) mod 2^40``.

    ``rate = 1 + drift_ppm * 1e-6``: a positive drift means the node's clock runs fast.
    """

    #: Local reading at true time 0 (any integer; reduced mod 2^40 when read).
    offset_ticks: int = 0
    #: Frequency error in ppm (must keep the clock running forward).
    drift_ppm: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.drift_ppm) and self.drift_ppm > -1e6):
            raise ValueError(f"drift_ppm must be finite and > -1e6, got {self.drift_ppm!r}")

    @property
    def rate(self) -> float:
        """Local seconds per true second."""
        return 1.0 + self.drift_ppm * 1e-6

    def _reading(self, true_time_s: float) -> tuple[int, float]:
        """Unrounded, unwrapped local time as an exact integer plus a float remainder."""
        whole = math.floor(true_time_s)
        frac = true_time_s - whole  # exact for any finite float
        base_int = whole * TICKS_PER_S
        base_frac = frac * TICKS_PER_S
        extra = base_frac + (base_int + base_frac) * (self.drift_ppm * 1e-6)
        return self.offset_ticks + base_int, extra

    def ticks_at(self, true_time_s: float, after_s: float = 0.0) -> int:
        """The 40-bit timestamp this clock reads at true time ``true_time_s`` + ``after_s``.

        ``after_s`` (a time of flight) is added in ticks, not to ``true_time_s``: 10 ns
        added to a float of a month's seconds would keep only whole 0.5 ns steps.
        """
        whole, extra = self._reading(true_time_s)
        if after_s:
            extra += after_s * TICKS_PER_S * self.rate
        return (whole + math.floor(extra + 0.5)) & TS_MASK

    def true_time_of(self, local_ticks: int, near_true_time: float) -> float:
        """True time when the clock reads ``local_ticks`` (the wrap nearest ``near_true_time``).

        Returns the instant at which the *unrounded* local time equals ``local_ticks``
        (the middle of the tick), so ``ticks_at`` of the result gives ``local_ticks``
        back. Used to schedule delayed TX at a local timestamp. The answer lies within
        half a wrap (~8.6 s of local time) of ``near_true_time``.
        """
        whole, extra = self._reading(near_true_time)
        now = whole + math.floor(extra + 0.5)
        ahead = signed_delta(local_ticks, now)
        delta_ticks = float(now - whole + ahead) - extra
        return near_true_time + delta_ticks / (TICKS_PER_S * self.rate)

    def shifted(self, delta_ticks: int) -> NodeClock:
        """The same crystal with its counter moved by ``delta_ticks`` (a jump, a counter reset).

        Drift is a property of the crystal and stays; only the reading moves, from
        every true time on (the caller decides from when the new clock applies).
        """
        return NodeClock(offset_ticks=(self.offset_ticks + delta_ticks) & TS_MASK,
                         drift_ppm=self.drift_ppm)  # fmt: skip

    def set_to(self, local_ticks: int, true_time_s: float) -> NodeClock:
        """The same crystal, its counter set so that it reads ``local_ticks`` at ``true_time_s``.

        ``ticks_at(true_time_s)`` of the result is exactly ``local_ticks`` (mod 2^40).
        """
        return self.shifted(local_ticks - self.ticks_at(true_time_s))

    @classmethod
    def random(cls, rng: Random, max_drift_ppm: float = 10.0) -> NodeClock:
        """A clock with offset uniform in [0, 2^40) and drift uniform in ±max_drift_ppm."""
        offset = rng.randrange(TS_WRAP)
        drift = rng.uniform(-max_drift_ppm, max_drift_ppm)
        return cls(offset_ticks=offset, drift_ppm=drift)
