"""Benchmark: a stage's keypoints against the same after the zero-phase Butterworth low-pass Pose2Sim users apply
(4th order, 6 Hz), on a finished store; and the time the metrics take, single thread.

On the finished frames of `--stage` (default fit_icp_2) of the store in WORK:

- accuracy rows: the stage, the stage + Butterworth, and (with ground truth) the ground truth itself: MPJPE per
  group (mm, with ground truth), acceleration error per group (mm/frame², with ground truth), jitter per group
  (mm/frame²), bone-length coefficient of variation over the body limbs (mean and max, %);
- timing: each metric of `tasks.capture.metrics` on the whole (frame, 137, 3) sequence (best of `--repeats`),
  and our vectorized Butterworth against Pose2Sim's way of applying the same filter (a loop over every coordinate
  column and every NaN-free run, `scipy.signal.filtfilt` on each; the baseline a user would otherwise run), with
  the largest difference between the two results.

Prints a table and writes `benchmarks/results/smoothing.json`.

Run: `.venv/bin/python benchmarks/bench_smoothing.py WORK [--stage fit_icp_2] [--gt SEQ/gt] [--cutoff 6]`
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
import scipy
from _results import write_result
from scipy.signal import butter, filtfilt
from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, store_location
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.report.evaluate import (
    butterworth_row,
    load_detections,
    load_gt_keypoints,
    sequence_fps,
)
from totalcapture.pipeline.stages import KEYPOINT_STAGES
from totalcapture.tasks.capture.metrics import (
    BODY_LIMBS,
    KEYPOINT_GROUPS,
    TOTAL_BONES,
    acceleration_error,
    bone_length_cv,
    butterworth_lowpass,
    group_mean,
    jitter,
    keypoint_errors,
    nanmean_or_nan,
    reprojection_errors,
)

RESULTS = Path(__file__).resolve().parent / "results" / "smoothing.json"
LIMBS = [i for i, (name, _, _) in enumerate(TOTAL_BONES) if name in set(BODY_LIMBS.values())]


def pose2sim_butterworth(points: np.ndarray, fps: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """The baseline: Pose2Sim's `butterworth_filter_1d` on every coordinate column (frames consecutive)."""
    b, a = butter(order / 2, cutoff_hz / (fps / 2), "low", analog=False)
    padlen = 3 * max(len(a), len(b))
    flat = points.reshape(len(points), -1)
    out = flat.copy()
    for c in range(flat.shape[1]):
        col = flat[:, c]
        idx = np.flatnonzero(np.isfinite(col))
        for seq in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            if len(seq) > padlen:
                out[seq, c] = filtfilt(b, a, col[seq])
    return out.reshape(points.shape)


def row(kp: np.ndarray, frames: np.ndarray, gt: np.ndarray | None) -> dict:
    out: dict = {}
    for g, v in group_mean(jitter(kp, frames) * 1000).items():
        out[f"jitter_{g}_mm"] = nanmean_or_nan(v)
    if gt is not None:
        err = keypoint_errors(kp, gt) * 1000
        acc = group_mean(acceleration_error(kp, gt, frames) * 1000)
        for g, idx in KEYPOINT_GROUPS.items():
            out[f"mpjpe_{g}_mm"] = nanmean_or_nan(err[:, idx])
            out[f"accel_{g}_mm"] = nanmean_or_nan(acc[g])
    cv = bone_length_cv(kp)[LIMBS] * 100
    out["bone_cv_limbs_pct"] = nanmean_or_nan(cv)
    out["bone_cv_max_pct"] = float(np.nanmax(cv)) if np.isfinite(cv).any() else float("nan")
    return out


