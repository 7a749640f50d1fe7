"""Swarm key files and the persistent frame counters (the I/O around :mod:`swarmd.mac.auth`).

A key file is TOML, one ``[[key]]`` table per key, readable by the swarmd user only::

    [[key]]
    id = 1
    secret = "5f0c...32 to 64 hex digits..."
    not_before = 2026-12-01T00:00:00Z   # optional: TOML datetimes or Unix seconds
    not_after = 2027-01-01T00:00:00Z    # optional

Rotation: add the next key with a ``not_before`` some time before the old key's
``not_after``, distribute the file, restart (or reload) the nodes; during the
overlap every node sends with the new key (from a minute in) and accepts both.

The frame counter is the message sequence number. A receiver's replay window
refuses counters it has seen, so a restarted node must continue where it left
off: :class:`CounterStore` persists a reservation ahead of the counter (as
802.15.4 implementations do) so that a crash never reuses a value, at the cost
of skipping at most one reservation block. A restarted receiver must not take a
recording for fresh frames either: :class:`HeardCounters` persists the newest
counter heard from each sender, the floors of the next start's window.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import secrets
import tempfile
from pathlib import Path
from typing import Any

from swarmd.mac.auth import Key, Keyring
from swarmd.sim.scenario import read_toml


class KeyFileError(ValueError):
    """A key file that cannot be used; one line naming the file and the key."""


def _seconds(value: Any, where: str) -> float:
    if isinstance(value, dt.datetime):
        if value.tzinfo is None:
            raise KeyFileError(f"{where}: datetimes need a time zone (e.g. a trailing Z)")
        return value.timestamp()
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    raise KeyFileError(f"{where}: expected a TOML datetime or Unix seconds")


def load_keyring(path: Path, swarm: str) -> Keyring:
    """The keyring of ``swarm`` from key file ``path``."""
    data = read_toml(path, KeyFileError)
    entries = data.get("key")
    if not isinstance(entries, list) or not entries:
        raise KeyFileError(f"{path}: no [[key]] tables")
    keys = []
    for i, entry in enumerate(entries):
        where = f"{path}: key[{i}]"
        unknown = set(entry) - {"id", "secret", "not_before", "not_after"}
        if unknown:
            raise KeyFileError(f"{where}: unknown field {sorted(unknown)[0]!r}")
        try:
            secret = bytes.fromhex(str(entry["secret"]))
            key = Key(
                int(entry["id"]),
                secret,
                _seconds(entry.get("not_before", 0.0), f"{where}.not_before"),
                _seconds(entry.get("not_after", float("inf")), f"{where}.not_after"),
            )
        except KeyError as exc:
            raise KeyFileError(f"{where}: missing field {exc.args[0]!r}") from None
        except ValueError as exc:
            if isinstance(exc, KeyFileError):
                raise
            raise KeyFileError(f"{where}: {exc}") from None
        keys.append(key)
    ids = [k.key_id for k in keys]
    if len(set(ids)) != len(ids):
        raise KeyFileError(f"{path}: two keys with the same id")
    return Keyring(keys, swarm)


def new_key_entry(key_id: int, not_before: float | None = None, days: float | None = None) -> str:
    """A ``[[key]]`` table with a fresh 256-bit secret (``swarmd keygen``)."""
    lines = ["[[key]]", f"id = {key_id}", f'secret = "{secrets.token_hex(32)}"']
    start = (
        dt.datetime.now(dt.UTC)
        if not_before is None
        else dt.datetime.fromtimestamp(not_before, dt.UTC)
    )
    if not_before is not None or days is not None:
        lines.append(f"not_before = {start.replace(microsecond=0).isoformat()}")
    if days is not None:
        end = start + dt.timedelta(days=days)
        lines.append(f"not_after = {end.replace(microsecond=0).isoformat()}")
    return "\n".join(lines).replace("+00:00", "Z") + "\n"


class CounterStore:
    """A frame counter that survives restarts: the file holds a value above any used."""

    def __init__(self, path: Path, block: int = 1024) -> None:
        self.path = path
        self.block = block
        self._reserved = 0

    def start(self) -> int:
        """The first counter to use after (re)start; reserves the next block on disk."""
        try:
            used = int(self.path.read_text().strip() or 0)
        except FileNotFoundError:
            used = 0
        except ValueError:
            raise KeyFileError(f"{self.path}: not a counter") from None
        self._reserve(used + self.block)
        return used + 1

    def advance(self, seq: int) -> None:
        """Call with each counter sent; writes a new reservation when one runs out."""
        if seq >= self._reserved:
            self._reserve(seq + self.block)

    def _reserve(self, value: int) -> None:
        _replace_file(self.path, f"{value}\n")
        self._reserved = value


class HeardCounters:
    """Each sender's newest frame counter heard, kept across the receiver's restarts.

    Loaded into :class:`~swarmd.mac.auth.Verifier` as its floors, so that a
    recording of genuine frames is not accepted after a restart. Saved now and then
    (a crash forgets what was heard since the last save) and at a clean stop.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._saved: dict[int, int] = {}

    @staticmethod
    def beside(counter_file: Path) -> Path:
        """Where the node keeps them: next to its own counter, ``<counter_file>.heard``."""
        return counter_file.with_name(counter_file.name + ".heard")

    def load(self) -> dict[int, int]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        try:
            heard = {int(src): int(seq) for src, seq in json.loads(text or "{}").items()}
        except (ValueError, AttributeError):
            raise KeyFileError(f"{self.path}: not a table of heard counters") from None
        self._saved = heard
        return dict(heard)

    def save(self, heard: dict[int, int]) -> None:
        """Write ``heard`` if it changed since the last save (one fsync)."""
        if heard != self._saved:
            _replace_file(self.path, json.dumps({str(k): v for k, v in sorted(heard.items())}))
            self._saved = dict(heard)


def _replace_file(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically and durably (a crash leaves the old or the new)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}-")
    with os.fdopen(fd, "w") as out:
        out.write(text)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, path)
