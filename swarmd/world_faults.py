"""Fault injection in a running world: make a node's radio clock jump (docs/reliability.md).

With ``[faults] control = true`` the world answers queries on
``swarmd/<swarm>/world/control/clock`` whose payload is one JSON object:

* ``{"node": 3, "jump_ticks": N}``: node 3's 40-bit counter moves by ``N`` ticks
  (signed; a glitch, a counter reset);
* ``{"node": 3, "set_ticks": T}``: it reads ``T`` now (e.g. half a second before
  the wrap at 2^40, to watch a wrap without waiting up to 17.2 s).

The reply says what the counter read just before and just after, and the jump as a
signed number of ticks; a bad request gets an error reply ``{"error": reason}``.
This module is the pure part (parsing, and the new clock); the world swaps the
clock and answers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Final

from swarmd.mac.dstwr import TS_MASK, TS_WRAP, signed_delta
from swarmd.sim.clock import NodeClock

__all__ = [
    "CLOCK_CONTROL_KEY",
    "ClockControlError",
    "ClockJump",
    "ClockRequest",
    "apply_clock_request",
    "parse_clock_request",
]

#: The control's key inside the world's key space (``swarmd/<swarm>/world/...``).
CLOCK_CONTROL_KEY: Final = "control/clock"

_FIELDS: Final = frozenset({"node", "jump_ticks", "set_ticks"})


class ClockControlError(ValueError):
    """A clock request that cannot be applied; ``reason`` says why, in one line."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class ClockRequest:
    """One validated request: exactly one of ``jump_ticks`` and ``set_ticks`` is set."""

    node: int
    jump_ticks: int | None = None
    set_ticks: int | None = None


@dataclass(frozen=True, slots=True)
class ClockJump:
    """What a request did to a node's counter, at world time ``at``."""

    node: int
    at: float
    before_ticks: int
    after_ticks: int
    #: The move, in ticks: as asked for a jump; in [-2^39, 2^39) for a set.
    jump_ticks: int

    def to_json(self, **extra: Any) -> str:
        return json.dumps({
            "node": self.node, "before_ticks": self.before_ticks,
            "after_ticks": self.after_ticks, "jump_ticks": self.jump_ticks, **extra,
        })  # fmt: skip


def _integer(data: dict[str, Any], name: str) -> int | None:
    value = data.get(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ClockControlError(f"{name} must be an integer, got {value!r}")
    return value


def parse_clock_request(payload: bytes) -> ClockRequest:
    """Validate a request's JSON payload; :class:`ClockControlError` names what is wrong."""
    try:
        data = json.loads(payload)
    except (UnicodeDecodeError, ValueError, RecursionError):  # RecursionError: nested deep
        raise ClockControlError("payload is not JSON") from None
    if not isinstance(data, dict):
        raise ClockControlError("payload must be a JSON object")
    unknown = sorted(set(data) - _FIELDS)
    if unknown:
        raise ClockControlError(f"unknown field(s) {', '.join(unknown)}; known: "
                                f"{', '.join(sorted(_FIELDS))}")  # fmt: skip
    node = _integer(data, "node")
    if node is None or not 1 <= node <= 254:
        raise ClockControlError(f"node must be an address 1..254, got {data.get('node')!r}")
    jump, set_to = _integer(data, "jump_ticks"), _integer(data, "set_ticks")
    if (jump is None) == (set_to is None):
        raise ClockControlError("give exactly one of jump_ticks and set_ticks")
    if jump is not None and not -TS_WRAP < jump < TS_WRAP:
        raise ClockControlError(f"jump_ticks must be within +-2^40, got {jump}")
    if set_to is not None and not 0 <= set_to <= TS_MASK:
        raise ClockControlError(f"set_ticks must be 0..2^40-1, got {set_to}")
    return ClockRequest(node, jump, set_to)


def apply_clock_request(
    clock: NodeClock, request: ClockRequest, now: float
) -> tuple[NodeClock, ClockJump]:
    """The node's clock after ``request`` at true time ``now``, and what it did."""
    before = clock.ticks_at(now)
    if request.set_ticks is not None:
        new = clock.set_to(request.set_ticks, now)
        delta = signed_delta(request.set_ticks, before)
    else:
        assert request.jump_ticks is not None
        new, delta = clock.shifted(request.jump_ticks), request.jump_ticks
    return new, ClockJump(request.node, now, before, new.ticks_at(now), delta)
