"""The real job of issue 26: videos of a few cameras at 1920x1088, detection and the whole capture, wall time.

Simulates one sequence (the `realistic` preset: a clothed subject, detector-like everything), then writes what a
user brings: one MP4 per fitting camera (`videos/<camera>.mp4`, encoded at the calibrated 1920x1088 by OpenCV's
mp4v writer), the calibration and `sequence.yaml`, and nothing else (no images, no OpenPose files, no point
clouds, no empty-studio frames). `totalcapture run` then does everything: the built-in detector on the videos,
triangulation, the fits with MediaPipe's person segmentation as the surface cue, the three flow passes, on a
LocalCluster with `--workers` workers. Reports the wall time, the task seconds per stage (detection's share beside
the capture's) and the accuracy of `flow_3` against the simulator's ground truth (keypoints, surface, jitter).

    python benchmarks/bench_real_job.py OUT [--frames 100] [--views 4] [--workers 2] [--seed 31] [--config CFG.yaml]

Results: benchmarks/results/real_job.json (or --out) and a table on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "real_job.json"
DETECTION = ("detect",)
METRICS = (
    "body_mm",
    "hands_mm",
    "face_mm",
    "accel_body_mm",
    "accel_hands_mm",
    "accel_face_mm",
    "jitter_body_mm",
    "surface_area_mm",
    "reproj_body_px",
    "reproj_hands_px",
    "reproj_face_px",
    "reproj_body_model_px",
    "reprojected",
)
"""`flow_3` against the simulator's ground truth, and two figures a user without ground truth has too (issue 28's
real-footage targets): the body's jitter (mm/frame²) and the median reprojection against the detections (px) of the
points the fits matched (`reprojected`: the Adam's detection targets), with the model's own keypoints' beside it."""


def users_folder(seq: Path, dst: Path) -> Path:
    """`dst`: the fitting cameras' images of `seq` as MP4 videos, its calibration, `sequence.yaml` and `gt/` (read
    only by `evaluate`); none of the simulator's detections, clouds or background frames."""
    import cv2
    from totalcapture.pipeline.io.panoptic import discover_sequence, image_path
    from totalcapture.pipeline.io.video import write_video

    man = discover_sequence(seq)
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for entry in seq.iterdir():
        if entry.is_file():
            shutil.copy2(entry, dst / entry.name)
    (dst / "gt").symlink_to((seq / "gt").resolve())
    for cam in man.rig.fit_cameras:
        frames = [cv2.cvtColor(cv2.imread(str(image_path(seq, cam, f))), cv2.COLOR_BGR2RGB) for f in man.frames]
        write_video(dst / "videos" / f"{cam}.mp4", frames, fps=man.fps if getattr(man, "fps", None) else 30.0)
    return dst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="folder for the sequences and the work store")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1088)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--until", default="flow_3")
    ap.add_argument("--config", help="pipeline config YAML (default: the defaults), to compare a setting")
    ap.add_argument("--out", dest="results", default=str(RESULTS))
    args = ap.parse_args()

    from totalcapture.pipeline.commands.common import load_config
    from totalcapture.pipeline.engine.runner import run_pipeline
    from totalcapture.pipeline.report.evaluate import evaluate
    from totalcapture.pipeline.sim.simulate import simulate, simulation_is_current
    from totalcapture.schemas.simulation import preset_config

    config = load_config(args.config)
    out = Path(args.out).resolve()
    sim = preset_config(
        "realistic",
        frames=args.frames,
        views=args.views,
        eval_views=1,
        width=args.width,
        height=args.height,
        motion="gesture",
        seed=args.seed,
    )
    seq = out / "simulated"
    t0 = time.perf_counter()
    if not simulation_is_current(seq, sim):
        simulate(seq, sim, scheduler="local", workers=args.workers, progress=False)
    simulate_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    user = users_folder(seq, out / "videos_only")
    encode_s = time.perf_counter() - t0
    work = out / "work"
    shutil.rmtree(work, ignore_errors=True)
    load_start = list(os.getloadavg())
    walls, stages = {}, {}
    for part in ("detect", args.until):  # detection alone first (it also feeds the person count), then the capture
        t0 = time.perf_counter()
        result = run_pipeline(user, str(work), config, "local", args.workers, until=part, progress=False)
        walls[part] = time.perf_counter() - t0
        for name in result.plan.stage_names:
            recs = [r for r in result.summary.records if r.stage == name]
            if recs:
                stages[name] = {
                    "task_seconds": sum(r.seconds for r in recs),
                    "frames": len(recs),
                    "failed": sum(r.status == 2 for r in recs),
                }
    wall = sum(walls.values())
    load_end = list(os.getloadavg())
    total = sum(s["task_seconds"] for s in stages.values())
    detect = sum(s["task_seconds"] for n, s in stages.items() if n in DETECTION)
    metrics = evaluate(str(work), user / "gt", stages=(args.until,))
    acc = {k: metrics[args.until].get(k) for k in METRICS}
    import cv2
    import scipy

    report = {
        "benchmark": "real_job",
        "args": vars(args),
        "sequence": {"frames": args.frames, "views": args.views, "size": [args.width, args.height], "seed": args.seed},
        "simulate_seconds": simulate_s,
        "encode_seconds": encode_s,
        "wall_seconds": wall,
        "wall_seconds_per_frame": wall / args.frames,
        "wall_seconds_detection": walls["detect"],
        "wall_seconds_capture": walls[args.until],
        "ok": bool(result.ok),
        "stages": stages,
        "task_seconds": total,
        "detect_share": detect / total if total else float("nan"),
        "accuracy": {args.until: acc},
        "machine": {
            "cores": os.cpu_count(),
            "load_average_1_5_15_min": {"start": load_start, "end": load_end},
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "opencv": cv2.__version__,
        },
    }
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(report, indent=1, default=float))
    print(f"{args.views} videos x {args.frames} frames at {args.width}x{args.height}, {args.workers} workers")
    print(
        f"wall {wall:.1f} s ({wall / args.frames:.2f} s/frame): detection {walls['detect']:.1f} s, capture "
        f"{walls[args.until]:.1f} s; task seconds {total:.1f}, detection's share {100 * detect / total:.1f} %"
    )
    for name, s in stages.items():  # a reduction's one task spread over the frames too
        print(f"  {name:18s} {s['task_seconds'] / args.frames:.3f} task-s/frame  ({s['failed']} failed)")
    print("  " + ", ".join(f"{k} {v:.2f}" for k, v in acc.items() if isinstance(v, float)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
