"""Stage code versions that cannot go stale: a checked-in lock of the code behind every stage.

A stage's results depend on the code of its adapter module and of every `totalcapture` module that one imports,
transitively (the engine excepted: it moves data, it does not compute it). `stage_sources` finds that code by
reading import statements (the modules are parsed, not run) and hashes it. `code_versions.json` (next to the stage
table) records, per stage, the declared `version` and those hashes; a test fails when the code changed but the
version did not, so a change that alters results reruns cached work once its version is bumped.

What is hashed is the code, not the text: each module's syntax tree with its docstrings (module, class and function
docstrings, and every other bare string statement, e.g. the field docstrings of the config models) left out,
dumped without positions. Comments, docstrings and formatting (line breaks, quotes, parentheses, trailing commas)
therefore move no hash; any change to what runs does. The dump leaves out empty and None fields, so the new empty
fields of later Pythons' syntax trees (3.12's `type_params`) do not move it either.

The lock of a stage has one entry per module and a few per definition:

- every module reached by imports from the modules of the stage's hooks (`func`, `files`, `key_extra`,
  `dim_sizes`, `derive`, `block_state`, `block_of`, `active`, `active_for`), whole (function-level imports
  included), except `schemas.config`;
- `schemas.config`, which every stage imports (its own config model), is hashed per definition, so that one
  section's edit does not re-lock every stage. `config:<Class>` is the stage's config section
  (`PipelineConfig.model_fields[stage.config_section]`): the class statement (fields, defaults, validators,
  methods) and, recursively, every top-level definition of its module that it names (base classes, the models
  its fields use, constants and type aliases used as defaults or annotations, module-level functions), plus the
  top-level statements that are not definitions but name one of them (`X.model_rebuild()`). A name that module
  imports from another `totalcapture` module brings that module whole (with its imports), like a module of the
  closure: `schemas.base` (`StrictModel`, in every stage anyway), `schemas.triangulation`, `schemas.multiperson`,
  `schemas.adam` where a class used needs them. A section class defined elsewhere (`TriangulateConfig`,
  `TrackingConfig`, `AdamConfig`) has its entry and brings its module whole;
- `totalcapture.schemas.config:<Name>`: each other name a module of the closure imports from `schemas.config` and
  uses at run time (a constant such as `BUNDLED_FIT_MODELS`, a model it builds or validates, such as
  `FitWeightsConfig()` or `ModelPartsConfig.model_validate`), with the same closure as a section.

Not covered:

- `PipelineConfig` and the other stages' sections, unless named as above: `PipelineConfig`'s validators change the
  values a stage receives (e.g. `flow.model` from `fit_icp`), and those values are part of the stage's cache key;
- a name of `schemas.config` used only in the signature annotations of functions (`config: FlowConfig`), which
  decide nothing at run time (those of a function with a decorator other than `staticmethod`, `classmethod`,
  `property` or a `functools` cache do count: the decorator may read them); a module importing `schemas.config`
  itself (`from totalcapture.schemas import config`) gets the whole module instead, as before;
- code reached other than through import statements (`importlib`, entry points), files read at run time (the
  model files: `key_extra`), third-party packages and their versions, and the engine; behaviour that depends on
  docstrings (`__doc__`);
- which functions of a module a stage reaches: a module counts whole. Stages that share an adapter module depend
  on all of it and on all it imports, which is why each stage family has its own adapter module (`identity` and
  the flow passes each their own, so an edit of `tasks/capture/flow.py` moves exactly `flow_*`). Telling apart
  stages that share a module would need the functions reached from their hooks, followed through the calls.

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
from collections.abc import Mapping
from functools import cache, lru_cache, partial
from pathlib import Path

PACKAGE = "totalcapture"
CLI = "totalcapture.pipeline.engine.versions"
EXCLUDED = ("totalcapture.pipeline.engine", "totalcapture.pipeline.cli", "totalcapture.pipeline.commands")
SYMBOL_MODULES = ("totalcapture.schemas.config",)
"""Modules hashed per definition where names are imported from them (the config models every stage imports)."""
HOOKS = ("func", "files", "key_extra", "dim_sizes", "derive", "block_state", "block_of", "active", "active_for")
"""The `Stage` callables whose modules root a stage's closure (those that decide what it computes)."""
CONFIG_PREFIX = "config:"
LOCK_NAME = "code_versions.json"
_PLAIN_DECORATORS = frozenset({"staticmethod", "classmethod", "property", "cache", "lru_cache", "cached_property"})
"""Decorators that do not read a function's annotations."""


