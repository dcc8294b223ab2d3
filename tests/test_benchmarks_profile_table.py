"""The profile table of docs/speed.md is what `benchmarks/profile_table.py` renders from the committed
`benchmarks/results/pipeline_profile.json`."""

from __future__ import annotations

from pathlib import Path

import pytest
from benchmark_modules import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
RESULT = ROOT / "benchmarks" / "results" / "pipeline_profile.json"


@pytest.fixture(scope="module")
def table():
    return load_benchmark("profile_table")


def test_the_generator_writes_docs_speed_md(table):
    assert table.PAGE == ROOT / "docs" / "speed.md"
    assert table.RESULT == RESULT


def test_profile_table_matches_the_benchmark_json(table):
    rendered = table.render(table.load_result(RESULT))
    assert table.page_region(table.PAGE.read_text()) == rendered, (
        "docs/speed.md's profile table differs from benchmarks/results/pipeline_profile.json: run "
        "`.venv/bin/python benchmarks/profile_table.py --write`"
    )


def test_every_stage_and_sequence_is_in_the_table(table):
    result = table.load_result(RESULT)
    rendered = table.render(result)
    demo = result["sequences"][0]
    stages = [s for s in (demo.get("plain") or demo["sampled"])["per_frame"] if s != table.OUTSIDE]
    assert stages[-1] == result["until"]
    for stage in stages:
        assert f"| `{stage}` |" in rendered
    for seq in result["sequences"]:
        assert f"task s/frame, {seq['label']} ({seq['frames']} frames)" in rendered
    shares = [c["share"] for c in demo["sampled"]["profile"]["categories"].values()]
    assert sum(shares) == pytest.approx(1.0)


def test_region_markers_are_required(table):
    with pytest.raises(ValueError, match="profile-table"):
        table.page_region("no markers here")
    text = f"a\n{table.BEGIN}\nold\n{table.END}\nb\n"
    assert table.replace_region(text, "new\n") == f"a\n{table.BEGIN}\nnew\n{table.END}\nb\n"


def test_write_replaces_only_the_region(table, tmp_path):
    page = tmp_path / "speed.md"
    page.write_text(f"# Speed\n\nbefore\n\n{table.BEGIN}\nstale\n{table.END}\n\nafter\n")
    assert table.main(["--write", "--page", str(page), "--result", str(RESULT)]) == 0
    text = page.read_text()
    assert table.page_region(text) == table.render(table.load_result(RESULT))
    assert text.startswith("# Speed\n\nbefore\n\n") and text.endswith("\n\nafter\n")
