"""Speed-up of the whole capture against a baseline commit (issue 26, part 2), side by side on the same sequences.

Run: `.venv/bin/python benchmarks/bench_speedup.py [--baseline f46e22d] [--code HEAD] [--repeats 1]` (one BLAS
thread: `benchmarks/_prologue.py`). Writes `benchmarks/results/speedup.json`; `docs/speed.md`'s speed-up section
quotes it. Takes tens of minutes on a loaded 2-core machine.

Sequences: those of `bench_pipeline_profile.py` (the demo sample, 60 frames, 16 fitting views, 960x540, seed 0;
and `--frames-second` frames of seed `--seed-second`), simulated once into `--cache` (shared with that benchmark,
so neither simulates twice).

Each code (the baseline commit and `--code`, each a `git archive` snapshot first on the run's PYTHONPATH, as
`bench_pipeline_profile.snapshot` makes them; `--code worktree` runs the checkout as it is) runs every sequence
through `run_pipeline(..., scheduler="synchronous", until="flow_3")` with the default config, each run in a fresh
process into a fresh work folder. The runs alternate on each sequence (baseline, new, then new, baseline for a
second repeat, ...) so that a drift of the machine's load falls on both. Per run: task seconds per frame per
stage (`RunResult.summary.records`, every stage `ingest` .. `flow_3`, a reduction's one task divided by the frames
too), the wall time, the 1-minute load before and after; then, outside the timing, the run's own `evaluate`
(`pipeline.report.evaluate`) of `fit_icp_2` and `flow_3` against the sequence's ground truth: keypoint error per
group, acceleration error per group, the area-weighted surface error. ``ratio`` = baseline task seconds / new task
seconds (the mean over repeats of each), per stage and for the whole capture; ``accuracy`` the new figures against
the baseline's (relative change).

`--workers` also times the new code's whole capture on the demo with a `LocalCluster` of 1 and of 2 workers (wall
seconds, start-up included) for the parallel-scaling target.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "speedup.json"
CACHE = ROOT / ".cache" / "bench_pipeline_profile"
UNTIL = "flow_3"
EVALUATED = ("fit_icp_2", "flow_3")
METRICS = ("body_mm", "hands_mm", "face_mm", "accel_body_mm", "accel_hands_mm", "accel_face_mm", "surface_area_mm")
LIMITS = {
    "body_mm": 0.03,
    "hands_mm": 0.03,
    "face_mm": 0.03,
    "surface_area_mm": 0.03,
    "accel_body_mm": 0.10,
    "accel_hands_mm": 0.10,
    "accel_face_mm": 0.10,
}
"""The issue's accuracy budget at flow_3: keypoints and surface within +3 %, acceleration within +10 %."""


# ------------------------------------------------------------------------------------------------ one run (child)
def _load_config():
    """The default config as the command line builds it (`pipeline.commands.common.load_config`; before the
    command modules existed, `pipeline.cli._load_config`), fitting the Frankenstein: the baseline's default model,
    so that both codes do the same work (the default is the bundled Adam since issue 28's switch)."""
    try:
        from totalcapture.pipeline.commands.common import load_config
    except ImportError:
        from totalcapture.pipeline.cli import _load_config as load_config
    config = load_config(None)
    if config.fit_icp.model != "frankenstein":
        config = config.with_model("frankenstein")
    return config


def one_run(seq: Path, work: Path, scheduler: str, workers: int | None, evaluate: bool) -> dict:
    """Run the pipeline on `seq` up to `UNTIL` into the fresh folder `work`; task seconds per stage, accuracy."""
    from totalcapture.pipeline.engine.runner import run_pipeline

    shutil.rmtree(work, ignore_errors=True)
    config = _load_config()
    load_start = list(os.getloadavg())
    t0, cpu0 = time.perf_counter(), time.process_time()
    result = run_pipeline(seq, str(work), config, scheduler, workers, until=UNTIL, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    load_end = list(os.getloadavg())
    stages: dict[str, dict] = {}
    for name in result.plan.stage_names:
        recs = [r for r in result.summary.records if r.stage == name]
        stages[name] = {
            "tasks_seconds": sum(r.seconds for r in recs),
            "frames": len(recs),
            "failed": sum(r.status == 2 for r in recs),
        }
    out = {
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "ok": result.ok,
        "stages": stages,
        "load_average_1_5_15_min": {"start": load_start, "end": load_end},
    }
    if evaluate:
        from totalcapture.pipeline.report.evaluate import evaluate as evaluate_work

        t0 = time.perf_counter()
        ev = evaluate_work(str(work), seq / "gt", stages=EVALUATED)
        out["accuracy"] = {s: {m: ev[s].get(m) for m in METRICS} for s in EVALUATED if s in ev}
        out["evaluate_seconds"] = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)
    return out


