"""Delivery-trace model, JSON-lines reader/writer and the sniffer-CSV reconstruction."""

from __future__ import annotations

import copy
import io
import json
import pickle
from pathlib import Path

import pytest

from swarmd.trace import (
    TraceError,
    TraceRecord,
    load_trace,
    read_jsonl,
    read_sniffer_csv,
    write_jsonl,
)


def _repo_root() -> Path:
    for parent in Path(__file__).resolve().parents:
        if (parent / "pyproject.toml").is_file():
            return parent
    raise RuntimeError("repository root (pyproject.toml) not found")


REAL_DIR = _repo_root().parent / "shared" / "data" / "real_dw3000"
REAL_CSV = REAL_DIR / "raw_sensor_data.part.csv"
needs_real = pytest.mark.skipif(
    not REAL_CSV.is_file(), reason=f"real DW3000 fixture not found at {REAL_CSV}"
)
WRAP = 1 << 40


# --------------------------------------------------------------------------- real trace


@pytest.fixture(scope="module")
def real() -> list[TraceRecord]:
    if not REAL_CSV.is_file():
        pytest.skip(f"real DW3000 fixture not found at {REAL_CSV}")
    return read_sniffer_csv(REAL_CSV)


@pytest.fixture(scope="module")
def real_by_key(real: list[TraceRecord]) -> dict[tuple[int, int], TraceRecord]:
    return {(r.src, r.seq): r for r in real}


@needs_real
def test_real_counts_and_order(real: list[TraceRecord]) -> None:
    assert len(real) == 672
    assert [r.t for r in real] == sorted(r.t for r in real)
    assert real[0].t == pytest.approx(1409.177) and real[-1].t == pytest.approx(1425.942)
    for node, first, last in ((3, 16791, 17126), (2, 590, 925)):
        seqs = [r.seq for r in real if r.src == node]
        assert seqs == list(range(first, last + 1))
    assert all(r.truth is None for r in real)


@needs_real
def test_real_readme_example(real_by_key: dict[tuple[int, int], TraceRecord]) -> None:
    msg = real_by_key[(3, 16792)]
    assert msg.t == pytest.approx(1409.227)
    assert msg.tx_ts == 998044183041
    assert dict(msg.rx) == {2: 935909623232}


@needs_real
def test_real_wraps(real_by_key: dict[tuple[int, int], TraceRecord]) -> None:
    assert real_by_key[(3, 16823)].tx_ts == 1097029420033
    assert real_by_key[(3, 16824)].tx_ts == 645370369
    assert real_by_key[(2, 641)].tx_ts == 1096875136001
    assert real_by_key[(2, 642)].tx_ts == 622308865
    # Intervals stay ~50 ms across the wrap when taken mod 2^40.
    for node, seq in ((3, 16823), (2, 641)):
        a, b = real_by_key[(node, seq)].tx_ts, real_by_key[(node, seq + 1)].tx_ts
        assert a is not None and b is not None
        assert 0.045 < ((b - a) % WRAP) / 63_897_600_000 < 0.055


@needs_real
def test_real_unknowable_tail(real: list[TraceRecord]) -> None:
    unknown_tx = [(r.src, r.seq) for r in real if r.tx_ts is None]
    assert unknown_tx == [(3, 17126), (2, 925)]  # the last message of each sender
    # Nobody reported node 2's last message: it looks lost, but it is just unknown.
    assert [(r.src, r.seq) for r in real if not r.rx] == [(2, 925)]
    others = [r for r in real if r.rx]
    assert all(set(r.rx) == {5 - r.src} for r in others)


@needs_real
def test_real_tx_stamps_match_pool_copies() -> None:
    # Independent check against the raw Tx1 column: Tx1 of seq s+2 is the TX of s.
    lines = REAL_CSV.read_text().splitlines()[1:]
    rows = [line.split(",") for line in lines]
    by_key = {(r.src, r.seq): r for r in read_sniffer_csv(REAL_CSV)}
    checked = 0
    for f in rows:
        src, tx1, tx1_seq = int(f[1]), int(f[7]), int(f[8])
        if (src, tx1_seq) in by_key:
            assert by_key[(src, tx1_seq)].tx_ts == tx1
            checked += 1
    assert checked == 672 - 4


