"""Benchmark: simulating the demo sample (16 fitting + 5 evaluation views, 60 frames, 960x540) on 2 cores.

Runs `pipeline.sim.simulate.simulate` on a dask LocalCluster of `--workers` single-threaded processes (default 2) and
reports the wall time (target <= 120 s) and the share of the per-frame CPU time spent rendering (ray casting and
shading), detecting, fusing point clouds and writing files. Optionally writes the preview contact sheet.
Also measures the triangulation accuracy of visible body keypoints against ground truth at the default noise,
and the peak memory of each worker process (VmHWM, see `benchmarks/_memory.py`) and, separately, of this process
(the driver: the LocalCluster's scheduler and nannies, the subject and its posed meshes).
Prints a table and writes `benchmarks/results/simulate.json`.

Run: `.venv/bin/python benchmarks/bench_simulate.py [--preview assets/preview_sample.png]`
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _memory import WorkerPeaks, self_peak_mb
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_detections
from totalcapture.pipeline.sim.simulate import simulate, write_preview
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.capture.triangulation import triangulate


def triangulation_error_mm(seq: Path) -> dict[str, float]:
    man = discover_sequence(seq)
    fit = man.rig.fit_cameras
    det = np.stack([read_frame_detections(man, f, fit)[0] for f in man.frames])
    tri = triangulate(det, man.rig.arrays(fit), TOTAL_137.group, TriangulateConfig())
    gt = np.load(layout.gt_keypoints_file(seq))["body25"]
    vis = np.load(seq / "gt" / "visibility.npz")
    names = list(vis["cameras"])
    n_vis = vis["visible"][:, [names.index(c) for c in fit], :25].sum(axis=1)
    ok = (n_vis >= 2) & np.all(np.isfinite(tri.xyz[:, :25]), axis=-1)
    err = np.linalg.norm(tri.xyz[:, :25] - gt, axis=-1)[ok] * 1000
    return {
        "mean_mm": float(err.mean()),
        "median_mm": float(np.median(err)),
        "p95_mm": float(np.percentile(err, 95)),
        "supported_fraction": float(ok.mean()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=None, help="sequence directory (default: a temporary one)")
    ap.add_argument("--preview", default=None, help="also write the preview contact sheet here")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "simulate.json"))
    args = ap.parse_args()
    config = SimulationConfig(frames=args.frames)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "seq"
        t0 = time.perf_counter()
        with WorkerPeaks() as peaks:
            simulate(out, config, scheduler="local", workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        driver_mb = self_peak_mb()
        timing = json.loads((layout.gt_simulation_file(out)).read_text())["timing"]
        accuracy = triangulation_error_mm(out)
        if args.preview:
            write_preview(out, args.preview)
        size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    stages = timing["seconds_by_stage_cpu"]
    total_cpu = sum(stages.values())
    shares = {k: v / total_cpu for k, v in stages.items()}
    result = {
        "config": {
            "frames": config.frames,
            "views": config.views,
            "eval_views": config.eval_views,
            "width": config.width,
            "height": config.height,
            "workers": args.workers,
        },
        "wall_seconds": wall,
        "target_wall_seconds": 120.0,
        "seconds_by_stage_cpu": stages,
        "share_by_stage": shares,
        "seconds_driver": timing["seconds_subject"],
        "points_per_frame": timing["points_per_frame"],
        "output_megabytes": size_mb,
        "memory": {"worker": peaks.summary(), "benchmark_process_peak_rss_mb": round(driver_mb, 1)},
        "triangulation_body_error": accuracy,
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_average_1_5_15_min": {"start": load_start, "end": os.getloadavg()},
        },
    }
    print(
        f"simulate {config.frames} frames x {config.views}+{config.eval_views} views {config.width}x{config.height}"
        f" on {args.workers} workers: {wall:.1f} s wall (target 120 s)"
    )
    print(f"{'stage':<12}{'cpu s':>10}{'share':>8}")
    for k, v in stages.items():
        print(f"{k:<12}{v:>10.1f}{shares[k]:>8.1%}")
    print(f"output {size_mb:.0f} MB, {timing['points_per_frame']:.0f} points/frame")
    print(
        f"peak RSS per worker process: {', '.join(f'{m:.0f}' for m in peaks.summary()['peak_rss_mb'])} MB; "
        f"this process (driver, scheduler): {driver_mb:.0f} MB"
    )
    print(
        "body triangulation error (visible in >= 2 views): mean {mean_mm:.2f} mm, median {median_mm:.2f} mm, "
        "p95 {p95_mm:.2f} mm".format(**accuracy)
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
