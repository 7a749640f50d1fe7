"""Fuzz targets for every decoder on a receive path, and a driver for long runs.

Each target takes arbitrary bytes and checks the one property that matters on a
receive path: **nothing escapes but the decoder's own error, and every input is
accounted for** (processed, or dropped under a reason). Anything else raised is
a bug, and the fuzzer reports it with the input that caused it.

``swarmd fuzz TARGET --runs N`` runs one target: coverage-guided with atheris when
it is installed (``pip install atheris``; ``make fuzz`` does it), otherwise with a
seeded mutation fuzzer over the same seed corpus. ``tests/test_fuzz_targets.py``
runs every target on hypothesis inputs in ``make test``.
"""

from __future__ import annotations

import contextlib
import random
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TextIO

from pydantic import ValidationError

from swarmd.mac import firmware_wire, wire
from swarmd.mac.auth import AuthError, Key, Keyring, Verifier, seal
from swarmd.mac.events import MessageDropped
from swarmd.mac.message import BodyUnit, RangingMessage, SenderState, Stamp
from swarmd.mac.ranging import SwarmRanging


class PropertyViolation(AssertionError):
    """A target's accounting property failed (not merely a rejected input)."""


def _seed_messages() -> list[RangingMessage]:
    units = tuple(BodyUnit(a, 100 + a, 7_000 * a) for a in range(1, 6))
    stamps = tuple(Stamp(1_000 * j, 50 - j) for j in range(1, 6))
    return [
        RangingMessage(3, 1),
        RangingMessage(3, 50, stamps, units),
        RangingMessage(9, 50, stamps[:1], units[:1], SenderState(0.5, -0.2, 0.1, 1.5)),
        RangingMessage(9, 50, stamps, units, None, 0, b"\x01\x02\x03"),
    ]


# -- targets ---------------------------------------------------------------------------------


def wire_decode(data: bytes) -> None:
    """Native frames: decode raises DecodeError with a known reason, or round-trips."""
    try:
        msg = wire.decode(data)
    except wire.DecodeError as exc:
        if exc.reason not in wire.REASONS:
            raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None
        return
    if wire.decode(wire.encode(msg)) != msg:
        raise PropertyViolation("a decoded frame does not survive re-encoding")


def firmware_decode(data: bytes) -> None:
    """Reference-firmware frames: DecodeError with a known reason only."""
    for localization in (False, True):
        try:
            firmware_wire.decode(data, localization=localization)
        except wire.DecodeError as exc:
            if exc.reason not in firmware_wire.REASONS:
                raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None


_RX_NODE: list[SwarmRanging] = []


def ranging_receive(data: bytes) -> None:
    """The node's receive path: never raises; each frame processed or dropped with a reason."""
    if not _RX_NODE:
        _RX_NODE.append(SwarmRanging(200))
    node = _RX_NODE[0]
    before = node.counters.received, node.counters.processed, sum(node.counters.dropped.values())
    node.receive_frame(data, 123_456_789, time.monotonic())
    drops = [e for e in node.events() if isinstance(e, MessageDropped)]
    received, processed, dropped = (
        node.counters.received,
        node.counters.processed,
        sum(node.counters.dropped.values()),
    )
    if received != before[0] + 1:
        raise PropertyViolation("a frame was not counted as received")
    if (processed - before[1]) + (dropped - before[2]) != 1 or len(drops) != dropped - before[2]:
        raise PropertyViolation("a frame was neither processed nor dropped with a reason")


_KEYS = Keyring([Key(1, bytes(range(32)))], "fuzz")


def auth_open(data: bytes) -> None:
    """Authenticated frames: AuthError with a known reason only (forgeries never pass)."""
    from swarmd.mac.auth import REASONS

    try:
        Verifier(_KEYS).open(data, 0.0)
    except AuthError as exc:
        if exc.reason not in REASONS:
            raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None


def serial_stream(data: bytes) -> None:
    """The serial line: the streaming decoder never raises and counts what it drops."""
    from swarmd.backends import serial_proto

    decoder = serial_proto.FrameDecoder()
    cut = len(data) // 2
    decoder.feed(data[:cut])
    decoder.feed(data[cut:])
    unknown = set(decoder.errors) - serial_proto.REASONS
    if unknown:
        raise PropertyViolation(f"unregistered reasons {sorted(unknown)}")


