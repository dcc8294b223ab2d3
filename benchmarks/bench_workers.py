"""Scaling with workers on a longer sequence (issue 26): the whole capture with a LocalCluster of 1 and of 2 workers.

Simulates the demo's rig for `--frames` frames (16 fitting + 5 held-out views, 960x540, seed 0; cached under
`--cache`), then runs `ingest` .. `flow_3` fitting the Frankenstein (issue 26's model) with 1, 2, 2 and 1 workers,
start-up included, each into a fresh work folder, and reports the mean wall time per worker count, their ratio and
the task seconds (which grow with 2 workers: each worker process has its own caches and model set-up). The 60-frame
demo's figure is `bench_speedup.py --workers`'s.

    python benchmarks/bench_workers.py [--frames 180] [--cache .cache/bench_workers]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "workers.json"


def main(argv=None) -> int:
    from totalcapture.pipeline.demo import ensure_sample
    from totalcapture.pipeline.engine.runner import run_pipeline
    from totalcapture.schemas.config import PipelineConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=180)
    ap.add_argument("--cache", type=Path, default=Path(".cache/bench_workers"))
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    seq = ensure_sample(args.cache / f"seq{args.frames}", "local", 2, False, frames=args.frames)
    config = PipelineConfig().with_model("frankenstein")
    runs: dict[int, list[dict]] = {1: [], 2: []}
    for n in (1, 2, 2, 1):
        work = args.cache / f"work_{n}"
        shutil.rmtree(work, ignore_errors=True)
        load = list(os.getloadavg())
        t0 = time.perf_counter()
        result = run_pipeline(seq, str(work), config, "local", n, until="flow_3", progress=False)
        wall = time.perf_counter() - t0
        task = sum(r.seconds for r in result.summary.records)
        runs[n].append({"wall_s": wall, "task_s": task, "ok": bool(result.ok), "load_1_5_15_min_start": load})
        print(f"{n} worker(s): wall {wall:.1f} s, task {task:.1f} s, ok {result.ok}", flush=True)
    mean = {n: sum(r["wall_s"] for r in rs) / len(rs) for n, rs in runs.items()}
    report = {
        "benchmark": "workers",
        "frames": args.frames,
        "model": "frankenstein",
        "runs": runs,
        "mean_wall_s": mean,
        "ratio_2_over_1": mean[1] / mean[2],
        "task_s_per_frame": {n: sum(r["task_s"] for r in rs) / len(rs) / args.frames for n, rs in runs.items()},
        "cores": os.cpu_count(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"{args.frames} frames: 1 worker {mean[1]:.1f} s, 2 workers {mean[2]:.1f} s: {mean[1] / mean[2]:.2f}x")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
