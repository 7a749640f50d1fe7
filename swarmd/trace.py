"""Delivery traces: who transmitted when, and who received it at which local timestamp.

A delivery trace is the protocol-independent part of a recording (spec §7, "fair
comparison on one trace"): only timing and delivery come from the trace, and each
ranging protocol builds its own message contents from its own state. So every
protocol can be replayed on exactly the same radio events.

Two on-disk formats are read:

* ``jsonl``: swarmd's own format, one transmission per line, sorted by ``t``::

      {"t": 0.0123, "src": 1, "seq": 1, "tx_ts": 123, "rx": {"2": 456}, "truth": {"2": 3.1}}

  ``truth`` is optional. ``rx_t`` is optional too: ``{"<addr>": <s>}``, the true
  time at which each receiver *processed* the frame, when that is later than ``t``
  (a simulated receive queue); without it, receptions are processed at ``t``.
  ``tx_ts`` may be ``null``: that is *only* the "unknown"
  case of a trace reconstructed from a sniffer log (a message whose TX time no
  later message reported), never "not transmitted".
* ``sniffer-csv``: the AdHocUWB sniffer log (``raw_sensor_data.csv``), from which the
  delivery trace is reconstructed by matching the TX pools and body units that the
  nodes themselves broadcast (:func:`read_sniffer_csv`).
* ``mcap``: a ``swarmd record --frames`` recording; its frames channel holds one
  JSON-lines record per transmission plus the frame's bytes (:func:`read_mcap`).
"""

from __future__ import annotations

import bisect
import json
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any, TextIO

from swarmd.mac.dstwr import TS_MASK
from swarmd.mac.message import MAX_ADDRESS, MIN_ADDRESS, unwrap_seq

__all__ = [
    "FORMATS",
    "TraceError",
    "TraceRecord",
    "check_record",
    "iter_mcap",
    "load_trace",
    "positions_at",
    "read_jsonl",
    "read_mcap",
    "read_sniffer_csv",
    "write_jsonl",
]

#: Formats accepted by :func:`load_trace`.
FORMATS = ("jsonl", "sniffer-csv", "mcap")


class TraceError(ValueError):
    """A trace file is malformed. ``line`` is 1-based (the CSV header is line 1).

    In an MCAP recording, ``line`` counts the frames channel's messages (``unit``).
    ``line`` 0 is the file as a whole: the message has no position then.
    """

    def __init__(self, line: int, message: str, *, unit: str = "line") -> None:
        super().__init__(f"{unit} {line}: {message}" if line else message)
        self.line = line
        self.message = message
        self.unit = unit


#: What a text reader decodes a byte that is not text into (``errors="surrogateescape"``).
_UNDECODED = re.compile("[\udc80-\udcff]")


def _check_text(text: str, lineno: int, encoding: str) -> None:
    """A line read with ``errors="surrogateescape"`` holds only ``encoding`` text."""
    if not text.isascii() and (bad := _UNDECODED.search(text)):
        byte = ord(bad.group()) - 0xDC00
        raise TraceError(
            lineno, f"not {encoding} text: byte 0x{byte:02x} at column {bad.start() + 1}"
        )


def _freeze(mapping: Mapping[int, Any]) -> MappingProxyType[int, Any]:
    # Sorted by address so that iteration order (and hence everything downstream)
    # does not depend on the order in which a reader or generator filled the dict.
    return MappingProxyType(dict(sorted(mapping.items())))