@needs_real
def test_real_roundtrip_jsonl(real: list[TraceRecord], tmp_path: Path) -> None:
    path = tmp_path / "real.jsonl"
    assert write_jsonl(real, path) == 672
    assert load_trace(path, "jsonl") == real
    assert load_trace(REAL_CSV, "sniffer-csv") == real
    first = json.loads(path.read_text().splitlines()[0])
    assert first == {"t": 1409.177, "src": 3, "seq": 16791, "tx_ts": 994785803265,
                     "rx": {"2": 932651253318}}  # fmt: skip
    last = json.loads(path.read_text().splitlines()[-1])
    assert last["tx_ts"] is None and last["rx"] == {}


# --------------------------------------------------------------------------- record model


def test_record_mappings_are_frozen_copies() -> None:
    rx = {3: 20, 2: 10}
    rec = TraceRecord(t=0.5, src=1, seq=1, tx_ts=5, rx=rx, truth={3: 1.0, 2: 2.0})
    rx[4] = 99
    assert dict(rec.rx) == {2: 10, 3: 20}
    assert list(rec.rx) == [2, 3]  # sorted by address
    assert rec.truth is not None and list(rec.truth) == [2, 3]
    with pytest.raises(TypeError):
        rec.rx[5] = 1  # type: ignore[index]
    assert rec == TraceRecord(0.5, 1, 1, 5, {2: 10, 3: 20}, {2: 2.0, 3: 1.0})
    assert pickle.loads(pickle.dumps(rec)) == rec
    assert copy.deepcopy(rec) == rec
    bare = TraceRecord(0.5, 1, 1, None, {})
    assert bare.truth is None and copy.deepcopy(bare) == bare


# --------------------------------------------------------------------------- JSON lines


def _sample() -> list[TraceRecord]:
    return [
        TraceRecord(0.0, 1, 1, 0, {2: 5, 10: (1 << 40) - 1}, {2: 1.25, 10: 0.1}),
        TraceRecord(0.1, 2, 7, 123, {}, None),
        TraceRecord(0.1, 1, 2, None, {2: 77}, {2: 1.0 / 3.0}),
    ]


def test_jsonl_roundtrip_and_determinism() -> None:
    out = io.StringIO()
    assert write_jsonl(_sample(), out) == 3
    text = out.getvalue()
    assert text.splitlines()[0] == (
        '{"t":0.0,"src":1,"seq":1,"tx_ts":0,"rx":{"2":5,"10":1099511627775},'
        '"truth":{"2":1.25,"10":0.1}}'
    )
    assert '"tx_ts":null' in text.splitlines()[2]
    assert list(read_jsonl(io.StringIO(text))) == _sample()
    again = io.StringIO()
    write_jsonl(list(read_jsonl(io.StringIO(text))), again)
    assert again.getvalue() == text
    assert repr(1.0 / 3.0) in text  # floats round-trip exactly


def test_jsonl_tolerates_blank_lines_and_missing_truth() -> None:
    text = '\n{"t":1,"src":1,"seq":1,"tx_ts":3,"rx":{}}\n\n'
    (rec,) = read_jsonl(io.StringIO(text))
    assert rec.t == 1.0 and isinstance(rec.t, float) and rec.truth is None


GOOD = {"t": 1.0, "src": 1, "seq": 2, "tx_ts": 3, "rx": {"2": 4}, "truth": {"2": 1.5}}


def _with(**changes: object) -> str:
    obj = {**GOOD, **changes}
    return json.dumps({k: v for k, v in obj.items() if v is not _DROP})


_DROP = object()


