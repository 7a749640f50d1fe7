"""The demos: a live virtual swarm (``swarmd demo``) and an offline trace replay (``--offline``)."""

from __future__ import annotations

import functools
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any, TextIO

from swarmd.config import swarm_size_env
from swarmd.daemon import stop_processes
from swarmd.mac.ranging import RangingConfig
from swarmd.replay import Replay
from swarmd.tracegen import TraceGenConfig, generate


def run_offline_demo(*, nodes: int, duration_s: float, seed: int, out: TextIO) -> int:
    """Generate a trace (clock offsets, ±10 ppm drift, 10% loss, 5 cm noise), replay it, report."""
    cfg = TraceGenConfig(
        nodes=nodes,
        duration_s=duration_s,
        loss_prob=0.1,
        max_drift_ppm=10.0,
        tof_noise_m=0.05,
        seed=seed,
    )
    started = time.perf_counter()
    records = generate(cfg)
    replay = Replay(RangingConfig())
    by_pair: dict[tuple[int, int], list[tuple[float, float, str]]] = {}
    for d in replay.run(records):
        if d.truth_m is not None:
            key = (d.node, d.measurement.peer)
            by_pair.setdefault(key, []).append(
                (d.measurement.distance_m, d.truth_m, d.measurement.kind.value)
            )
    elapsed = time.perf_counter() - started
    summary = replay.summary()["pairs"]
    out.write(
        f"swarmd demo: {nodes} static nodes, {duration_s:g} s, periods U[40,80] ms, "
        f"random 40-bit clock offsets, ±10 ppm drift, 10% frame loss, σ = 5 cm ranging noise\n"
        f"{len(records)} transmissions replayed with SRv2 (k = 5) in {elapsed:.2f} s\n\n"
    )
    header = (
        f"{'pair':>7} {'truth m':>8} {'mean m':>8} {'MAE cm':>7} "
        f"{'frames':>7} {'heard':>6} {'regular':>8} {'comp.':>6}"
    )
    out.write(header + "\n" + "-" * len(header) + "\n")
    all_errors: list[float] = []
    for (node, peer), rows in sorted(by_pair.items()):
        measured = [m for m, _, _ in rows]
        errors = [t - m for m, t, _ in rows]
        all_errors.extend(errors)
        stats = summary[f"{node}<-{peer}"]
        out.write(
            f"{node:>3}<-{peer:<3} {rows[0][1]:>8.3f} {statistics.mean(measured):>8.3f} "
            f"{statistics.mean(abs(e) for e in errors) * 100:>7.2f} {stats['frames_sent']:>7} "
            f"{stats['frames_received']:>6} {stats['distances']['regular']:>8} "
            f"{stats['distances']['compensatory']:>6}\n"
        )
    if all_errors:
        out.write(
            f"\nall pairs: {len(all_errors)} distances, mean error "
            f"{statistics.mean(all_errors) * 100:+.2f} cm, MAE "
            f"{statistics.mean(abs(e) for e in all_errors) * 100:.2f} cm "
            f"(error = truth - measured)\n"
        )
    return 0


# -- the live demo: router + world + N nodes as real processes ------------------------------------


#: systemd's notification settings: meant for the demo (when it runs as a service), not
#: for its children, whose READY=1 would otherwise speak for it under NotifyAccess=all.
_SERVICE_ENV = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def _spawn(
    args: list[str], stderr: IO[bytes], extra_env: Mapping[str, str] | None = None
) -> subprocess.Popen[bytes]:
    """``swarmd ARGS`` as a child, its stderr to a file (a pipe nobody reads would fill up).

    The child gets our environment without systemd's notification settings, plus
    ``extra_env``.
    """
    env = {k: v for k, v in os.environ.items() if k not in _SERVICE_ENV}
    return subprocess.Popen(
        [sys.executable, "-m", "swarmd", *args],
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        env={**env, **(extra_env or {})},
        preexec_fn=_death_signal(),
    )


def _spawn_router(
    endpoint: str, stderr: IO[bytes], procs: list[subprocess.Popen[bytes]], timeout_s: float = 30.0
) -> None:
    """Start the router and return once it listens; RuntimeError if it exits first.

    The router says it is ready as it says it to systemd (READY=1 on
    ``$NOTIFY_SOCKET``), here to a socket of ours. Until then nothing else starts:
    on an endpoint another router holds, a world and nodes started at once would
    join that other router's swarm.
    """
    with (
        tempfile.TemporaryDirectory() as folder,
        socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as notify,
    ):
        path = os.path.join(folder, "notify")
        notify.bind(path)
        notify.settimeout(0.2)
        router = _spawn(["router", "--listen", endpoint], stderr, {"NOTIFY_SOCKET": path})
        procs.append(router)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if b"READY=1" in notify.recv(4096).split(b"\n"):
                    return
            except TimeoutError:
                pass
            if router.poll() is not None:
                raise RuntimeError(f"{_command(router)!r} stopped early; so does the demo")
        raise RuntimeError(f"{_command(router)!r} was not listening after {timeout_s:g} s")


