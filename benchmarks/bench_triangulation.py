"""Benchmark: vectorized robust triangulation vs a per-keypoint OpenCV loop, single thread.

Synthesizes 300 frames x 137 keypoints (TOTAL_137 layout) x 31 views (a 3 m dome, HD cameras, Panoptic-like
distortion) with 1.5 px detection noise, 20% outlier detections (30-300 px off) and 5% missing ones, then times

- ours: `tasks.capture.triangulation.triangulate` on all frames (best and median of `--repeats` runs);
- robust loop: the same algorithm written as a loop per frame and keypoint around OpenCV calls
  (on `--robust-loop-frames` frames);
- baseline: a straightforward loop per frame and keypoint that picks the best view pair (highest confidence
  product), undistorts the two detections and calls `cv2.triangulatePoints` (on `--baseline-frames` frames);

and reports ms per frame, the speed-up ratio and the 3D error against ground truth of both. Prints a table and
writes `benchmarks/results/triangulation.json`.

Run: `.venv/bin/python benchmarks/bench_triangulation.py`
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import cv2
import numpy as np
from _results import write_result
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.geometry.camera import project_points

RESULTS = Path(__file__).resolve().parent / "results" / "triangulation.json"


def make_rig(rng: np.random.Generator, n_view: int, radius: float = 3.0):
    """A dome of cameras looking at the capture volume: K, dist, R, t (metres), image_width."""
    K, dist, R, t = [], [], [], []
    for _ in range(n_view):
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 1.0)
        centre = radius * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), 1.0 + np.sin(elevation)]
        )
        z = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.05, 3) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        f = rng.uniform(1400, 1600)
        K.append([[f, 0, 960 + rng.normal(0, 5)], [0, f * 1.001, 540 + rng.normal(0, 5)], [0, 0, 1]])
        dist.append([rng.uniform(-0.3, -0.15), rng.uniform(0.05, 0.2), rng.normal(0, 3e-4), rng.normal(0, 3e-4), -0.02])
        R.append(rot)
        t.append(-rot @ centre)
    return np.array(K, float), np.array(dist), np.array(R), np.array(t), np.full(n_view, 1920.0)


def make_detections(rng, n_frame, n_kp, cams, sigma=1.5, outlier_rate=0.2, missing_rate=0.05):
    """Ground truth (frame, keypoint, 3) moving smoothly in a 1 x 1 x 1.8 m box, and detections (f, v, k, 3)."""
    K, dist, R, t, _ = cams
    start = rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 1.9], size=(n_kp, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(n_kp, 3))
    time_s = np.arange(n_frame)[:, None, None] / 30.0
    truth = start + 0.1 * np.sin(2 * np.pi * 0.5 * time_s + phase)  # (frame, keypoint, 3)
    uv, _ = project_points(truth, K, dist, R, t)  # (view, frame, keypoint, 2)
    uv = uv.transpose(1, 0, 2, 3) + rng.normal(0, sigma, size=(n_frame, K.shape[0], n_kp, 2))
    outlier = rng.random(uv.shape[:-1]) < outlier_rate
    angle = rng.uniform(0, 2 * np.pi, outlier.sum())
    uv[outlier] += rng.uniform(30, 300, outlier.sum())[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    conf = np.where(outlier, rng.uniform(0.1, 0.8, outlier.shape), rng.uniform(0.4, 1.0, outlier.shape))
    det = np.concatenate([uv, conf[..., None]], axis=-1)
    det[rng.random(outlier.shape) < missing_rate] = 0.0  # OpenPose's (0, 0, 0) = missing
    return truth, det, outlier


def baseline_triangulate(det, cams, min_confidence):
    """Per frame and keypoint: best-confidence view pair, cv2.undistortPoints + cv2.triangulatePoints."""
    K, dist, R, t, _ = cams
    n_frame, n_view, n_kp, _ = det.shape
    P = [K[v] @ np.hstack([R[v], t[v][:, None]]) for v in range(n_view)]
    out = np.full((n_frame, n_kp, 3), np.nan)
    for f in range(n_frame):
        for j in range(n_kp):
            conf = det[f, :, j, 2]
            conf = np.where(np.isfinite(conf) & (conf >= min_confidence) & (conf > 0), conf, 0.0)
            a, b = np.argsort(conf)[-2:]
            if conf[a] <= 0:
                continue
            pa = cv2.undistortPoints(det[f, a, j, :2].reshape(1, 1, 2), K[a], dist[a], P=K[a])
            pb = cv2.undistortPoints(det[f, b, j, :2].reshape(1, 1, 2), K[b], dist[b], P=K[b])
            X = cv2.triangulatePoints(P[a], P[b], pa.reshape(2, 1), pb.reshape(2, 1))
            out[f, j] = X[:3, 0] / X[3, 0]
    return out


def robust_loop_triangulate(det, cams, config):
    """The same algorithm as `triangulate`, written as a plain loop per frame and keypoint around OpenCV calls.

    Best-confidence pairs first (cv2.triangulatePoints hypotheses, scored on all views, adaptive stop with the
    same rule), then a confidence-weighted DLT (np.linalg.svd) on the inliers and Gauss-Newton steps.
    """
    K, dist, R, t, width = cams
    n_frame, n_view, n_kp, _ = det.shape
    P = np.stack([K[v] @ np.hstack([R[v], t[v][:, None]]) for v in range(n_view)])  # (view, 3, 4)
    thr2 = (config.inlier_threshold_px * np.hypot(width, width * 9 / 16) / config.reference_diagonal_px) ** 2
    log_fail = np.log1p(-config.ransac_success_probability)
    out = np.full((n_frame, n_kp, 3), np.nan)
    for f in range(n_frame):
        und = np.stack(  # undistorted pixels, one cv2 call per view and frame
            [
                cv2.undistortPoints(det[f, v, :, :2].reshape(-1, 1, 2), K[v], dist[v], P=K[v])[:, 0]
                for v in range(n_view)
            ]
        )
        for j in range(n_kp):
            conf = det[f, :, j, 2]
            views = np.flatnonzero(np.isfinite(conf) & (conf >= config.min_confidence) & (conf > 0))
            if views.size < 2:
                continue
            pairs = [(a, b) for i, a in enumerate(views) for b in views[i + 1 :]]
            pairs.sort(key=lambda ab: -conf[ab[0]] * conf[ab[1]])
            best, best_key = None, -np.inf
            for k, (a, b) in enumerate(pairs[: config.max_pairs]):
                Xh = cv2.triangulatePoints(P[a], P[b], und[a, j].reshape(2, 1), und[b, j].reshape(2, 1))[:, 0]
                hom = P[views] @ Xh
                hom = hom * np.sign(Xh[3])
                e2 = np.sum((hom[:, :2] / hom[:, 2:] - und[views, j]) ** 2, axis=1)
                inl = (hom[:, 2] > 0) & (e2 < thr2[views])
                key = inl.sum() * 1e6 - e2[inl].sum()
                if key > best_key:
                    best, best_key = inl, key
                ratio = best.sum() / views.size
                if k + 1 >= log_fail / np.log1p(-ratio * ratio) if ratio < 1 else True:
                    break
            iv = views[best]
            if iv.size < 2:
                continue
            w = np.sqrt(conf[iv])[:, None]
            A = np.concatenate([w * (und[iv, j, :1] * P[iv, 2] - P[iv, 0]), w * (und[iv, j, 1:] * P[iv, 2] - P[iv, 1])])
            X = np.linalg.svd(A)[2][-1]
            X = X[:3] / X[3]
            for _ in range(config.gauss_newton_iterations):
                hom = P[iv, :, :3] @ X + P[iv, :, 3]
                uv = hom[:, :2] / hom[:, 2:]
                J = (P[iv, :2, :3] - uv[:, :, None] * P[iv, 2:, :3]) / hom[:, 2:, None]  # (n, 2, 3)
                r = (uv - und[iv, j]).reshape(-1)
                J = J.reshape(-1, 3)
                wr = np.repeat(conf[iv], 2)
                X = X - np.linalg.solve(J.T @ (wr[:, None] * J), J.T @ (wr * r))
            out[f, j] = X
    return out


def error_stats(xyz, truth):
    err = np.linalg.norm(xyz - truth, axis=-1)
    ok = np.isfinite(err)
    return {
        "mean_error_mm": float(np.mean(err[ok]) * 1e3),
        "median_error_mm": float(np.median(err[ok]) * 1e3),
        "p99_error_mm": float(np.percentile(err[ok], 99) * 1e3),
        "supported_fraction": float(ok.mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--views", type=int, default=31)
    parser.add_argument("--baseline-frames", type=int, default=20)
    parser.add_argument("--robust-loop-frames", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    rng = np.random.default_rng(0)
    cams = make_rig(rng, args.views)
    group = TOTAL_137.group
    truth, det, outlier = make_detections(rng, args.frames, len(group), cams)
    config = TriangulateConfig(adaptive_gate=False)  # the loop baseline has the fixed gate
    K, dist, R, t, width = cams
    cameras = CameraArrays(K, dist, R, t, np.stack([width, np.full_like(width, 1080.0)], axis=-1))

    triangulate(det[:5], cameras, group, config)  # warm-up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        result = triangulate(det, cameras, group, config)
        times.append(time.perf_counter() - t0)
    ours_ms = 1e3 * min(times) / args.frames
    ours_median_ms = 1e3 * float(np.median(times)) / args.frames

    nb = min(args.baseline_frames, args.frames)
    t0 = time.perf_counter()
    base_xyz = baseline_triangulate(det[:nb], cams, config.min_confidence)
    base_ms = 1e3 * (time.perf_counter() - t0) / nb

    nr = min(args.robust_loop_frames, args.frames)
    t0 = time.perf_counter()
    robust_xyz = robust_loop_triangulate(det[:nr], cams, config)
    robust_ms = 1e3 * (time.perf_counter() - t0) / nr

    detected = det[..., 2] > 0
    report = {
        "frames": args.frames,
        "keypoints": len(group),
        "views": args.views,
        "outlier_rate": 0.2,
        "noise_px": 1.5,
        "threads": 1,
        "ours_ms_per_frame": ours_ms,
        "ours_ms_per_frame_median": ours_median_ms,
        "baseline_ms_per_frame": base_ms,
        "baseline_frames": nb,
        "speedup": base_ms / ours_ms,
        "robust_loop_ms_per_frame": robust_ms,
        "robust_loop_frames": nr,
        "speedup_vs_robust_loop": robust_ms / ours_ms,
        "robust_loop": error_stats(robust_xyz, truth[:nr]),
        "ours": error_stats(result.xyz, truth),
        "ours_on_baseline_frames": error_stats(result.xyz[:nb], truth[:nb]),
        "baseline": error_stats(base_xyz, truth[:nb]),
        "ours_outliers_rejected": float(
            1 - (result.inlier_mask & outlier & detected).sum() / (outlier & detected).sum()
        ),
        "targets": {"ms_per_frame_max": 10.0, "speedup_min": 20.0, "speedup_vs_robust_loop_min": 20.0},
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "opencv": cv2.__version__,
        },
    }
    report["meets_targets"] = bool(ours_ms <= 10.0 and report["speedup"] >= 20.0)
    # The best-pair baseline does about 1/30 of the work; the like-for-like target is against the robust loop.
    report["meets_robust_loop_target"] = bool(ours_ms <= 10.0 and report["speedup_vs_robust_loop"] >= 20.0)

    rows = [
        ("ours (vectorized RANSAC + GN)", ours_ms, report["ours"]),
        ("baseline (loop, best pair, cv2)", base_ms, report["baseline"]),
        ("same algorithm as a loop (cv2)", robust_ms, report["robust_loop"]),
    ]
    print(f"{args.frames} frames x {len(group)} keypoints x {args.views} views, 20% outliers, single thread")
    print(f"{'method':34s} {'ms/frame':>9s} {'mean mm':>8s} {'median mm':>10s} {'p99 mm':>8s} {'supported':>9s}")
    for name, ms, stats in rows:
        print(
            f"{name:34s} {ms:9.2f} {stats['mean_error_mm']:8.2f} {stats['median_error_mm']:10.2f} "
            f"{stats['p99_error_mm']:8.1f} {stats['supported_fraction']:9.3f}"
        )
    print(f"speed-up vs same-algorithm loop {report['speedup_vs_robust_loop']:.1f}x")
    print(f"speed-up {report['speedup']:.1f}x; outlier detections rejected {report['ours_outliers_rejected']:.4f}")
    write_result(report, args.out, indent=2)


if __name__ == "__main__":
    main()
