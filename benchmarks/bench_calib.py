"""Benchmark: calibrating and synchronizing a rig (issue 24) on the simulator's known answers.

- **Extrinsics from people**: 4 cameras (1920 x 1080, the simulator's dome at 3.6-4.2 m) x 100 frames of a person
  walking a loop, detections with Gaussian noise and gross outliers (`--noise-px`, `--outliers`), intrinsics known;
  the poses are forgotten and recovered (`tasks.calib.extrinsics`, `tasks.calib.world`). Per seed: rotation (deg)
  and centre (mm) errors after the similarity of the centres, the similarity's scale (%), the centre error after
  a rigid motion only (the scale kept: metres from the height or the bone prior), and the project's triangulation
  reprojection error with the estimated calibration over the true one's (same detections), with and without
  `--person-height-m`. A second, harder noise level is reported too.
- **Bundle adjustment solvers** on one problem (the first round of the 4 x 100 calibration), same run: the Schur
  LM, least_squares with the analytic sparse Jacobian, least_squares with `jac_sparsity` (finite differences),
  and least_squares with no sparsity pattern (dense finite differences) -- the last on a subset of frames only
  (the full problem's dense Jacobian does not fit), where all four are timed again.
- **Intrinsics from a board**: checkerboard (4 x 7) and ChArUco (5 x 7) views rendered through known distorted
  cameras (960 x 540): focal (%), principal point (px), RMS.
- **Sync**: `--sync-seeds` scenes desynchronized by random integer offsets (up to +-12 frames), recovered without
  extrinsics: how many exactly.
- **Extrinsics from a board** (`--board-seeds`, `--board-moments`): a 4 x 7 checkerboard (100 mm squares) at 24
  poses in the 4-camera rig above, each turned towards a camera pair (chained over pairs), rendered and detected;
  the poses from the board alone (metric: scale error and the centres without a similarity; the world on the
  board of the reference moment), refined with the person (Gaussian and detector-like noise), and aniposelib's
  `calibrate_rows` on the same images. `--only board_extrinsics` runs this section alone and merges it into
  the JSON.
- **calib compute** on a 4-camera x 100-frame sequence on disk (intrinsics reused), wall time, with the
  synchronization declared and with `calib sync` run first.

Writes `benchmarks/results/calib.json`. Run: `.venv/bin/python benchmarks/bench_calib.py` (a few minutes).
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
from _results import write_result
from totalcapture.schemas.calibration import BoardConfig, WorldConfig
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.calib.board import calibrate_intrinsics, charuco_board_image, detect_board
from totalcapture.tasks.calib.bundle import bundle_adjust
from totalcapture.tasks.calib.extrinsics import calibrate_from_people, first_bundle_problem
from totalcapture.tasks.calib.geometry import compare_rigs, triangulation_reprojection
from totalcapture.tasks.calib.sync import estimate_offsets
from totalcapture.tasks.calib.synthetic import (
    EYE_HEIGHT_M,
    board_pose,
    checkerboard_image,
    desynchronize,
    detector_like_detections,
    people_scene,
    render_board_view,
)
from totalcapture.tasks.calib.world import world_frame
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat

RESULTS = Path(__file__).resolve().parent / "results" / "calib.json"
HEIGHT_M = EYE_HEIGHT_M / WorldConfig().eye_height_ratio
TARGETS = {
    "focal_pct": 2.0,
    "centre_mm": 50.0,
    "rotation_deg": 1.0,
    "reprojection_ratio": 1.2,
    "compute_seconds": 120.0,
}


def _people(seeds, noise_px, outliers, n_frames=100, detector_like=False):
    rows = []
    for seed in seeds:
        scene = people_scene(
            n_views=4,
            n_frames=n_frames,
            sigma_px=noise_px,
            outlier_rate=outliers,
            seed=seed,
            detector_like=detector_like,
        )
        c = scene.cameras
        t0 = time.perf_counter()
        cal = calibrate_from_people(scene.detections, c.K, c.dist, c.size)
        seconds = time.perf_counter() - t0
        err_true, _ = triangulation_reprojection(scene.detections, c)
        row = {"seed": seed, "seconds": seconds, "true_reprojection_px": err_true}
        for label, h in (("height", HEIGHT_M), ("bone_prior", None)):
            wf = world_frame(cal.points, cal.R, cal.t, WorldConfig(person_height_m=h))
            R, t = wf.similarity.apply_to_cameras(cal.R, cal.t)
            cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
            err, _ = triangulation_reprojection(scene.detections, CameraArrays(c.K, c.dist, R, t, c.size))
            row[label] = {
                "rotation_deg_max": float(cmp.rotation_deg.max()),
                "centre_mm_max": float(cmp.centre_mm.max()),
                "scale_error_pct": float(100 * (cmp.scale - 1)),
                "centre_rigid_mm_max": float(cmp.centre_rigid_mm.max()),
                "reprojection_px": err,
                "reprojection_ratio": err / err_true,
            }
        rows.append(row)
        print(
            f"  seed {seed}: {seconds:.1f} s, rot {row['height']['rotation_deg_max']:.3f} deg, centre "
            f"{row['height']['centre_mm_max']:.1f} mm, scale {row['height']['scale_error_pct']:+.2f} % "
            f"(prior {row['bone_prior']['scale_error_pct']:+.2f} %), reproj x{row['height']['reprojection_ratio']:.3f}"
        )
    worst = {k: {m: max(abs(r[k][m]) for r in rows) for m in rows[0][k]} for k in ("height", "bone_prior")}
    body = np.linalg.norm(scene.detections[:, :, :25, :2] - _true_uv(scene)[:, :, :25], axis=-1)
    return {
        "noise": "detector_like" if detector_like else "gaussian",
        "noise_px": noise_px,
        "outlier_rate": outliers,
        "median_body_error_px_last_seed": float(np.nanmedian(body)),
        "frames": n_frames,
        "cameras": 4,
        "runs": rows,
        "worst": worst,
        "median_seconds": float(np.median([r["seconds"] for r in rows])),
    }


def _true_uv(scene):
    from totalcapture.tasks.geometry.camera import project_points

    c = scene.cameras
    return np.moveaxis(project_points(scene.keypoints, c.K, c.dist, c.R, c.t).uv, 0, 1)


def _bundle(seed, subset_frames):
    scene = people_scene(n_views=4, n_frames=100, sigma_px=2.0, outlier_rate=0.03, seed=seed)
    c = scene.cameras
    out = {}
    for label, det in (("full", scene.detections), (f"{subset_frames}_frames", scene.detections[:subset_frames])):
        prob = first_bundle_problem(det, c.K, c.dist, c.size)
        methods = ("schur", "analytic", "sparsity") + (("dense",) if label != "full" else ())
        n_par = 6 * 4 - 7 + 3 * len(prob["X0"])
        rec = {"observations": len(prob["cam"]), "points": len(prob["X0"]), "parameters": n_par}
        for m in methods:
            res = bundle_adjust(**prob, method=m, max_nfev=100)
            rec[m] = {
                "seconds": res.seconds,
                "iterations_or_nfev": res.nfev,
                "median_px": float(np.median(res.residual)),
            }
            print(f"  BA {label} {m}: {res.seconds:.2f} s, {res.nfev} it, median {np.median(res.residual):.3f} px")
        if "dense" in rec:
            rec["dense_over_sparsity"] = rec["dense"]["seconds"] / rec["sparsity"]["seconds"]
            rec["dense_over_schur"] = rec["dense"]["seconds"] / rec["schur"]["seconds"]
        rec["sparsity_over_schur"] = rec["sparsity"]["seconds"] / rec["schur"]["seconds"]
        rec["analytic_over_schur"] = rec["analytic"]["seconds"] / rec["schur"]["seconds"]
        out[label] = rec
    return out


K_BOARD = np.array([[610.0, 0, 482.0], [0, 612.0, 268.0], [0, 0, 1]])
DIST_BOARD = np.array([-0.09, 0.03, 0.0008, -0.0005, 0.0])


def _board(n_views, seeds):
    rows = {"checkerboard": [], "charuco": []}
    for seed in seeds:
        for kind in rows:
            if kind == "checkerboard":
                cfg = BoardConfig(corners=(4, 7), square_mm=60)
                tex, px_m, origin, dist_m = checkerboard_image(4, 7, 60, 60), 0.06 / 60, (119.5, 119.5), (0.8, 1.6)
            else:
                cfg = BoardConfig(kind="charuco", corners=(5, 7), square_mm=40, marker_mm=30)
                tex, px_m, origin, dist_m = charuco_board_image(cfg, 80, 40), 0.04 / 80, (39.5, 39.5), (0.45, 0.9)
            rng = np.random.default_rng(seed)
            h, w = tex.shape
            mid = ((w / 2 - origin[0]) * px_m, (h / 2 - origin[1]) * px_m)
            t0 = time.perf_counter()
            views = []
            for _ in range(n_views):
                img = render_board_view(
                    tex,
                    px_m,
                    origin,
                    K_BOARD,
                    DIST_BOARD,
                    *board_pose(rng, dist_m, 40, mid),
                    (960, 540),
                    rng,
                    blur_px=0.6,
                )
                d = detect_board(img, cfg)
                if d.view is not None:
                    views.append(d.view)
            res = calibrate_intrinsics(views, (960, 540), cfg)
            f_err = 100 * np.abs(np.diag(res.K)[:2] / np.diag(K_BOARD)[:2] - 1)
            rows[kind].append(
                {
                    "seed": seed,
                    "views_found": len(views),
                    "views_used": len(res.used),
                    "focal_pct_max": float(f_err.max()),
                    "principal_point_px_max": float(np.abs(res.K[:2, 2] - K_BOARD[:2, 2]).max()),
                    "k1_error": float(res.dist[0] - DIST_BOARD[0]),
                    "rms_px": res.rms_px,
                    "seconds": time.perf_counter() - t0,
                }
            )
            print(f"  {kind} seed {seed}: focal {f_err.max():.3f} %, rms {res.rms_px:.3f} px")
    return {k: {"runs": v, "worst_focal_pct": max(r["focal_pct_max"] for r in v)} for k, v in rows.items()}


def _sync(seeds, n_frames, detector_like=False):
    rows = []
    for seed in seeds:
        rng = np.random.default_rng(100 + seed)
        off = np.concatenate([[0], rng.integers(-12, 13, 3)])
        scene = people_scene(n_frames=n_frames, seed=seed, sigma_px=3.0, outlier_rate=0.05, detector_like=detector_like)
        c = scene.cameras
        t0 = time.perf_counter()
        res = estimate_offsets(desynchronize(scene.detections, off), c.K, c.dist, c.size)
        got, exp = res.integer_offsets(), off[res.reference] - off
        sub = max(abs(o.subframe - o.offset) for o in res.offsets)
        rows.append(
            {
                "seed": seed,
                "true": (-off).tolist(),
                "found": got.tolist(),
                "exact": got.tolist() == exp.tolist(),
                "rounds": res.iterations,
                "max_subframe_deviation": sub,
                "seconds": time.perf_counter() - t0,
            }
        )
        print(
            f"  sync {n_frames} frames seed {seed}: {'exact' if rows[-1]['exact'] else 'WRONG'} "
            f"({rows[-1]['seconds']:.1f} s, {res.iterations} rounds)"
        )
    return {
        "frames": n_frames,
        "noise": "detector_like" if detector_like else "gaussian 3 px, 5 % outliers",
        "runs": rows,
        "exact": sum(r["exact"] for r in rows),
        "of": len(rows),
        "median_seconds": float(np.median([r["seconds"] for r in rows])),
    }


def _compute():
    from totalcapture.pipeline.calib.compute import ComputeOptions, compute_calibration
    from totalcapture.pipeline.calib.simulate import write_people_sequence, write_true_calibration

    scene = people_scene(n_views=4, n_frames=100, sigma_px=2.0, outlier_rate=0.03, seed=21)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        truth = write_true_calibration(Path(tmp) / "truth.toml", scene.cameras)
        for label, offsets in (("declared_sync", None), ("sync_first", np.array([0, 4, -3, 6]))):
            seq = write_people_sequence(Path(tmp) / label, scene, offsets, declare_sync=offsets is None)
            t0 = time.perf_counter()
            s = compute_calibration(seq, ComputeOptions(intrinsics=truth, world=WorldConfig(person_height_m=HEIGHT_M)))
            wall = time.perf_counter() - t0
            from totalcapture.pipeline.io.calibration_formats import read_cameras

            cams, _ = read_cameras(seq / "calibration" / "Calib.toml")
            c = scene.cameras
            cmp = compare_rigs(
                c.K, np.stack([x.R_array for x in cams]), np.stack([x.t_array for x in cams]), c.K, c.R, c.t
            )
            out[label] = {
                "wall_seconds": wall,
                "rotation_deg_max": float(cmp.rotation_deg.max()),
                "centre_mm_max": float(cmp.centre_mm.max()),
                "video_offsets": (s.get("sync") or {}).get("video_offsets"),
            }
            print(f"  calib compute ({label}): {wall:.1f} s")
    return out


ANIPOSE_SCRIPT = r"""
import json, sys, glob, os
import cv2, numpy as np
from aniposelib.boards import Checkerboard
from aniposelib.cameras import CameraGroup
folder, names = sys.argv[1], sys.argv[2].split(",")
board = Checkerboard(4, 7, square_length=0.06)
rows_all, sizes = [], []
for n in names:
    rows = []
    for k, f in enumerate(sorted(glob.glob(os.path.join(folder, n, "*.png")))):
        img = cv2.imread(f)
        corners, ids = board.detect_image(img)
        if corners is not None and len(corners):
            rows.append({"framenum": (0, k), "corners": corners, "ids": ids})
    rows_all.append(rows)
    sizes.append(img.shape[1::-1])