def _death_signal() -> Callable[[], object] | None:
    """For a child, before exec: SIGTERM when the demo dies, even by SIGKILL (Linux prctl).

    Otherwise a killed demo leaves its router, world and nodes running, the nodes
    retrying their router forever. The function is looked up here, in the parent,
    so that the child only calls it.
    """
    import ctypes

    try:
        prctl = ctypes.CDLL(None).prctl
    except (OSError, AttributeError):  # not Linux
        return None
    pr_set_pdeathsig = 1
    return functools.partial(prctl, pr_set_pdeathsig, signal.SIGTERM)


def _command(proc: subprocess.Popen[bytes]) -> str:
    """``swarmd router --listen ...``: how a child was started, for messages."""
    return " ".join(["swarmd", *map(str, proc.args[3:])])  # type: ignore[index]


def _tail(log: IO[bytes], size: int = 400) -> str:
    log.seek(0)
    return log.read().decode(errors="replace")[-size:].strip()


async def _first_exit(procs: list[subprocess.Popen[bytes]]) -> subprocess.Popen[bytes]:
    """The first of ``procs`` to exit (polled: they are not asyncio's children)."""
    import asyncio

    while True:
        for proc in procs:
            if proc.poll() is not None:
                return proc
        await asyncio.sleep(0.2)


def run_live_demo(
    *,
    nodes: int,
    duration_s: float,
    listen: str,
    swarm: str,
    out: TextIO,
    plot: Path | None,
    err: TextIO = sys.stderr,
) -> int:
    """``swarmd demo``: a virtual swarm of ``nodes`` processes for ``duration_s``, then a report.

    The report goes to ``out``; why the demo stopped early, if it did, to ``err``.
    """
    import asyncio

    endpoint = listen
    samples: dict[tuple[int, int], list[tuple[float, float]]] = {}
    truth: dict[str, tuple[float, float, float]] = {}
    # The router's stderr, and everybody else's (files: a pipe nobody reads fills up).
    with tempfile.TemporaryFile() as router_log, tempfile.TemporaryFile() as others_log:
        procs: list[subprocess.Popen[bytes]] = []
        try:
            _spawn_router(endpoint, router_log, procs)
            world = ["world", "--swarm", swarm, "--nodes", str(nodes), "--connect", endpoint]
            procs.append(_spawn(world, others_log))
            if sized := swarm_size_env(nodes):
                settings = ", ".join(f"{k}={v}" for k, v in sized.items())
                out.write(f"swarmd demo: {nodes} nodes exceed the firmware's limits: {settings}\n")
            for addr in range(1, nodes + 1):
                node = ["run", "--address", str(addr), "--swarm", swarm, "--connect", endpoint]
                procs.append(_spawn(node, others_log, sized))
            out.write(
                f"swarmd demo: router on {endpoint}, world and {nodes} nodes in swarm {swarm!r}, "
                f"ranging for {duration_s:g} s once all are up\n"
                f"  watch it live:  swarmd watch --connect {endpoint} --swarm {swarm}\n"
            )
            out.flush()
            asyncio.run(_collect(endpoint, swarm, nodes, duration_s, samples, truth, procs))
        except RuntimeError as exc:
            err.write(f"swarmd demo: {exc}\n")
        finally:  # the world and nodes first, while their router still carries their goodbyes
            stop_processes(procs[1:])
            stop_processes(procs[:1])
        failed = [p for p in procs if p.returncode not in (0, -signal.SIGTERM)]
        for proc in failed:
            err.write(f"swarmd demo: {_command(proc)!r} exited with {proc.returncode}\n")
        if failed:
            for log in (router_log, others_log):
                if tail := _tail(log):
                    err.write(tail + "\n")
    _summarise(samples, truth, out)
    if plot is not None and samples:
        _plot_live(samples, truth, plot)
        out.write(f"\ndistance vs time per pair: {plot}\n")
    return 1 if failed or not samples else 0


