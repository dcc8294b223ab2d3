"""The README and `docs/` stay true: links and anchors resolve, nothing cites the old design file, every dotted name
the prose mentions (`totalcapture.`, `tasks.`, `pipeline.`, `schemas.`) exists, and the README is a front door of one
screen whose commands the command line accepts."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import io
import re
import shlex
import subprocess
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
CODE_DIRS = ("schemas", "tasks", "pipeline", "tests", "benchmarks")
OLD_DESIGN = "DESIGN" + ".md"  # spelled apart so that this file does not cite it
PREFIXES = ("totalcapture.", "tasks.", "pipeline.", "schemas.")
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", flags=re.S | re.M)
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
CODE_SPAN = re.compile(r"(`+)(.+?)\1", flags=re.S)
DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+")
CITATION = re.compile(r"docs/(\w+\.md)#([\w-]+)")


def _prose(text: str) -> str:
    """Markdown without its fenced code blocks (line numbers kept)."""
    return FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a heading: links reduced to their text, lowercase, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (repeated headings get GitHub's -1, -2, ... suffixes)."""
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        a = github_anchor(m.group(1))
        out.add(a if a not in seen else f"{a}-{seen[a]}")
        seen[a] = seen.get(a, 0) + 1
    return out


def _code_files() -> list[Path]:
    return sorted(p for d in CODE_DIRS for p in (ROOT / d).rglob("*.py") if p != Path(__file__).resolve())


def _repo_text_files() -> list[Path]:
    """Files git tracks or would track (ignored ones left out), readable as UTF-8."""
    try:
        listing = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout.decode()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the repository's files are unknown")
    out = []
    for name in filter(None, listing.split("\0")):
        path = ROOT / name
        if path.is_file() and path.resolve() != Path(__file__).resolve():
            out.append(path)
    return out


# ------------------------------------------------------------------------------------------------ (a) links
def test_the_anchor_rules_are_githubs():
    assert github_anchor("Formats and units") == "formats-and-units"
    assert github_anchor("The face's jaw line (contour keypoints)") == "the-faces-jaw-line-contour-keypoints"
    assert github_anchor("Training population and build (paper §5)") == "training-population-and-build-paper-5"
    assert github_anchor("`make demo` and [the store](x.md)") == "make-demo-and-the-store"


def broken_links(pages: list[Path], root: Path = ROOT) -> list[str]:
    """'PAGE:LINE: TARGET: why' for every relative link of `pages` whose file or heading anchor does not exist."""
    bad = []
    for page in pages:
        for lineno, line in enumerate(_prose(page.read_text(encoding="utf-8")).splitlines(), 1):
            for target in LINK.findall(CODE_SPAN.sub("", line)):
                if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
                    continue
                path, _, anchor = target.partition("#")
                dest = (page.parent / path).resolve() if path else page
                where = f"{page.relative_to(root)}:{lineno}: {target}"
                if not dest.exists():
                    bad.append(f"{where}: no such file")
                elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
                    bad.append(f"{where}: no heading with anchor #{anchor}")
    return bad


