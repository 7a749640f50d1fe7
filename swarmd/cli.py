"""The ``swarmd`` command line.

Each subcommand is a small function taking parsed arguments and returning an
exit code: 0 success, 1 failure at run time, 2 bad input (usage, config, trace),
with a one-line error on stderr. Heavy imports happen inside the subcommands so
``swarmd --help`` stays fast and a node never imports backends it does not use.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from swarmd.mac.ranging import RangingConfig

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class InputError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


def _add_ranging_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--protocol",
        default="srv2",
        choices=["srv2", "srv1", "srv1-paper", "ieee"],
        help="ranging protocol (default: srv2)",
    )
    p.add_argument(
        "--k", type=int, default=None, help="carried TX stamps (default: 5 for srv2, 1 otherwise)"
    )
    p.add_argument(
        "--fidelity",
        default="fixed",
        choices=["fixed", "firmware"],
        help="'fixed' (default): wrap-aware window and range check before narrowing; "
        "'firmware': the reference code bit for bit",
    )
    p.add_argument(
        "--antenna-delay-correction",
        type=int,
        default=0,
        metavar="TICKS",
        help="added to every ToF, in DW3000 ticks (4.69 mm each); see docs/calibration.md",
    )


def _ranging_config(args: argparse.Namespace) -> RangingConfig:
    from swarmd.mac.dstwr import Fidelity
    from swarmd.mac.ranging import ProtocolName, RangingConfig

    try:
        return RangingConfig(
            protocol=ProtocolName(args.protocol),
            k=args.k,
            fidelity=Fidelity(args.fidelity),
            antenna_delay_correction_ticks=args.antenna_delay_correction,
        )
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def cmd_replay(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.replay import Replay
    from swarmd.trace import TraceError, load_trace

    config = _ranging_config(args)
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
    if args.summary:
        Path(args.summary).write_text(json.dumps(replay.summary(), indent=2) + "\n")
    return EXIT_OK


def cmd_demo(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.demo import run_offline_demo

    return run_offline_demo(nodes=args.nodes, duration_s=args.duration, seed=args.seed, out=out)


def cmd_bench(args: argparse.Namespace, out: TextIO) -> int:
    from swarmd.bench import run_bench

    return run_bench(args.target, neighbours=args.neighbours, repeat=args.repeat, out=out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarmd",
        description="UWB swarm ranging: Swarm Ranging 2.0 (with SRv1 and DS-TWR baselines), "
        "trace replay, simulation and a real-time daemon.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "replay",
        help="run a ranging protocol on a recorded delivery trace",
        description="Run one protocol instance per node on a delivery trace and print one JSON "
        "line per computed distance: "
        '{"t", "node", "peer", "seq", "kind", "tof_ticks", "distance_m"}.',
    )
    p.add_argument("trace", help="trace file (JSON lines, or a sniffer CSV with --format)")
    p.add_argument(
        "--format",
        default="jsonl",
        choices=["jsonl", "sniffer-csv"],
        help="jsonl: swarmd's delivery trace; sniffer-csv: the reference project's sniffer log",
    )
    _add_ranging_options(p)
    p.add_argument("--summary", metavar="FILE", help="write per-pair counts and errors as JSON")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "demo",
        help="generate a trace for a few nodes and replay it with SRv2",
        description="Generate a delivery trace for a few static nodes with clock offsets, drift "
        "and losses, replay it with SRv2 and print distances against truth.",
    )
    p.add_argument("--nodes", type=int, default=5, help="number of nodes (default 5)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of trace (default 20)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "bench",
        help="micro-benchmarks of the hot paths",
        description="Measure the receive path of one frame and the building of one message "
        "for a node with many neighbours; prints medians in microseconds.",
    )
    p.add_argument("target", choices=["ranging"], help="what to measure")
    p.add_argument("--neighbours", type=int, default=26, help="neighbour count (default 26)")
    p.add_argument("--repeat", type=int, default=7, help="timing rounds (default 7)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace, TextIO], int] = args.func
    try:
        return func(args, out or sys.stdout)
    except InputError as exc:
        print(f"swarmd {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:
        return EXIT_OK
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