@dataclass(frozen=True, slots=True)
class TraceRecord:
    """One transmission and its deliveries.

    ``rx`` and ``truth`` are copied into read-only mappings sorted by address at
    construction, so a record can be shared freely. Records compare by value, pickle
    and copy, but are not hashable (mappings are not).
    """

    #: True TX time, s (trace order).
    t: float
    #: Sender address, 1..254.
    src: int
    #: Sender's sequence number, >= 1, strictly increasing per sender.
    seq: int
    #: 40-bit TX timestamp in the sender's clock; None only when a reconstructed trace
    #: cannot know it.
    tx_ts: int | None
    #: Receiver address -> 40-bit RX timestamp in that receiver's clock. A receiver
    #: missing from it did not receive the frame.
    rx: Mapping[int, int]
    #: Receiver/peer address -> true distance at ``t``, m (synthetic traces only).
    truth: Mapping[int, float] | None = None
    #: Receiver address -> true time the receiver processed the frame (>= t); receivers
    #: not listed process it at ``t``.
    rx_t: Mapping[int, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "rx", _freeze(self.rx))
        if self.truth is not None:
            object.__setattr__(self, "truth", _freeze(self.truth))
        if self.rx_t is not None:
            object.__setattr__(self, "rx_t", _freeze(self.rx_t))

    def processed_at(self, addr: int) -> float:
        """When receiver ``addr`` processed this frame."""
        return self.t if self.rx_t is None else self.rx_t.get(addr, self.t)

    def __reduce__(self) -> tuple[type[TraceRecord], tuple[Any, ...]]:
        # mappingproxy cannot be pickled or deep-copied; rebuild from plain dicts.
        truth = None if self.truth is None else dict(self.truth)
        rx_t = None if self.rx_t is None else dict(self.rx_t)
        return (
            TraceRecord,
            (self.t, self.src, self.seq, self.tx_ts, dict(self.rx), truth, rx_t),
        )


def _check_addr(value: int, what: str) -> None:
    if not MIN_ADDRESS <= value <= MAX_ADDRESS:
        raise ValueError(f"{what}: address {value} outside {MIN_ADDRESS}..{MAX_ADDRESS}")


def _check_ts(value: int, what: str) -> None:
    if not 0 <= value <= TS_MASK:
        raise ValueError(f"{what}: timestamp {value} outside 0..2^40-1")


def check_record(rec: TraceRecord) -> None:
    """Raise ValueError (message starting with the field name) if ``rec`` breaks a range rule.

    Checks one record on its own; the ordering rules (``t`` non-decreasing, ``seq``
    increasing per sender) are checked by the readers and the writer.
    """
    if not math.isfinite(rec.t):
        raise ValueError(f"t: not finite ({rec.t!r})")
    _check_addr(rec.src, "src")
    if rec.seq < 1:
        raise ValueError(f"seq: {rec.seq} < 1")
    if rec.tx_ts is not None:
        _check_ts(rec.tx_ts, "tx_ts")
    for addr, ts in rec.rx.items():
        _check_addr(addr, "rx")
        if addr == rec.src:
            raise ValueError(f"rx: sender {addr} cannot receive its own frame")
        _check_ts(ts, f"rx[{addr}]")
    if rec.truth is not None:
        for addr, dist in rec.truth.items():
            _check_addr(addr, "truth")
            if addr == rec.src:
                raise ValueError(f"truth: distance of sender {addr} to itself")
            if not (math.isfinite(dist) and dist >= 0.0):
                raise ValueError(f"truth[{addr}]: distance {dist!r} is not finite and >= 0")
    if rec.rx_t is not None:
        for addr, when in rec.rx_t.items():
            if addr not in rec.rx:
                raise ValueError(f"rx_t[{addr}]: receiver not in rx")
            if not (math.isfinite(when) and when >= rec.t):
                raise ValueError(f"rx_t[{addr}]: {when!r} is not finite and >= t")


class _OrderCheck:
    """Trace-wide ordering rules: t non-decreasing, seq strictly increasing per sender."""

    __slots__ = ("last_seq", "last_t")

    def __init__(self) -> None:
        self.last_t = -math.inf
        self.last_seq: dict[int, int] = {}

    def check(self, rec: TraceRecord) -> None:
        if rec.t < self.last_t:
            raise ValueError(f"t: {rec.t!r} is before the previous record's {self.last_t!r}")
        prev = self.last_seq.get(rec.src)
        if prev is not None and rec.seq <= prev:
            raise ValueError(f"seq: {rec.seq} of node {rec.src} does not increase (was {prev})")
        self.last_t = rec.t
        self.last_seq[rec.src] = rec.seq