cg = CameraGroup.from_names(names)
for cam, size in zip(cg.cameras, sizes):
    cam.set_size(size)
err = cg.calibrate_rows(rows_all, board, init_intrinsics=True, init_extrinsics=True, verbose=False)
print("RESULT" + json.dumps({"median_reprojection_px": float(err), "views": [len(r) for r in rows_all],
                             "K": [c.get_camera_matrix().tolist() for c in cg.cameras],
                             "dist": [np.asarray(c.get_distortions()).ravel().tolist() for c in cg.cameras]}))
"""


def _aniposelib(python: str | None, n_poses: int = 14, seed: int = 4):
    """Two cameras seeing a 4 x 7 checkerboard at the same moments (world poses): aniposelib's board
    calibration (intrinsics + extrinsics, its joint bundle adjustment) against ours (intrinsics per camera) on the
    same images; focal errors against the truth and reprojection errors."""
    import subprocess

    import cv2

    if not python:
        return {"ran": False, "why": "no --aniposelib-python given (aniposelib lives in its own venv)"}
    rng = np.random.default_rng(seed)
    Ks = [K_BOARD, K_BOARD * np.array([[1.04, 1, 1.01], [1, 1.04, 0.99], [1, 1, 1]])]
    dists = [DIST_BOARD, DIST_BOARD * 0.6]
    ang = np.radians([-25.0, 25.0])
    Rc = [rotvec_to_rotmat(np.array([0.0, -a, 0.0])) for a in ang]
    Cc = [np.array([-1.6 * np.sin(a), 0.0, -1.6 * np.cos(a)]) for a in ang]
    tex = checkerboard_image(4, 7, 60, 60)
    px_m, origin = 0.06 / 60, (119.5, 119.5)
    mid = np.array([1.5 * 0.06, 3 * 0.06, 0.0])
    names = ["left", "right"]
    ours = {}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(n_poses):
            ax = rng.normal(size=3)
            Rb = rotvec_to_rotmat(ax / np.linalg.norm(ax) * np.radians(rng.uniform(5, 30)))
            tb = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.15), rng.uniform(-0.3, 0.3)]) - Rb @ mid
            for n, K, d, R, C in zip(names, Ks, dists, Rc, Cc):
                Path(tmp, n).mkdir(exist_ok=True)
                img = render_board_view(tex, px_m, origin, K, d, R @ Rb, R @ (tb - C), (960, 540), rng, blur_px=0.6)
                cv2.imwrite(str(Path(tmp, n, f"view_{k:02d}.png")), img)
        cfg = BoardConfig(corners=(4, 7), square_mm=60)
        for n, K in zip(names, Ks):
            views = [
                d.view
                for d in (detect_board(cv2.imread(str(p), 0), cfg) for p in sorted(Path(tmp, n).glob("*.png")))
                if d.view is not None
            ]
            res = calibrate_intrinsics(views, (960, 540), cfg)
            ours[n] = {
                "views": len(views),
                "rms_px": res.rms_px,
                "median_reprojection_px": res.median_px,
                "focal_pct": float(100 * np.abs(np.diag(res.K)[:2] / np.diag(K)[:2] - 1).max()),
            }
        try:
            out = subprocess.run(
                [python, "-c", ANIPOSE_SCRIPT, tmp, ",".join(names)], capture_output=True, text=True, timeout=900
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            return {"ran": False, "why": f"{type(exc).__name__}: {exc}", "ours": ours}
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT")]
    if out.returncode or not line:
        return {"ran": False, "why": (out.stderr or out.stdout)[-500:], "ours": ours}
    a = json.loads(line[0][6:])
    theirs = {
        n: {"views": v, "focal_pct": float(100 * np.abs(np.diag(np.array(Ka))[:2] / np.diag(K)[:2] - 1).max())}
        for n, v, Ka, K in zip(names, a["views"], a["K"], Ks)
    }
    ver = subprocess.run(
        [python, "-c", "import importlib.metadata as m; print(m.version('aniposelib'))"], capture_output=True, text=True
    ).stdout.strip()
    return {
        "ran": True,
        "aniposelib_version": ver,
        "poses": n_poses,
        "image": [960, 540],
        "aniposelib": {"median_reprojection_px": a["median_reprojection_px"], "cameras": theirs},
        "ours": ours,
        "note": "aniposelib: intrinsics from cv2.initCameraMatrix2D (no distortion) refined with the extrinsics "
        "in its joint bundle adjustment of the views both cameras see (median error over the points); "
        "ours: cv2.calibrateCamera per camera, each view's pose free (RMS and median over the corners)",
    }


ANIPOSE_EXTRINSICS_SCRIPT = r"""
import json, sys, glob, os, time
import cv2, numpy as np
from aniposelib.boards import Checkerboard
from aniposelib.cameras import CameraGroup
folder, names, intr_path = sys.argv[1], sys.argv[2].split(","), sys.argv[3]
intr = json.load(open(intr_path))
board = Checkerboard(4, 7, square_length=0.1)
rows_all = []
for n in names:
    rows = []
    for f in sorted(glob.glob(os.path.join(folder, n, "*.png"))):
        corners, ids = board.detect_image(cv2.imread(f))
        if corners is not None and len(corners):
            rows.append({"framenum": (0, int(os.path.basename(f)[7:10])), "corners": corners, "ids": ids})
    rows_all.append(board.fill_points_rows(rows))
