"""Benchmark: several people through the pipeline (issue 15, parts 2-4): `simulate-crowd` on disk, then
`totalcapture run` (ingest with association -> track -> triangulate) with `ingest.max_people` = people.

Per seed (default: the association benchmark's test seeds 101-105), 3 people, 16 views of 1920x1080, 60 frames,
default `CrowdConfig` (detector-like noise, limb swaps, occlusion, ghosts 0.15 per view, hand mix-ups):

- found: fraction of the (frame, true person) pairs with the person reported in >= 3 views in which a slot of
  `triangulate` holds them (mean body keypoint distance < 0.1 m, the nearest slot to them); target >= 98 %;
- switches: times a true person's slot changes between frames where they are found (target 0);
- body error: mean over frames, persons and BODY_25 keypoints of triangulate's keypoints3d against the ground
  truth, metres, and the oracle's (the same detections grouped by their true labels, triangulated with the same
  settings); target: ratio <= 1.2;
- ingest / track / triangulate task seconds per frame (synchronous scheduler, one thread).

Writes `benchmarks/results/multiperson_pipeline.json`.
Run: `.venv/bin/python benchmarks/bench_multiperson_pipeline.py [--seeds 101 102] [--frames 60]`
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import tempfile
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.io.panoptic import discover_sequence
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.schemas.config import PipelineConfig, TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import triangulate

RESULTS = Path(__file__).resolve().parent / "results" / "multiperson_pipeline.json"
BODY = TOTAL_137.slices["body25"]
STRESS = {"noise_scale": 1.5, "false_per_view": 0.5, "mixup_probability": 0.5}
"""The harder crowd of `bench_association.py` (with 4 people)."""


def oracle(seq, cameras, n_f: int, n_p: int) -> np.ndarray:
    """(frame, true person, 137, 3) each person's own detections triangulated."""
    det = seq.detections
    own = np.full((n_f, n_p, det.shape[1], len(TOTAL_137), 3), np.nan)
    own[..., 2] = 0.0
    for k in range(n_p):
        f, v, d = np.nonzero(seq.person == k)
        own[f, k, v] = det[f, v, d]
    tri = triangulate(own.reshape(n_f * n_p, *own.shape[2:]), cameras, TOTAL_137.group, TriangulateConfig())
    return tri.xyz.reshape(n_f, n_p, len(TOTAL_137), 3)


def run_seed(seed: int, people: int, frames: int, views: int, tmp: Path, **crowd) -> dict:
    root, seq = write_crowd(tmp / f"seq{seed}", people, frames, views, seed=seed, **crowd)
    config = PipelineConfig.model_validate({"ingest": {"max_people": people}})
    res = run_pipeline(
        root, str(tmp / f"work{seed}"), config, scheduler="synchronous", until="triangulate", progress=False
    )
    seq_name = next(iter(res.plan.contexts))
    kp = np.asarray(res.instances[("triangulate", seq_name)].group["keypoints3d"][...])[..., :3].astype(np.float64)
    gt = seq.keypoints_world
    d = np.nanmean(np.linalg.norm(kp[:, :, None, BODY] - gt[:, None, :, BODY], axis=-1), axis=-1)  # (f, slot, k)
    visible = (seq.views_detected >= 3) & seq.present
    held = np.full((frames, people), -1)
    for f in range(frames):
        for k in range(people):
            col = np.where(np.isfinite(d[f, :, k]), d[f, :, k], np.inf)
            s = int(np.argmin(col))
            if col[s] < 0.1:
                held[f, k] = s
    found = (held >= 0) & visible
    switches = 0
    for k in range(people):
        slots = held[found[:, k], k]
        switches += int(np.sum(slots[1:] != slots[:-1]))
    ours = np.full_like(gt, np.nan)
    for f, k in zip(*np.nonzero(held >= 0)):
        ours[f, k] = kp[f, held[f, k]]
    rig = discover_sequence(root).rig
    orc = oracle(seq, rig.arrays(rig.fit_cameras), frames, people)
    mask = found[..., None]
    err = float(np.nanmean(np.where(mask, np.linalg.norm(ours[..., BODY, :] - gt[..., BODY, :], axis=-1), np.nan)))
    err_o = float(np.nanmean(np.where(mask, np.linalg.norm(orc[..., BODY, :] - gt[..., BODY, :], axis=-1), np.nan)))
    secs = res.summary.to_json()["task_seconds"]
    return {
        "seed": seed,
        "found_fraction": float(found.sum() / max(visible.sum(), 1)),
        "identity_switches": switches,
        "body_error_m": err,
        "oracle_body_error_m": err_o,
        "error_ratio": err / err_o,
        "ms_per_frame": {s: 1000.0 * secs[s] / (frames if s != "track" else 1) for s in secs},
        "track_ms_total": 1000.0 * secs.get("track", 0.0),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104, 105])
    ap.add_argument("--people", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument(
        "--stress",
        action="store_true",
        help="the association benchmark's harder crowd: 4 people, 1.5 x noise, 0.5 ghosts per view, "
        "hand mix-ups 0.5 (writes multiperson_pipeline_stress.json)",
    )
    args = ap.parse_args()
    crowd = STRESS if args.stress else {}
    people = 4 if args.stress else args.people
    logging.basicConfig(level=logging.ERROR)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            rows.append(run_seed(seed, people, args.frames, args.views, Path(tmp), **crowd))
            r = rows[-1]
            print(
                f"seed {seed}: found {r['found_fraction']:.3f}, switches {r['identity_switches']}, body "
                f"{r['body_error_m'] * 1000:.1f} mm vs oracle {r['oracle_body_error_m'] * 1000:.1f} mm "
                f"(x{r['error_ratio']:.3f}); ms/frame {', '.join(f'{k} {v:.1f}' for k, v in r['ms_per_frame'].items() if k != 'track')}"
                f", track {r['track_ms_total']:.0f} ms total"
            )
    out = {
        "people": people,
        "crowd": crowd,
        "frames": args.frames,
        "views": args.views,
        "per_seed": rows,
        "found_fraction_min": min(r["found_fraction"] for r in rows),
        "identity_switches_total": sum(r["identity_switches"] for r in rows),
        "error_ratio_max": max(r["error_ratio"] for r in rows),
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "threads": 1,
        },
    }
    results = RESULTS.with_name(RESULTS.stem + "_stress.json") if args.stress else RESULTS
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps(out, indent=1))
    print(
        f"found >= {out['found_fraction_min']:.3f}, switches {out['identity_switches_total']}, error ratio <= "
        f"{out['error_ratio_max']:.3f}; wrote {results}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
