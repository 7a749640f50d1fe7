"""``swarmd plot``: the standard figures of a ``swarmd record`` recording (matplotlib, Agg).

* ``distances.png``: per pair, both directions' distances over time against the
  true distance (from the recorded world truth, interpolated), with each pair's
  mean absolute error;
* ``rates.png``: per node, the reception rate (frames received / frames its peers
  sent) and the ranging rate (distances computed / frames its peers sent) over
  time, the definitions of ``docs/experiments.md``, from the nodes' ``health``
  counters;
* ``tdma.png``, when the recording has ``tdma`` channels: the slot grid (which node
  sends in which slot, at the end of the recording; a slot held by two nodes is
  marked) and each node's number of send slots over time.

The recording is read into a :class:`Recording` first (plain data, tested apart
from the drawing); channels are told apart by their key's last chunk.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from swarmd.api import HealthPayload, RangePayload, TruthPayload
from swarmd.observe import tdma_slots
from swarmd.trace import TraceError, iter_mcap, positions_at

#: Width of a rate bin, s (health comes about once a second).
RATE_BIN_S = 2.0
#: Most pairs drawn in distances.png.
MAX_PAIRS = 36


class RecordingError(ValueError):
    """The file is not a recording ``swarmd plot`` can draw."""


@dataclass
class Recording:
    """What the figures need of a recording; times are Unix s (publishers' clocks)."""

    #: (node, peer) -> [(t, distance_m)], in time order.
    ranges: dict[tuple[int, int], list[tuple[float, float]]] = field(default_factory=dict)
    #: [(t, {address: position})], in time order.
    truth: list[tuple[float, dict[int, tuple[float, ...]]]] = field(default_factory=list)
    #: node -> [(t, frames_sent, frames_received, distances)], counters made monotonic
    #: across node restarts.
    health: dict[int, list[tuple[float, int, int, int]]] = field(default_factory=dict)
    #: node -> [(t, send slots)].
    tdma: dict[int, list[tuple[float, tuple[int, ...]]]] = field(default_factory=dict)
    #: Messages skipped because they did not parse, by leaf.
    skipped: dict[str, int] = field(default_factory=dict)
    _truth_times: list[float] = field(default_factory=list, repr=False)

    def start(self) -> float:
        times = [rows[0][0] for rows in self.ranges.values()]
        times += [rows[0][0] for rows in self.health.values()]
        times += [self.truth[0][0]] if self.truth else []
        return min(times) if times else 0.0

    def true_distance(self, a: int, b: int, t: float) -> float | None:
        if len(self._truth_times) != len(self.truth):
            self._truth_times = [s for s, _ in self.truth]
        positions = positions_at(self.truth, self._truth_times, t)
        if positions is None or a not in positions or b not in positions:
            return None
        return math.dist(positions[a], positions[b])


def load_recording(path: Path) -> Recording:
    """Read the range, truth, health and tdma channels of an MCAP recording."""
    rec = Recording()
    counters: dict[int, tuple[tuple[int, int, int], tuple[int, int, int]]] = {}
    try:
        for _, topic, data in iter_mcap(path):
            leaf = topic.rsplit("/", 1)[-1]
            try:
                _fold(rec, counters, leaf, data)
            except (ValidationError, ValueError, TypeError):
                rec.skipped[leaf] = rec.skipped.get(leaf, 0) + 1
    except TraceError as exc:
        raise RecordingError(exc.message) from exc
    if not rec.ranges and not rec.health:
        raise RecordingError("no range or health channel: not a 'swarmd record' recording?")
    for rows in rec.ranges.values():
        rows.sort()
    for health in rec.health.values():
        health.sort()
    rec.truth.sort(key=lambda item: item[0])
    return rec


def _fold(
    rec: Recording,
    counters: dict[int, tuple[tuple[int, int, int], tuple[int, int, int]]],
    leaf: str,
    data: bytes,
) -> None:
    if leaf == "range":
        r = RangePayload.model_validate_json(data)
        rec.ranges.setdefault((r.node, r.peer), []).append((r.t, r.distance_m))
    elif leaf == "truth":
        truth = TruthPayload.model_validate_json(data)
        rec.truth.append((truth.t, {int(a): tuple(p) for a, p in truth.positions.items()}))
    elif leaf == "health":
        h = HealthPayload.model_validate_json(data)
        now = (h.frames_sent, h.frames_received, h.distances)
        last, offset = counters.get(h.node, (now, (0, 0, 0)))
        if any(n < p for n, p in zip(now, last, strict=True)):  # the node restarted
            offset = tuple(o + p for o, p in zip(offset, last, strict=True))  # type: ignore[assignment]
        counters[h.node] = (now, offset)
        sent, received, distances = (n + o for n, o in zip(now, offset, strict=True))
        rec.health.setdefault(h.node, []).append((h.t, sent, received, distances))
    elif leaf == "tdma":
        obj = json.loads(data)
        slots = tdma_slots(obj) if isinstance(obj, dict) else None
        node = obj.get("node") if isinstance(obj, dict) else None
        if slots is None or type(node) is not int:
            raise ValueError("no node or slots")
        rec.tdma.setdefault(node, []).append((float(obj.get("t", 0.0)), slots))


def rates(rec: Recording, bin_s: float = RATE_BIN_S) -> dict[int, list[tuple[float, float, float]]]:
    """Per node, per bin: (bin end, reception rate, ranging rate); NaN where peers sent nothing.

    Every node's counters are interpolated at the common bin edges, from the last
    first sample to the first last sample, so that the peers' frames sent and the
    node's frames received cover the same interval.
    """
    import numpy as np

    series = {n: rows for n, rows in rec.health.items() if len(rows) >= 2}
    if len(series) < 2:
        return {}
    lo = max(rows[0][0] for rows in series.values())
    hi = min(rows[-1][0] for rows in series.values())
    if hi - lo < bin_s:
        return {}
    edges = np.arange(lo, hi + 1e-9, bin_s)

    def at_edges(node: int, column: int) -> Any:
        rows = series[node]
        return np.interp(edges, [r[0] for r in rows], [r[column] for r in rows])

    sent = {n: np.diff(at_edges(n, 1)) for n in series}
    out: dict[int, list[tuple[float, float, float]]] = {}
    for node in series:
        peers_sent = sum(s for n, s in sent.items() if n != node)
        received = np.diff(at_edges(node, 2))
        distances = np.diff(at_edges(node, 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            reception = np.where(peers_sent > 0, received / peers_sent, np.nan)
            ranging = np.where(peers_sent > 0, distances / peers_sent, np.nan)
        out[node] = [(float(t), float(a), float(b))
                     for t, a, b in zip(edges[1:], reception, ranging, strict=True)]  # fmt: skip
    return out


def pair_errors(rec: Recording, a: int, b: int) -> list[float]:
    """Distance minus truth of every distance of the pair (both directions), m."""
    errors = []
    for key in ((a, b), (b, a)):
        for t, d in rec.ranges.get(key, []):
            true = rec.true_distance(key[0], key[1], t)
            if true is not None:
                errors.append(d - true)
    return errors


def _colour(node: int) -> Any:
    import matplotlib.pyplot as plt

    return plt.get_cmap("tab10")(node % 10)


def plot_distances(rec: Recording, path: Path) -> Path:
    import matplotlib.pyplot as plt

    pairs = sorted({(min(a, b), max(a, b)) for a, b in rec.ranges})[:MAX_PAIRS]
    cols = min(4, max(1, len(pairs)))
    rows = max(1, math.ceil(len(pairs) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.5 * rows), squeeze=False)
    t0 = rec.start()
    for ax, (a, b) in zip(axes.flat, pairs, strict=False):
        for node, peer in ((a, b), (b, a)):
            pts = rec.ranges.get((node, peer), [])
            ax.plot([t - t0 for t, _ in pts], [d for _, d in pts], ".", ms=2,
                    color=_colour(node), label=f"{node} ranging {peer}")  # fmt: skip
        times = sorted(t for key in ((a, b), (b, a)) for t, _ in rec.ranges.get(key, []))
        truth = [(t - t0, rec.true_distance(a, b, t)) for t in times]
        shown = [(t, d) for t, d in truth if d is not None]
        if shown:
            ax.plot([t for t, _ in shown], [d for _, d in shown], "-", color="black", lw=1,
                    label="truth")  # fmt: skip
        errors = pair_errors(rec, a, b)
        mae = f", MAE {sum(map(abs, errors)) / len(errors) * 100:.1f} cm" if errors else ""
        ax.set_title(f"{a} – {b}{mae}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6, loc="upper right")
    for ax in list(axes.flat)[len(pairs) :]:
        ax.axis("off")
    fig.supxlabel("time since the recording's start (s)")
    fig.supylabel("distance (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_rates(rec: Recording, path: Path) -> Path:
    import matplotlib.pyplot as plt

    series = rates(rec)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t0 = rec.start()
    for node, rows in sorted(series.items()):
        times = [t - t0 for t, _, _ in rows]
        top.plot(times, [r for _, r, _ in rows], "-", color=_colour(node), label=f"node {node}")
        bottom.plot(times, [g for _, _, g in rows], "-", color=_colour(node), label=f"node {node}")
    top.set_ylabel("reception rate")
    bottom.set_ylabel("ranging rate")
    bottom.set_xlabel(f"time since the recording's start (s), {RATE_BIN_S:g} s bins")
    for ax in (top, bottom):
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    if series:
        top.legend(fontsize=7, ncol=4, loc="lower right")
    else:
        top.set_title("fewer than two nodes' health in the recording: no rates")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_tdma(rec: Recording, path: Path) -> Path:
    import matplotlib.pyplot as plt
    import numpy as np

    nodes = sorted(rec.tdma)
    final = {n: rec.tdma[n][-1][1] for n in nodes}
    width = max((max(s) for s in final.values() if s), default=0) + 1
    grid = np.full((len(nodes), width), np.nan)
    holders: dict[int, list[int]] = {}
    for row, node in enumerate(nodes):
        for slot in final[node]:
            grid[row, slot] = node % 10
            holders.setdefault(slot, []).append(node)
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 0.4 * len(nodes) + 2.5))
    left.imshow(grid, cmap="tab10", vmin=0, vmax=9, aspect="auto", interpolation="nearest")
    for slot, who in holders.items():
        if len(who) > 1:
            left.axvspan(slot - 0.5, slot + 0.5, fill=False, edgecolor="red", lw=2)
    left.set_yticks(range(len(nodes)), [str(n) for n in nodes])
    left.set_xlabel("slot (red: held by more than one node)")
    left.set_ylabel("node")
    left.set_title("send slots at the end of the recording", fontsize=10)
    t0 = rec.start()
    for node in nodes:
        rows = rec.tdma[node]
        right.step([t - t0 for t, _ in rows], [len(s) for _, s in rows], where="post",
                   color=_colour(node), label=f"node {node}")  # fmt: skip
    right.set_xlabel("time since the recording's start (s)")
    right.set_ylabel("send slots")
    right.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_recording(path: Path, out_dir: Path) -> list[Path]:
    """Write the figures of the recording at ``path`` into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    rec = load_recording(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [plot_distances(rec, out_dir / "distances.png")]
    written.append(plot_rates(rec, out_dir / "rates.png"))
    if rec.tdma:
        written.append(plot_tdma(rec, out_dir / "tdma.png"))
    return written
