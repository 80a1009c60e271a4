"""Reading the small JSON files users hand us (T.json, state.json), with one-line errors."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from cellsight.core.errors import ConfigError, InputError


def read_json(path: str | os.PathLike[str], missing: str) -> Any:
    """Parsed JSON of ``path``; InputError "<path>: <missing>" when absent, ConfigError when not JSON."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {missing}")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: not valid JSON ({e.__class__.__name__})") from None
