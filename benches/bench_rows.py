"""What the long Python benches share: their rows, one JSON object a line, appended as each is done,
so that an interrupted run resumes where it stopped."""

from __future__ import annotations

import json
from pathlib import Path


def load_rows(path: Path) -> list[dict]:
    """The rows `path` holds so far (none if it does not exist yet)."""
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def append_row(path: Path, row: dict) -> None:
    """Appends `row` to `path` (created with its folder if needed) as one line."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")
