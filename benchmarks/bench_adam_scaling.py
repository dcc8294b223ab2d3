"""How the Adam build scales with workers: the same population built from scratch with 1 and with N workers.

Run: `.venv/bin/python benchmarks/bench_adam_scaling.py [--subjects 8 --poses 3 --components 8 --workers 1,2]`
(a LocalCluster of one-thread worker processes per count; sets the BLAS thread variables to 1 itself). Writes
`benchmarks/results/adam_scaling.json`.

The population is simulated once; each worker count then runs the whole build graph (every Frankenstein fit,
`adam_targets`, `adam_delta`, `adam_shape`) into a fresh work folder, so nothing is cached between them. The
counts alternate twice (1, N, 1, N) and the figure is the mean of each count's wall times: this machine's speed
drifts over minutes. Speed-up = wall(1 worker) / wall(N); parallel efficiency = speed-up / N. The arrays of the
last reduction are compared between the counts (the scheduler must not change the result).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.sim.dataset import DEFAULT_BASE, simulate_dataset
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig
from totalcapture.schemas.config import PipelineConfig

ROOT = Path(__file__).resolve().parents[1]


def build_seconds(dataset: Path, work: Path, config: PipelineConfig, workers: int) -> tuple[float, dict]:
    """Wall seconds of the whole build into the fresh folder `work`, and adam_shape's arrays."""
    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    res = run_pipeline(dataset, str(work), config, "local", workers, until="adam_shape", progress=False)
    seconds = time.perf_counter() - t0
    failed = [r.error for r in res.summary.failed if r.stage.startswith("adam")]
    if failed:
        raise SystemExit("the build failed:\n" + "\n".join(failed))
    shape = res.instances[("adam_shape", None)]
    return seconds, {k: shape.read_reduction(k) for k in ("mean", "components")}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=8)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--components", type=int, default=8)
    ap.add_argument("--workers", default="1,2", help="two worker counts, the first the baseline")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "adam_scaling.json"))
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    if len(counts) != 2 or min(counts) < 1:
        raise SystemExit(f"--workers {args.workers!r}: expected two counts, e.g. 1,2")
    cfg = PipelineConfig(adam=AdamConfig(build=True, shape=AdamShapeConfig(components=args.components)))
    load_before = os.getloadavg()
    walls: dict[int, list[float]] = {w: [] for w in counts}
    arrays = {}
    with tempfile.TemporaryDirectory(prefix="bench_adam_scaling_") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        dataset = simulate_dataset(
            tmp / "pop",
            args.subjects,
            args.poses,
            0,
            seed=0,
            base=DEFAULT_BASE,
            scheduler="local",
            workers=max(counts),
            progress=False,
        )
        simulate_s = time.perf_counter() - t0
        for w in (*counts, *counts):
            seconds, arrays[w] = build_seconds(dataset, tmp / f"work_{w}", cfg, w)
            walls[w].append(seconds)
            print(f"{w} worker(s): {seconds:.1f} s", flush=True)
    base, other = counts
    mean = {w: float(np.mean(v)) for w, v in walls.items()}
    speedup = mean[base] / mean[other]
    same = all(np.array_equal(arrays[base][k], arrays[other][k], equal_nan=True) for k in arrays[base])
    result = {
        "command": f"benchmarks/bench_adam_scaling.py --subjects {args.subjects} --poses {args.poses} "
        f"--components {args.components} --workers {args.workers}",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "frames": args.subjects * args.poses,
        "simulate_s": round(simulate_s, 1),
        "build_wall_s": {str(w): [round(x, 1) for x in v] for w, v in walls.items()},
        "build_wall_mean_s": {str(w): round(v, 1) for w, v in mean.items()},
        "speedup": round(speedup, 3),
        "parallel_efficiency": round(speedup * base / other, 3),
        "same_shape_space": same,
    }
    write_result(result, args.out, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
