"""Stage code versions that cannot go stale: a checked-in lock of the source hashes behind every stage.

A stage's results depend on the code of its adapter module and of every `totalcapture` module that one imports,
transitively (the engine excepted: it moves data, it does not compute it). `stage_sources` finds those modules by
reading their import statements (the modules are parsed, not run) and hashes their source. `code_versions.json` (next to the
stage table) records, per stage, the declared `version` and that hash; a test fails when the code changed but the
version did not, so a change that alters results reruns cached work once its version is bumped.

    python -m totalcapture.pipeline.engine.versions            # check (what the test does)
    python -m totalcapture.pipeline.engine.versions --update   # after bumping the versions of changed stages
    python -m totalcapture.pipeline.engine.versions --update --refactor fit_torso ...  # same results, new code
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.util
import json
import sys
from functools import cache
from pathlib import Path

PACKAGE = "totalcapture"
EXCLUDED = ("totalcapture.pipeline.engine", "totalcapture.pipeline.cli")
LOCK_NAME = "code_versions.json"


@cache
def _module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, AttributeError, ValueError):  # `from module import function`: not a module
        return None
    if spec is None or spec.origin in (None, "built-in", "frozen"):
        return None
    return Path(spec.origin)


def _imports(name: str, path: Path) -> set[str]:
    """`totalcapture` modules a module imports anywhere in its body (function-level imports included)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            modules = {f"{base}.{a.name}" for a in node.names if _module_file(f"{base}.{a.name}") is not None}
            found |= modules  # `from pkg import module` needs the module, not pkg/__init__.py
            if len(modules) < len(node.names):
                found.add(base)
    out = set()
    for m in found:
        if (m == PACKAGE or m.startswith(PACKAGE + ".")) and _module_file(m) is not None:
            out.add(m)
    return out


def module_closure(roots: list[str]) -> list[str]:
    """Every `totalcapture` module reachable from `roots` by imports, the engine excluded; sorted. Packages count only
    where their `__init__` is imported from (our `__init__` files define nothing a stage computes with)."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen or name == PACKAGE or name.startswith(EXCLUDED):
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen.add(name)
        todo += sorted(_imports(name, path))
    return sorted(seen)


def stage_sources(stage) -> dict[str, str]:
    """Module name -> sha256 of its source, for every module behind a stage's task function (and its file and key
    hooks)."""
    roots = {stage.func.__module__}
    for hook in (stage.files, stage.key_extra, stage.dim_sizes):
        if hook is not None:
            roots.add(hook.__module__)
    out = {}
    for name in module_closure(sorted(roots)):
        out[name] = hashlib.sha256(_module_file(name).read_bytes()).hexdigest()
    return out


def sources_hash(sources: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(sources, sort_keys=True).encode()).hexdigest()[:16]


def lock_path() -> Path:
    from totalcapture.pipeline import stages

    return Path(stages.__file__).with_name(LOCK_NAME)


def read_lock(path: Path | None = None) -> dict:
    path = path or lock_path()
    return json.loads(path.read_text()) if path.exists() else {}


def check(stages_list, lock: dict) -> list[str]:
    """Problems: stages whose code changed without a version bump, or whose lock entry is missing or out of date."""
    problems = []
    for s in stages_list:
        sources = stage_sources(s)
        entry = lock.get(s.name)
        if entry is None:
            problems.append(f"stage {s.name!r} is not in {LOCK_NAME}: run `python -m {__name__} --update`")
            continue
        if sources_hash(sources) == entry["sources"] and s.version == entry["version"]:
            continue
        changed = sorted(
            m for m in set(sources) | set(entry.get("modules", {})) if sources.get(m) != entry["modules"].get(m)
        )
        if s.version == entry["version"]:
            problems.append(
                f"stage {s.name!r}: code changed ({', '.join(changed)}) but its version is still {s.version!r}: "
                f"bump `version` in the stage table (cached results rerun), or, if results are unchanged, run "
                f"`python -m {__name__} --update --refactor {s.name}`"
            )
        else:
            problems.append(
                f"stage {s.name!r}: version {entry['version']!r} -> {s.version!r} is not recorded: run "
                f"`python -m {__name__} --update`"
            )
    return problems


def update(stages_list, lock: dict, refactor: set[str]) -> dict:
    """A new lock; refuses stages whose code changed at the same version unless named in `refactor`."""
    new = {}
    refused = []
    for s in stages_list:
        sources = stage_sources(s)
        entry = lock.get(s.name)
        same_version = entry is not None and entry["version"] == s.version
        if same_version and entry["sources"] != sources_hash(sources) and s.name not in refactor:
            refused.append(s.name)
        new[s.name] = {"version": s.version, "sources": sources_hash(sources), "modules": sources}
    if refused:
        raise SystemExit(
            f"code of {refused} changed at the same version: bump their `version`, or pass --refactor {' '.join(refused)} "
            "if their results are unchanged"
        )
    return new


def main(argv: list[str] | None = None) -> int:
    from totalcapture.pipeline.stages import STAGES

    ap = argparse.ArgumentParser(prog=f"python -m {__name__}", description=__doc__.splitlines()[0])
    ap.add_argument("--update", action="store_true", help=f"rewrite {LOCK_NAME}")
    ap.add_argument("--refactor", nargs="*", default=[], help="stages whose code changed with unchanged results")
    args = ap.parse_args(argv)
    lock = read_lock()
    if args.update:
        new = update(STAGES, lock, set(args.refactor))
        lock_path().write_text(json.dumps(new, indent=1, sort_keys=True) + "\n")
        print(f"wrote {lock_path()}")
        return 0
    problems = check(STAGES, lock)
    for p in problems:
        print(p, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
