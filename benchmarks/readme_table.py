"""The speed table of `docs/speed.md`, rendered from what the benchmarks recorded in `benchmarks/results/*.json`.

Run: `.venv/bin/python benchmarks/readme_table.py` prints the table; `--write` replaces the region of docs/speed.md
between ``<!-- speed-table:begin -->`` and ``<!-- speed-table:end -->`` with it. `tests/test_benchmarks_readme.py`
fails when docs/speed.md differs from what this renders from the committed JSON, so a figure on that page is always
one a benchmark measured, targets not met included.

Each row: what was measured, the figure, the ratio against the baseline measured in the same run, the target
and whether it was met (where the benchmark has one), and the command that measures it.
"""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture.pipeline.report import pages

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGE = ROOT / "docs" / "speed.md"
REGION = "speed-table"
BEGIN, END = pages.markers(REGION)
FILES = ("triangulation", "fitting", "models", "simulate", "flow")
INTRO = (
    "Speed on one core of this 2-core machine, as recorded in `benchmarks/results/*.json` (this table is generated "
    "from them by `python benchmarks/readme_table.py --write`; ratios are against a baseline measured in the same "
    "process, a ratio N× means ours takes 1/N of the baseline's time):"
)


def num(x: float) -> str:
    """About three significant digits, thousands separated: 2.82, 22.6, 124, 5,189."""
    x = float(x)
    if abs(x) >= 100:
        return f"{x:,.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.2f}"


def tnum(x: float) -> str:
    """A target as written: 10, 1.7, 150."""
    return f"{float(x):,g}"


def target(text: str, met: bool) -> str:
    return f"{text}: {'met' if met else '**not met**'}"


def _triangulation(j: dict) -> list[tuple]:
    t = j["targets"]
    cmd = "`python benchmarks/bench_triangulation.py`"
    what = f"triangulation, {j['keypoints']} keypoints × {j['views']} views, {j['outlier_rate']:.0%} outliers"
    ours = j["ours_ms_per_frame"]
    worse = j["baseline"]["mean_error_mm"] / j["ours"]["mean_error_mm"]
    return [
        (
            what,
            f"{num(ours)} ms/frame",
            "–",
            target(f"≤ {tnum(t['ms_per_frame_max'])} ms", ours <= t["ms_per_frame_max"]),
            cmd,
        ),
        (
            "… against the same robust algorithm as a per-keypoint OpenCV loop",
            f"loop {num(j['robust_loop_ms_per_frame'])} ms/frame",
            f"{num(j['speedup_vs_robust_loop'])}×",
            target(f"≥ {tnum(t['speedup_vs_robust_loop_min'])}×", bool(j["meets_robust_loop_target"])),
            cmd,
        ),
        (
            f"… against a best-pair `cv2.triangulatePoints` loop (one 2-view solve per keypoint, {num(worse)}× the mean "
            "error)",
            f"loop {num(j['baseline_ms_per_frame'])} ms/frame",
            f"{num(j['speedup'])}×",
            target(f"≥ {tnum(t['speedup_min'])}×", bool(j["meets_targets"])),
            cmd,
        ),
    ]


def _fitting(j: dict) -> list[tuple]:
    t, met, ms = j["targets"], j["met"], j["stage_ms"]
    cmd = "`python benchmarks/bench_fitting.py`"
    n = j["frames"]
    rows = [
        (
            f"fit_torso + fit_keypoints, median of {n} frames",
            f"{num(j['torso_plus_keypoints_ms'])} ms/frame",
            "–",
            target(f"≤ {tnum(t['torso_plus_keypoints_ms'])} ms", met["torso_plus_keypoints_ms"]),
            cmd,
        ),
        (
            "each fit_icp pass (1 / 2)",
            f"{num(ms['fit_icp_1'])} / {num(ms['fit_icp_2'])} ms/frame",
            "–",
            target(f"≤ {tnum(t['icp_ms'])} ms", met["icp_ms"]),
            cmd,
        ),
    ]
    sm = j["solvers"]["summary"]
    if sm:
        f = sm["frames"]
        ours = sm["total_seconds"]["ours"] / f
        goal = f"≥ {tnum(t['baseline_ratio'])}× at equal or lower cost"
        for ref, label in (
            ("scipy_jac", "with our analytic Jacobian (the solver baseline)"),
            ("scipy_fd", "with a finite-difference Jacobian"),
        ):
            s = sm[ref]
            excess = 100 * s["ours_cost_excess_max"]
            cost = f"our final cost at most {excess:.3f}% above its" if excess > 0 else "our final cost ≤ its"
            extra = (
                f"; {num(s['ratio_all_phases_vs_ours_dense'])}× our LM on the same dense Jacobian"
                if "ratio_all_phases_vs_ours_dense" in s
                else ""
            )
            rows.append(
                (
                    f"`scipy.optimize.least_squares` (trf) {label}: the four fit phases, {f} frames, same start",
                    f"ours {num(ours)} s, scipy {num(sm['total_seconds'][ref] / f)} s per frame; {cost}",
                    f"{num(s['ratio_all_phases'])}× (per phase: median {num(s['ratio_per_phase_median'])}×, "
                    f"min {num(s['ratio_per_phase_min'])}×){extra}",
                    target(goal, met[f"baseline_ratio_{ref}"]),
                    cmd,
                )
            )
    w, mem = j["workers"], j["memory"]
    if w:
        rows.append(
            (
                f"whole pipeline, {w['frames']} frames, LocalCluster",
                f"{num(w['workers_1_s'])} s with 1 worker, {num(w['workers_2_s'])} s with 2",
                f"{num(w['speedup'])}× (2 workers over 1)",
                target(f"≥ {tnum(t['workers_speedup'])}×", met["workers_speedup"]),
                cmd,
            )
        )
        per = "; ".join(
            f"{k} worker{'s' if k != '1' else ''}: {' / '.join(num(x) for x in v['peak_rss_mb'])} MB"
            for k, v in sorted(mem["workers"].items())
        )
        bp = mem["benchmark_process_peak_rss_mb"]["at_end"]
        rows.append(
            (
                "… peak RSS of each worker process (VmHWM)",
                f"{per} (the benchmark process itself: {num(bp)} MB)",
                "–",
                "–",
                cmd,
            )
        )
    return rows