@cache
def _module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, AttributeError, ValueError):  # `from module import function`: not a module
        return None
    if spec is None or spec.origin in (None, "built-in", "frozen"):
        return None
    return Path(spec.origin)


def _ours(name: str) -> bool:
    return (name == PACKAGE or name.startswith(PACKAGE + ".")) and _module_file(name) is not None


def _source(name: str, sources: Mapping[str, str] | None) -> str:
    if sources is not None and name in sources:
        return sources[name]
    return _module_file(name).read_text(encoding="utf-8")


def _package(name: str) -> str:
    return name if _module_file(name).name == "__init__.py" else name.rpartition(".")[0]


# ------------------------------------------------------------------------------------------------ syntax trees
def _is_string_statement(stmt: ast.stmt) -> bool:
    return isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str)


@lru_cache(maxsize=1024)
def _tree(text: str) -> ast.Module:
    """The module's syntax tree without docstrings and other bare string statements (cached: not to be modified)."""
    tree = ast.parse(text)
    for node in ast.walk(tree):
        for field in ("body", "orelse", "finalbody"):
            stmts = getattr(node, field, None)
            if not isinstance(stmts, list) or not stmts or not isinstance(stmts[0], ast.stmt):
                continue
            kept = [s for s in stmts if not _is_string_statement(s)]
            if len(kept) < len(stmts):
                setattr(node, field, kept or ([ast.Pass()] if field == "body" else []))
    return tree


def _dump(node) -> str:
    """`ast.dump` without positions, empty fields or None fields (stable across the Pythons that add fields)."""
    if isinstance(node, ast.AST):
        fields = (f"{k}={_dump(v)}" for k, v in ast.iter_fields(node) if v is not None and v != [])
        return f"{type(node).__name__}({', '.join(fields)})"
    if isinstance(node, list):
        return f"[{', '.join(_dump(x) for x in node)}]"
    return repr(node)


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@lru_cache(maxsize=1024)
def _module_hash(text: str) -> str:
    return _sha(_dump(_tree(text)))


def _resolve(node: ast.ImportFrom, package: str) -> str:
    base = node.module or ""
    if node.level:
        parts = package.split(".")
        base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
    return base


def _import_refs(node: ast.AST, package: str) -> tuple[set[str], set[tuple[str, str, str]]]:
    """The imports anywhere in `node`: `totalcapture` modules imported as modules (`import m`, `from pkg import
    module`, a star import), and names imported from `totalcapture` modules as (module, name, local name)."""
    modules: set[str] = set()
    names: set[tuple[str, str, str]] = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Import):
            modules |= {a.name for a in n.names if _ours(a.name)}
        elif isinstance(n, ast.ImportFrom):
            base = _resolve(n, package)
            if not _ours(base):
                continue
            for a in n.names:
                if a.name == "*" or _module_file(f"{base}.{a.name}") is not None:
                    modules.add(base if a.name == "*" else f"{base}.{a.name}")  # the module, not pkg/__init__.py
                else:
                    names.add((base, a.name, a.asname or a.name))
    return modules, names


def _plain_decorator(d: ast.expr) -> bool:
    d = d.func if isinstance(d, ast.Call) else d
    name = d.id if isinstance(d, ast.Name) else d.attr if isinstance(d, ast.Attribute) else None
    return name in _PLAIN_DECORATORS


