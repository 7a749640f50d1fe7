"""Key files and the persistent frame counter."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from swarmd.keys import CounterStore, HeardCounters, KeyFileError, load_keyring, new_key_entry
from swarmd.mac import wire
from swarmd.mac.auth import AuthError, Verifier, seal
from swarmd.mac.message import RangingMessage


def test_generated_key_file_loads_and_seals(tmp_path: Path) -> None:
    path = tmp_path / "swarm.keys"
    path.write_text(new_key_entry(1) + "\n" + new_key_entry(2, not_before=2e9, days=30))
    keys = load_keyring(path, "alpha")
    assert keys.sending_key(1.9e9).key_id == 1
    assert keys.sending_key(2e9 + 60).key_id == 2
    entry = tomllib.loads(new_key_entry(7, not_before=2e9, days=1))["key"][0]
    assert len(bytes.fromhex(entry["secret"])) == 32
    assert entry["not_after"].timestamp() - entry["not_before"].timestamp() == 86400
    frame = wire.encode(RangingMessage(4, 9))
    assert Verifier(keys).open(seal(frame, keys, 1.9e9), 1.9e9) == frame


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "no [[key]] tables"),
        ("[[key]]\nid = 1\n", "key[0]: missing field 'secret'"),
        ('[[key]]\nid = 1\nsecret = "zz"\n', "key[0]:"),
        ('[[key]]\nid = 1\nsecret = "00ff"\n', "16 to 32 bytes"),
        (f'[[key]]\nid = 1\nsecret = "{"ab" * 16}"\nnot_before = 2026-01-01T00:00:00\n', "zone"),
        (f'[[key]]\nid = 1\nsecret = "{"ab" * 16}"\ncolour = 3\n', "unknown field 'colour'"),
        (f'[[key]]\nid = 1\nsecret = "{"ab" * 16}"\n' * 2, "same id"),
        ("not toml [", "invalid TOML"),
    ],
)
def test_bad_key_files_are_one_line_errors(tmp_path: Path, text: str, fragment: str) -> None:
    path = tmp_path / "swarm.keys"
    path.write_text(text)
    with pytest.raises(KeyFileError) as err:
        load_keyring(path, "alpha")
    assert fragment in str(err.value)
    assert "\n" not in str(err.value)


def test_counter_never_repeats_across_restarts_and_crashes(tmp_path: Path) -> None:
    path = tmp_path / "state" / "node-3.counter"
    store = CounterStore(path, block=100)
    first = store.start()
    assert first == 1
    for seq in range(first, 250):
        store.advance(seq)
    # Crash: nothing flushed beyond the reservations. The restart must not reuse 1..249.
    again = CounterStore(path, block=100).start()
    assert again >= 250
    assert again <= 250 + 100  # at most one block skipped


def test_restart_with_counter_passes_the_replay_window(tmp_path: Path) -> None:
    keys_path = tmp_path / "swarm.keys"
    keys_path.write_text(new_key_entry(1))
    keys = load_keyring(keys_path, "alpha")
    verifier = Verifier(keys)
    store = CounterStore(tmp_path / "c", block=16)
    first = store.start()
    for seq in range(first, first + 40):
        store.advance(seq)
        verifier.open(seal(wire.encode(RangingMessage(4, seq)), keys, 0.0), 0.0)
    restarted = CounterStore(tmp_path / "c", block=16).start()
    verifier.open(seal(wire.encode(RangingMessage(4, restarted)), keys, 0.0), 0.0)
    with pytest.raises(AuthError):  # what a restart from 1 would send
        verifier.open(seal(wire.encode(RangingMessage(4, 1)), keys, 0.0), 0.0)


def test_keygen_prints_a_loadable_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from swarmd.cli import main

    assert main(["keygen", "--id", "4", "--not-before", "2027-01-01T00:00:00Z", "--days", "7"]) == 0
    path = tmp_path / "k.toml"
    path.write_text(capsys.readouterr().out)
    keys = load_keyring(path, "alpha")
    assert keys.sending_key(1798761600.0 + 3600).key_id == 4  # 2027-01-01T01:00Z
    assert main(["keygen", "--not-before", "2027-01-01"]) == 2
    assert "time zone" in capsys.readouterr().err


def test_heard_counters_survive_a_restart_and_are_written_only_when_changed(
    tmp_path: Path,
) -> None:
    path = HeardCounters.beside(tmp_path / "node.counter")
    assert path == tmp_path / "node.counter.heard"
    store = HeardCounters(path)
    assert store.load() == {}  # first start
    store.save({3: 149, 4: 7})
    written = path.stat().st_mtime_ns
    path.touch()
    touched = path.stat().st_mtime_ns
    store.save({3: 149, 4: 7})  # unchanged: no write
    assert path.stat().st_mtime_ns == touched != 0 and written <= touched
    assert HeardCounters(path).load() == {3: 149, 4: 7}
    path.write_text("[1, 2]")
    with pytest.raises(KeyFileError) as err:
        HeardCounters(path).load()
    assert "not a table of heard counters" in str(err.value) and "\n" not in str(err.value)
