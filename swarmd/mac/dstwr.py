"""DS-TWR arithmetic on 40-bit DW3000 timestamps.

Every duration between two timestamps is taken modulo 2^40, so a clock that wraps
(every ~17.2 s on a DW3000) never produces a negative or huge interval. The
time of flight is computed in exact integer arithmetic, as the reference firmware
does, and only then converted to metres.

Two fidelities exist for the ToF-to-distance step:

* ``"fixed"`` (default): the raw ToF is range-checked (0 < t <= 2131 ticks, i.e.
  up to 10 m) *before* anything narrows it, and the distance is the exact
  ``t * c * tick`` in metres (spec D9).
* ``"firmware"``: the reference code bit for bit: narrow to int16, scale to cm,
  truncate to whole cm, keep 1..1000 cm. A garbage ToF of 65536 + x then aliases
  to x, which is why this is not the default.
"""

from __future__ import annotations

from enum import StrEnum

#: DW3000 timestamp resolution: 1 / (499.2 MHz * 128), in seconds (15.65 ps).
TICK_S = 1.0 / (499.2e6 * 128)
#: Timestamps are 40-bit counters.
TS_BITS = 40
TS_WRAP = 1 << TS_BITS
TS_MASK = TS_WRAP - 1
_HALF_WRAP = TS_WRAP >> 1
#: Speed of light in vacuum, m/s (the firmware's constant).
SPEED_OF_LIGHT = 299_792_458.0
#: Metres travelled by light in one tick (~4.69 mm).
METRES_PER_TICK = SPEED_OF_LIGHT * TICK_S
#: The firmware's cm-per-tick constant (c * tick * 100, as written in the C code).
FIRMWARE_CM_PER_TICK = 0.4691763978616
#: Largest distance the ranging code accepts, in cm.
MAX_DISTANCE_CM = 1000
#: Largest raw ToF (ticks) that maps to at most MAX_DISTANCE_CM.
MAX_TOF_TICKS = int(MAX_DISTANCE_CM / FIRMWARE_CM_PER_TICK)  # 2131


class Fidelity(StrEnum):
    """How closely to follow the reference firmware where it has known defects."""

    #: Wrap-aware candidate window (spec D8) and range check before narrowing (D9).
    FIXED = "fixed"
    #: Reproduce the reference C code bit for bit, defects included.
    FIRMWARE = "firmware"


def delta(a: int, b: int) -> int:
    """Duration from ``b`` to ``a`` in ticks, wrap-safe: (a - b) mod 2^40, never negative."""
    return (a - b) & TS_MASK


def signed_delta(a: int, b: int) -> int:
    """``a - b`` in ticks as the nearer way round the wrap: -2^39 .. 2^39 - 1 (±8.6 s)."""
    return ((a - b + _HALF_WRAP) & TS_MASK) - _HALF_WRAP


def ts(value: int) -> int:
    """Reduce any integer to a 40-bit timestamp."""
    return value & TS_MASK


def tof_from_durations(round1: int, reply1: int, round2: int, reply2: int) -> int | None:
    """Exact DS-TWR ToF in ticks from the four durations (all already wrap-reduced).

    ToF = (round1*round2 - reply1*reply2) / (round1 + round2 + reply1 + reply2),
    evaluated as the firmware does, with d1 = round1 - reply1, d2 = round2 - reply2:
    numerator = d1*reply2 + d2*reply1 + d1*d2, truncated toward zero.
    Returns None when the denominator is zero.
    """
    den = round1 + round2 + reply1 + reply2
    if den == 0:
        return None
    d1 = round1 - reply1
    d2 = round2 - reply2
    num = d1 * reply2 + d2 * reply1 + d1 * d2
    # C's int64 division truncates toward zero (den > 0 here: durations are >= 0).
    return num // den if num >= 0 else -(-num // den)


def tof_ticks(tp: int, rp: int, tr: int, rr: int, tf: int, rf: int) -> int | None:
    """ToF of one send-receive-send exchange A_p, Y_r, A_f from its six timestamps.

    ``tp, rr, tf`` are in A's clock, ``rp, tr, rf`` in Y's clock. For a compensatory
    (receive-send-receive) exchange Y_b, A_p, Y_r pass the timestamps in the same
    roles: ``tof_ticks(Tb, Rb, Tp, Rp, Tr, Rr)`` with the sides swapped, see
    :func:`compensatory_tof_ticks`.
    """
    m = TS_MASK  # inlined delta(): this runs on every ranging
    return tof_from_durations((rr - tp) & m, (tr - rp) & m, (rf - tr) & m, (tf - rr) & m)


def compensatory_tof_ticks(tb: int, rb: int, tp: int, rp: int, tr: int, rr: int) -> int | None:
    """ToF of the receive-send-receive exchange Y_b, A_p, Y_r (spec §1).

    ``tb, rp, tr`` are in Y's clock, ``rb, tp, rr`` in A's clock.
    """
    m = TS_MASK
    return tof_from_durations((rp - tb) & m, (tp - rb) & m, (rr - tp) & m, (tr - rp) & m)


def _narrow_int16(value: int) -> int:
    value &= 0xFFFF
    return value - 0x10000 if value & 0x8000 else value


def firmware_distance_cm(tof: int) -> int:
    """The reference firmware's ToF-to-distance step: int16 narrowing, whole cm, -1 if invalid."""
    cm = int(_narrow_int16(tof) * FIRMWARE_CM_PER_TICK)  # int() truncates toward zero
    cm = _narrow_int16(cm)
    if cm < 0 or cm > MAX_DISTANCE_CM:
        return -1
    return cm


def tof_to_distance_m(tof: int, fidelity: Fidelity = Fidelity.FIXED) -> float | None:
    """Distance in metres for a ToF in ticks, or None when the ranging filters reject it.

    ``fixed``: 0 < tof <= MAX_TOF_TICKS, distance = tof * c * tick.
    ``firmware``: the firmware's whole-cm value, published only when it is 1..1000 cm.
    """
    if fidelity is Fidelity.FIRMWARE:
        cm = firmware_distance_cm(tof)
        return cm / 100.0 if cm > 0 else None
    if 0 < tof <= MAX_TOF_TICKS:
        return tof * METRES_PER_TICK
    return None


def metres_to_ticks(metres: float) -> float:
    """Time of flight in (fractional) ticks for a distance in metres."""
    return metres / METRES_PER_TICK


def seconds_to_ticks(seconds: float) -> float:
    return seconds / TICK_S
