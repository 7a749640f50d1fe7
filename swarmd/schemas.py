"""The JSON Schemas of the public payloads, as committed files in ``docs/schemas/``.

Dashboards validate against the files, never against swarmd's models, so the files
are part of the contract: :func:`write_schemas` regenerates them from
:func:`swarmd.api.json_schemas` and :func:`check_schemas` (run by the tests) reports
any that went stale. The text is canonical (sorted keys, indent 2, trailing newline)
so regenerating an unchanged model changes no byte.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from swarmd.api import json_schemas

#: Where the committed schemas live, relative to the repository root.
DEFAULT_DIRECTORY = Path("docs/schemas")


def schema_text(schema: dict[str, Any]) -> str:
    """The canonical file text of one schema."""
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def expected_files() -> dict[str, str]:
    """File name -> text, for every payload (``range.json``, ``health.json``, ...)."""
    return {f"{leaf}.json": schema_text(schema) for leaf, schema in json_schemas().items()}


def write_schemas(directory: Path) -> list[Path]:
    """Write ``<leaf>.json`` for every payload into ``directory``; returns the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in sorted(expected_files().items()):
        path = directory / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def check_schemas(directory: Path) -> list[str]:
    """Names of the files in ``directory`` that are missing or differ from the models."""
    stale = []
    for name, text in sorted(expected_files().items()):
        path = directory / name
        try:
            current = path.read_text(encoding="utf-8")
        except OSError:
            current = None
        if current != text:
            stale.append(name)
    return stale
