"""The crowd-capture tables of `docs/people.md`, rendered from `benchmarks/results/crowd_capture*.json`.

Run: `.venv/bin/python benchmarks/crowd_table.py` prints the tables; `--write` replaces the region of
docs/people.md between ``<!-- crowd-table:begin -->`` and ``<!-- crowd-table:end -->`` with them.
`tests/test_benchmarks_crowd_table.py` fails when docs/people.md differs from what this renders from the committed
JSON, so every figure there is one `benchmarks/bench_crowd_capture.py` measured.

Two tables: the errors of each participant of each group (and of the one participant rendered alone on the same
rig, run beside the group) at each stage evaluated, and per group what the run found: the count, the people found
per frame, identity switches, merges, bystanders and seconds per frame against the lone person.
"""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture.pipeline.report import pages

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FILES = ("crowd_capture.json", "crowd_capture_3p.json", "crowd_capture_4p.json")
"""The whole captures of rendered groups through flow_3, in the order of the tables (those present)."""
PAGE = ROOT / "docs" / "people.md"
REGION = "crowd-table"
BEGIN, END = pages.markers(REGION)
STAGES = ("triangulate", "fit_keypoints", "fit_icp_2", "flow_3")


def load_result(path: Path = RESULTS) -> list[dict]:
    """The results of `FILES` found in the folder `path`, in that order."""
    return [json.loads((Path(path) / f).read_text()) for f in FILES if (Path(path) / f).exists()]


def _mm(x) -> str:
    return "–" if x is None else f"{x:.1f}"


def _cell(row: dict) -> str:
    return " / ".join(_mm(row.get(k)) for k in ("body_mm", "hands_mm", "face_mm"))


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def _group(result: dict) -> str:
    s = result["scene"]
    return f"{s['people']} + {s['bystanders']}"


def _error_rows(result: dict, alone_seen: set[str]) -> list[str]:
    """The participants' rows, then the lone participant's unless a row with the same figures is in
    `alone_seen` (the same scene rendered alone beside every group: deterministic, the same errors)."""
    rows = []
    for label, run in (("crowd", result["runs"]["crowd"]), ("single", result["runs"].get("single"))):
        if run is None:
            continue
        stages = run["stages"]
        n = len(stages[STAGES[0]]["persons"])
        for i in range(n):
            p = stages[STAGES[0]]["persons"][i]
            cells = [_cell(stages[s]["persons"][i]) for s in STAGES]
            last = stages[STAGES[-1]]["persons"][i]
            hands = stages[STAGES[0]]["persons"][i].get("coverage_hands")
            figures = f"{' | '.join(cells)} | {_mm(last.get('surface_mean_mm'))} | {_pct(hands)} |"
            if label == "crowd":
                name = f"group of {_group(result)}: participant {p['person']} (slot {p['slot']})"
            elif figures in alone_seen:
                continue
            else:
                alone_seen.add(figures)
                name = f"one participant alone (seed {result['scene']['seed']}, the same rig)"
            rows.append(f"| {name} | {figures}")
    return rows


def _span(values: list[int]) -> str:
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}-{hi}"


def _found_rows(result: dict) -> list[str]:
    crowd = result["runs"]["crowd"]
    single = result["runs"].get("single")
    stages = crowd["stages"]
    found = sorted({v for s in STAGES for v in stages[s]["people_found_per_frame"]})
    switches = max(stages[s]["identity_switch_frames"] for s in STAGES)
    changes = max(sum(stages[s]["slot_changes"]) for s in STAGES)
    track = crowd.get("track_summary", {})
    by_slot = max(stages[s]["bystander_in_a_slot_frames"] for s in STAGES)
    few = crowd["persons_few_views_per_frame"]
    ratio = result["runs"].get("crowd_over_single_seconds_per_frame")
    cells = [
        f"{_group(result)} (seed {result['scene']['seed']})",
        str(crowd["resolved_max_people"]),
        f"{found[0]}" if len(found) == 1 else f"{found[0]}-{found[-1]}",
        f"{switches} / {changes}",
        str(track.get("merged_frames", "–")),
        f"{crowd['bystanders_reported']} reported; {_span(few)} per frame left out; {by_slot} in a slot",
        f"{crowd['seconds_per_frame']:.2f}",
        "–" if single is None else f"{single['seconds_per_frame']:.2f}",
        "–" if ratio is None else f"{ratio:.2f}",
    ]
    return ["| " + " | ".join(cells) + " |"]


def render(results: list[dict]) -> str:
    head = [
        "body / hands / face (mm)",
        *(f"`{s}`" for s in STAGES),
        f"surface `{STAGES[-1]}`",
        "hands triangulated (frames)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    alone_seen: set[str] = set()
    for result in results:
        lines += _error_rows(result, alone_seen)
    lines.append("")
    head = [
        "group: participants + bystanders",
        "count",
        "people found per frame",
        "identity switches: frames / slot changes",
        "merged frames",
        "bystanders (views < 3)",
        "s / frame, group",
        "s / frame, alone",
        "ratio",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for result in results:
        lines += _found_rows(result)
    return "\n".join(lines) + "\n"


def page_region(text: str) -> str:
    """The generated region of the page (`pipeline.report.pages`)."""
    return pages.page_region(text, REGION)


def main(argv: list[str] | None = None) -> int:
    return pages.generator_main(
        argv,
        description=__doc__.splitlines()[0],
        region=REGION,
        page=PAGE,
        results=RESULTS,
        load=load_result,
        render=render,
        what="the crowd tables",
    )


if __name__ == "__main__":
    raise SystemExit(main())