def _child(args) -> int:
    import totalcapture

    print(f"  totalcapture from {Path(totalcapture.__file__).parent}", flush=True)
    res = one_run(
        Path(args.child_seq), Path(args.child_work), args.child_scheduler, args.child_workers, not args.child_no_eval
    )
    Path(args.child_out).write_text(json.dumps(res, indent=1, default=float))
    return 0


def run_in_process(
    seq: Path,
    work: Path,
    code: Path | None,
    scheduler: str = "synchronous",
    workers: int | None = None,
    evaluate: bool = True,
) -> dict:
    """`one_run` in a fresh Python process importing `totalcapture` from `code` (a snapshot; None: the checkout)."""
    out = work.with_suffix(".json")
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child-seq",
        str(seq),
        "--child-work",
        str(work),
        "--child-out",
        str(out),
        "--child-scheduler",
        scheduler,
    ]
    if workers is not None:
        cmd += ["--child-workers", str(workers)]
    if not evaluate:
        cmd.append("--child-no-eval")
    env = dict(os.environ)
    if code is not None:  # ahead of the editable install's finder, which comes after sys.path
        env["PYTHONPATH"] = os.pathsep.join([str(code), *filter(None, [env.get("PYTHONPATH")])])
    print(
        f"run of {seq} with {code or 'the checkout'} ({scheduler}{'' if workers is None else f', {workers}'})",
        flush=True,
    )
    subprocess.run(cmd, check=True, env=env)
    res = json.loads(out.read_text())
    total = sum(s["tasks_seconds"] for s in res["stages"].values())
    print(f"  wall {res['wall_seconds']:.1f} s, tasks {total:.1f} s, ok {res['ok']}", flush=True)
    return res


# ------------------------------------------------------------------------------------------------ summary
def _mean_stage_seconds(runs: list[dict], frames: int) -> dict[str, float]:
    names = runs[0]["stages"]
    return {n: float(np.mean([r["stages"][n]["tasks_seconds"] for r in runs])) / frames for n in names}


