"""Small helpers shared by the CLI subcommands: reading JSON input, writing JSON output."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from ppsr_core.jsonable import to_jsonable


def read_json_file(path: str) -> Any:
    """Read a JSON document; unreadable or malformed files raise ``CLIError`` (exit 2)."""
    from ppsr_cli import CLIError

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CLIError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise CLIError(f"{path} is not valid JSON: {exc.msg} (line {exc.lineno})") from None
    except ValueError as exc:
        raise CLIError(f"{path}: {exc}") from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout (no NaN/inf ever)."""
    sys.stdout.write(json.dumps(to_jsonable(obj), allow_nan=False) + "\n")
    sys.stdout.flush()