def crtp_link(data: bytes) -> None:
    """Crazyflie app channel: reassembly of 30-byte packets and the app messages they carry."""
    from swarmd.backends import crtp_frames

    reassembler = crtp_frames.Reassembler()
    now = 0.0
    for i in range(0, len(data), crtp_frames.PACKET_MTU):
        now += 0.001
        message = reassembler.feed(data[i : i + crtp_frames.PACKET_MTU], now)
        if message is not None:
            try:
                crtp_frames.decode_message(message)
            except crtp_frames.LinkDecodeError as exc:
                if exc.reason not in crtp_frames.REASONS:
                    raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None
    with contextlib.suppress(crtp_frames.LinkDecodeError):
        crtp_frames.decode_message(data)


def medium_messages(data: bytes) -> None:
    """The zenoh medium's binary payloads a node or the world consumes."""
    from swarmd.backends import medium_wire

    decoders = (
        medium_wire.decode_air, medium_wire.decode_tx, medium_wire.decode_bundle,
        medium_wire.decode_odometry,
    )  # fmt: skip
    for decode in decoders:
        try:
            decode(data)
        except medium_wire.MediumDecodeError as exc:
            if exc.reason not in medium_wire.REASONS:
                raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None


def tdma_block(data: bytes) -> None:
    """The TDMA block of a ranging message (slot sets, relayed states), and what it leads to.

    A decoded block is then heard by a scheduler for four frames, as its sender's block
    or the answer of a neighbour; every block that scheduler plans must still encode
    (a block that decodes yet makes our own next block unsendable stops a node).
    """
    from swarmd.mac import tdma

    try:
        block = tdma.decode_block(data)
    except wire.DecodeError as exc:
        if exc.reason not in tdma.BLOCK_REASONS:
            raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None
        return
    node = tdma.TdmaNode(5, tdma.TdmaConfig(n_slots=16, listen_frames=0), 0.0)
    for _ in range(4):
        start = node.frame_start
        node.receive(start + 0.001, block.sender, block)
        node.handle_timer(node.get_timer())
        node.events()
        for tx in node.transmissions(node.frame_start, node.get_timer()):
            try:
                node.block(tx.start, tx)
            except ValueError as exc:
                raise PropertyViolation(f"our own block does not encode: {exc}") from None
    unknown = set(node.counters.rejected) - tdma.BLOCK_REASONS
    if unknown:
        raise PropertyViolation(f"unregistered reasons {sorted(unknown)}")


def estimation_blocks(data: bytes) -> None:
    """The distance-report and local-map extension blocks (network maps)."""
    from swarmd.estimation import reports

    for decode in (reports.decode_report, reports.decode_map):
        try:
            decode(data, 5)
        except wire.DecodeError as exc:
            if exc.reason not in reports.REASONS:
                raise PropertyViolation(f"unregistered reason {exc.reason!r}") from None


def node_config(data: bytes) -> None:
    """Node configuration files: invalid ones fail validation, nothing else escapes."""
    from swarmd.config import NodeConfig

    try:
        table = tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return
    with contextlib.suppress(ValidationError):
        NodeConfig.model_validate(table)


@dataclass(frozen=True)
class Target:
    check: Callable[[bytes], None]
    seeds: Callable[[], list[bytes]]


def _native_seeds() -> list[bytes]:
    return [wire.encode(m) for m in _seed_messages()]


def _sealed_seeds() -> list[bytes]:
    return [seal(f, _KEYS, 0.0) for f in _native_seeds()]


def _firmware_seeds() -> list[bytes]:
    return [firmware_wire.encode(m._replace(tdma=None)) for m in _seed_messages()]


def _serial_seeds() -> list[bytes]:
    from swarmd.backends import serial_proto

    msgs: list[serial_proto.Message] = [
        serial_proto.Tx(handle=1, frame=b"\x01" * 20),
        serial_proto.Rx(rx_ts=12345, frame=b"\x02" * 30),
        serial_proto.Heartbeat(
            flags=0, uptime_ms=10, sys_time=5, link_sent=1, link_received=1, link_errors=0
        ),
    ]
    return [b"".join(serial_proto.encode(m, seq=i) for i, m in enumerate(msgs))]


def _crtp_seeds() -> list[bytes]:
    from swarmd.backends import crtp_frames

    frag = crtp_frames.Fragmenter()
    msg = crtp_frames.encode_message(crtp_frames.RxMsg(rx_ts=99, frame=b"\x05" * 70))
    # Packets padded to the MTU so that the target's fixed-size split finds them again.
    return [b"".join(p.ljust(crtp_frames.PACKET_MTU, b"\0") for p in frag.fragment(msg))]