cg = CameraGroup.from_names(names)
for cam, n in zip(cg.cameras, names):
    cam.set_size(intr[n]["size"])
    cam.set_camera_matrix(np.array(intr[n]["K"]))
    cam.set_distortions(np.array(intr[n]["dist"]))
t0 = time.perf_counter()
err = cg.calibrate_rows(rows_all, board, init_intrinsics=False, init_extrinsics=True, verbose=False)
print("RESULT" + json.dumps({"error": float(err), "seconds": time.perf_counter() - t0,
                             "views": [len(r) for r in rows_all],
                             "rvecs": np.asarray(cg.get_rotations()).tolist(),
                             "tvecs": np.asarray(cg.get_translations()).tolist(),
                             "K": [c.get_camera_matrix().tolist() for c in cg.cameras]}))
"""


def _board_extrinsics(seeds, n_moments: int, python: str | None, n_frames: int = 100):
    """Extrinsics from a board: a 4 x 7 checkerboard of 100 mm squares at `n_moments` poses in the volume, each
    turned towards a random camera pair, rendered into the 4-camera 1920 x 1080 rig of the people benchmark
    (intrinsics known); the poses forgotten and recovered from the board alone and refined with the person
    (Gaussian 2 px + 3 % outliers, and the detector's error model); aniposelib's board calibration
    (`calibrate_rows`, the same images, the true intrinsics to start from) on the same views."""

    from totalcapture.tasks.calib.board_extrinsics import calibrate_from_board, refine_with_people
    from totalcapture.tasks.calib.geometry import centres, rotation_angle_deg
    from totalcapture.tasks.calib.synthetic import board_rig_scene
    from totalcapture.tasks.calib.world import board_world_frame

    cfg = BoardConfig(corners=(4, 7), square_mm=100)
    rows = []
    for seed in seeds:
        people = people_scene(n_views=4, n_frames=n_frames, sigma_px=2.0, outlier_rate=0.03, seed=seed)
        c = people.cameras
        scene = board_rig_scene(c, n_moments, corners=(4, 7), square_m=0.1, seed=seed)
        t0 = time.perf_counter()
        views = [{} for _ in range(4)]
        for v, m in zip(*np.nonzero(scene.visible)):
            d = detect_board(scene.images[v][m], cfg, oriented=True)
            if d.view is not None:
                views[v][f"{m:03d}"] = d.view
        t_detect = time.perf_counter() - t0
        cal = calibrate_from_board(views, c.K, c.dist, c.size)
        cmp = compare_rigs(c.K, cal.R, cal.t, c.K, c.R, c.t)
        m = int(cal.moments[cal.reference])
        Rw, tw = board_world_frame(cal.Q[cal.reference], cal.d[cal.reference]).apply_to_cameras(cal.R, cal.t)
        Rt, tt = board_world_frame(scene.Q[m], scene.d[m]).apply_to_cameras(c.R, c.t)
        row = {
            "seed": seed,
            "board_views_visible": int(scene.visible.sum()),
            "board_views_found": sum(len(x) for x in views),
            "moments_seen_by": np.bincount(scene.visible.sum(axis=0), minlength=5).tolist(),
            "detect_seconds": t_detect,
            "seconds": cal.seconds["total"],
            "board": {
                "rotation_deg_max": float(cmp.rotation_deg.max()),
                "centre_mm_max": float(cmp.centre_mm.max()),
                "scale_error_pct": float(100 * (cmp.scale - 1)),
                "centre_rigid_mm_max": float(cmp.centre_rigid_mm.max()),
                "world_rotation_deg_max": float(rotation_angle_deg(Rw, Rt).max()),
                "world_centre_mm_max": float(1000 * np.linalg.norm(centres(Rw, tw) - centres(Rt, tt), axis=1).max()),
                "board_median_view_rms_px": cal.rounds[-1]["median_view_rms_px"],
            },
        }
        for label, det in (
            ("board+people", people.detections),
            ("board+people_detector_like", detector_like_detections(people.keypoints, c, np.random.default_rng(seed))),
        ):
            j = refine_with_people(cal, det, c.K, c.dist, c.size)
            cj = compare_rigs(c.K, j.R, j.t, c.K, c.R, c.t)
            err_true, _ = triangulation_reprojection(det, c)
            err, _ = triangulation_reprojection(det, CameraArrays(c.K, c.dist, j.R, j.t, c.size))
            row[label] = {
                "rotation_deg_max": float(cj.rotation_deg.max()),
                "centre_mm_max": float(cj.centre_mm.max()),
                "scale_error_pct": float(100 * (cj.scale - 1)),
                "centre_rigid_mm_max": float(cj.centre_rigid_mm.max()),
                "board_weight": j.board_weight,
                "board_median_px": j.board_median_px,
                "reprojection_ratio": err / err_true,
                "seconds": j.seconds,
            }
        row["aniposelib"] = _anipose_board_rig(python, scene, c, cfg)
        rows.append(row)
        b, jp = row["board"], row["board+people"]
        an = row["aniposelib"]
        print(
            f"  board seed {seed}: {row['board_views_found']}/{row['board_views_visible']} views, rot "
            f"{b['rotation_deg_max']:.3f} deg, centre {b['centre_mm_max']:.1f} mm, scale {b['scale_error_pct']:+.2f} %,"
            f" world {b['world_centre_mm_max']:.1f} mm; +people rot {jp['rotation_deg_max']:.3f} centre "
            f"{jp['centre_mm_max']:.1f} mm; aniposelib "
            + (f"rot {an['rotation_deg_max']:.3f} centre {an['centre_mm_max']:.1f} mm" if an.get("ran") else "not run")
        )
    keys = ("rotation_deg_max", "centre_mm_max", "scale_error_pct", "centre_rigid_mm_max")
    worst = {
        k: {m: max(abs(r[k][m]) for r in rows) for m in keys}
        for k in ("board", "board+people", "board+people_detector_like")
    }
    ran = [r["aniposelib"] for r in rows if r["aniposelib"].get("ran")]
    if ran:
        worst["aniposelib"] = {m: max(abs(a[m]) for a in ran) for m in keys}
    return {
        "cameras": 4,
        "image": [1920, 1080],
        "board": "checkerboard 4x7 inner corners, 100 mm squares",
        "moments": n_moments,
        "frames_people": n_frames,
        "runs": rows,
        "worst": worst,
    }


def _board_met(section: dict) -> dict:
    w = section["worst"]
    return {
        "board_extrinsics_rotations_within_1deg": w["board"]["rotation_deg_max"] <= TARGETS["rotation_deg"]
        and w["board+people"]["rotation_deg_max"] <= TARGETS["rotation_deg"],
        "board_extrinsics_centres_within_50mm": w["board"]["centre_mm_max"] <= TARGETS["centre_mm"]
        and w["board+people"]["centre_mm_max"] <= TARGETS["centre_mm"],
    }


def _anipose_board_rig(python, scene, c, cfg):
    """aniposelib's calibrate_rows on the scene's board images (written to disk), the true intrinsics given."""
    import subprocess

    import cv2
    from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat

    if not python:
        return {"ran": False, "why": "no --aniposelib-python given (aniposelib lives in its own venv)"}
    names = ["cam0", "cam1", "cam2", "cam3"]
    with tempfile.TemporaryDirectory() as tmp:
        for v, n in enumerate(names):
            Path(tmp, n).mkdir()
            for m, img in enumerate(scene.images[v]):
                if img is not None:
                    cv2.imwrite(str(Path(tmp, n, f"moment_{m:03d}.png")), img)
        intr = {
            n: {"K": c.K[v].tolist(), "dist": c.dist[v].tolist(), "size": [int(x) for x in c.size[v]]}
            for v, n in enumerate(names)
        }
        Path(tmp, "intr.json").write_text(json.dumps(intr))
        try:
            out = subprocess.run(
                [python, "-c", ANIPOSE_EXTRINSICS_SCRIPT, tmp, ",".join(names), str(Path(tmp, "intr.json"))],
                capture_output=True,
                text=True,
                timeout=900,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            return {"ran": False, "why": f"{type(exc).__name__}: {exc}"}
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT")]
    if out.returncode or not line:
        return {"ran": False, "why": (out.stderr or out.stdout)[-500:]}
    a = json.loads(line[0][6:])
    R = rotvec_to_rotmat(np.array(a["rvecs"], np.float64))
    t = np.array(a["tvecs"], np.float64)
    cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
    Ka = np.array(a["K"])
    return {
        "ran": True,
        "views": a["views"],
        "error_px": a["error"],
        "seconds": a["seconds"],
        "rotation_deg_max": float(cmp.rotation_deg.max()),
        "centre_mm_max": float(cmp.centre_mm.max()),
        "scale_error_pct": float(100 * (cmp.scale - 1)),
        "centre_rigid_mm_max": float(cmp.centre_rigid_mm.max()),
        "focal_pct_max_after": float(100 * np.abs(Ka[:, 0, 0] / c.K[:, 0, 0] - 1).max()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--noise-px", type=float, default=2.0)
    ap.add_argument("--outliers", type=float, default=0.03)
    ap.add_argument("--sync-seeds", type=int, default=6)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument(
        "--aniposelib-python",
        default=None,
        help="a Python with aniposelib installed (its own venv) for the board comparison",
    )
    ap.add_argument("--board-seeds", type=int, default=3)
    ap.add_argument("--board-moments", type=int, default=24)
    ap.add_argument(
        "--only",
        choices=("board_extrinsics",),
        default=None,
        help="run only this section and merge it into the existing --out file",
    )
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.only == "board_extrinsics":
        print("extrinsics from a board")
        section = _board_extrinsics(range(args.board_seeds), args.board_moments, args.aniposelib_python)
        result = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {"benchmark": "calib"}
        result["extrinsics_from_board"] = section
        result.setdefault("met", {}).update(_board_met(section))
        result["extrinsics_from_board"]["seconds"] = time.perf_counter() - t_start
        result["extrinsics_from_board"]["command"] = (
            "python benchmarks/bench_calib.py --only board_extrinsics --aniposelib-python /tmp/anipose_venv/bin/python"
        )
        result["extrinsics_from_board"]["machine"] = {
            "load_average_1_5_15_min": list(os.getloadavg()),
            "cpus": os.cpu_count(),
        }
        write_result(result, args.out)
        print(_board_met(section))
        return 0
    print("extrinsics from people")
    people = _people(range(args.seeds), args.noise_px, args.outliers)
    print("extrinsics from people, harder noise")
    harder = _people(range(args.seeds), 5.0, 0.08)
    print("extrinsics from people, the built-in detector's error model")
    detector = _people(range(args.seeds), 0.0, 0.0, detector_like=True)
    detector300 = _people(range(args.seeds), 0.0, 0.0, n_frames=300, detector_like=True)
    print("bundle adjustment solvers")
    ba = _bundle(seed=1, subset_frames=20)
    print("intrinsics from boards")
    boards = _board(12, range(2))
    print("sync")
    sync = _sync(range(args.sync_seeds), 100)
    sync150 = _sync(range(args.sync_seeds), 150)
    sync_det = _sync(range(args.sync_seeds), 150, detector_like=True)
    print("calib compute")
    compute = _compute()
    print("aniposelib")
    anipose = _aniposelib(args.aniposelib_python)
    print(" ", anipose)
    print("extrinsics from a board")
    board_ext = _board_extrinsics(range(args.board_seeds), args.board_moments, args.aniposelib_python)
    w = people["worst"]["height"]
    met = {
        "focal_within_2pct": max(boards["checkerboard"]["worst_focal_pct"], boards["charuco"]["worst_focal_pct"])
        <= TARGETS["focal_pct"],
        "centres_within_50mm": w["centre_mm_max"] <= TARGETS["centre_mm"]
        and people["worst"]["bone_prior"]["centre_mm_max"] <= TARGETS["centre_mm"],
        "rotations_within_1deg": w["rotation_deg_max"] <= TARGETS["rotation_deg"],
        "reprojection_within_1.2x": w["reprojection_ratio"] <= TARGETS["reprojection_ratio"],
        "sync_exact": sync["exact"] == sync["of"] and sync150["exact"] == sync150["of"],
        "compute_under_2_min": max(v["wall_seconds"] for v in compute.values()) <= TARGETS["compute_seconds"],
        **_board_met(board_ext),
    }
    result = {
        "benchmark": "calib",
        "command": "python benchmarks/bench_calib.py",
        "targets": TARGETS,
        "met": met,
        "extrinsics_from_people": people,
        "extrinsics_from_people_harder": harder,
        "extrinsics_from_people_detector_like": detector,
        "extrinsics_from_people_detector_like_300_frames": detector300,
        "bundle_adjustment": ba,
        "intrinsics_from_board": boards,
        "sync_100_frames": sync,
        "sync_150_frames": sync150,
        "sync_150_frames_detector_like": sync_det,
        "calib_compute": compute,
        "aniposelib": anipose,
        "extrinsics_from_board": board_ext,
        "seconds": time.perf_counter() - t_start,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average_1_5_15_min": list(os.getloadavg()),
        },
        "notes": [
            "extrinsics_from_people / _harder: Gaussian noise (noise_px at 1920 px width) plus gross outliers (~8 % "
            "of the width). _detector_like: the built-in detector's error model (tasks.sim.detector_noise: "
            "heavy-tailed, limb- and time-correlated, left/right swaps; 14 px median body error at 2.75 m, here "
            "scaled to the 3.6-4.2 m cameras), no occlusion.",
            "Centre and rotation errors are after the similarity of the camera centres; centre_rigid_mm_max keeps "
            "the calibration's own scale (from --person-height-m or the bone-length prior).",
            "The dense least_squares is timed on a subset of frames: its dense finite-difference Jacobian on the "
            "full problem would be about 20000 x 7500.",
        ],
    }
    write_result(result, args.out)
    print({k: bool(v) for k, v in met.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
