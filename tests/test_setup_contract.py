"""The README's set-up contract: its two commands exist in the Makefile, `.ci/run` runs exactly them (plus lint) with
no install step of its own, and, under `make test`, everything that set-up promises is installed."""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_COMMANDS = ["make demo", "make test"]
CI_COMMANDS = ["make lint", "make demo", "make test"]


def _setup_block() -> list[str]:
    """Commands of the first ```bash block under the README's "## Set up" heading, comments dropped."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = re.search(r"^## Set up.*?$(.*?)^## ", text, flags=re.S | re.M)
    assert section, "README.md has no '## Set up ...' section"
    block = re.search(r"```bash\n(.*?)```", section.group(1), flags=re.S)
    assert block, "the README's set-up section has no ```bash block"
    lines = (line.split("#", 1)[0].strip() for line in block.group(1).splitlines())
    return [line for line in lines if line]


def _ci_commands() -> list[str]:
    """The shell commands `.ci/run` runs (comments, `set`, `cd` and `export` lines dropped; `|| ...` fallbacks cut)."""
    out = []
    for line in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip() if not line.startswith("#!") else ""
        if not line or line.split()[0] in ("set", "cd", "export"):
            continue
        out.append(line.split("||", 1)[0].strip())
    return out


def test_readme_setup_block_is_the_two_commands():
    assert _setup_block() == README_COMMANDS


def test_makefile_has_the_readme_targets():
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    for command in README_COMMANDS + ["make lint"]:
        target = shlex.split(command)[1]
        assert re.search(rf"^{target}:", makefile, flags=re.M), f"Makefile has no `{target}` target"


def test_ci_runs_the_readme_commands_and_nothing_else():
    commands = _ci_commands()
    assert commands == CI_COMMANDS, f".ci/run runs {commands}, expected exactly {CI_COMMANDS}"
    assert [c for c in commands if c in README_COMMANDS] == README_COMMANDS


EXTRAS = os.environ.get("TOTALCAPTURE_MAKE_TEST")
PROMISED = {
    "test": ["pytest", "ruff", "hypothesis", "pygltflib", "ezc3d"],
    "detect": ["mediapipe", "google.protobuf"],
    "anny": ["anny", "torch"],
}


@pytest.mark.skipif(EXTRAS is None, reason="not run by `make test` (which says which extras it installed)")
def test_make_test_installed_what_it_promises():
    extras = EXTRAS.split(",")
    missing = [m for e in extras for m in PROMISED.get(e, []) if importlib.util.find_spec(m) is None]
    assert not missing, f"`make test` (extras {EXTRAS}) should have installed {missing}"