def compare(base: list[dict], new: list[dict], frames: int) -> dict:
    """Task seconds per frame (mean over repeats) per stage and whole, their ratios, and the accuracy change."""
    b, n = _mean_stage_seconds(base, frames), _mean_stage_seconds(new, frames)
    out = {
        "baseline_task_s_per_frame": b,
        "new_task_s_per_frame": n,
        "ratio_per_stage": {k: b[k] / n[k] if n.get(k) else None for k in b},
        "baseline_total_task_s_per_frame": sum(b.values()),
        "new_total_task_s_per_frame": sum(n.values()),
        "ratio": sum(b.values()) / sum(n.values()),
        "baseline_wall_s": [r["wall_seconds"] for r in base],
        "baseline_cpu_s_per_frame": float(np.mean([r["cpu_seconds"] for r in base])) / frames,
        "new_cpu_s_per_frame": float(np.mean([r["cpu_seconds"] for r in new])) / frames,
        "ratio_cpu": float(np.mean([r["cpu_seconds"] for r in base]) / np.mean([r["cpu_seconds"] for r in new])),
        "new_wall_s": [r["wall_seconds"] for r in new],
    }
    if "accuracy" in base[0] and "accuracy" in new[0]:
        acc = {}
        for stage in EVALUATED:
            rows = {}
            for m in METRICS:
                vb, vn = base[0]["accuracy"].get(stage, {}).get(m), new[0]["accuracy"].get(stage, {}).get(m)
                if vb is None or vn is None:
                    continue
                rows[m] = {"baseline": vb, "new": vn, "change": vn / vb - 1 if vb else None}
                if stage == UNTIL and m in LIMITS:
                    rows[m]["limit"] = LIMITS[m]
                    rows[m]["within"] = bool(vn <= vb * (1 + LIMITS[m]))
            acc[stage] = rows
        out["accuracy"] = acc
        out["accuracy_within_limits"] = all(r.get("within", True) for r in acc.get(UNTIL, {}).values())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="f46e22d", help="the commit to compare with")
    ap.add_argument("--code", default="HEAD", help="the new code: a commit (snapshot) or 'worktree' (this checkout)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each code per sequence (alternating)")
    ap.add_argument("--cache", default=str(CACHE), help="where the sequences are simulated (kept) and the runs work")
    ap.add_argument("--frames-second", type=int, default=20, help="frames of the second sequence (0: demo only)")
    ap.add_argument("--seed-second", type=int, default=1)
    ap.add_argument("--sim-workers", type=int, default=2, help="workers that simulate the sequences (not timed)")
    ap.add_argument("--workers", action="store_true", help="also time the new code with 1 and 2 LocalCluster workers")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--child-seq", help=argparse.SUPPRESS)
    ap.add_argument("--child-work", help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    ap.add_argument("--child-scheduler", default="synchronous", help=argparse.SUPPRESS)
    ap.add_argument("--child-workers", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--child-no-eval", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_seq:
        return _child(args)

    import cv2
    import scipy
    from bench_pipeline_profile import snapshot
    from totalcapture.pipeline.demo import DEMO_SIMULATION, ensure_sample
    from totalcapture.pipeline.io.panoptic import discover_sequence

    cache = Path(args.cache).resolve()
    load_start = list(os.getloadavg())
    sequences = [("demo", ensure_sample(cache / "demo", "local", args.sim_workers, False, **DEMO_SIMULATION))]
    if args.frames_second:
        second = {**DEMO_SIMULATION, "frames": args.frames_second, "seed": args.seed_second}
        name = f"seed{args.seed_second}_{args.frames_second}"
        sequences.append(
            (f"seed{args.seed_second}", ensure_sample(cache / name, "local", args.sim_workers, False, **second))
        )
    work_root = cache / "work_speedup"
    work_root.mkdir(parents=True, exist_ok=True)
    base_code, base_sha = snapshot(args.baseline, cache)
    new_code, new_sha = (None, None) if args.code == "worktree" else snapshot(args.code, cache)
    entries = []
    for label, seq in sequences:
        frames = len(discover_sequence(seq).frames)
        runs: dict[str, list[dict]] = {"baseline": [], "new": []}
        for rep in range(args.repeats):
            order = ("baseline", "new") if rep % 2 == 0 else ("new", "baseline")
            for which in order:
                code = base_code if which == "baseline" else new_code
                runs[which].append(run_in_process(seq, work_root / f"{label}_{which}_{rep}", code))
        entry = {
            "label": label,
            "sequence": str(seq.relative_to(ROOT) if seq.is_relative_to(ROOT) else seq),
            "frames": frames,
            "runs": runs,
            **compare(runs["baseline"], runs["new"], frames),
        }
        print(
            f"{label}: {entry['baseline_total_task_s_per_frame']:.3f} -> {entry['new_total_task_s_per_frame']:.3f} "
            f"task-s/frame, {entry['ratio']:.2f}x; process CPU {entry['baseline_cpu_s_per_frame']:.3f} -> "
            f"{entry['new_cpu_s_per_frame']:.3f} s/frame, {entry['ratio_cpu']:.2f}x",
            flush=True,
        )
        entries.append(entry)
    result = {
        "benchmark": "speedup",
        "until": UNTIL,
        "scheduler": "synchronous",
        "blas_threads": int(os.environ["OPENBLAS_NUM_THREADS"]),
        "baseline": {"commit": base_sha, "asked": args.baseline},
        "code": {"commit": new_sha, "source": "working tree" if new_sha is None else "git archive of the commit"},
        "repeats": args.repeats,
        "sequences": entries,
    }
    if args.workers:
        demo = sequences[0][1]
        frames = len(discover_sequence(demo).frames)
        walls: dict[int, list[dict]] = {1: [], 2: []}
        for rep in range(args.repeats):
            for n in (1, 2) if rep % 2 == 0 else (2, 1):
                res = run_in_process(demo, work_root / f"demo_workers_{n}", new_code, "local", n, evaluate=False)
                walls[n].append(
                    {
                        "wall_seconds": res["wall_seconds"],
                        "task_s_per_frame": sum(s["tasks_seconds"] for s in res["stages"].values()) / frames,
                        "load": res["load_average_1_5_15_min"],
                    }
                )
        mean_wall = {n: float(np.mean([r["wall_seconds"] for r in rs])) for n, rs in walls.items()}
        result["workers"] = {
            "runs": walls,
            "mean_wall_seconds": mean_wall,
            "ratio_2_over_1": mean_wall[1] / mean_wall[2],
        }
        print(
            f"LocalCluster: 1 worker {mean_wall[1]:.1f} s, 2 workers {mean_wall[2]:.1f} s: {mean_wall[1] / mean_wall[2]:.2f}x"
        )
    result["machine"] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cores": os.cpu_count(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "opencv": cv2.__version__,
        "load_average_1_5_15_min": {"start": load_start, "end": list(os.getloadavg())},
    }
    write_result(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
