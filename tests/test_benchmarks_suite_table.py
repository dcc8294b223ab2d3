"""The benchmark suite's table in docs/accuracy.md is what `benchmarks/suite_table.py` renders from the committed
`benchmarks/results/benchmark_test*.json`."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from benchmark_modules import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


@pytest.fixture(scope="module")
def table():
    return load_benchmark("suite_table")


def test_the_generator_writes_docs_accuracy_md(table):
    assert table.PAGE == ROOT / "docs" / "accuracy.md"


def test_suite_table_matches_the_benchmark_json(table):
    rendered = table.render(table.load_results(RESULTS))
    assert table.page_region(table.PAGE.read_text()) == rendered, (
        "docs/accuracy.md's benchmark table differs from benchmarks/results/benchmark_test*.json: run "
        "`.venv/bin/python benchmarks/suite_table.py --write`"
    )


def test_rows_are_every_frankenstein_stage_then_adams_model_stages(table):
    rows = [r.strip("| ").split(" | ") for r in table.render(table.load_results(RESULTS)).splitlines()[4:]]
    by_noise = {}
    for noise, stage, *_ in rows:
        by_noise.setdefault(noise, []).append(stage)
    assert list(by_noise) == ["legacy", "realistic"]
    for stages in by_noise.values():
        assert stages[:2] == ["triangulate", "fit_torso"] and stages[-1] == "flow_3, Adam"
        assert "triangulate, Adam" not in stages and "fit_torso, Adam" not in stages and "gt" not in stages
        assert stages.index("flow_3") < stages.index("fit_keypoints, Adam")


def test_a_changed_figure_changes_the_table_and_other_seeds_are_refused(table):
    results = table.load_results(RESULTS)
    changed = copy.deepcopy(results)
    changed[1]["summary"]["realistic"]["flow_3"]["body_mm"]["mean"] += 1.0
    assert table.render(changed) != table.render(results)
    changed[1]["seeds"] = [101, 102, 103]
    with pytest.raises(ValueError, match="seeds"):
        table.render(changed)


def test_region_markers_are_required(table):
    with pytest.raises(ValueError, match="benchmark-table"):
        table.page_region("no markers here")
    text = f"a\n{table.BEGIN}\nold\n{table.END}\nb\n"
    assert table.replace_region(text, "new\n") == f"a\n{table.BEGIN}\nnew\n{table.END}\nb\n"