def best_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", help="work directory holding a finished store.zarr")
    parser.add_argument("--stage", default="fit_icp_2")
    parser.add_argument("--gt", help="gt/ folder (default: the sequence's own, if any)")
    parser.add_argument("--sequence", help="which sequence of a dataset store")
    parser.add_argument("--cutoff", type=float, default=6.0, help="Hz")
    parser.add_argument("--fps", type=float, help="default: the sequence's frame rate")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()

    store = ArtifactStore(store_location(args.work), create=False)
    inst = latest_instance(store, args.stage, None, args.sequence)
    done = inst.status() == DONE
    frames = np.asarray(inst.frames)[done]
    kp = inst.read_all(KEYPOINT_STAGES[args.stage])[done][:, 0, :, :3].astype(np.float64)
    root = inst.attrs.get("sequence")
    gt_dir = Path(args.gt) if args.gt else (Path(root) / "gt" if root and (Path(root) / "gt").is_dir() else None)
    gt = None
    if gt_dir is not None:
        gt_frames, gt_kp = load_gt_keypoints(gt_dir)
        keep = np.isin(frames, gt_frames)
        frames, kp = frames[keep], kp[keep]
        gt = gt_kp[np.searchsorted(gt_frames, frames)]
    fps = args.fps or sequence_fps(root)
    smooth = butterworth_lowpass(kp, frames, fps, args.cutoff)
    name = butterworth_row(args.stage, args.cutoff)
    rows = {args.stage: row(kp, frames, gt), name: row(smooth, frames, gt)}
    if gt is not None:
        rows["gt"] = row(gt, frames, None)

    timing = {
        "jitter": best_ms(lambda: jitter(kp, frames), args.repeats),
        "bone_length_cv": best_ms(lambda: bone_length_cv(kp), args.repeats),
        "butterworth_lowpass": best_ms(lambda: butterworth_lowpass(kp, frames, fps, args.cutoff), args.repeats),
        "pose2sim_butterworth_loop": best_ms(lambda: pose2sim_butterworth(kp, fps, args.cutoff), args.repeats),
    }
    if gt is not None:
        timing["acceleration_error"] = best_ms(lambda: acceleration_error(kp, gt, frames), args.repeats)
        timing["keypoint_errors"] = best_ms(lambda: keypoint_errors(kp, gt), args.repeats)
    det = load_detections(store, args.sequence, root)
    if det is not None:
        d = det.at(frames)
        timing["reprojection_errors"] = best_ms(
            lambda: reprojection_errors(kp, d, det.cameras, det.min_confidence), args.repeats
        )
    consecutive = bool(np.all(np.diff(frames) == 1))
    max_diff = float(np.nanmax(np.abs(smooth - pose2sim_butterworth(kp, fps, args.cutoff)))) if consecutive else None

    report = {
        "store": str(Path(args.work).resolve()),
        "stage": args.stage,
        "key": inst.key,
        "frames": int(len(frames)),
        "views": None if det is None else int(det.cameras.n_views),
        "fps": fps,
        "cutoff_hz": args.cutoff,
        "order": 4,
        "ground_truth": None if gt_dir is None else str(gt_dir),
        "rows": rows,
        "timing_ms": timing,
        "butterworth_speedup_vs_pose2sim_loop": timing["pose2sim_butterworth_loop"] / timing["butterworth_lowpass"],
        "butterworth_max_abs_diff_vs_pose2sim_m": max_diff,
        "threads": 1,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
        },
    }
    cols = [k for k in next(iter(rows.values())) if k in {**rows[args.stage], **rows[name]}]
    print(
        f"{args.stage} on {len(frames)} frames at {fps:g} fps, Butterworth {args.cutoff:g} Hz (4th order, zero-phase)"
    )
    print(f"{'row':<28}" + "".join(f"{c:>18}" for c in cols))
    for r, v in rows.items():
        print(f"{r:<28}" + "".join(f"{v[c]:>18.3f}" if c in v else f"{'-':>18}" for c in cols))
    print("timing (ms per call on the whole sequence): " + ", ".join(f"{k} {v:.2f}" for k, v in timing.items()))
    write_result(report, args.out, indent=2)


if __name__ == "__main__":
    main()
