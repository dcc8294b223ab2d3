"""Benchmark: per-person fitting of a crowd with bodies (issue 15, part 4): `simulate-crowd --bodies` on disk, then
`totalcapture run` through `fit_icp_2` with `ingest.max_people` = people, evaluated per person against the
ground-truth keypoints and meshes.

Per seed (default 201; seed 7 is the development seed used to try the script, never reported): 3 people, 16 views
of 1920x1080, 24 frames, default `CrowdConfig` detections (detector-like noise, limb swaps, occlusion, ghosts,
hand mix-ups) of the people's own keypoints (the `realistic` preset's simulator keypoints), the `realistic`
preset's people (wide population, clothing), cloud (estimated normals, floor, clutter) and calibration errors.

- crowd: per matched (gt person, slot) the body keypoint error (mm) and the area-weighted surface error (mm, both
  directions, `evaluate`'s `surface_area_mm`) after `fit_keypoints` and after `fit_icp_2`;
- whole cloud: the same run with every person fitted to the whole cloud (`pipeline.stages.fit.person_clouds`
  replaced, in this process, by one that gives no shares), after `fit_icp_2`;
- alone: each person of `--alone` (default: person 0) simulated alone on the same path with the same mesh and
  keypoints (`write_crowd(..., only=(k,))`, detections drawn anew), through the single-person pipeline
  (`max_people` 1); the issue's target: crowd body error after the fits within 20 % of this.

`--min-separation M` draws a closer crowd (`CrowdConfig.min_separation_m`, default 0.5 m between pelvises).
Writes `benchmarks/results/multiperson_fit.json` (or `--out`).
Run: `.venv/bin/python benchmarks/bench_multiperson_fit.py [--seeds 201] [--frames 24] [--alone 0 1 2]`
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.report.evaluate import evaluate
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.pipeline.stages import fit as fit_stages
from totalcapture.schemas.config import PipelineConfig

RESULTS = Path(__file__).resolve().parent / "results" / "multiperson_fit.json"
STAGES = ("fit_keypoints", "fit_icp_2")
METRICS = ("body_mm", "hands_mm", "face_mm", "surface_area_mm", "surface_mean_mm", "surface_body_mm")


def _pick(row: dict) -> dict:
    return {k: row[k] for k in METRICS if k in row}


def _run(root: Path, work: Path, people: int, scheduler: str, workers: int) -> tuple[dict, dict, float, np.ndarray]:
    """Run through fit_icp_2 and evaluate; returns the evaluation rows, task seconds, wall seconds and fit_icp_2's
    params (frame, person, param)."""
    config = PipelineConfig.model_validate({"ingest": {"max_people": people}})
    t0 = time.perf_counter()
    res = run_pipeline(root, str(work), config, scheduler=scheduler, workers=workers, until="fit_icp_2", progress=False)
    wall = time.perf_counter() - t0
    if not res.ok:
        raise RuntimeError(f"{work}: failed frames {res.summary.failed}")
    seq_name = next(iter(res.plan.contexts))
    params = np.asarray(res.instances[("fit_icp_2", seq_name)].group["params"][...], np.float64)
    return evaluate(str(work), stages=STAGES), res.summary.to_json()["task_seconds"], wall, params


def _per_person(rows: dict) -> dict[int, dict]:
    """{gt person: {stage: metrics, 'slot': s}} of a multi-person evaluation."""
    out: dict[int, dict] = {}
    for stage in STAGES:
        for p in rows[stage]["persons"]:
            if p["person"] is None:
                continue
            out.setdefault(p["person"], {"slot": p["slot"]})[stage] = _pick(p)
    return out


def run_seed(
    seed: int, people: int, frames: int, views: int, alone: list[int], tmp: Path, scheduler: str, workers: int, **crowd
) -> dict:
    t0 = time.perf_counter()
    root, seq = write_crowd(tmp / f"seq{seed}", people, frames, views, seed=seed, bodies=True, **crowd)
    sim_s = time.perf_counter() - t0
    rows, secs, wall, params = _run(root, tmp / f"work{seed}", people, scheduler, workers)
    persons = _per_person(rows)
    result = {
        "seed": seed,
        "simulate_s": sim_s,
        "points_per_frame": json.loads((layout.gt_simulation_file(root)).read_text())["bodies"]["points_per_frame"],
        "person_match": rows["fit_icp_2"].get("person_match"),
        "identity_switches": rows["fit_icp_2"].get("identity_switches"),
        "mean": {stage: _pick(rows[stage]) for stage in STAGES},
        "wall_s": wall,
        "task_seconds": secs,
    }
    # every person fitted to the whole cloud (no shares), the same run otherwise
    share = fit_stages.person_clouds
    fit_stages.person_clouds = lambda *args, **kwargs: None
    try:
        rows_w, _, wall_w, params_w = _run(root, tmp / f"work{seed}_whole", people, scheduler, workers)
    finally:
        fit_stages.person_clouds = share
    for g, p in _per_person(rows_w).items():
        persons.setdefault(g, {})["fit_icp_2_whole_cloud"] = p.get("fit_icp_2", {})
    result["mean"]["fit_icp_2_whole_cloud"] = _pick(rows_w["fit_icp_2"])
    result["whole_cloud_wall_s"] = wall_w
    both = np.isfinite(params) & np.isfinite(params_w)
    result["whole_cloud_params_max_abs_diff"] = float(np.max(np.abs(params - params_w)[both])) if both.any() else None
    for k in alone:
        one, _ = write_crowd(
            tmp / f"alone{seed}_{k}", people, frames, views, seed=seed, bodies=True, only=(k,), **crowd
        )
        rows_a, _, wall_a, _ = _run(one, tmp / f"work{seed}_alone{k}", 1, scheduler, workers)
        persons.setdefault(k, {})["alone"] = {stage: _pick(rows_a[stage]) for stage in STAGES}
        persons[k]["alone_wall_s"] = wall_a
        for stage in STAGES:
            crowd_mm, alone_mm = persons[k].get(stage, {}).get("body_mm"), persons[k]["alone"][stage].get("body_mm")
            if crowd_mm is not None and alone_mm:
                persons[k].setdefault("body_ratio_crowd_over_alone", {})[stage] = crowd_mm / alone_mm
    result["persons"] = {str(g): persons[g] for g in sorted(persons)}
    result["found_person_frames"] = int(seq.present.sum())
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[201])
    ap.add_argument("--people", type=int, default=3)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--alone", type=int, nargs="*", default=[0], help="people also simulated and fitted alone")
    ap.add_argument(
        "--scheduler",
        default="threads",
        help="in-process (threads | synchronous): the whole-cloud variant replaces a function of this process",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--min-separation",
        type=float,
        default=None,
        help="CrowdConfig.min_separation_m (default 0.5 m between pelvises): closer crowds",
    )
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    crowd = {} if args.min_separation is None else {"min_separation_m": args.min_separation}
    if args.scheduler not in ("threads", "synchronous"):
        raise SystemExit("--scheduler: threads or synchronous (the whole-cloud variant needs this process)")
    logging.basicConfig(level=logging.ERROR)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            rows.append(
                run_seed(
                    seed,
                    args.people,
                    args.frames,
                    args.views,
                    args.alone,
                    Path(tmp),
                    args.scheduler,
                    args.workers,
                    **crowd,
                )
            )
            r = rows[-1]
            for g, p in r["persons"].items():
                line = [f"seed {seed} person {g} (slot {p.get('slot')}):"]
                for stage in (*STAGES, "fit_icp_2_whole_cloud"):
                    m = p.get(stage, {})
                    line.append(
                        f"{stage} body {m.get('body_mm', float('nan')):.1f} surf "
                        f"{m.get('surface_area_mm', float('nan')):.2f}"
                    )
                if "alone" in p:
                    line.append(
                        "alone: "
                        + ", ".join(
                            f"{s} body {p['alone'][s].get('body_mm', float('nan')):.1f} surf "
                            f"{p['alone'][s].get('surface_area_mm', float('nan')):.2f}"
                            for s in STAGES
                        )
                    )
                print("; ".join(line))
            print(
                f"seed {seed}: identity switches {r['identity_switches']}, crowd run {r['wall_s']:.0f} s; whole "
                f"cloud vs shares: params differ by at most {r['whole_cloud_params_max_abs_diff']}"
            )
    out = {
        "people": args.people,
        "frames": args.frames,
        "views": args.views,
        "preset": "realistic",
        "crowd": crowd,
        "alone": args.alone,
        "scheduler": args.scheduler,
        "workers": args.workers,
        "per_seed": rows,
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "threads": 1,
            "load_average_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
    }
    write_result(out, args.out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