# --------------------------------------------------------------------------- JSON lines

_KEYS = frozenset({"t", "src", "seq", "tx_ts", "rx", "truth", "rx_t"})
_REQUIRED = ("t", "src", "seq", "tx_ts", "rx")
_ADDR_KEY = re.compile(r"[1-9][0-9]{0,2}")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a valid number")


def _as_int(value: Any, what: str) -> int:
    if type(value) is not int:  # bool is an int subclass, and 1.0 is not an integer here
        raise ValueError(f"{what}: expected an integer, got {value!r}")
    return value


def _as_float(value: Any, what: str) -> float:
    if type(value) is not int and type(value) is not float:
        raise ValueError(f"{what}: expected a number, got {value!r}")
    return float(value)


def _as_addr_map(value: Any, what: str) -> dict[int, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{what}: expected an object, got {value!r}")
    out: dict[int, Any] = {}
    for key, item in value.items():
        if not _ADDR_KEY.fullmatch(key):
            raise ValueError(f"{what}: key {key!r} is not a decimal address")
        out[int(key)] = item
    return out


def _parse_line(text: str | bytes) -> TraceRecord:
    return _record_from(_load_object(text))


def _load_object(text: str | bytes) -> dict[str, Any]:
    obj = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    if not isinstance(obj, dict):
        raise ValueError("expected a JSON object")
    return obj


def _record_from(obj: dict[str, Any]) -> TraceRecord:
    unknown = sorted(set(obj) - _KEYS)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown field")
    for key in _REQUIRED:
        if key not in obj:
            raise ValueError(f"{key}: missing")
    tx_raw = obj["tx_ts"]
    rx = {a: _as_int(v, f"rx[{a}]") for a, v in _as_addr_map(obj["rx"], "rx").items()}
    truth_raw = obj.get("truth")
    truth = (
        None
        if truth_raw is None
        else {a: _as_float(v, f"truth[{a}]") for a, v in _as_addr_map(truth_raw, "truth").items()}
    )
    rx_t_raw = obj.get("rx_t")
    rx_t = (
        None
        if rx_t_raw is None
        else {a: _as_float(v, f"rx_t[{a}]") for a, v in _as_addr_map(rx_t_raw, "rx_t").items()}
    )
    rec = TraceRecord(
        t=_as_float(obj["t"], "t"),
        src=_as_int(obj["src"], "src"),
        seq=_as_int(obj["seq"], "seq"),
        tx_ts=None if tx_raw is None else _as_int(tx_raw, "tx_ts"),
        rx=rx,
        truth=truth,
        rx_t=rx_t,
    )
    check_record(rec)
    return rec


def _iter_jsonl(stream: IO[str]) -> Iterator[TraceRecord]:
    order = _OrderCheck()
    for lineno, text in enumerate(stream, start=1):
        if not text.strip():
            continue  # tolerate blank lines (e.g. an editor's final empty line)
        _check_text(text, lineno, "UTF-8")
        try:
            rec = _parse_line(text)
            order.check(rec)
        except ValueError as exc:  # json.JSONDecodeError is a ValueError too
            raise TraceError(lineno, str(exc)) from exc
        yield rec


def read_jsonl(source: str | os.PathLike[str] | IO[str]) -> Iterator[TraceRecord]:
    """Stream the records of a JSON-lines trace, validating every line strictly.

    Raises :class:`TraceError` naming the line and the field at the first violation
    (records before it have already been yielded). A path is opened lazily and closed
    when the iterator is exhausted.
    """
    if isinstance(source, str | os.PathLike):
        path = Path(source)

        def from_path() -> Iterator[TraceRecord]:
            with path.open(encoding="utf-8", errors="surrogateescape") as stream:
                yield from _iter_jsonl(stream)

        return from_path()
    return _iter_jsonl(source)


def _format_record(rec: TraceRecord) -> str:
    rx = ",".join(f'"{a}":{ts}' for a, ts in sorted(rec.rx.items()))
    tx = "null" if rec.tx_ts is None else str(rec.tx_ts)
    line = f'{{"t":{rec.t!r},"src":{rec.src},"seq":{rec.seq},"tx_ts":{tx},"rx":{{{rx}}}'
    if rec.truth is not None:
        truth = ",".join(f'"{a}":{float(d)!r}' for a, d in sorted(rec.truth.items()))
        line += f',"truth":{{{truth}}}'
    if rec.rx_t is not None:
        rx_t = ",".join(f'"{a}":{float(w)!r}' for a, w in sorted(rec.rx_t.items()))
        line += f',"rx_t":{{{rx_t}}}'
    return line + "}\n"


def write_jsonl(records: Iterable[TraceRecord], dest: str | os.PathLike[str] | TextIO) -> int:
    """Write records as JSON lines; returns the number written.

    Output is deterministic (fixed key order, addresses in numeric order, compact
    separators, floats as ``repr``), so identical traces give identical bytes.
    Raises ValueError for a record :func:`read_jsonl` would reject.
    """
    if isinstance(dest, str | os.PathLike):
        with Path(dest).open("w", encoding="utf-8", newline="\n") as stream:
            return write_jsonl(records, stream)
    order = _OrderCheck()
    count = 0
    for rec in records:
        try:
            check_record(rec)
            order.check(rec)
        except ValueError as exc:
            raise ValueError(f"record {count}: {exc}") from exc
        dest.write(_format_record(rec))
        count += 1
    return count


# --------------------------------------------------------------------------- sniffer CSV

_BASE_COLUMNS = ("system_time", "src_addr", "msg_seq", "msg_len", "filter")
_TX_COLUMN = re.compile(r"Tx(\d+)_(time|seq)")
_RX_COLUMN = re.compile(r"Rx(\d+)_(addr|time|seq)")
#: The firmware's sequence numbers are uint16 on the air (and in the log).
_SEQ_BITS = 16
_SEQ_WRAP = 1 << _SEQ_BITS
#: Address / sequence number 0 marks an unused TX-pool entry or body unit.
_NULL = 0


@dataclass(slots=True)
class _Layout:
    """Column indices of one sniffer log, from its header."""

    ncols: int
    base: dict[str, int]
    tx: list[tuple[int, int]]  # (time column, seq column), pool order
    rx: list[tuple[int, int, int]]  # (addr column, time column, seq column), unit order


def _split(line: str) -> list[str]:
    fields = line.rstrip("\r\n").split(",")
    if fields and fields[-1] == "":
        fields.pop()  # the sniffer ends every line, header included, with a comma
    return fields


def _parse_header(line: str) -> _Layout:
    names = _split(line)
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in index:
            raise TraceError(1, f"{name}: duplicate column")
        index[name] = i
    for name in _BASE_COLUMNS:
        if name not in index:
            raise TraceError(1, f"{name}: missing column")
    tx_groups: dict[int, dict[str, int]] = {}
    rx_groups: dict[int, dict[str, int]] = {}
    for name, i in index.items():
        if m := _TX_COLUMN.fullmatch(name):
            tx_groups.setdefault(int(m[1]), {})[m[2]] = i
        elif m := _RX_COLUMN.fullmatch(name):
            rx_groups.setdefault(int(m[1]), {})[m[2]] = i
        # any other column is ignored: only the ranging fields matter here
    for n, group in sorted(tx_groups.items()):
        for part in ("time", "seq"):
            if part not in group:
                raise TraceError(1, f"Tx{n}_{part}: missing column")
    for n, group in sorted(rx_groups.items()):
        for part in ("addr", "time", "seq"):
            if part not in group:
                raise TraceError(1, f"Rx{n}_{part}: missing column")
    return _Layout(
        ncols=len(names),
        base={name: index[name] for name in _BASE_COLUMNS},
        tx=[(g["time"], g["seq"]) for _, g in sorted(tx_groups.items())],
        rx=[(g["addr"], g["time"], g["seq"]) for _, g in sorted(rx_groups.items())],
    )


class _Row:
    """Field access with line-aware errors for one CSV row."""

    __slots__ = ("fields", "lineno")

    def __init__(self, fields: list[str], lineno: int) -> None:
        self.fields = fields
        self.lineno = lineno

    def num(self, col: int, name: str) -> int:
        text = self.fields[col]
        if not (text.isascii() and text.isdigit()):
            raise TraceError(self.lineno, f"{name}: not a non-negative integer: {text!r}")
        return int(text)

    def stamp(self, col: int, name: str) -> int:
        value = self.num(col, name)
        if value > TS_MASK:
            raise TraceError(self.lineno, f"{name}: timestamp {value} >= 2^40")
        return value

    def seq16(self, col: int, name: str) -> int:
        value = self.num(col, name)
        if value >= _SEQ_WRAP:
            raise TraceError(self.lineno, f"{name}: {value} is not a uint16")
        return value


@dataclass(slots=True)
class _Pending:
    t: float
    src: int
    seq: int
    tx_ts: int | None = None
    rx: dict[int, int] = field(default_factory=dict)


def read_sniffer_csv(path: str | os.PathLike[str]) -> list[TraceRecord]:
    """Reconstruct the delivery trace from an AdHocUWB sniffer log.

    Every sniffed message (src, seq) becomes one record, in file order:

    * ``t`` = ``system_time`` / 1000 (host ms at USB arrival, so a few ms late);
    * ``tx_ts`` = the TX time that a later message of the same sender carries for
      that seq in its TX pool, None if no later message does (the last ones);
    * ``rx[B]`` = the RX time from B's first later message whose body unit names
      (src, seq). A node missing from ``rx`` either lost the frame or never reported
      it afterwards (at the end of the log the two cannot be told apart);
    * ``truth`` = None.

    Any number of ``Tx<i>`` and ``Rx<i>`` column groups is accepted. A pool entry or
    body unit with seq (or address) 0 is an empty slot. Sequence numbers are uint16
    in the log; they are unwrapped per sender, so records carry increasing seqs even
    across a 65535 -> 0 wrap. Raises :class:`TraceError` for a malformed row, time
    going backwards, a repeated message, or TX-pool copies that disagree.
    """
    with Path(path).open(encoding="ascii", errors="surrogateescape", newline="") as stream:
        lines = iter(stream)
        header = next(lines, None)
        if header is None or not header.strip():
            raise TraceError(1, "missing header")
        _check_text(header, 1, "ASCII")
        layout = _parse_header(header)
        pending: list[_Pending] = []
        by_key: dict[tuple[int, int], _Pending] = {}
        latest_seq: dict[int, int] = {}  # sender -> full seq of its latest sniffed message
        last_ms = -1
        base = layout.base
        for lineno, line in enumerate(lines, start=2):
            if not line.strip():
                continue
            _check_text(line, lineno, "ASCII")
            fields = _split(line)
            if len(fields) != layout.ncols:
                raise TraceError(
                    lineno, f"expected {layout.ncols} fields, got {len(fields)}: {line!r}"
                )

            row = _Row(fields, lineno)
            num, stamp, seq16 = row.num, row.stamp, row.seq16

            system_ms = num(base["system_time"], "system_time")
            src = num(base["src_addr"], "src_addr")
            raw_seq = seq16(base["msg_seq"], "msg_seq")
            num(base["msg_len"], "msg_len")
            num(base["filter"], "filter")
            if not MIN_ADDRESS <= src <= MAX_ADDRESS:
                raise TraceError(lineno, f"src_addr: {src} outside {MIN_ADDRESS}..{MAX_ADDRESS}")
            if system_ms < last_ms:
                raise TraceError(lineno, f"system_time: {system_ms} is before {last_ms}")
            last_ms = system_ms

            prev = latest_seq.get(src)
            if prev is None:
                seq = raw_seq if raw_seq >= 1 else _SEQ_WRAP
            else:
                step = (raw_seq - prev) % _SEQ_WRAP
                if step == 0:
                    raise TraceError(lineno, f"msg_seq: message ({src}, {raw_seq}) repeated")
                seq = prev + step

            for i, (time_col, seq_col) in enumerate(layout.tx):
                pool_seq = seq16(seq_col, f"Tx{i}_seq")
                tx_time = stamp(time_col, f"Tx{i}_time")
                if pool_seq == _NULL:
                    continue
                # A message carries TX times of earlier messages only.
                target = by_key.get((src, unwrap_seq(pool_seq, seq - 1, _SEQ_BITS)))
                if target is None:
                    continue
                if target.tx_ts is None:
                    target.tx_ts = tx_time
                elif target.tx_ts != tx_time:
                    raise TraceError(
                        lineno,
                        f"Tx{i}_time: {tx_time} for ({src}, {target.seq}) contradicts the "
                        f"earlier copy {target.tx_ts}",
                    )

            for i, (addr_col, time_col, seq_col) in enumerate(layout.rx):
                addr = num(addr_col, f"Rx{i}_addr")
                rx_time = stamp(time_col, f"Rx{i}_time")
                unit_seq = seq16(seq_col, f"Rx{i}_seq")
                if addr == _NULL or unit_seq == _NULL:
                    continue
                if not MIN_ADDRESS <= addr <= MAX_ADDRESS:
                    raise TraceError(
                        lineno, f"Rx{i}_addr: {addr} outside {MIN_ADDRESS}..{MAX_ADDRESS}"
                    )
                if addr == src:
                    raise TraceError(lineno, f"Rx{i}_addr: node {src} reports its own message")
                reference = latest_seq.get(addr)
                if reference is None:
                    continue  # names a message sent before the log starts
                target = by_key.get((addr, unwrap_seq(unit_seq, reference, _SEQ_BITS)))
                if target is not None:
                    target.rx.setdefault(src, rx_time)  # first report wins

            item = _Pending(t=system_ms / 1000.0, src=src, seq=seq)
            pending.append(item)
            by_key[(src, seq)] = item
            latest_seq[src] = seq

    return [TraceRecord(p.t, p.src, p.seq, p.tx_ts, p.rx, None) for p in pending]


# --------------------------------------------------------------------------- MCAP

#: Schema name of a recording's frames channel (``swarmd record --frames``).
MCAP_FRAME_SCHEMA = "swarmd.frame"
#: Schema name of the world's truth channel in a recording.
MCAP_TRUTH_SCHEMA = "swarmd.truth"


_Positions = dict[int, tuple[float, ...]]


def _truth_sample(data: bytes) -> tuple[float, _Positions]:
    obj = json.loads(data)
    positions = {int(a): tuple(float(x) for x in p) for a, p in obj["positions"].items()}
    return float(obj["t"]), positions


def positions_at(
    truth: list[tuple[float, _Positions]], times: list[float], t: float
) -> _Positions | None:
    """Every node's position at ``t``, linear between the two truth samples around it.

    ``truth`` is sorted by time and ``times`` holds its times; before the first and
    after the last sample the nearest one holds.
    """
    if not truth:
        return None
    i = bisect.bisect_right(times, t)
    if i == 0 or i == len(truth):
        return truth[max(0, i - 1)][1]
    (t0, p0), (t1, p1) = truth[i - 1], truth[i]
    w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    return {
        a: tuple(u + w * (v - u) for u, v in zip(p0[a], p1[a], strict=True))
        for a in p0.keys() & p1.keys()
    }


_MCAP_MAGIC = b"\x89MCAP0\r\n"


def iter_mcap(path: str | os.PathLike[str]) -> Iterator[tuple[str, str, bytes]]:
    """(schema name, topic, data) of every message of an MCAP file, in file order.

    A file that is not a complete MCAP file (a recorder killed with SIGKILL leaves
    one without its summary) raises :class:`TraceError`; a missing file ``OSError``.
    """
    import struct

    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with Path(path).open("rb") as stream:
        if stream.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise TraceError(0, "not an MCAP file", unit="file")
        stream.seek(0)
        try:
            for schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
                yield "" if schema is None else schema.name, channel.topic, message.data
        except (McapError, struct.error, EOFError, OSError) as exc:
            raise TraceError(0, f"not a complete MCAP file: {exc}", unit="file") from exc


def read_mcap(path: str | os.PathLike[str]) -> list[TraceRecord]:
    """The delivery trace of a ``swarmd record --frames`` recording.

    Each message of the frames channel is one JSON-lines trace record plus a
    ``frame`` field (the frame's bytes, base64) that replay does not need: each node
    builds its own messages. ``truth`` comes from the recording's world truth,
    interpolated to each transmission's ``t``. Records are sorted by ``t`` (the
    recorder estimates it per transmission, so arrival order may differ by
    microseconds). Raises :class:`TraceError` naming the frames message, and for a
    recording without frames.
    """
    rows: list[TraceRecord] = []
    truth: list[tuple[float, _Positions]] = []
    for name, _, data in iter_mcap(path):
        if name == MCAP_TRUTH_SCHEMA:
            try:
                truth.append(_truth_sample(data))
            except (ValueError, KeyError, TypeError) as exc:
                raise TraceError(len(truth) + 1, f"bad truth: {exc!r}",
                                 unit="truth message") from exc  # fmt: skip
        elif name == MCAP_FRAME_SCHEMA:
            try:
                obj = _load_object(data)
                if not isinstance(obj.pop("frame", None), str):
                    raise ValueError("frame: missing or not a base64 string")
                rows.append(_record_from(obj))
            except ValueError as exc:
                raise TraceError(len(rows) + 1, str(exc), unit="frames message") from exc
    if not rows:
        raise TraceError(0, "no frames channel: record with 'swarmd record --frames'", unit="file")
    truth.sort(key=lambda item: item[0])
    times = [t for t, _ in truth]
    rows.sort(key=lambda rec: rec.t)
    order = _OrderCheck()
    out = []
    for index, rec in enumerate(rows, start=1):
        try:
            order.check(rec)
        except ValueError as exc:
            raise TraceError(index, f"{exc} (did the node restart?)", unit="frames record") from exc
        positions = positions_at(truth, times, rec.t)
        if positions is not None and rec.src in positions:
            here = positions[rec.src]
            distances = {a: math.dist(here, p) for a, p in positions.items() if a != rec.src}
            rec = TraceRecord(rec.t, rec.src, rec.seq, rec.tx_ts, rec.rx, distances, rec.rx_t)
        out.append(rec)
    return out


def load_trace(path: str | os.PathLike[str], fmt: str) -> list[TraceRecord]:
    """Read a whole trace in one of :data:`FORMATS`.

    A :class:`TraceError` in a file that looks like another format says which.
    """
    try:
        if fmt == "jsonl":
            return list(read_jsonl(path))
        if fmt == "sniffer-csv":
            return read_sniffer_csv(path)
        if fmt == "mcap":
            return read_mcap(path)
    except TraceError as exc:
        looks = _guess_format(path)
        if looks is None or looks == fmt:
            raise
        hint = f"{exc.message} ({_FORMAT_NAMES[looks]}: --format {looks}?)"
        raise TraceError(exc.line, hint, unit=exc.unit) from exc
    raise ValueError(f"unknown trace format {fmt!r}; expected one of {', '.join(FORMATS)}")


_FORMAT_NAMES = {"jsonl": "a JSON-lines trace", "sniffer-csv": "a sniffer CSV",
                 "mcap": "an MCAP file"}  # fmt: skip


def _guess_format(path: str | os.PathLike[str]) -> str | None:
    """The format a trace file's first bytes look like, None if none of :data:`FORMATS`."""
    try:
        with Path(path).open("rb") as stream:
            head = stream.read(4096)
    except OSError:
        return None
    if head.startswith(_MCAP_MAGIC):
        return "mcap"
    first = head.split(b"\n", 1)[0].decode("ascii", "replace")
    if first.lstrip().startswith("{"):
        return "jsonl"
    try:
        _parse_header(first)
    except TraceError:
        return None
    return "sniffer-csv"
