"""Progress bars for long runs (on stderr, only when it is a terminal or asked for)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm


@contextmanager
def progress_bar(
    total: float, desc: str, *, unit: str = "it", enabled: bool = True
) -> Iterator[Callable[[float], None]]:
    """A callback taking the absolute progress (0..total) that drives a tqdm bar."""
    bar = tqdm(
        total=total,
        desc=desc,
        unit=unit,
        disable=not enabled or not sys.stderr.isatty(),
        leave=False,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} {unit} [{elapsed}<{remaining}]",
    )

    def update(done: float) -> None:
        bar.update(max(0.0, done - bar.n))

    try:
        yield update
    finally:
        bar.close()
