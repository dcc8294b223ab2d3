"""The crowd-capture tables of docs/people.md are what `benchmarks/crowd_table.py` renders from the committed
`benchmarks/results/crowd_capture*.json`."""

from __future__ import annotations

from pathlib import Path

import pytest
from benchmark_modules import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


@pytest.fixture(scope="module")
def table():
    return load_benchmark("crowd_table")


def test_the_generator_writes_docs_people_md(table):
    assert table.PAGE == ROOT / "docs" / "people.md"
    assert table.RESULTS == RESULTS


def test_crowd_tables_match_the_benchmark_json(table):
    rendered = table.render(table.load_result(RESULTS))
    assert table.page_region(table.PAGE.read_text()) == rendered, (
        "docs/people.md's crowd tables differ from benchmarks/results/crowd_capture*.json: run "
        "`.venv/bin/python benchmarks/crowd_table.py --write`"
    )


def test_every_participant_of_every_group_is_in_the_table(table):
    results = table.load_result(RESULTS)
    assert results, "no crowd_capture*.json"
    rendered = table.render(results)
    for result in results:
        persons = result["runs"]["crowd"]["stages"]["flow_3"]["persons"]
        assert len(persons) == result["scene"]["people"]
        group = f"{result['scene']['people']} + {result['scene']['bystanders']}"
        for p in persons:
            assert f"| group of {group}: participant {p['person']} (slot {p['slot']}) |" in rendered
        assert f"| {group} (seed {result['scene']['seed']}) |" in rendered
