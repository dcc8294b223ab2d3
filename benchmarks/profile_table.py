"""The profile table of `docs/speed.md`, rendered from `benchmarks/results/pipeline_profile.json`.

Run: `.venv/bin/python benchmarks/profile_table.py` prints the tables; `--write` replaces the region of
docs/speed.md between ``<!-- profile-table:begin -->`` and ``<!-- profile-table:end -->`` with them.
`tests/test_benchmarks_profile_table.py` fails when docs/speed.md differs from what this renders from the committed
JSON, so every figure there is one `benchmarks/bench_pipeline_profile.py` measured.

Two tables: per stage (task seconds per frame of both sequences, the engine's share of the task time, LM
iterations, solves and evaluations per frame, the stage's largest costs), and the cost categories of the whole run
(seconds per frame and share of the sampled run, the functions most of it is in).
"""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture.pipeline.report import pages

ROOT = Path(__file__).resolve().parents[1]
RESULT = ROOT / "benchmarks" / "results" / "pipeline_profile.json"
PAGE = ROOT / "docs" / "speed.md"
REGION = "profile-table"
BEGIN, END = pages.markers(REGION)
OUTSIDE = "(outside tasks)"
MIN_SHARE = 0.005
"""Categories below this share of the demo run are summed into one row."""


def num(x: float) -> str:
    """About three significant digits: 0.0123, 0.123, 1.23, 12.3, 123."""
    x = float(x)
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:,.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    if abs(x) >= 1:
        return f"{x:.2f}"
    if abs(x) >= 0.1:
        return f"{x:.3f}"
    return f"{x:.2g}"


def pct(x: float) -> str:
    return f"{100 * float(x):.1f}%"


def short(function: str) -> str:
    """'tasks/capture/fitting.py:_Problem.normal_equations' -> '`fitting._Problem.normal_equations`'."""
    file, _, name = function.partition(":")
    module = Path(file).stem if file.endswith(".py") else file
    return f"`{module}.{name}`" if name else f"`{module}`"


def load_result(path: Path = RESULT) -> dict:
    return json.loads(Path(path).read_text())


def _timing(seq: dict) -> dict:
    """The run whose task seconds are reported: the plain one, else the sampled one."""
    return seq.get("plain") or seq["sampled"]


def _stage_rows(result: dict) -> list[str]:
    demo, *others = result["sequences"]
    prof = demo["sampled"]["profile"]
    stages = list(_timing(demo)["per_frame"])
    head = [
        "stage",
        *(f"task s/frame, {s['label']} ({s['frames']} frames)" for s in result["sequences"]),
        "engine share of the task",
        "LM iterations / frame",
        "LM solves; evaluations with / without Jacobian, per frame",
        "evaluations' share of the solver",
        f"largest costs in the stage ({demo['label']}, share of its sampled time)",
    ]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    totals = [0.0] * len(result["sequences"])
    for stage in stages:
        cells = [f"`{stage}`" if stage != OUTSIDE else "engine, outside the tasks"]
        for i, seq in enumerate(result["sequences"]):
            v = _timing(seq)["per_frame"].get(stage, {}).get("task_s_per_frame")
            totals[i] += v or 0.0
            cells.append(num(v) if v is not None else "–")
        pf = _timing(demo)["per_frame"][stage]
        cells.append(pct(pf["engine_fraction_of_task"]) if "engine_fraction_of_task" in pf else "–")
        cells.append(num(pf["lm_iterations_per_frame"]) if "lm_iterations_per_frame" in pf else "–")
        sv = prof["solver"].get(stage)
        if sv:
            cells.append(
                f"{num(sv['solves_per_frame'])}; {num(sv['jacobian_evaluations_per_frame'])} / "
                f"{num(sv['residual_evaluations_per_frame'])}"
            )
            cells.append(pct(sv["evaluations_fraction_of_solver"]))
        else:
            cells += ["–", "–"]
        cats = prof["stages"].get(stage, {}).get("categories", {})
        top = sorted(cats.items(), key=lambda kv: -kv[1]["share"])[:3]
        cells.append(", ".join(f"{name} {pct(c['share'])}" for name, c in top) or "–")
        rows.append("| " + " | ".join(cells) + " |")
    rows.append("| **total** | " + " | ".join(f"**{num(t)}**" for t in totals) + " | | | | | |")
    return rows


