"""The benchmark suite's table in `docs/accuracy.md`, rendered from `benchmarks/results/benchmark_test*.json`.

Run: `.venv/bin/python benchmarks/suite_table.py` prints the table; `--write` replaces the region of docs/accuracy.md
between ``<!-- benchmark-table:begin -->`` and ``<!-- benchmark-table:end -->`` with it.
`tests/test_benchmarks_suite_table.py` fails when the page differs from what this renders from the committed JSON,
so every figure of the table is one `totalcapture benchmark` measured.

Rows: per noise setting, every stage of the Frankenstein run (`benchmark_test.json`, the default model), then the
model-dependent stages of the Adam run (`benchmark_test_adam.json`, `--model adam` on the same sequences), marked
", Adam"; each cell is the mean ± std over the test seeds (`pipeline.report.benchmark_suite.format_suite_table`).
"""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture.pipeline.report import pages
from totalcapture.pipeline.report.benchmark_suite import format_suite_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGE = ROOT / "docs" / "accuracy.md"
REGION = "benchmark-table"
BEGIN, END = pages.markers(REGION)
RUNS = (("benchmark_test.json", ""), ("benchmark_test_adam.json", ", Adam"))
"""(file, label appended to its stage names); the first run's stages are all shown."""
MODEL_FREE = ("triangulate",)
"""Stages that do not depend on the model: shown once, from the first run."""
SKIP_LATER = MODEL_FREE + ("fit_torso",)
"""Stages of the later runs left out (the torso fit only starts the fit)."""
INTRO = (
    "Generated from `benchmarks/results/benchmark_test.json` (the Frankenstein) and `benchmark_test_adam.json` "
    "(rows marked Adam) by `python benchmarks/suite_table.py --write`; mean ± std over the test seeds {seeds}:"
)


def load_results(folder: str | Path = RESULTS) -> list[dict]:
    """The suite's JSON records, in `RUNS` order; a missing or unreadable file is an error naming it."""
    out = []
    for name, _ in RUNS:
        path = Path(folder) / name
        try:
            out.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise FileNotFoundError(f"{path}: cannot read the benchmark record ({exc})") from exc
    return out


def render(results: list[dict]) -> str:
    """The page's region (intro line and markdown table), without the markers."""
    seeds = results[0]["seeds"]
    for (name, _), r in zip(RUNS, results):
        if r["seeds"] != seeds:
            raise ValueError(f"{name}: seeds {r['seeds']}, expected the same as {RUNS[0][0]}'s {seeds}")
    merged: dict = {}
    for i, ((_, label), r) in enumerate(zip(RUNS, results)):
        for noise, by_stage in r["summary"].items():
            rows = merged.setdefault(noise, {})
            for stage, row in by_stage.items():
                if i == 0 or stage not in SKIP_LATER:
                    rows[f"{stage}{label}" if stage != "gt" else stage] = row
    intro = INTRO.format(seeds=", ".join(str(s) for s in seeds))
    return intro + "\n\n" + format_suite_table(merged) + "\n"


def page_region(text: str) -> str:
    """The generated region of the page (`pipeline.report.pages`)."""
    return pages.page_region(text, REGION)


def replace_region(text: str, table: str) -> str:
    return pages.replace_region(text, REGION, table)


def main(argv: list[str] | None = None) -> int:
    return pages.generator_main(
        argv,
        description=__doc__.splitlines()[0],
        region=REGION,
        page=PAGE,
        results=RESULTS,
        load=load_results,
        render=render,
        what="the benchmark suite's table",
    )


if __name__ == "__main__":
    raise SystemExit(main())
