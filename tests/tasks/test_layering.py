"""The one-way layering of docs/architecture.md#layers: pipeline -> tasks -> schemas, and capture never imports sim."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RULES = [
    ("tasks/capture", ("totalcapture.tasks.sim", "totalcapture.pipeline")),
    ("tasks", ("totalcapture.pipeline",)),
    ("schemas", ("totalcapture.tasks", "totalcapture.pipeline")),
]


def _imports(root: Path, path: Path) -> list[str]:
    """Every module a file imports (absolute names; relative imports resolved against its package)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    parts = ["totalcapture", *path.relative_to(root).with_suffix("").parts]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(parts[: len(parts) - node.level])
                out.append(f"{base}.{node.module}" if node.module else base)
            else:
                out.append(node.module)
    return out


def violations(root: Path, folder: str, forbidden: tuple[str, ...]) -> list[str]:
    """'FILE imports MODULE' for every import under root/folder of a forbidden package."""
    return [
        f"{f.relative_to(root)} imports {m}"
        for f in sorted((root / folder).rglob("*.py"))
        for m in _imports(root, f)
        if any(m == p or m.startswith(p + ".") for p in forbidden)
    ]


@pytest.mark.parametrize(("folder", "forbidden"), RULES, ids=[r[0] for r in RULES])
def test_imports_point_one_way(folder, forbidden):
    assert list((ROOT / folder).rglob("*.py")), folder
    bad = violations(ROOT, folder, forbidden)
    assert not bad, "layering broken:\n" + "\n".join(bad)


def test_the_check_reports_a_capture_module_importing_the_simulator(tmp_path):
    (tmp_path / "tasks" / "capture").mkdir(parents=True)
    (tmp_path / "tasks" / "capture" / "x.py").write_text(
        "import numpy\nfrom totalcapture.tasks.sim.render import cast_view\nfrom ..sim import clouds\n"
        "from totalcapture.tasks.geometry import mesh\n"
    )
    assert violations(tmp_path, *RULES[0]) == [
        "tasks/capture/x.py imports totalcapture.tasks.sim.render",
        "tasks/capture/x.py imports totalcapture.tasks.sim",
    ]