async def _collect(
    endpoint: str,
    swarm: str,
    nodes: int,
    duration_s: float,
    samples: dict[tuple[int, int], list[tuple[float, float]]],
    truth: dict[str, tuple[float, float, float]],
    procs: list[subprocess.Popen[bytes]],
) -> None:
    """Wait for every node's token, then keep the distances and the truth for ``duration_s``.

    A child that exits meanwhile (a router that cannot listen, say) ends the demo at once.
    """
    import asyncio

    from swarmd.config import ZenohSection
    from swarmd.daemon import close_session, open_session

    exited = asyncio.ensure_future(_first_exit(procs))
    gone = asyncio.Event()
    exited.add_done_callback(lambda _: gone.set())
    session = await open_session(ZenohSection(connect=[endpoint]), gone)
    if session is None:
        raise RuntimeError(f"{_command(exited.result())!r} stopped early; so does the demo")
    loop = asyncio.get_running_loop()

    def on_range(sample: Any) -> None:
        payload = json.loads(sample.payload.to_bytes())
        loop.call_soon_threadsafe(
            samples.setdefault((payload["node"], payload["peer"]), []).append,
            (payload["t"], payload["distance_m"]),
        )

    def on_truth(sample: Any) -> None:
        positions = json.loads(sample.payload.to_bytes())["positions"]
        loop.call_soon_threadsafe(truth.update, positions)

    alive: set[str] = set()
    all_up = asyncio.Event()

    def on_alive(sample: Any) -> None:
        def update() -> None:
            alive.add(str(sample.key_expr).split("/")[2])
            if len(alive) >= nodes:
                all_up.set()

        loop.call_soon_threadsafe(update)

    token_sub = session.liveliness().declare_subscriber(
        f"swarmd/{swarm}/*/alive", on_alive, history=True
    )
    up = asyncio.ensure_future(all_up.wait())
    try:
        await asyncio.wait({up, exited}, timeout=60.0, return_when=asyncio.FIRST_COMPLETED)
        if not exited.done() and not up.done():
            raise RuntimeError(f"only nodes {sorted(alive)} came up within 60 s")
        if not exited.done():
            samples.clear()
            subs = [
                session.declare_subscriber(f"swarmd/{swarm}/*/range", on_range),
                session.declare_subscriber(f"swarmd/{swarm}/world/truth", on_truth),
            ]
            await asyncio.wait({exited}, timeout=duration_s)
            for sub in subs:
                sub.undeclare()
        if exited.done():
            raise RuntimeError(f"{_command(exited.result())!r} stopped early; so does the demo")
    finally:
        up.cancel()
        exited.cancel()
        token_sub.undeclare()
        await close_session(session)


def _true_distance(truth: dict[str, tuple[float, float, float]], a: int, b: int) -> float | None:
    pa, pb = truth.get(str(a)), truth.get(str(b))
    if pa is None or pb is None:
        return None
    return float(sum((x - y) ** 2 for x, y in zip(pa, pb, strict=True)) ** 0.5)


def _summarise(
    samples: dict[tuple[int, int], list[tuple[float, float]]],
    truth: dict[str, tuple[float, float, float]],
    out: TextIO,
) -> None:
    if not samples:
        return
    header = (
        f"{'pair':>7} {'truth m':>8} {'mean m':>8} {'MAE cm':>7} {'distances':>9} {'rate Hz':>8}"
    )
    out.write("\n" + header + "\n" + "-" * len(header) + "\n")
    errors: list[float] = []
    for (node, peer), rows in sorted(samples.items()):
        d = [m for _, m in rows]
        span = rows[-1][0] - rows[0][0] if len(rows) > 1 else 0.0
        true_d = _true_distance(truth, node, peer)
        mae = ""
        if true_d is not None:
            pair_err = [true_d - m for m in d]
            errors.extend(pair_err)
            mae = f"{statistics.mean(abs(e) for e in pair_err) * 100:.2f}"
        out.write(
            f"{node:>3}<-{peer:<3} {true_d if true_d is not None else float('nan'):>8.3f} "
            f"{statistics.mean(d):>8.3f} {mae:>7} {len(d):>9} "
            f"{(len(d) - 1) / span if span > 0 else 0.0:>8.1f}\n"
        )
    if errors:
        out.write(
            f"\nall pairs: {len(errors)} distances, mean error "
            f"{statistics.mean(errors) * 100:+.2f} cm, MAE "
            f"{statistics.mean(abs(e) for e in errors) * 100:.2f} cm (truth - measured)\n"
        )


def _plot_live(
    samples: dict[tuple[int, int], list[tuple[float, float]]],
    truth: dict[str, tuple[float, float, float]],
    path: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = sorted(p for p in samples if p[0] < p[1])[:12]
    cols = 3
    rows = max(1, (len(pairs) + cols - 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.6 * rows), squeeze=False)
    t0 = min(t for rows_ in samples.values() for t, _ in rows_)
    for ax, (a, b) in zip(axes.flat, pairs, strict=False):
        for key_, colour in (((a, b), "tab:red"), ((b, a), "tab:blue")):
            pts = samples.get(key_, [])
            ax.plot([t - t0 for t, _ in pts], [d for _, d in pts], ".", ms=2, color=colour,
                    label=f"{key_[0]} ranging {key_[1]}")  # fmt: skip
        true_d = _true_distance(truth, a, b)
        if true_d is not None:
            ax.axhline(true_d, color="black", lw=1, label="truth")
        ax.set_title(f"{a} - {b}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(pairs) :]:
        ax.axis("off")
    fig.supxlabel("time (s)")
    fig.supylabel("distance (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