@pytest.mark.parametrize(
    ("line", "field"),
    [
        (_with(src=0), "src"),
        (_with(src=255), "src"),
        (_with(src=True), "src"),
        (_with(src="1"), "src"),
        (_with(seq=0), "seq"),
        (_with(seq=1.0), "seq"),
        (_with(tx_ts=1 << 40), "tx_ts"),
        (_with(tx_ts=-1), "tx_ts"),
        (_with(tx_ts=3.0), "tx_ts"),
        (_with(t="1.0"), "t"),
        (_with(t=_DROP), "t"),
        (_with(rx=_DROP), "rx"),
        (_with(tx_ts=_DROP), "tx_ts"),
        (_with(extra=1), "extra"),
        (_with(rx={"02": 4}), "rx"),
        (_with(rx={"x": 4}), "rx"),
        (_with(rx={" 2": 4}), "rx"),
        (_with(rx={"255": 4}), "rx"),
        (_with(rx={"1": 4}), "rx"),  # the sender itself
        (_with(rx={"2": 1 << 40}), "rx[2]"),
        (_with(rx={"2": None}), "rx[2]"),
        (_with(rx=[4]), "rx"),
        (_with(truth={"2": -1.0}), "truth[2]"),
        (_with(truth={"2": "1"}), "truth[2]"),
        (_with(truth={"0": 1.0}), "truth"),
        ('{"t": NaN, "src": 1, "seq": 2, "tx_ts": 3, "rx": {}}', "NaN"),
        ('{"t": 1.0, "src": 1, "src": 1, "seq": 2, "tx_ts": 3, "rx": {}}', "src"),
        ("[1, 2]", "object"),
        ("{", "line 2"),
    ],
)
def test_jsonl_rejects(line: str, field: str) -> None:
    text = json.dumps({**GOOD, "t": 0.5, "seq": 1}) + "\n" + line + "\n"
    it = read_jsonl(io.StringIO(text))
    assert next(it).seq == 1
    with pytest.raises(TraceError) as err:
        next(it)
    assert err.value.line == 2
    assert field in str(err.value)


@pytest.mark.parametrize(
    ("second", "field"),
    [
        ({**GOOD, "t": 0.25}, "t:"),  # time goes backwards
        ({**GOOD, "seq": 1}, "seq:"),  # same sender, seq does not increase
    ],
)
def test_jsonl_ordering_rules(second: dict[str, object], field: str) -> None:
    text = json.dumps({**GOOD, "t": 0.5, "seq": 1}) + "\n" + json.dumps(second) + "\n"
    with pytest.raises(TraceError, match=f"line 2: {field}"):
        list(read_jsonl(io.StringIO(text)))


def test_write_rejects_invalid_records() -> None:
    with pytest.raises(ValueError, match="src"):
        write_jsonl([TraceRecord(0.0, 0, 1, 1, {}, None)], io.StringIO())
    with pytest.raises(ValueError, match="t:"):
        write_jsonl([TraceRecord(1.0, 1, 1, 1, {}), TraceRecord(0.5, 2, 1, 1, {})], io.StringIO())


# --------------------------------------------------------------------------- sniffer CSV


HEADER3 = (
    "system_time,src_addr,msg_seq,msg_len,filter,Tx0_time,Tx0_seq,Tx1_time,Tx1_seq,"
    "Rx0_addr,Rx0_time,Rx0_seq,Rx1_addr,Rx1_time,Rx1_seq,"
)


def _csv(tmp_path: Path, header: str, rows: list[str]) -> Path:
    path = tmp_path / "sniff.csv"
    path.write_text("\n".join([header, *rows]) + "\n", encoding="ascii")
    return path


