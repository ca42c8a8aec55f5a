"""Writing result files so that a reader never sees half of one."""

from __future__ import annotations

import json
from pathlib import Path


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` atomically: a reader (a launcher polling for a summary, a resumed experiment) sees
    the old file or the new one, never part of it. Returns the path."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def write_json(path: str | Path, values: object, *, indent: int | None = 2) -> Path:
    """Write ``values`` as JSON atomically (:func:`write_text`)."""
    return write_text(path, json.dumps(values, indent=indent))