def _run_time_names(tree: ast.Module) -> set[str]:
    """Names a module uses other than in the signature annotations of functions that nothing reads them from."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and all(
            _plain_decorator(d) for d in node.decorator_list
        ):
            a = node.args
            for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg):
                if arg is not None and arg.annotation is not None:
                    skip |= {id(x) for x in ast.walk(arg.annotation)}
            if node.returns is not None:
                skip |= {id(x) for x in ast.walk(node.returns)}
    return {x.id for x in ast.walk(tree) if isinstance(x, ast.Name) and id(x) not in skip}


@lru_cache(maxsize=1024)
def _module_refs(package: str, text: str) -> tuple[frozenset[str], frozenset[tuple[str, str]]]:
    """What a module needs: whole modules, and (module, name) definitions of `SYMBOL_MODULES` it uses at run time."""
    tree = _tree(text)
    modules, names = _import_refs(tree, package)
    used = _run_time_names(tree)
    symbols = set()
    for module, name, local in names:
        if module not in SYMBOL_MODULES:
            modules.add(module)
        elif local in used:
            symbols.add((module, name))
    return frozenset(modules), frozenset(symbols)


def _bound(stmt: ast.stmt) -> set[str]:
    """Names a top-level statement binds in its module."""
    if isinstance(stmt, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
        return {stmt.name}
    if isinstance(stmt, (ast.Import, ast.ImportFrom)):
        return {(a.asname or a.name).split(".")[0] for a in stmt.names if a.name != "*"}
    if isinstance(stmt, (ast.If, ast.Try, ast.With, ast.For, ast.While)):  # `if TYPE_CHECKING:`, `try: import`
        inner = [*stmt.body, *getattr(stmt, "orelse", []), *getattr(stmt, "finalbody", [])]
        inner += [s for h in getattr(stmt, "handlers", []) for s in h.body]
        out = set().union(*(_bound(s) for s in inner)) if inner else set()
        return out | {x.id for x in ast.walk(stmt) if isinstance(x, ast.Name) and isinstance(x.ctx, ast.Store)}
    return {x.id for x in ast.walk(stmt) if isinstance(x, ast.Name) and isinstance(x.ctx, ast.Store)}


@lru_cache(maxsize=256)
def _top_level(text: str) -> tuple[tuple[frozenset[str], frozenset[str], str, ast.stmt], ...]:
    """Per top-level statement: names bound, names used, its dump, the statement."""
    out = []
    for stmt in _tree(text).body:
        used = frozenset(x.id for x in ast.walk(stmt) if isinstance(x, ast.Name))
        out.append((frozenset(_bound(stmt)), used, _dump(stmt), stmt))
    return tuple(out)


def _definitions(root: tuple[str, str], sources: Mapping[str, str] | None) -> tuple[str, set[str]]:
    """sha256 of the definitions behind `root` (module, name): that top-level definition and, recursively, the
    top-level definitions of the `SYMBOL_MODULES` it names; and the modules it needs whole (those of the names it
    takes from other modules, its own module where that is not a symbol module)."""
    modules: set[str] = set() if root[0] in SYMBOL_MODULES else {root[0]}
    parts: set[str] = set()
    needed: dict[str, set[str]] = {}
    todo = [root]
    while todo:
        module, name = todo.pop()
        if name in needed.setdefault(module, set()):
            continue
        needed[module].add(name)
        package = _package(module)
        statements = _top_level(_source(module, sources))
        top = set().union(*(bound for bound, _, _, _ in statements))
        for bound, used, dump, stmt in statements:
            if not (bound & needed[module] or (not bound and used & needed[module])):  # a definition, `X.y = ...`
                continue
            if isinstance(stmt, (ast.Import, ast.ImportFrom)):
                for a in stmt.names:
                    local = (a.asname or a.name).split(".")[0]
                    if local not in needed[module]:
                        continue
                    if isinstance(stmt, ast.Import):
                        target = a.name
                        if _ours(target):
                            modules.add(target)
                    else:
                        base = _resolve(stmt, package)
                        target = f"{base}.{a.name}"
                        if _ours(target):
                            modules.add(target)
                        elif _ours(base) and base in SYMBOL_MODULES:
                            todo.append((base, a.name))
                        elif _ours(base):
                            modules.add(base)
                    parts.add(f"{module}:{local} = {target}")
                continue
            parts.add(f"{module}:{','.join(sorted(bound))}\n{dump}")
            inner_modules, inner_names = _import_refs(stmt, package)  # function-level imports
            modules |= inner_modules
            modules |= {m for m, _, _ in inner_names if m not in SYMBOL_MODULES}
            todo += [(m, n) for m, n, _ in inner_names if m in SYMBOL_MODULES]
            todo += [(module, n) for n in (used | bound) & top - needed[module]]
    return _sha("\n\n".join(sorted(parts))), modules


def _section_class(section: str) -> type:
    from totalcapture.schemas.config import PipelineConfig

    field = PipelineConfig.model_fields.get(section)
    if field is None or not isinstance(field.annotation, type):
        raise ValueError(f"config section {section!r} is not a model field of PipelineConfig")
    return field.annotation


# ------------------------------------------------------------------------------------------------ closures
def _closure(
    roots: list[str], symbol_roots: dict[str, tuple[str, str]], sources: Mapping[str, str] | None
) -> tuple[dict[str, str], dict[str, str]]:
    """(module -> hash, entry -> hash of the definitions behind it) reachable from `roots` and `symbol_roots`."""
    modules: dict[str, str] = {}
    entries: dict[str, str] = {}
    symbol_roots = dict(symbol_roots)
    todo = list(roots)
    while todo or len(entries) < len(symbol_roots):
        for entry, root in sorted(symbol_roots.items()):
            if entry not in entries:
                entries[entry], needs = _definitions(root, sources)
                todo += sorted(needs)
        while todo:
            name = todo.pop()
            if name in modules or name == PACKAGE or name.startswith(EXCLUDED) or _module_file(name) is None:
                continue
            text = _source(name, sources)
            try:
                _tree(text)
            except SyntaxError as exc:
                raise SyntaxError(f"{name}: {exc}") from None
            modules[name] = _module_hash(text)
            needs, symbols = _module_refs(_package(name), text)
            todo += sorted(needs)
            for module, symbol in symbols:
                symbol_roots.setdefault(f"{module}:{symbol}", (module, symbol))
    return modules, entries


def module_closure(roots: list[str], sources: Mapping[str, str] | None = None) -> list[str]:
    """Every `totalcapture` module reachable from `roots` by imports, the engine excluded; sorted. Packages count only
    where their `__init__` is imported from (our `__init__` files define nothing a stage computes with). Names
    taken from `SYMBOL_MODULES` bring the modules their definitions need, not the symbol module itself."""
    return sorted(_closure(list(roots), {}, sources)[0])


def stage_sources(stage, sources: Mapping[str, str] | None = None) -> dict[str, str]:
    """Entry -> sha256 of its code, for the code behind a stage (module docstring): a module name per module,
    `config:<Class>` for its config section, `<symbol module>:<name>` per definition used from a symbol module.
    `sources` (module name -> source text) replaces modules' files (to see what an edit would move)."""
    hooks = [getattr(stage, k, None) for k in HOOKS]
    hooks = [h.func if isinstance(h, partial) else h for h in hooks if h is not None]
    roots = {getattr(h, "__module__", None) for h in hooks}
    section = _section_class(stage.config_section)
    symbol_roots = {}
    if _ours(section.__module__):
        symbol_roots[f"{CONFIG_PREFIX}{section.__name__}"] = (section.__module__, section.__name__)
    modules, entries = _closure(sorted(r for r in roots if r), symbol_roots, sources)
    return dict(sorted({**modules, **entries}.items()))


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
            problems.append(f"stage {s.name!r} is not in {LOCK_NAME}: run `python -m {CLI} --update`")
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
                f"`python -m {CLI} --update --refactor {s.name}`"
            )
        else:
            problems.append(
                f"stage {s.name!r}: version {entry['version']!r} -> {s.version!r} is not recorded: run "
                f"`python -m {CLI} --update`"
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

    ap = argparse.ArgumentParser(prog=f"python -m {CLI}", description=__doc__.splitlines()[0])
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
