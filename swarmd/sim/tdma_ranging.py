"""How many distances SRv2 can compute at most from a run's transmissions.

The yardstick for SRv2 over TDMA. A TDMA schedule with spatial reuse gives nodes
very different numbers of send slots (2 to 60 in ``tdma-100``), and SRv2 cannot
turn every reception into a distance when two neighbours send at different rates
(seed 000 Lemma 1, ``fig10-mismatch``): at a receiver R, the messages of a
neighbour S that arrive between two of R's own transmissions all report the same
(latest) reception of R's messages, so only the first of them is a new report --
a regular ranging -- and only the one after it can be a compensatory ranging. A
run of S's messages received between two transmissions of R therefore gives R at
most ``min(run, 2)`` distances to S, however long the run. The sum over every
receiver, neighbour and run is what SRv2 can compute from these transmissions;
a run's ``ranging_rate`` (distances / frames sent) is low when that sum is, and
the share of it that was computed tells whether anything else was lost.

The count is an upper bound: a receiver's first runs from a new neighbour give
nothing (its table starts without a report), and a run whose regular ranging
fails (a lost message of R) has no compensatory one after it.
"""

from __future__ import annotations

from collections.abc import Iterable

from swarmd.trace import TraceRecord

__all__ = ["MAX_PER_RUN", "srv2_possible_distances"]

#: Distances per run of a neighbour's messages between two own transmissions: one
#: regular, one compensatory (Lemma 1: only the first compensatory ranging counts).
MAX_PER_RUN = 2


def srv2_possible_distances(records: Iterable[TraceRecord]) -> int:
    """The distances SRv2 can compute at most from ``records`` (in TX-time order).

    Counts ``min(run, 2)`` for every run of a sender's messages that a receiver
    received between two of its own transmissions (module docstring).
    """
    runs: dict[int, dict[int, int]] = {}  # receiver -> sender -> messages since its last TX
    total = 0
    for rec in records:
        mine = runs.pop(rec.src, None)
        if mine:
            total += sum(min(count, MAX_PER_RUN) for count in mine.values())
        src = rec.src
        for receiver in rec.rx:
            heard = runs.setdefault(receiver, {})
            heard[src] = heard.get(src, 0) + 1
    for heard in runs.values():
        total += sum(min(count, MAX_PER_RUN) for count in heard.values())
    return total
