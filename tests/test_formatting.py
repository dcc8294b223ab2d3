"""The code is the formatter's own output (`make lint` runs `ruff format --check`): no line opts out of it."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("schemas", "tasks", "pipeline", "tests", "benchmarks")


def test_no_line_opts_out_of_the_formatter():
    marker = "# fmt: " + "skip"  # not spelled whole here, or this file would count itself
    found = [
        f"{path.relative_to(ROOT)}:{i}"
        for folder in FOLDERS
        for path in sorted((ROOT / folder).rglob("*.py"))
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if marker in line or "# fmt: " + "off" in line
    ]
    assert not found, f"lines that opt out of `ruff format` (let it format them): {found[:20]}"
