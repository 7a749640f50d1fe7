"""The ``swarmd`` command line.

Each subcommand is a small function taking parsed arguments and returning an
exit code: 0 success, 1 failure at run time, 2 bad input (usage, config, trace),
with a one-line error on stderr. Heavy imports happen inside the subcommands so
``swarmd --help`` stays fast and a node never imports backends it does not use.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import signal
import sys
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO, TypeVar

if TYPE_CHECKING:
    from pydantic import BaseModel

    from swarmd.mac.ranging import RangingConfig
    from swarmd.sim.scenario import Scenario

_M = TypeVar("_M", bound="BaseModel")

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class InputError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


class HostRefused(Exception):
    """A valid configuration this host refused (an endpoint in use): one line, exit code 1."""


def _serve(main: Coroutine[Any, Any, int]) -> int:
    """Run a daemon's main coroutine; a zenoh session that cannot open is :class:`HostRefused`."""
    import asyncio

    from swarmd.daemon import SessionError

    try:
        return asyncio.run(main)
    except SessionError as exc:
        raise HostRefused(str(exc)) from None


def _number(kind: type[int] | type[float], low: float, high: float = math.inf, *,
            low_open: bool = False) -> Callable[[str], Any]:  # fmt: skip
    """An argparse ``type`` for a finite number in [low, high] (``(low, high]`` if low_open)."""
    if low_open:
        bounds = f"> {low:g}" if high == math.inf else f"in ({low:g}, {high:g}]"
    else:
        bounds = f">= {low:g}" if high == math.inf else f"{low:g}..{high:g}"
    noun = "an integer" if kind is int else "a number"

    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        inside = (value > low if low_open else value >= low) and value <= high
        if not (math.isfinite(value) and inside):
            raise argparse.ArgumentTypeError(f"must be {bounds}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in some messages
    return parse


#: Argument types of the flags: counts, durations, probabilities.
_POSITIVE_INT = _number(int, 1)
_POSITIVE = _number(float, 0.0, low_open=True)
_NON_NEGATIVE = _number(float, 0.0)
_PROBABILITY = _number(float, 0.0, 1.0)
_NODE_COUNT = _number(int, 1, 254)
_PRIORITY = _number(int, 1, 99)  # SCHED_RR


def _swarm_name(text: str) -> str:
    """An argparse ``type`` for ``--swarm``: the config's pattern (a zenoh key chunk)."""
    from swarmd.config import SWARM_NAME

    if not re.fullmatch(SWARM_NAME, text):
        raise argparse.ArgumentTypeError(f"letters, digits, '_' and '-' only, got {text!r}")
    return text


def _add_ranging_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        metavar="SCENARIO.toml",
        help="take every ranging setting from this scenario's [ranging] (the one 'swarmd sim "
        "--trace' ran), so that the replay computes the simulation's distances; the flags "
        "below override it",
    )
    p.add_argument(
        "--protocol",
        default=None,
        choices=["srv2", "srv1", "srv1-paper", "ieee"],
        help="ranging protocol (default: srv2, or the scenario's)",
    )
    p.add_argument(
        "--k",
        type=_POSITIVE_INT,
        default=None,
        help="carried TX stamps (default: 5 for srv2, 1 otherwise, or the scenario's)",
    )
    p.add_argument(
        "--fidelity",
        default=None,
        choices=["fixed", "firmware"],
        help="'fixed' (default): wrap-aware window and range check before narrowing; "
        "'firmware': the reference code bit for bit",
    )
    p.add_argument(
        "--antenna-delay-correction",
        type=int,
        default=None,
        metavar="TICKS",
        help="added to every ToF, in DW3000 ticks (4.69 mm each; default 0, or the "
        "scenario's); see docs/calibration.md",
    )


def _ranging_config(args: argparse.Namespace) -> RangingConfig:
    from swarmd.mac.dstwr import Fidelity
    from swarmd.mac.ranging import ProtocolName
    from swarmd.sim.scenario import RangingSection

    base = RangingSection() if args.scenario is None else _load_scenario(args.scenario).ranging
    chosen: dict[str, Any] = {}
    if args.protocol is not None:
        chosen["protocol"] = ProtocolName(args.protocol)
    if args.k is not None:
        chosen["k"] = args.k
    if args.fidelity is not None:
        chosen["fidelity"] = Fidelity(args.fidelity)
    if args.antenna_delay_correction is not None:
        chosen["antenna_delay_correction_ticks"] = args.antenna_delay_correction
    try:
        return replace(base.to_config(), **chosen)
    except ValueError as exc:
        source = f"{args.scenario} with the flags" if args.scenario else "ranging flags"
        raise InputError(f"{source}: {exc}") from exc


