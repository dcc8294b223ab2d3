"""The speed table of docs/speed.md is what `benchmarks/readme_table.py` renders from the committed benchmark JSON."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from benchmark_modules import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def table():
    return load_benchmark("readme_table")


def test_the_generator_writes_docs_speed_md(table):
    assert table.PAGE == ROOT / "docs" / "speed.md"


def test_speed_table_matches_the_benchmark_json(table):
    page = table.PAGE.read_text()
    rendered = table.render(table.load_results(ROOT / "benchmarks" / "results"))
    assert table.page_region(page) == rendered, (
        "docs/speed.md's speed table differs from benchmarks/results/*.json: run "
        "`.venv/bin/python benchmarks/readme_table.py --write`"
    )


def test_a_missed_target_is_shown_as_not_met(table):
    results = table.load_results(ROOT / "benchmarks" / "results")
    worse = copy.deepcopy(results)
    worse["simulate"]["wall_seconds"] = 2 * worse["simulate"]["target_wall_seconds"]
    worse["fitting"]["met"] = {k: False for k in worse["fitting"]["met"]}
    rows = [r.strip("| ").split(" | ") for r in table.render(worse).splitlines() if "benchmarks/bench_" in r]
    sim = [r for r in rows if r[0].startswith("simulating")]
    assert len(sim) == 1 and sim[0][3].endswith("**not met**")
    fit = [r for r in rows if "bench_fitting" in r[4] and r[3] != "–"]
    assert len(fit) >= 3 and all(r[3].endswith("**not met**") for r in fit)
    assert table.render(worse) != table.render(results)


def test_region_markers_are_required(table):
    with pytest.raises(ValueError, match="speed-table"):
        table.page_region("no markers here")
    text = f"a\n{table.BEGIN}\nold\n{table.END}\nb\n"
    assert table.replace_region(text, "new\n") == f"a\n{table.BEGIN}\nnew\n{table.END}\nb\n"


def test_write_replaces_only_the_region(table, tmp_path):
    page = tmp_path / "speed.md"
    page.write_text(f"# Speed\n\nbefore\n\n{table.BEGIN}\nstale\n{table.END}\n\nafter\n")
    assert table.main(["--write", "--page", str(page), "--results", str(ROOT / "benchmarks" / "results")]) == 0
    text = page.read_text()
    assert table.page_region(text) == table.render(table.load_results(ROOT / "benchmarks" / "results"))
    assert text.startswith("# Speed\n\nbefore\n\n") and text.endswith("\n\nafter\n")