def test_sniffer_three_nodes_two_units(tmp_path: Path) -> None:
    # Nodes 1, 2, 5. Empty slots have addr 0 / seq 0. The last row has no trailing comma.
    rows = [
        "1000,1,10,54,0,0,0,0,0,0,0,0,0,0,0,",
        "1010,2,20,54,0,0,0,0,0,1,111,10,0,0,0,",
        "1020,5,30,54,0,0,0,0,0,2,222,20,1,333,10,",
        "1030,1,11,54,0,1000,10,0,0,2,444,20,5,555,30,",
        "1040,2,21,54,0,2000,20,0,0,1,666,11,5,777,30,",
        "1050,1,12,54,0,1100,11,1000,10,2,888,21,5,555,30",
    ]
    recs = read_sniffer_csv(_csv(tmp_path, HEADER3, rows))
    got = {(r.src, r.seq): (r.t, r.tx_ts, dict(r.rx)) for r in recs}
    assert [(r.src, r.seq) for r in recs] == [(1, 10), (2, 20), (5, 30), (1, 11), (2, 21), (1, 12)]
    assert got[(1, 10)] == (1.0, 1000, {2: 111, 5: 333})
    assert got[(2, 20)] == (1.01, 2000, {5: 222, 1: 444})
    assert got[(5, 30)] == (1.02, None, {1: 555, 2: 777})
    assert got[(1, 11)] == (1.03, 1100, {2: 666})
    assert got[(2, 21)][1:] == (None, {1: 888})
    assert got[(1, 12)][1:] == (None, {})


def test_sniffer_seq_wrap_is_unwrapped(tmp_path: Path) -> None:
    header = (
        "system_time,src_addr,msg_seq,msg_len,filter,Tx0_time,Tx0_seq,Rx0_addr,Rx0_time,Rx0_seq,"
    )
    rows = [
        "1,1,65535,46,0,0,65534,0,0,0,",
        "2,2,7,46,0,0,6,1,50,65535,",
        "3,1,0,46,0,900,65535,2,60,7,",
        "4,2,8,46,0,901,7,1,70,0,",  # seq 0 in a body unit means "empty"
        "5,1,1,46,0,902,0,2,80,8,",  # seq 0 in a TX pool means "empty"
    ]
    recs = read_sniffer_csv(_csv(tmp_path, header, rows))
    by_key = {(r.src, r.seq): r for r in recs}
    assert sorted(by_key) == [(1, 65535), (1, 65536), (1, 65537), (2, 7), (2, 8)]
    assert by_key[(1, 65535)].tx_ts == 900 and dict(by_key[(1, 65535)].rx) == {2: 50}
    assert by_key[(1, 65536)].tx_ts is None  # its pool slot was empty
    assert dict(by_key[(1, 65536)].rx) == {}
    assert by_key[(2, 7)].tx_ts == 901 and dict(by_key[(2, 7)].rx) == {1: 60}
    assert dict(by_key[(2, 8)].rx) == {1: 80}


BASE_ROW = "1000,1,10,46,0,0,0,0,0,2,5,3,0,0,0,"


@pytest.mark.parametrize(
    ("rows", "line", "field"),
    [
        (["1000,1,10,46,0,0,0,0,0,2,5,3,0,0,"], 2, "fields"),
        (["1000,1,10,46,0,0,0,0,0,2,5,3,0,0,0,0,"], 2, "fields"),
        (["1000"], 2, "fields"),
        (["1000,1,x,46,0,0,0,0,0,2,5,3,0,0,0,"], 2, "msg_seq"),
        (["1000,1,-1,46,0,0,0,0,0,2,5,3,0,0,0,"], 2, "msg_seq"),
        (["1000,1,70000,46,0,0,0,0,0,2,5,3,0,0,0,"], 2, "msg_seq"),
        (["1000,0,10,46,0,0,0,0,0,2,5,3,0,0,0,"], 2, "src_addr"),
        (["1000,1,10,46,0,1099511627776,9,0,0,2,5,3,0,0,0,"], 2, "Tx0_time"),
        (["1000,1,10,46,0,0,0,0,0,2,5,3,0,0,0,", BASE_ROW], 3, "msg_seq"),
        (["1000,1,10,46,0,0,0,0,0,255,5,3,0,0,0,"], 2, "Rx0_addr"),
        (["1000,1,10,46,0,0,0,0,0,1,5,3,0,0,0,"], 2, "Rx0_addr"),
        ([BASE_ROW, "999,2,3,46,0,0,0,0,0,1,5,10,0,0,0,"], 3, "system_time"),
        (
            [
                BASE_ROW,
                "1010,1,11,46,0,500,10,0,0,2,5,3,0,0,0,",
                "1020,1,12,46,0,600,11,501,10,2,5,3,0,0,0,",
            ],
            4,
            "Tx1_time",
        ),
    ],
)
def test_sniffer_rejects(tmp_path: Path, rows: list[str], line: int, field: str) -> None:
    with pytest.raises(TraceError) as err:
        read_sniffer_csv(_csv(tmp_path, HEADER3, rows))
    assert err.value.line == line
    assert field in str(err.value)