def _models(j: dict) -> list[tuple]:
    t = j["targets_ms"]
    ours = {r["model"]: r for r in j["results"]}["frankenstein"]
    ratio = j.get("torch_over_ours") or {}
    cmd = "`python benchmarks/bench_models.py`"
    rows = []
    for key, label in (("forward_keypoint_jacobian", "keypoint"), ("forward_vertex_jacobian", "all-vertex")):
        ms = ours[key + "_ms"]
        r = ratio.get(key + "_ms")
        base = f"{num(r)}× `torch.func` on Anny (different models: an order of magnitude)" if r else "–"
        rows.append(
            (
                f"Frankenstein forward + {label} Jacobian",
                f"{num(ms)} ms",
                base,
                target(f"≤ {tnum(t[key])} ms", ms <= t[key]),
                cmd,
            )
        )
    return rows


def _simulate(j: dict) -> list[tuple]:
    c = j["config"]
    cmd = "`python benchmarks/bench_simulate.py`"
    what = (
        f"simulating the demo sample ({c['frames']} frames, {c['views']} + {c['eval_views']} views, "
        f"{c['width']}×{c['height']}), {c['workers']} workers"
    )
    wall, goal = j["wall_seconds"], j["target_wall_seconds"]
    rows = [
        (
            what,
            f"{num(wall)} s ({j['share_by_stage']['render']:.0%} rendering)",
            "–",
            target(f"≤ {tnum(goal)} s", wall <= goal),
            cmd,
        )
    ]
    mem = j.get("memory")
    if mem:
        per = " / ".join(num(x) for x in mem["worker"]["peak_rss_mb"])
        rows.append(
            (
                "… peak RSS of each worker process (VmHWM)",
                f"{per} MB (the benchmark process itself: {num(mem['benchmark_process_peak_rss_mb'])} MB)",
                "–",
                "–",
                cmd,
            )
        )
    return rows


def _flow(j: dict) -> list[tuple]:
    t, p = j["targets"], j["flow_pass"]
    cmd = "`python benchmarks/bench_flow.py`"
    m = j["flow_methods"]
    crop, full = m[f"{j['method']}-crop"], m[f"{j['method']}-full"]
    return [
        (
            f"one optical-flow pass (`flow_1`), {p['views']} views, median of {len(p['frames'])} frames",
            f"{num(p['median_s'])} s/frame",
            "–",
            target(f"≤ {tnum(t['flow_pass_s_max'])} s", p["median_s"] <= t["flow_pass_s_max"]),
            cmd,
        ),
        (
            f"… dense flow ({j['method']}) on the crop around the person against the whole image, end-point error of the "
            "ground truth's visible vertices",
            f"crop {num(crop['ms_per_view'])} ms/view, EPE median {crop['epe_median_px']:.3f} px "
            f"(full image: {num(full['ms_per_view'])} ms, {full['epe_median_px']:.3f} px)",
            f"{num(j['crop_speedup'])}×",
            target(
                f"≥ {tnum(t['crop_speedup_min'])}× at equal EPE",
                j["crop_speedup"] >= t["crop_speedup_min"] and j["crop_epe_ratio"] <= 1.02,
            ),
            cmd,
        ),
    ]


BUILDERS = {
    "triangulation": _triangulation,
    "fitting": _fitting,
    "models": _models,
    "simulate": _simulate,
    "flow": _flow,
}


def load_results(folder: Path = RESULTS) -> dict[str, dict]:
    """The benchmarks' JSON records by name (FILES); a missing or unreadable file is an error naming it."""
    out = {}
    for name in FILES:
        path = Path(folder) / f"{name}.json"
        try:
            out[name] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise FileNotFoundError(f"{path}: cannot read the benchmark record ({exc})") from exc
    return out


def render(results: dict[str, dict]) -> str:
    """The page's region (intro line and markdown table), without the markers."""
    lines = [INTRO, "", "| what | figure | baseline ratio | target | command |", "|---|---|---|---|---|"]
    for name in FILES:
        try:
            rows = BUILDERS[name](results[name])
        except KeyError as exc:
            raise KeyError(f"benchmarks/results/{name}.json: no field {exc} (rerun the benchmark?)") from exc
        lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    loads = []
    for name in FILES:
        machine = results[name].get("machine")
        la = machine.get("load_average_1_5_15_min") if isinstance(machine, dict) else None
        if la:
            loads.append(f"{name} {la['start'][0]:.1f} at the start, {la['end'][0]:.1f} at the end")
    if loads:
        lines += [
            "",
            "Other jobs share these 2 cores, so absolute times grow with the load (1-minute load average "
            f"recorded by the benchmarks: {'; '.join(loads)}); ratios are measured within one run.",
        ]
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
        results=RESULTS,
        load=load_results,
        render=render,
        what="the speed table",
    )


if __name__ == "__main__":
    raise SystemExit(main())