def test_the_link_check_finds_missing_files_and_anchors(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text(
        "# A\n\n## Keys and stamps\n\nsee [b](b.md#nothing), [me](#keys-and-stamps)\n"
    )
    (tmp_path / "docs" / "b.md").write_text("# B\n\n```\n## not a heading\n```\n[x](#not-a-heading) `[y](z.md)`\n")
    (tmp_path / "README.md").write_text("[a](docs/a.md#keys-and-stamps) [gone](docs/c.md) [web](https://x.org/#y)\n")
    pages = [tmp_path / "README.md", tmp_path / "docs" / "a.md", tmp_path / "docs" / "b.md"]
    assert broken_links(pages, tmp_path) == [
        "README.md:1: docs/c.md: no such file",
        "docs/a.md:5: b.md#nothing: no heading with anchor #nothing",
        "docs/b.md:6: #not-a-heading: no heading with anchor #not-a-heading",
    ]


def test_every_relative_link_and_anchor_resolves():
    bad = broken_links(PAGES)
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_code_citations_of_the_docs_name_existing_sections():
    bad, found = [], 0
    for path in _code_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for page, anchor in CITATION.findall(line):
                found += 1
                dest = DOCS / page
                if not dest.exists() or anchor not in anchors(dest):
                    bad.append(f"{path.relative_to(ROOT)}:{lineno}: docs/{page}#{anchor}")
    assert found, "no code cites docs/<page>.md#<anchor>: the check found nothing to check"
    assert not bad, "citations of missing docs sections:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------------------------ (b) old design
def test_no_file_cites_the_old_design_document():
    bad = []
    for path in _repo_text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        bad += [f"{path.relative_to(ROOT)}:{i}" for i, line in enumerate(text.splitlines(), 1) if OLD_DESIGN in line]
    assert not bad, (
        f"{OLD_DESIGN} is not in the repository; cite docs/architecture.md#<section> instead:\n" + "\n".join(bad)
    )


# ------------------------------------------------------------------------------------------------ (c) dotted names
def _python_prose(path: Path):
    """(line, text) of every docstring-like string statement and every comment of a Python file."""
    source = path.read_text(encoding="utf-8")
    for node in ast.walk(ast.parse(source, filename=str(path))):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            yield node.lineno, node.value.value
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def dotted_names(text: str) -> list[str]:
    """Dotted names starting a code span (`...`, ``...``) that begin with one of `PREFIXES`."""
    out = []
    for m in CODE_SPAN.finditer(text):
        name = DOTTED.match(m.group(2).strip())
        if name and name.group(0).startswith(PREFIXES):
            out.append(name.group(0))
    return out


def _has_member(obj, name: str) -> bool:
    if hasattr(obj, name):
        return True
    fields = getattr(obj, "model_fields", None)  # pydantic fields are not class attributes
    if isinstance(fields, dict) and name in fields:
        return True
    return any(name in getattr(c, "__annotations__", {}) for c in getattr(obj, "__mro__", ()))  # dataclass fields


def resolve(name: str) -> str | None:
    """None when `name` exists (prefixed with `totalcapture.` where missing); else what is missing. Names whose
    module needs a package that is not installed count as existing (they cannot be checked here)."""
    parts = (name if name.startswith("totalcapture.") else f"totalcapture.{name}").split(".")
    for i in range(len(parts), 1, -1):
        module = ".".join(parts[:i])
        try:
            if importlib.util.find_spec(module) is None:
                continue
        except ModuleNotFoundError as exc:
            if exc.name and (exc.name + ".").startswith("totalcapture."):
                continue
            return None
        try:
            obj = importlib.import_module(module)
        except ImportError as exc:
            if exc.name and not exc.name.startswith("totalcapture"):
                return None
            return f"module {module} fails to import ({exc})"
        for j, attr in enumerate(parts[i:], i):
            if not _has_member(obj, attr):
                return f"{'.'.join(parts[:j])} has no {attr!r}"
            obj = getattr(obj, attr, None)
            if obj is None:  # a field: nothing further to look into
                return None if j == len(parts) - 1 else f"{'.'.join(parts[: j + 1])} is a field"
        return None
    return f"no module {'.'.join(parts[:2])}"


def test_the_name_check_finds_stale_names():
    assert dotted_names("see `tasks.camera.project_points` and ``pipeline.io.params`` but not `WORK.x`") == [
        "tasks.camera.project_points",
        "pipeline.io.params",
    ]
    assert resolve("tasks.geometry.camera.project_points") is None
    assert resolve("schemas.config.FitWeightsConfig.icp_inside_weight") is None  # a pydantic field
    assert resolve("totalcapture.pipeline.stages.STAGES") is None
    assert resolve("tasks.camera") is not None
    assert resolve("pipeline.model_io") is not None
    assert resolve("tasks.geometry.camera.no_such_function") is not None


def test_every_dotted_name_in_docstrings_comments_and_docs_exists():
    seen: dict[str, str | None] = {}
    bad = []
    for path in _code_files():
        for lineno, text in _python_prose(path):
            for name in dotted_names(text):
                if name not in seen:
                    seen[name] = resolve(name)
                if seen[name]:
                    bad.append(f"{path.relative_to(ROOT)}:{lineno}: `{name}`: {seen[name]}")
    for page in PAGES:
        for lineno, line in enumerate(_prose(page.read_text(encoding="utf-8")).splitlines(), 1):
            for name in dotted_names(line):
                if name not in seen:
                    seen[name] = resolve(name)
                if seen[name]:
                    bad.append(f"{page.relative_to(ROOT)}:{lineno}: `{name}`: {seen[name]}")
    assert seen, "no dotted names found: the check found nothing to check"
    assert not bad, "stale names (the line is where the docstring starts):\n" + "\n".join(sorted(set(bad)))


def test_every_repository_path_the_docs_name_exists():
    """`schemas/...`, `tasks/...`, `benchmarks/....py` and the like in the pages' code spans are real files."""
    bad = []
    top = "|".join(("schemas", "tasks", "pipeline", "tests", "benchmarks", "assets", "docs"))
    path_re = re.compile(rf"(?:{top})/[\w./-]*\w")
    for page in PAGES:
        for lineno, line in enumerate(_prose(page.read_text(encoding="utf-8")).splitlines(), 1):
            for m in CODE_SPAN.finditer(line):
                for word in m.group(2).split():
                    p = path_re.fullmatch(word.rstrip(",;:"))
                    if p and "<" not in word and "*" not in word and not (ROOT / p.group(0)).exists():
                        bad.append(f"{page.relative_to(ROOT)}:{lineno}: {p.group(0)}")
    assert not bad, "paths that do not exist:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------------------------ the front door
def test_docs_pages_start_with_what_they_answer():
    bad = []
    for page in sorted(DOCS.glob("*.md")):
        paragraphs = page.read_text(encoding="utf-8").strip().split("\n\n")
        if not paragraphs[0].startswith("# ") or "\n" in paragraphs[0] or len(paragraphs) < 2:
            bad.append(f"{page.name}: does not start with a '# Title' line")
        elif "\n" in paragraphs[1].strip() or paragraphs[1].startswith(("#", "|", "`", "-", "!")):
            bad.append(f"{page.name}: the line after the title should be one sentence saying what the page answers")
    assert not bad, "\n".join(bad)


def test_the_readme_is_one_screen_with_the_three_commands_first():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 120, f"README.md has {len(lines)} lines: move the detail to docs/"
    first = "\n".join(lines[:60])
    for command in ("totalcapture run ", "--model frankenstein", "totalcapture export ", "totalcapture evaluate "):
        assert command in first, f"the README's first 60 lines do not show `{command.strip()}`"
    assert re.search(r"^## Set up", first, flags=re.M), "the set-up section is not in the first 60 lines"
    assert re.search(r"!\[[^\]]*\]\(assets/[^)]+\)", first), "the README's picture is not in the first 60 lines"
    mapped = set(re.findall(r"\]\((docs/\w+\.md)\)", "\n".join(lines)))
    assert mapped >= {str(p.relative_to(ROOT)) for p in DOCS.glob("*.md")}, "every docs page is in the README's map"


def test_the_readmes_commands_are_accepted_by_the_command_line():
    from totalcapture.pipeline.cli import build_parser

    parser = build_parser()
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = [
        line.split("#", 1)[0].strip()
        for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M)
        for line in block.splitlines()
        if line.strip().startswith("totalcapture ")
    ]
    assert len(commands) >= 4
    for command in commands:
        try:
            parser.parse_args(shlex.split(command)[1:])
        except SystemExit:
            pytest.fail(f"README: `{command}` is not accepted by `totalcapture` (see its --help)")
