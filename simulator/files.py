"""Reading the TOML and JSON files users hand over, with the project's one-line errors."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from .errors import RimrError


def read_toml(path: str | Path, error: type[RimrError] = RimrError) -> dict[str, Any]:
    """Parse a TOML file; a malformed or non-UTF-8 file raises `error` naming the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None


def read_json(path: str | Path, error: type[RimrError] = RimrError) -> Any:
    """Parse a JSON file; a malformed or non-UTF-8 file raises `error` naming the file."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None