def cmd_replay(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.replay import Replay
    from swarmd.trace import TraceError, load_trace

    config = _ranging_config(args)
    summary = None if args.summary is None else _output_path(args.summary, "--summary")
    try:
        records = load_trace(Path(args.trace), args.format)
    except OSError as exc:
        raise InputError(f"{args.trace}: {exc.strerror or exc}") from exc
    except TraceError as exc:
        raise InputError(f"{args.trace}: {exc}") from exc
    replay = Replay(config)
    write = out.write
    for distance in replay.run(records):
        write(json.dumps(distance.to_json(), separators=(",", ":")) + "\n")
    if summary is not None:
        summary.write_text(json.dumps(replay.summary(), indent=2) + "\n")
    return EXIT_OK


def _load_scenario(path: str) -> Scenario:
    from swarmd.sim.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(Path(path))
    except ScenarioError as exc:
        raise InputError(str(exc)) from exc


def _output_path(text: str, flag: str) -> Path:
    """A file to write at the end of a run, checked before the run (its directory exists)."""
    path = Path(text)
    if not path.parent.is_dir():
        raise InputError(f"{flag}: no directory {str(path.parent)!r}")
    if path.is_dir():
        raise InputError(f"{flag}: {text!r} is a directory")
    return path


def _output_dir(text: str, flag: str) -> Path:
    """A directory to write into at the end of a run, made (with its parents) before the run."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag}: {text!r} is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{flag}: cannot make directory {text!r}: {exc.strerror or exc}") from None
    return path


def cmd_sim(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.mac.ranging import ProtocolName
    from swarmd.progress import progress_bar
    from swarmd.sim.engine import Simulation
    from swarmd.trace import write_jsonl

    scenario = _load_scenario(args.scenario)
    result_path = _output_path(args.out, "--out")
    trace_path = None if args.trace is None else _output_path(args.trace, "--trace")
    try:  # the mobility model reads its trajectory file here
        sim = Simulation(
            scenario,
            seed=args.seed,
            protocol=ProtocolName(args.protocol) if args.protocol else None,
            duration_s=args.duration,
            record_trace=trace_path is not None,
        )
    except OSError as exc:
        raise InputError(f"{args.scenario}: {exc.filename}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise InputError(f"{args.scenario}: {exc}") from None
    with progress_bar(sim.duration, "simulating", unit="s", enabled=not args.quiet) as bar:
        result = sim.run(progress=bar)
    if args.no_timing:
        del result["timing"]
    result_path.write_text(json.dumps(result, indent=2) + "\n")
    if trace_path is not None:
        write_jsonl(sim.trace_records(), trace_path)
    totals = result["totals"]
    out.write(
        f"{scenario.name}: {result['nodes']} nodes, {sim.duration:g} s, {result['protocol']}: "
        f"reception rate {totals['reception_rate']:.3f}, "
        f"ranging rate {totals['ranging_rate']:.3f}, "
        f"{totals['distances']['total']} distances -> {args.out}\n"
    )
    return EXIT_OK


def cmd_experiment(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.sim.experiments import EXPERIMENTS, run_experiment

    if args.name not in EXPERIMENTS:
        raise InputError(f"unknown experiment {args.name!r}; one of: {', '.join(EXPERIMENTS)}")
    path = run_experiment(
        args.name, _output_dir(args.out, "--out"), runs=args.runs, seed=args.seed, quick=args.quick,
        progress=not args.quiet,
    )  # fmt: skip
    out.write(f"{args.name}: {path}\n")
    return EXIT_OK


def _zenoh_overrides(args: argparse.Namespace) -> dict[str, object]:
    zenoh: dict[str, object] = {}
    if getattr(args, "connect", None):
        zenoh["connect"] = args.connect
    if getattr(args, "listen", None):
        zenoh["listen"] = args.listen
    if getattr(args, "mode", None):
        zenoh["mode"] = args.mode
    return {"zenoh": zenoh} if zenoh else {}


def _load_config(model: type[_M], args: argparse.Namespace, overrides: dict[str, object]) -> _M:
    from swarmd.config import ConfigError, load

    try:
        return load(model, Path(args.config) if args.config else None, overrides=overrides)
    except ConfigError as exc:
        raise InputError(str(exc)) from exc


def node_addresses(text: str) -> list[int]:
    """``--address``: ``3``, or several nodes for one process: ``1-5``, ``1,3,7``, ``1-4,9``."""
    addresses: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low = int(first)
            high = int(last) if dash else low
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an address or a range: {part!r}") from None
        if not 1 <= low <= high <= 254:
            raise argparse.ArgumentTypeError(f"addresses are 1..254, low to high: {part!r}")
        addresses.extend(range(low, high + 1))
    if len(set(addresses)) != len(addresses):
        raise argparse.ArgumentTypeError(f"an address given twice: {text!r}")
    return addresses


def _enter_realtime(args: argparse.Namespace) -> None:
    """``--realtime PRIO``: SCHED_RR before the zenoh session opens (its threads inherit it)."""
    if args.realtime is None:
        return
    from swarmd.daemon import enter_realtime

    try:
        enter_realtime(args.realtime)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def cmd_run(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.backends.base import load_backend
    from swarmd.config import NodeConfig
    from swarmd.daemon import check_shared_process, run_nodes

    overrides = _zenoh_overrides(args)
    if args.swarm:
        overrides["swarm"] = args.swarm
    configs = []
    for address in args.address or [None]:
        if address is not None:
            overrides["node"] = {"address": address}
        configs.append(_load_config(NodeConfig, args, overrides))
    try:
        check_shared_process(configs)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    # Every backend section is checked now, before zenoh waits for a router: the one in
    # use, and the others, whose typos would otherwise wait for the day they are used.
    for config in configs:
        for name in {config.node.backend, *config.backends}:
            try:
                load_backend(name).check_config(config.backends.get(name, {}))
            except ValueError as exc:
                raise InputError(f"{args.config or 'configuration'}: {exc}") from exc
    if args.check:
        for config in configs:
            _check_zenoh(config.zenoh)
        names = ", ".join(str(c.node.address) for c in configs)
        nodes = f"node{'s' if len(configs) > 1 else ''} {names}"
        out.write(f"swarmd run: configuration ok (swarm {configs[0].swarm}, {nodes})\n")
        return EXIT_OK
    _enter_realtime(args)
    return _serve(run_nodes(configs))


def _check_zenoh(section: Any) -> None:
    """Build the zenoh configuration of a section without opening a session (``--check``)."""
    from swarmd.config import zenoh_config

    try:
        zenoh_config(section)
    except Exception as exc:  # zenoh refuses a key path or a value: ZError, ValueError
        raise InputError(f"zenoh: {exc}") from None


def cmd_world(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.config import WorldConfig
    from swarmd.world import World, run_world

    overrides = _zenoh_overrides(args)
    if args.swarm:
        overrides["swarm"] = args.swarm
    if args.nodes is not None:
        overrides["nodes"] = args.nodes
    config = _load_config(WorldConfig, args, overrides)
    base_dir = Path(args.config).parent if args.config else None  # of a relative mobility.file
    try:  # a pure constructor: it reads the trajectory file and checks the drones
        world = World(config, base_dir=base_dir)
    except (ValueError, OSError) as exc:
        raise InputError(f"world configuration: {exc}") from None
    if args.check:
        _check_zenoh(config.zenoh)
        out.write(f"swarmd world: configuration ok (swarm {config.swarm}, {config.nodes} nodes)\n")
        return EXIT_OK
    _enter_realtime(args)
    return _serve(run_world(config, world=world))


def cmd_router(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.config import RouterConfig
    from swarmd.daemon import run_router

    config = _load_config(RouterConfig, args, _zenoh_overrides(args))
    if args.check:
        _check_zenoh(config.zenoh)
        out.write(f"swarmd router: configuration ok (listen {', '.join(config.zenoh.listen)})\n")
        return EXIT_OK
    _enter_realtime(args)
    return _serve(run_router(config))


def _viewer(args: argparse.Namespace) -> tuple[list[str], str, dict[str, Any]]:
    """A viewer's endpoints, swarm and zenoh settings: ``--config`` and env, then flags."""
    from swarmd.config import ConfigError, ViewerConfig

    viewer = _load_config(ViewerConfig, args, _zenoh_overrides(args))  # --connect checked too
    try:
        settings = viewer.client_settings()
    except ConfigError as exc:
        raise InputError(str(exc)) from exc
    return viewer.zenoh.connect, args.swarm or viewer.swarm, settings


def cmd_watch(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.watch import run_watch

    connect, swarm, extra = _viewer(args)
    return _serve(
        run_watch(
            connect, swarm, out=out, refresh_s=args.refresh, once_after_s=args.once, extra=extra
        )
    )


def cmd_record(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.record import run_record

    path = _output_path(args.out, "--out")
    connect, swarm, extra = _viewer(args)
    return run_record(
        connect, path, swarm=swarm, frames=args.frames, duration_s=args.duration, out=out,
        extra=extra,
    )  # fmt: skip


def cmd_foxglove(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.foxglove_bridge import run_bridge

    if not 0 <= args.port <= 65535:
        raise InputError("--port must be 0..65535")
    connect, swarm, extra = _viewer(args)
    return run_bridge(
        connect, swarm=swarm, host=args.host, port=args.port, duration_s=args.duration, out=out,
        extra=extra,
    )  # fmt: skip


def cmd_dashboard(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.dashboard.server import parse_http, run_dashboard

    try:
        host, port = parse_http(args.http)
    except ValueError as exc:
        raise InputError(f"--http: {exc}") from exc
    connect, swarm, extra = _viewer(args)
    return run_dashboard(
        connect, swarm=swarm, host=host, port=port, duration_s=args.duration, out=out,
        extra=extra,
    )  # fmt: skip


def cmd_plot(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.plot import RecordingError, plot_recording

    out_dir = _output_dir(args.out, "--out")
    try:
        paths = plot_recording(Path(args.recording), out_dir)
    except OSError as exc:
        raise InputError(f"{exc.filename or args.recording}: {exc.strerror or exc}") from exc
    except RecordingError as exc:
        raise InputError(f"{args.recording}: {exc}") from exc
    for path in paths:
        out.write(f"{path}\n")
    return EXIT_OK


def cmd_compose(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.compose import compose_file

    path = None if args.out is None else _output_path(args.out, "--out")
    try:
        text = compose_file(args.nodes, swarm=args.swarm, image=args.image, router_port=args.port)
    except ValueError as exc:  # named after compose_file's parameters: say the flags
        field, _, reason = str(exc).partition(": ")
        flag = {"router_port": "port"}.get(field, field)
        raise InputError(f"--{flag}: {reason}") from exc
    if path is not None:
        try:
            path.write_text(text)
        except OSError as exc:
            raise InputError(f"--out: {args.out}: {exc.strerror or exc}") from None
        out.write(f"wrote {args.out}: router, world and node1..node{args.nodes}\n")
    else:
        out.write(text)
    return EXIT_OK


def cmd_fuzz(args: argparse.Namespace, out: TextIO) -> int:
    import importlib.util
    import subprocess

    from swarmd.fuzz import TARGETS, run_atheris, run_mutation

    names = list(TARGETS) if args.target == "all" else [args.target]
    engine = args.engine
    if engine == "auto":
        engine = "atheris" if importlib.util.find_spec("atheris") else "mutation"
    if engine == "atheris" and importlib.util.find_spec("atheris") is None:
        raise InputError("--engine atheris: atheris is not installed (pip install atheris)")
    failed = 0
    for name in names:
        if engine == "mutation":
            failed |= run_mutation(name, args.runs, args.seed, out)
        elif len(names) == 1:
            corpus = None if args.corpus is None else str(Path(args.corpus) / name)
            return run_atheris(name, args.runs, corpus)  # libFuzzer exits the process
        else:  # one process per target: libFuzzer exits when it is done
            cmd = [sys.executable, "-m", "swarmd", "fuzz", name, "--engine", "atheris",
                   "--runs", str(args.runs)]  # fmt: skip
            if args.corpus is not None:
                cmd += ["--corpus", args.corpus]
            code = subprocess.run(cmd, check=False).returncode
            out.write(f"{name}: {args.runs:,} atheris inputs, exit {code}\n")
            failed |= code != 0
    return EXIT_FAILURE if failed else EXIT_OK


def cmd_soak(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.soak import run_soak

    if args.nodes < 1 or args.duration <= 0 or args.sample <= 0 or args.warmup < 0:
        raise InputError("--nodes >= 1, --duration > 0, --sample > 0, --warmup >= 0")
    return run_soak(
        nodes=args.nodes, duration_s=args.duration, sample_s=args.sample,
        warmup_s=args.warmup, out=out, json_out=Path(args.json) if args.json else None,
    )  # fmt: skip


def cmd_keygen(args: argparse.Namespace, out: TextIO) -> int:
    import datetime as dt

    from swarmd.keys import new_key_entry

    not_before = None
    if args.not_before is not None:
        try:
            when = dt.datetime.fromisoformat(args.not_before)
        except ValueError:
            raise InputError(f"--not-before: not an ISO 8601 time: {args.not_before!r}") from None
        if when.tzinfo is None:
            raise InputError("--not-before: give a time zone, e.g. 2027-01-01T00:00:00Z")
        not_before = when.timestamp()
    if not 0 <= args.id <= 255:
        raise InputError(f"--id must be 0..255, got {args.id}")
    out.write(new_key_entry(args.id, not_before=not_before, days=args.days))
    return EXIT_OK


def cmd_schemas(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.schemas import check_schemas, write_schemas

    directory = Path(args.dir)
    if args.check:
        stale = check_schemas(directory)
        for name in stale:
            out.write(f"stale: {name}\n")
        return EXIT_FAILURE if stale else EXIT_OK
    try:
        written = write_schemas(directory)
    except OSError as exc:
        raise InputError(f"--dir: {exc.filename}: {exc.strerror or exc}") from None
    for path in written:
        out.write(f"{path}\n")
    return EXIT_OK


def cmd_demo(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.demo import run_live_demo, run_offline_demo

    if not 2 <= args.nodes <= 254 or args.duration <= 0:
        raise InputError("--nodes must be 2..254 and --duration > 0")
    if args.offline:
        return run_offline_demo(nodes=args.nodes, duration_s=args.duration, seed=args.seed, out=out)
    plot = Path(args.plot) if args.plot else None
    return run_live_demo(
        nodes=args.nodes, duration_s=args.duration, listen=args.listen, swarm=args.swarm,
        out=out, plot=plot,
    )  # fmt: skip


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 2 or max(sizes) > 254:
        raise InputError(f"--nodes: swarm sizes must be 2..254, got {text!r}")
    return sizes


def _or(value: float | None, default: float) -> float:
    return default if value is None else value


def cmd_bench(args: argparse.Namespace, out: TextIO) -> int:
    if args.realtime_routers and args.realtime is None:
        raise InputError("--realtime-routers needs --realtime PRIO")
    if args.target == "daemon":
        from swarmd.bench_daemon import run_daemon_bench

        return run_daemon_bench(
            sizes=_sizes(args.nodes or "5,10,15,20,25"), duration_s=_or(args.duration, 30.0),
            out=out, per_process=args.per_process, realtime=args.realtime,
            realtime_routers=args.realtime_routers,
        )  # fmt: skip
    if args.target == "sim":
        from swarmd.bench import run_sim_bench

        return run_sim_bench(
            nodes=_sizes(args.nodes or "10,25,50,100"),
            duration_s=_or(args.duration, 200.0),
            out=out,
        )
    if args.target == "crazyflie":
        from swarmd.bench_crazyflie import run_crazyflie_bench

        return run_crazyflie_bench(duration_s=_or(args.duration, 5.0), out=out)
    if args.target == "auth":
        from swarmd.bench import run_auth_bench

        return run_auth_bench(repeat=args.repeat, out=out)
    if args.target == "ekf":
        from swarmd.bench import run_ekf_bench

        return run_ekf_bench(repeat=args.repeat, out=out)
    if args.target == "serial":
        from swarmd.emulators.dw3000 import run_link_bench

        return run_link_bench(rounds=500, out=out)
    if args.target == "tdma":
        from swarmd.bench import TDMA_BENCH_FRAMES, TDMA_BENCH_NODES, run_tdma_bench

        try:
            nodes = int(args.nodes) if args.nodes else TDMA_BENCH_NODES
        except ValueError:
            raise InputError(f"tdma: --nodes is one integer, got {args.nodes!r}") from None
        if not 2 <= nodes <= 2040:
            raise InputError(f"tdma: --nodes must be 2..2040, got {nodes}")
        return run_tdma_bench(nodes=nodes, frames=TDMA_BENCH_FRAMES, out=out)
    from swarmd.bench import run_bench

    return run_bench(args.target, neighbours=args.neighbours, repeat=args.repeat, out=out)


def cmd_emulate_dw3000(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.backends.serial_proto import VERSION
    from swarmd.emulators.dw3000 import Faults, LinkError, check_link, run_emulator

    for flag in ("corrupt", "garbage", "truncate"):
        if not 0.0 <= getattr(args, flag) <= 1.0:
            raise InputError(f"--{flag} must be a probability, 0..1")
    if args.address is not None and not 1 <= args.address <= 254:
        raise InputError("--address must be 1..254")
    version = VERSION if args.protocol_version is None else args.protocol_version
    if not 0 <= version <= 255:
        raise InputError("--protocol-version must be 0..255")
    faults = Faults(corrupt=args.corrupt, garbage=args.garbage, truncate=args.truncate)
    link = Path(args.link) if args.link else None
    try:
        if link is not None:
            check_link(link)  # now, not after the wait for a router
        return _serve(
            run_emulator(
                connect=args.connect or ["tcp/127.0.0.1:7447"], swarm=args.swarm, link=link,
                address=args.address, standalone=args.standalone, version=version,
                faults=faults, seed=args.seed, out=out,
            )
        )  # fmt: skip
    except LinkError as exc:
        raise (HostRefused if exc.held else InputError)(str(exc)) from None


def cmd_emulate_crazyflie(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.emulators.crazyflie import PortError, check_port, run_fake_crazyflie

    if not 1 <= args.address <= 254:
        raise InputError("--address must be 1..254")
    if not 0 <= args.port <= 65535:
        raise InputError("--port must be 0..65535")
    if not 0.0 <= args.drop <= 1.0:
        raise InputError("--drop must be a probability, 0..1")
    if args.silence <= 0:
        raise InputError("--silence must be > 0")
    try:
        check_port("127.0.0.1", args.port)  # now, not after the wait for a router
        return _serve(
            run_fake_crazyflie(
                connect=args.connect or ["tcp/127.0.0.1:7447"], swarm=args.swarm,
                address=args.address, port=args.port, onboard=args.onboard,
                standalone=args.standalone, drop=args.drop, silence_s=args.silence,
                seed=args.seed, out=out,
            )
        )  # fmt: skip
    except PortError as exc:
        raise HostRefused(f"--port: {exc}") from None


def package_version() -> str:
    """The installed package's version; in a source tree that is not installed, pyproject's."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("swarmd")
    except PackageNotFoundError:
        pass
    import tomllib

    from swarmd import __version__

    pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
    try:
        project = tomllib.loads(pyproject.read_text(encoding="utf-8")).get("project", {})
    except (OSError, ValueError):
        return __version__
    return str(project["version"]) if project.get("name") == "swarmd" else __version__


class _Version(argparse.Action):
    """``--version``, looked up only when asked (importlib.metadata is not free)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        print(f"swarmd {package_version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarmd",
        description="UWB swarm ranging: Swarm Ranging 2.0 (with SRv1 and DS-TWR baselines), "
        "trace replay, simulation and a real-time daemon.",
    )
    parser.add_argument("--version", action=_Version, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "replay",
        help="run a ranging protocol on a recorded delivery trace",
        description="Run one protocol instance per node on a delivery trace and print one JSON "
        "line per computed distance: "
        '{"t", "node", "peer", "seq", "kind", "tof_ticks", "distance_m"}.',
    )
    p.add_argument(
        "trace", help="trace file (JSON lines; a sniffer CSV or an MCAP recording with --format)"
    )
    p.add_argument(
        "--format",
        default="jsonl",
        choices=["jsonl", "sniffer-csv", "mcap"],
        help="jsonl: swarmd's delivery trace; sniffer-csv: the reference project's sniffer log; "
        "mcap: a 'swarmd record --frames' recording",
    )
    _add_ranging_options(p)
    p.add_argument("--summary", metavar="FILE", help="write per-pair counts and errors as JSON")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "sim",
        help="simulate a scenario file",
        description="Run a scenario (TOML, see configs/scenarios/) in the discrete-event "
        "simulator and write its result as JSON: per ordered pair frames sent, received, "
        "distances by kind and error against truth; totals; wall time.",
    )
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", required=True, metavar="RESULT.json", help="result file")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--duration", type=_POSITIVE, default=None, help="override the duration, s")
    p.add_argument(
        "--protocol", choices=["srv2", "srv1", "srv1-paper", "ieee"], default=None,
        help="override the scenario's ranging protocol",
    )  # fmt: skip
    p.add_argument(
        "--trace", metavar="TRACE.jsonl", default=None,
        help="also write the delivery trace (replayable with 'swarmd replay')",
    )  # fmt: skip
    p.add_argument(
        "--no-timing", action="store_true",
        help="leave wall-clock figures out, so the same seed gives a byte-identical file",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser(
        "experiment",
        help="reproduce a paper's table or figure",
        description="Run a named experiment and write DIR/result.json "
        '({"experiment": NAME, "rows": [...]}) and DIR/NAME.png. '
        "Experiments: table1-reception, fig13-density, fig10-mismatch, accuracy-motion, "
        "bus-boarding, network-map, ekf-convergence, ekf-unobservable, formation-13, "
        "tdma-scalability, tdma-fairness, tdma-join-leave, tdma-multihop, daemon-formation (see "
        "docs/experiments.md).",
    )
    p.add_argument("name", help="experiment name")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--runs", type=_POSITIVE_INT, default=None, help="runs per point (default: per experiment)"
    )
    p.add_argument("--seed", type=int, default=1, help="base seed (default 1)")
    p.add_argument("--quick", action="store_true", help="short runs, for tests and a first look")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)

    def zenoh_flags(p: argparse.ArgumentParser, listen: bool = False) -> None:
        p.add_argument(
            "--connect", action="append", metavar="ENDPOINT",
            help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
        )  # fmt: skip
        if listen:
            p.add_argument(
                "--listen", action="append", metavar="ENDPOINT",
                help="zenoh endpoint to listen on (repeatable)",
            )  # fmt: skip

    def check_flag(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--check", action="store_true",
            help="validate the configuration (file, environment, flags, backend options, zenoh "
            "settings) and exit: 0 if it would start, 2 with the error (for ExecStartPre=)",
        )  # fmt: skip

    def realtime_flag(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--realtime", type=_PRIORITY, default=None, metavar="PRIO",
            help="run this process's threads in the SCHED_RR real-time class at PRIO "
            "(1..99; needs root or CAP_SYS_NICE): keeps other processes from preempting "
            "it on a shared host",
        )  # fmt: skip

    p = sub.add_parser(
        "run",
        help="run one node (a robot's radio, ranging and published state)",
        description="Run a node until SIGTERM/SIGINT. Configuration: --config NODE.toml "
        "(see configs/node.example.toml), then SWARMD_* environment variables "
        "(SWARMD_NODE__ADDRESS=3), then these flags. With several addresses "
        "(--address 1-5), each node is that configuration with its own address.",
    )
    p.add_argument("--config", help="node configuration (TOML)")
    p.add_argument(
        "--address",
        type=node_addresses,
        default=None,
        metavar="ADDR",
        help="node address 1..254; or several (1-5, 1,3,7) to run that many nodes of a "
        "virtual swarm in this process, sharing one zenoh session (zenoh backend only: on "
        "one machine, a process per node spends most of its CPU being woken)",
    )
    p.add_argument("--swarm", type=_swarm_name, default=None, help="swarm name")
    zenoh_flags(p, listen=True)
    p.add_argument("--mode", choices=["client", "peer"], default=None, help="zenoh mode")
    realtime_flag(p)
    check_flag(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "world",
        help="run the virtual radio medium and world of a virtual swarm",
        description="Plays the radio channel (the simulator's medium model in real time) and "
        "the world (positions, clocks) for nodes using the zenoh backend; publishes ground "
        "truth on swarmd/<swarm>/world/truth.",
    )
    p.add_argument("--config", help="world configuration (TOML, see configs/world.example.toml)")
    p.add_argument("--swarm", type=_swarm_name, default=None, help="swarm name")
    p.add_argument(
        "--nodes", type=_NODE_COUNT, default=None, help="nodes placed by the mobility model"
    )
    zenoh_flags(p)
    realtime_flag(p)
    check_flag(p)
    p.set_defaults(func=cmd_world)

    p = sub.add_parser(
        "router",
        help="run a zenoh router (for multi-machine swarms)",
        description="zenoh's own router mode, embedded: nodes and worlds connect to it in client "
        "mode; routers on several machines connect to each other with --connect.",
    )
    p.add_argument("--config", help="router configuration (TOML)")
    zenoh_flags(p, listen=True)
    realtime_flag(p)
    check_flag(p)
    p.set_defaults(func=cmd_router)

    def viewer_flags(p: argparse.ArgumentParser) -> None:
        zenoh_flags(p)
        p.add_argument("--swarm", type=_swarm_name, default=None,
                       help="swarm name (default: --config's, else demo)")  # fmt: skip
        p.add_argument(
            "--config", metavar="NODE.toml",
            help="take the swarm and [zenoh] (endpoints, TLS, user, password_file) from a "
            "node's configuration file, as SWARMD_ZENOH__* from the environment; a viewer "
            "is always a client (docs/security.md)",
        )  # fmt: skip

    p = sub.add_parser(
        "watch",
        help="live terminal dashboard of a swarm",
        description="Subscribe to a swarm's published state and show, refreshing in place: "
        "nodes, backend state, rates, and the latest distance per pair (with its error "
        "when a virtual world publishes truth).",
    )
    viewer_flags(p)
    p.add_argument("--refresh", type=_POSITIVE, default=0.5, help="refresh period, s (default 0.5)")
    p.add_argument(
        "--once", type=_NON_NEGATIVE, default=None, metavar="SECONDS",
        help="print one frame SECONDS after the start and exit (for scripts); exit 1 if no "
        "router answered by then",
    )  # fmt: skip
    p.set_defaults(func=cmd_watch)

    def observer_flags(p: argparse.ArgumentParser) -> None:
        viewer_flags(p)
        p.add_argument(
            "--duration", type=_POSITIVE, default=None, metavar="SECONDS",
            help="stop after SECONDS (default: at SIGINT/SIGTERM)",
        )  # fmt: skip

    p = sub.add_parser(
        "record",
        help="record a swarm's zenoh traffic into an MCAP file",
        description="Subscribe to a swarm's documented keys (range, neighbors, health, relpose, "
        "tdma, world/truth) and write them to an MCAP file, one channel per key, JSON with the "
        "payloads' JSON Schemas; with --frames also every radio frame of the virtual medium "
        "with its timestamps (replayable with 'swarmd replay --format mcap'). Ctrl-C or "
        "SIGTERM stops it with the file complete (docs/observability.md).",
    )
    observer_flags(p)
    p.add_argument("--out", required=True, metavar="RUN.mcap", help="the MCAP file to write")
    p.add_argument("--frames", action="store_true", help="also record the medium's radio frames")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "foxglove",
        help="a live Foxglove view of a swarm (Foxglove WebSocket server)",
        description="Serve a swarm's state over the Foxglove WebSocket protocol: a 3D scene of "
        "the nodes (truth and EKF estimates), distances and rates as plottable channels, "
        "health as a table. Open ws://HOST:PORT in Foxglove (docs/foxglove.md).",
    )
    observer_flags(p)
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free)")
    p.set_defaults(func=cmd_foxglove)

    p = sub.add_parser(
        "dashboard",
        help="a live web dashboard of a swarm, served locally",
        description="Serve a small web page (no external resources) with a live map of the "
        "nodes (truth and estimates), distance vs time of a chosen pair and per-node health, "
        "updated over a WebSocket a few times a second (docs/observability.md).",
    )
    observer_flags(p)
    p.add_argument(
        "--http", default="127.0.0.1:8080", metavar="HOST:PORT",
        help="where to serve the page (default 127.0.0.1:8080; port 0: any free)",
    )  # fmt: skip
    p.set_defaults(func=cmd_dashboard)

    p = sub.add_parser(
        "plot",
        help="the standard figures of a recording",
        description="Read a 'swarmd record' MCAP file and write PNGs into DIR: distance vs "
        "truth per pair, reception and ranging rates over time, and the TDMA slot grid when "
        "the recording has tdma channels.",
    )
    p.add_argument("recording", help="an MCAP file written by 'swarmd record'")
    p.add_argument("--out", default=".", metavar="DIR", help="directory for the PNGs (default .)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser(
        "compose",
        help="write a docker-compose file for a virtual swarm",
        description="A compose file with one zenoh router, the world and node1..nodeN, all in "
        "client mode; only the router's port is published.",
    )
    p.add_argument("--nodes", type=_NODE_COUNT, required=True, help="number of nodes")
    p.add_argument("--swarm", type=_swarm_name, default="demo", help="swarm name (default demo)")
    p.add_argument("--image", default="swarmd:latest", help="image (default swarmd:latest)")
    p.add_argument("--port", type=int, default=7447, help="router port (default 7447)")
    p.add_argument("--out", default=None, help="file to write (default: standard output)")
    p.set_defaults(func=cmd_compose)

    from swarmd.fuzz import TARGETS as FUZZ_TARGETS

    p = sub.add_parser(
        "fuzz",
        help="fuzz the decoders of every receive path (long runs; docs/security.md)",
        description="Feed arbitrary bytes to a decoder and check that nothing escapes but its "
        "own error and every input is accounted for. Coverage-guided with atheris when it is "
        "installed (make fuzz installs it), else a seeded mutation fuzzer.",
    )
    p.add_argument("target", choices=[*FUZZ_TARGETS, "all"], help="decoder to fuzz, or all")
    p.add_argument("--runs", type=_POSITIVE_INT, default=1_000_000, help="inputs per target (10^6)")
    p.add_argument("--seed", type=int, default=1, help="mutation fuzzer seed (default 1)")
    p.add_argument("--engine", choices=["auto", "atheris", "mutation"], default="auto",
                   help="atheris if installed (auto), or force one")  # fmt: skip
    p.add_argument("--corpus", default=None, help="atheris: corpus directory (kept between runs)")
    p.set_defaults(func=cmd_fuzz)

    p = sub.add_parser(
        "soak",
        help="run a swarm of real processes for a long time and check for leaks",
        description="Start a router, the world and N nodes; sample every node's memory, "
        "threads, asyncio tasks and counters; after warm-up, memory must stay within 10 %, "
        "tasks and threads must not grow, and counters must add up (docs/reliability.md).",
    )
    p.add_argument("--nodes", type=_NODE_COUNT, default=25, help="nodes (default 25)")
    p.add_argument("--duration", type=_POSITIVE, default=600.0, help="seconds (default 600)")
    p.add_argument("--sample", type=_POSITIVE, default=10.0, help="sampling period, s (default 10)")
    p.add_argument("--warmup", type=_NON_NEGATIVE, default=60.0, help="warm-up, s (default 60)")
    p.add_argument("--json", default=None, metavar="FILE", help="write every sample here")
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser(
        "keygen",
        help="print a new swarm key for frame authentication (docs/security.md)",
        description="Print a [[key]] table with a fresh 256-bit secret, to append to the "
        "swarm's key file. For a rotation, give the new key a later --id and a --not-before "
        "inside the old key's validity.",
    )
    p.add_argument("--id", type=int, default=1, help="key id, 0..255 (default 1)")
    p.add_argument("--not-before", default=None, help="ISO 8601 start of validity (default now)")
    p.add_argument(
        "--days", type=_POSITIVE, default=None, help="validity in days (default: no end)"
    )
    p.set_defaults(func=cmd_keygen)

    p = sub.add_parser(
        "schemas",
        help="write or check the JSON Schemas of the published payloads",
        description="Write docs/schemas/<leaf>.json from the payload models, or with --check "
        "list the files that differ from them (exit 1).",
    )
    p.add_argument("--dir", default="docs/schemas", help="directory (default docs/schemas)")
    p.add_argument("--check", action="store_true", help="only check")
    p.set_defaults(func=cmd_schemas)

    p = sub.add_parser(
        "demo",
        help="a virtual swarm: router + world + N nodes, then distances vs truth",
        description="Start a zenoh router (listening on --listen), the virtual world and N "
        "nodes as real processes, let them range for --duration seconds (join with "
        "'swarmd watch --connect ENDPOINT' meanwhile), then print a summary of distances "
        "against truth and write a PNG of distance vs time per pair. --offline instead "
        "generates a synthetic trace and replays it with SRv2 (no processes, no network).",
    )
    p.add_argument("--nodes", type=int, default=8, help="number of nodes (default 8)")
    p.add_argument("--duration", type=_POSITIVE, default=20.0, help="seconds (default 20)")
    p.add_argument(
        "--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
        help="the router's endpoint (default tcp/127.0.0.1:7447)",
    )  # fmt: skip
    p.add_argument("--swarm", type=_swarm_name, default="demo", help="swarm name (default demo)")
    p.add_argument(
        "--plot",
        default="swarmd-demo.png",
        help="PNG of distance vs time (default swarmd-demo.png; '': none)",
    )
    p.add_argument(
        "--offline", action="store_true",
        help="a synthetic trace replayed in this process instead of processes (no router, "
        "so --listen, --swarm and --plot do not apply)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=1, help="random seed of --offline (default 1)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "bench",
        help="benchmarks of the hot paths and the simulator",
        description="'ranging': the receive path of one frame and the building of one message "
        "for a node with many neighbours (medians in microseconds). 'sim': simulated seconds "
        "per wall second for fully connected swarms of several sizes. 'daemon': real "
        "processes (router, world, N nodes) on this machine: late transmissions, "
        "RX-to-publish latency and CPU per swarm size. 'auth': sealing and verifying one "
        "authenticated frame. 'crazyflie': frames per second through cflib's udp driver to "
        "the fake Crazyflie, per frame size. 'serial': TX-to-TX_DONE and RX latency of the "
        "serial backend over a pty to the DW3000 emulator, and the serial codec's speed. "
        "'ekf': one predict + update of the relative EKF, plain floats vs numpy. "
        "'tdma': one 1000-node, 50-frame scheduling run (seed 003 Table III) and the "
        "TDMA cores' cost per frame and node.",
    )
    p.add_argument(
        "target",
        choices=["ranging", "sim", "daemon", "auth", "crazyflie", "serial", "ekf", "tdma"],
        help="what to measure",
    )
    p.add_argument(
        "--neighbours", type=_POSITIVE_INT, default=26, help="ranging: neighbour count (26)"
    )
    p.add_argument(
        "--repeat", type=_POSITIVE_INT, default=7, help="ranging / auth / ekf: timing rounds (7)"
    )
    p.add_argument(
        "--nodes", default=None,
        help="sim / daemon: swarm sizes (default 10,25,50,100 / 5,10,15,20,25); "
        "tdma: node count (1000)",
    )  # fmt: skip
    p.add_argument(
        "--duration", type=_POSITIVE, default=None,
        help="sim: simulated seconds (200); daemon: wall seconds per size (30); "
        "crazyflie: wall seconds per frame size (5)",
    )  # fmt: skip
    p.add_argument(
        "--per-process", type=_POSITIVE_INT, default=1, metavar="K",
        help="daemon: nodes per swarmd run process (1: a process per node, as on robots)",
    )  # fmt: skip
    p.add_argument(
        "--realtime", type=_PRIORITY, default=None, metavar="PRIO",
        help="daemon: run the world and the nodes with --realtime PRIO (SCHED_RR; needs "
        "root); the routers too with --realtime-routers, the bench's subscriber never",
    )  # fmt: skip
    p.add_argument(
        "--realtime-routers", action="store_true",
        help="daemon, with --realtime: the routers too",
    )  # fmt: skip
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser(
        "emulate",
        help="emulate radio hardware on this machine (tests and demos without it)",
        description="Play a radio device's side of its host protocol and bridge it to a "
        "virtual swarm's world as a virtual radio.",
    )
    devices = p.add_subparsers(dest="device", required=True, metavar="DEVICE")
    q = devices.add_parser(
        "dw3000",
        help="a DW3000 module on a pseudo-terminal (docs/serial-protocol.md)",
        description="Open a pseudo-terminal and speak the module side of the serial protocol "
        'on it; a node with backend = "serial" and port = the printed path (or --link) '
        "uses it as its radio. The radio is a virtual node in the world (its address is the "
        "CONFIG's short address, or --address). Runs until SIGTERM/SIGINT.",
    )
    q.add_argument("--link", metavar="PATH", help="keep a symlink PATH to the pty (a stable port)")
    zenoh_flags(q)
    q.add_argument("--swarm", type=_swarm_name, default="demo", help="swarm name (default demo)")
    q.add_argument(
        "--address", type=int, default=None,
        help="the virtual node's address (default: the short address the host configures)",
    )  # fmt: skip
    q.add_argument(
        "--standalone", action="store_true",
        help="no world: every frame is sent at once, nothing is received",
    )  # fmt: skip
    q.add_argument(
        "--protocol-version", type=int, default=None, metavar="V",
        help="pretend to speak protocol version V (fault injection)",
    )  # fmt: skip
    q.add_argument("--corrupt", type=_PROBABILITY, default=0.0, metavar="P",
                   help="replace each byte sent with a random one with probability P")  # fmt: skip
    q.add_argument("--garbage", type=_PROBABILITY, default=0.0, metavar="P",
                   help="send random bytes before a frame with probability P")  # fmt: skip
    q.add_argument("--truncate", type=_PROBABILITY, default=0.0, metavar="P",
                   help="cut a frame short with probability P")  # fmt: skip
    q.add_argument("--seed", type=int, default=1, help="seed of the fault injection (default 1)")
    q.set_defaults(func=cmd_emulate_dw3000)

    q = devices.add_parser(
        "crazyflie",
        help="a Crazyflie on a loopback UDP port, for cflib's udp:// driver "
        "(docs/crazyflie-protocol.md)",
        description="Speak CRTP on 127.0.0.1:PORT as cflib's udp driver expects: enough "
        "firmware for cflib to connect (TOC, log blocks, parameters), the swarmd app on the "
        "app channel (frames mode), odometry log variables from the world's truth, and with "
        "--onboard the reference firmware's own ranging with Ranging.distTo<peer> variables "
        "and the neighbours' states as neighbor.vx/vy/gz/h<peer>. "
        'A node with backend = "crazyflie" and uri = "udp://127.0.0.1:PORT" uses it. '
        "The radio is virtual node --address in the world. SIGUSR1 makes it go silent for "
        "--silence seconds (link loss). Runs until SIGTERM/SIGINT.",
    )
    q.add_argument("--port", type=int, default=19850, help="UDP port (default 19850)")
    q.add_argument("--address", type=int, required=True, help="the virtual node's address")
    zenoh_flags(q)
    q.add_argument("--swarm", type=_swarm_name, default="demo", help="swarm name (default demo)")
    q.add_argument(
        "--onboard", action="store_true",
        help="range onboard (SRv2) and log the distances, instead of the swarmd app",
    )  # fmt: skip
    q.add_argument(
        "--standalone", action="store_true",
        help="no world: every frame is sent at once, nothing is received",
    )  # fmt: skip
    q.add_argument("--drop", type=_PROBABILITY, default=0.0, metavar="P",
                   help="lose each app-channel and log-data packet with probability P")  # fmt: skip
    q.add_argument("--silence", type=_NON_NEGATIVE, default=3.0, metavar="S",
                   help="seconds of silence on SIGUSR1 (default 3)")  # fmt: skip
    q.add_argument("--seed", type=int, default=1, help="seed of the fault injection (default 1)")
    q.set_defaults(func=cmd_emulate_crazyflie)
    return parser


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    """The ``swarmd`` program (``argv`` None: the process's own arguments, and it exits next)."""
    code = _run(argv, out)
    if argv is None:
        _quiet_teardown()
    return code


def _run(argv: Sequence[str] | None, out: TextIO | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace, TextIO], int] = args.func
    try:
        return func(args, out or sys.stdout)
    except InputError as exc:
        print(f"swarmd {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except HostRefused as exc:
        print(f"swarmd {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except BrokenPipeError:
        return EXIT_OK
    except KeyboardInterrupt:
        return 130


def _quiet_teardown() -> None:
    """The work is done and the interpreter tears down (zenoh's threads, tens of ms): a
    SIGTERM or SIGINT now (systemd or a user repeating the stop) must not turn a clean exit
    into death by signal. Ignored, not handled: interpreter finalization resets Python-level
    handlers to the default, which is death."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