@pytest.mark.parametrize(
    ("header", "field"),
    [
        ("system_time,src_addr,msg_seq,msg_len,Tx0_time,Tx0_seq,", "filter"),
        ("system_time,src_addr,msg_seq,msg_len,filter,Tx0_time,", "Tx0_seq"),
        ("system_time,src_addr,msg_seq,msg_len,filter,Rx0_addr,Rx0_seq,", "Rx0_time"),
        ("system_time,src_addr,msg_seq,msg_len,filter,filter,", "filter"),
    ],
)
def test_sniffer_rejects_bad_header(tmp_path: Path, header: str, field: str) -> None:
    with pytest.raises(TraceError, match=f"line 1: {field}"):
        read_sniffer_csv(_csv(tmp_path, header, []))


def test_sniffer_accepts_crlf_and_extra_columns(tmp_path: Path) -> None:
    path = tmp_path / "crlf.csv"
    path.write_bytes(
        b"system_time,src_addr,msg_seq,msg_len,filter,Tx0_time,Tx0_seq,velocity,\r\n"
        b"1000,1,10,38,0,0,0,12,\r\n1050,1,11,38,0,42,10,13,\r\n"
    )
    recs = read_sniffer_csv(path)
    assert [(r.seq, r.tx_ts, dict(r.rx)) for r in recs] == [(10, 42, {}), (11, None, {})]


def test_load_trace_rejects_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown trace format"):
        load_trace(tmp_path / "x", "csv")


def test_a_byte_that_is_not_text_is_a_trace_error_naming_its_line(tmp_path: Path) -> None:
    jsonl = tmp_path / "t.jsonl"
    jsonl.write_bytes(json.dumps({**GOOD, "t": 0.5}).encode() + b'\n{"t": 1.0\xff}\n')
    with pytest.raises(TraceError, match=r"^line 2: not UTF-8 text: byte 0xff at column 10$"):
        load_trace(jsonl, "jsonl")
    csv = tmp_path / "sniff.csv"
    csv.write_bytes((HEADER3 + "\n" + BASE_ROW + "\n").encode() + "1010,\u00e9\n".encode())
    with pytest.raises(TraceError, match=r"^line 3: not ASCII text: byte 0xc3 at column 6$"):
        load_trace(csv, "sniffer-csv")


@pytest.mark.parametrize(
    ("content", "fmt", "hint"),
    [
        (b"\x89MCAP0\r\n\x00\x01 rest of a recording", "jsonl", "(an MCAP file: --format mcap?)"),
        (b"\x89MCAP0\r\n\x00\x01", "sniffer-csv", "(an MCAP file: --format mcap?)"),
        ((HEADER3 + "\n" + BASE_ROW + "\n").encode(), "jsonl",
         "line 1: Expecting value: line 1 column 1 (char 0) "
         "(a sniffer CSV: --format sniffer-csv?)"),
        (json.dumps(GOOD).encode() + b"\n", "sniffer-csv", "(a JSON-lines trace: --format jsonl?)"),
        (json.dumps(GOOD).encode() + b"\n", "mcap", "(a JSON-lines trace: --format jsonl?)"),
    ],
)  # fmt: skip
def test_a_trace_in_another_format_says_which(
    tmp_path: Path, content: bytes, fmt: str, hint: str
) -> None:
    path = tmp_path / "trace"
    path.write_bytes(content)
    with pytest.raises(TraceError) as err:
        load_trace(path, fmt)
    assert str(err.value).endswith(hint)


def test_an_error_about_a_whole_file_has_no_position(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    path.write_bytes(b"not a recording at all")
    with pytest.raises(TraceError) as err:
        load_trace(path, "mcap")
    assert str(err.value) == "not an MCAP file"