def _medium_seeds() -> list[bytes]:
    from swarmd.backends import medium_wire

    return [medium_wire.encode_tx(1, b"\x01" * 20, 5)]


def _tdma_seeds() -> list[bytes]:
    from swarmd.mac import tdma

    own = tdma.NodeState(3, 1, 1, 7, 0b1010000, 0b100000000)
    block = tdma.TdmaBlock(tdma.BlockKind.OWN, 3, 100, 1, 1, 5, own=own)
    sync = tdma.TdmaBlock(tdma.BlockKind.SYNC, 3, 0, 1, 254, 7)  # one hop short of the limit
    return [tdma.encode_block(block), tdma.encode_block(sync)]


def _estimation_seeds() -> list[bytes]:
    from swarmd.estimation import reports

    report = reports.DistanceReport((reports.ReportEntry(4, 2.5, 0.1),))
    chunk = reports.MapChunk(3, 2, (reports.MapEntry(4, 1.0, 2.0), reports.MapEntry(7, -1.5, 0.5)))
    return [reports.encode_report(report).data, reports.encode_map(chunk).data]


def _config_seeds() -> list[bytes]:
    return [b'swarm = "demo"\n[node]\naddress = 3\n[schedule]\nmodel = "uniform"\n']


TARGETS: dict[str, Target] = {
    "wire": Target(wire_decode, _native_seeds),
    "firmware-wire": Target(firmware_decode, _firmware_seeds),
    "ranging-rx": Target(ranging_receive, _native_seeds),
    "auth": Target(auth_open, _sealed_seeds),
    "serial": Target(serial_stream, _serial_seeds),
    "crtp": Target(crtp_link, _crtp_seeds),
    "medium": Target(medium_messages, _medium_seeds),
    "tdma-block": Target(tdma_block, _tdma_seeds),
    "estimation-blocks": Target(estimation_blocks, _estimation_seeds),
    "config": Target(node_config, _config_seeds),
}


# -- drivers ---------------------------------------------------------------------------------


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One random edit: flip, set, insert, delete, duplicate a slice, or truncate."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        at = rng.randrange(len(buf) + 1)
        if op == 0 and buf:
            buf[at % len(buf)] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            buf[at % len(buf)] = rng.choice((0, 1, 0x7F, 0x80, 0xFF, rng.randrange(256)))
        elif op == 2:
            buf[at:at] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and buf:
            del buf[at : at + rng.randint(1, 8)]
        elif op == 4 and buf:
            start = rng.randrange(len(buf))
            buf[at:at] = buf[start : start + rng.randint(1, 16)]
        else:
            del buf[at:]
    return bytes(buf)


def run_mutation(name: str, runs: int, seed: int, out: TextIO) -> int:
    """A seeded mutation fuzzer (no coverage feedback): the fallback without atheris."""
    target = TARGETS[name]
    rng = random.Random(seed)
    corpus = target.seeds()
    started = time.perf_counter()
    for i in range(runs):
        parent = rng.choice(corpus)
        data = mutate(parent, rng) if rng.random() < 0.95 else rng.randbytes(rng.randint(0, 64))
        try:
            target.check(data)
        except Exception as exc:
            out.write(f"{name}: input {i} raised {type(exc).__name__}: {exc}\n  {data.hex()}\n")
            return 1
        if len(corpus) < 512 and rng.random() < 0.01:
            corpus.append(data)
        if i and i % 100_000 == 0:
            out.write(f"  {name}: {i:,} inputs, {time.perf_counter() - started:.0f} s\n")
            out.flush()
    wall = time.perf_counter() - started
    out.write(f"{name}: {runs:,} inputs, nothing escaped ({wall:.1f} s, {runs / wall:,.0f}/s)\n")
    return 0


def run_atheris(name: str, runs: int, corpus_dir: str | None) -> int:  # pragma: no cover
    """Coverage-guided run with atheris; does not return (libFuzzer exits)."""
    import atheris

    target = TARGETS[name]
    argv = [sys.argv[0], f"-runs={runs}", "-max_len=512"]
    if corpus_dir is not None:
        import pathlib

        seeds = pathlib.Path(corpus_dir)
        seeds.mkdir(parents=True, exist_ok=True)
        for i, data in enumerate(target.seeds()):
            (seeds / f"seed-{i}").write_bytes(data)
        argv.append(str(seeds))
    atheris.instrument_all()
    atheris.Setup(argv, target.check)
    atheris.Fuzz()
    return 0