def _category_rows(result: dict) -> list[str]:
    demo, *others = result["sequences"]
    cats = demo["sampled"]["profile"]["categories"]
    head = [
        "category",
        f"s/frame, {demo['label']}",
        f"share, {demo['label']}",
        *(f"share, {s['label']}" for s in others),
        f"where ({demo['label']}: innermost function of the package)",
    ]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rest = {"s": 0.0, "share": 0.0, "others": [0.0] * len(others), "n": 0}
    for name, c in cats.items():
        shares = [s["sampled"]["profile"]["categories"].get(name, {}).get("share", 0.0) for s in others]
        if c["share"] < MIN_SHARE:
            rest["s"] += c["s_per_frame"]
            rest["share"] += c["share"]
            rest["others"] = [a + b for a, b in zip(rest["others"], shares)]
            rest["n"] += 1
            continue
        rows.append(
            "| "
            + " | ".join([name, num(c["s_per_frame"]), pct(c["share"]), *map(pct, shares), _where(demo, name)])
            + " |"
        )
    if rest["n"]:
        rows.append(
            "| "
            + " | ".join(
                [
                    f"{rest['n']} others, each < {pct(MIN_SHARE)}",
                    num(rest["s"]),
                    pct(rest["share"]),
                    *map(pct, rest["others"]),
                    "",
                ]
            )
            + " |"
        )
    return rows


def _where(seq: dict, category: str) -> str:
    """The two functions most of a category's time is in, over the stages."""
    detail: dict[str, float] = {}
    for s in seq["sampled"]["profile"]["stages"].values():
        for fn, v in s["categories"].get(category, {}).get("detail", {}).items():
            detail[fn] = detail.get(fn, 0.0) + v
    total = seq["sampled"]["profile"]["categories"][category]["s_per_frame"]
    top = sorted(detail.items(), key=lambda kv: -kv[1])[:2]
    return ", ".join(f"{short(fn)} {pct(v / total)}" for fn, v in top if total)


def render(result: dict) -> str:
    """The page's region (intro, the two tables, the run's figures), without the markers."""
    seqs = result["sequences"]
    demo = seqs[0]
    described = "; ".join(
        f"{s['label']}: {s['frames']} frames, {s['fitting_views']} fitting views, seed {s['simulation']['seed']}"
        for s in seqs
    )
    timing = "plain run's records" if "plain" in demo else "sampled run's records (no plain run)"
    intro = (
        f"Every stage up to `{result['until']}` on one core ({result['scheduler']} scheduler, "
        f"{result['blas_threads']} BLAS thread), as recorded in `benchmarks/results/pipeline_profile.json` by "
        "`python benchmarks/bench_pipeline_profile.py` (these tables are generated from it by "
        f"`python benchmarks/profile_table.py --write`). Sequences ({described}). Task seconds are from the "
        f"{timing}, per frame of the sequence (a reduction's one task divided by the frames too); the shares and the "
        "solver's counts are from a sampled run of the same sequence in a fresh process."
    )
    lines = [
        intro,
        "",
        *_stage_rows(result),
        "",
        "Cost categories of the whole run, from the sampled runs:",
        "",
        *_category_rows(result),
        "",
    ]
    facts = []
    for s in seqs:
        sp = s["sampled"]["profile"]
        bits = [f"{s['label']}: sampled run {num(s['sampled']['wall_seconds'])} s"]
        if "plain" in s:
            bits.append(
                f"plain run {num(s['plain']['wall_seconds'])} s (sampling costs {pct(s['sampling_overhead'] - 1)})"
            )
        bits.append(f"{sp['samples']:,} samples every {num(sp['interval_ms'])} ms, engine {pct(sp['engine_share'])}")
        load = (s.get("plain") or s["sampled"])["load"]
        bits.append(
            f"1-minute load {load['start'][0]:.1f} at the start, {s['sampled']['load']['end'][0]:.1f} at the end"
        )
        facts.append(", ".join(bits))
    lines.append("Runs: " + "; ".join(facts) + ".")
    return "\n".join(lines) + "\n"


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
        results=RESULT,
        load=load_result,
        render=render,
        what="the profile table",
        results_flag="--result",
    )


if __name__ == "__main__":
    raise SystemExit(main())
