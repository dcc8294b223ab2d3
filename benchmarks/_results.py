"""Writing a benchmark's result: one JSON file under `benchmarks/results/` (or where `--out` says)."""

from __future__ import annotations

import json
from pathlib import Path


def write_result(result: dict, path: str | Path, indent: int = 1, echo: bool = False) -> Path:
    """Write `result` as JSON to `path` (its folder created) and print it whole (`echo`) or where it went."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=indent)
    path.write_text(text + "\n")
    print(text if echo else f"wrote {path}")
    return path
