"""Built-in detector (MediaPipe Holistic) on the simulator's renders: 2D error against the projected ground truth,
and the triangulation that results with the first 4 and all fitting cameras.

    python benchmarks/detector_accuracy.py SEQ [--work DIR] [--cams 4,8] [--skip-detect] [--fit] [--out JSON]

SEQ is a `totalcapture simulate` output (images + gt/). The sequence is copied to DIR/seq without its OpenPose
files, detected there (`totalcapture detect`), then measured. `--fit` also runs the pipeline through
`fit_keypoints` with the first N fitting cameras (DIR/seq_<N>: links to DIR/seq with `fit_cameras` in its
sequence.yaml; store DIR/work_<N>) and reports the issue-11 §3 targets: frames with every limb keypoint, frames
whose fit failed, median reprojection of the fitted keypoints against the detections, keypoint error against the
ground truth. Prints a table; writes DIR/detector_accuracy.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_detections
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.geometry.camera import project_points

GROUPS = ("body25", "hand_left", "hand_right", "face70")
LIMBS = np.array([2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14])  # BODY_25 shoulders .. ankles


def _gt(seq: Path) -> tuple[np.ndarray, np.ndarray]:
    d = np.load(layout.gt_keypoints_file(seq))
    return d["frames"], np.concatenate([d[k] for k in GROUPS], axis=1)  # (F, 137, 3) metres


def errors_2d(man, gt_kp: np.ndarray) -> dict:
    """Per group: median / mean / p90 px error of the detections against the projected ground truth, detected %."""
    cams = man.rig.arrays(man.rig.fit_cameras)
    det = np.stack([read_frame_detections(man, f, man.rig.fit_cameras)[0] for f in man.frames])  # (F, V, 137, 3)
    uv = project_points(gt_kp, cams.K, cams.dist, cams.R, cams.t).uv  # (V, F, 137, 2)
    uv = uv.transpose(1, 0, 2, 3)
    w, h = cams.image_size(0)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    err = np.linalg.norm(det[..., :2] - uv, axis=-1)  # (F, V, 137)
    out = {}
    for g in GROUPS:
        sl = TOTAL_137.slices[g]
        e = err[..., sl][inside[..., sl]]
        found = np.isfinite(e)
        e = e[found]
        out[g] = {
            "median_px": float(np.median(e)) if e.size else float("nan"),
            "mean_px": float(np.mean(e)) if e.size else float("nan"),
            "p90_px": float(np.percentile(e, 90)) if e.size else float("nan"),
            "detected": float(found.mean()),
        }
    return out, det


def capture(man, det: np.ndarray, gt_kp: np.ndarray, n_cams: int, config: TriangulateConfig) -> dict:
    """Triangulate with the first `n_cams` cameras; 3D error (mm), limb coverage, reprojection (px)."""
    cams = man.rig.arrays(man.rig.fit_cameras[:n_cams])
    res = triangulate(det[:, :n_cams].astype(np.float64), cams, TOTAL_137.group, config)
    err = np.linalg.norm(res.xyz - gt_kp, axis=-1) * 1000  # (F, 137) mm
    out = {"cams": n_cams}
    for g in GROUPS:
        e = err[:, TOTAL_137.slices[g]]
        out[f"{g}_mm"] = float(np.nanmean(e)) if np.isfinite(e).any() else float("nan")
        out[f"{g}_triangulated"] = float(np.isfinite(e).mean())
    out["frames_all_limbs"] = float(np.all(np.isfinite(res.xyz[:, LIMBS, 0]), axis=1).mean())
    uv = project_points(res.xyz, cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 0, 2, 3)  # (F, V, 137, 2)
    rep = np.linalg.norm(uv - det[:, :n_cams, :, :2], axis=-1)
    out["reproj_median_px"] = float(np.nanmedian(rep))
    return out


def linked_sequence(src: Path, dst: Path, fit_cameras: tuple[str, ...]) -> Path:
    """DIR/seq_<N>: symbolic links to every entry of `src` but its sequence.yaml, which is rewritten with
    `fit_cameras` (the other keys kept)."""
    import yaml

    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for entry in src.iterdir():
        if entry.name != "sequence.yaml":
            (dst / entry.name).symlink_to(entry.resolve())
    seq_yaml = src / "sequence.yaml"
    data = (yaml.safe_load(seq_yaml.read_text()) or {}) if seq_yaml.exists() else {}
    data["fit_cameras"] = list(fit_cameras)
    (dst / "sequence.yaml").write_text(yaml.safe_dump(data))
    return dst


def fit_run(dst: Path, work: Path, n_cams: int, workers: int) -> dict:
    """`run --until fit_keypoints` with the first `n_cams` fitting cameras, then `evaluate` (the sequence's gt/):
    per stage (triangulate, fit_keypoints) the frames with every limb keypoint, failed frames, median reprojection
    px of the keypoints against the detections (per group and over all keypoints), keypoint error (mm)."""
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, store_location
    from totalcapture.pipeline.engine.store import DONE
    from totalcapture.pipeline.report.evaluate import evaluate, load_detections
    from totalcapture.pipeline.stages import KEYPOINT_STAGES
    from totalcapture.tasks.capture.metrics import reprojection_errors

    man = discover_sequence(dst)
    seq = linked_sequence(dst, work / f"seq_{n_cams}", man.rig.fit_cameras[:n_cams])
    store_dir = work / f"work_{n_cams}"
    t0 = time.perf_counter()
    res = runner.run_pipeline(
        seq, str(store_dir), scheduler="threads", workers=workers, until="fit_keypoints", progress=False
    )
    wall = time.perf_counter() - t0
    stages = ("triangulate", "fit_keypoints")
    ev = evaluate(str(store_dir), stages=stages)
    store = ArtifactStore(store_location(str(store_dir)), create=False)
    det = load_detections(store, None, str(seq))
    out: dict = {"cams": n_cams, "cameras": list(det.names), "run_ok": bool(res.ok), "run_wall_s": wall}
    keys = (
        "frames",
        "failed_frames",
        "coverage_limbs",
        "coverage_body",
        "coverage_hands",
        "coverage_face",
        "reproj_body_px",
        "reproj_hands_px",
        "reproj_face_px",
        "body_mm",
        "hands_mm",
        "face_mm",
        "body_found",
        "hands_found",
        "face_found",
    )
    for stage in stages:
        row = ev[stage]
        inst = latest_instance(store, stage)
        n_asked = len(inst.frames)
        entry = {k: row[k] for k in keys if k in row}
        entry["frames_asked"] = n_asked
        entry["failed_pct"] = 100.0 * row["failed_frames"] / max(n_asked, 1)
        entry["frames_all_limbs_pct"] = 100.0 * row["coverage_limbs"]
        done = np.flatnonzero(inst.status() == DONE)
        kp = inst.read_all(KEYPOINT_STAGES[stage])[done][:, 0, :, :3].astype(np.float64)
        err = reprojection_errors(kp, det.at(np.asarray(inst.frames)[done]), det.cameras, det.min_confidence)
        entry["reproj_all_median_px"] = float(np.nanmedian(err))
        entry["reproj_all_p90_px"] = float(np.nanpercentile(err, 90))
        out[stage] = entry
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("seq")
    ap.add_argument("--work", default="detector_work")
    ap.add_argument("--cams", default="4,8")
    ap.add_argument("--skip-detect", action="store_true")
    ap.add_argument("--fit", action="store_true", help="also run through fit_keypoints per camera count")
    ap.add_argument("--workers", type=int, default=2, help="threads of the --fit runs")
    ap.add_argument("--out", help="results JSON (default: WORK/detector_accuracy.json)")
    args = ap.parse_args(argv)
    started = time.perf_counter()
    seq, work = Path(args.seq), Path(args.work)
    dst = work / "seq"
    if not args.skip_detect:
        from totalcapture.pipeline.detect.holistic import DetectorSettings, detect_sequence

        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(seq, dst, ignore=shutil.ignore_patterns("openpose", "ptclouds"))
        t0 = time.perf_counter()
        rep = detect_sequence(discover_sequence(dst), settings=DetectorSettings())
        detect_s = time.perf_counter() - t0
        print(rep.summary())
    man = discover_sequence(dst)
    _, gt_kp = _gt(seq)
    e2d, det = errors_2d(man, gt_kp)
    sim = layout.gt_simulation_file(seq)
    result = {
        "command": "python benchmarks/detector_accuracy.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "simulation": json.loads(sim.read_text()).get("config") if sim.exists() else None,
        "frames": len(man.frames),
        "fit_cameras": list(man.rig.fit_cameras),
        "load_average_at_start": list(os.getloadavg()),
        "detector_2d": e2d,
        "capture": {},
    }
    if not args.skip_detect:
        result["detect_wall_s"] = detect_s
    print("2D error vs projected ground truth (px):")
    for g, v in e2d.items():
        print(
            f"  {g:10s} median {v['median_px']:6.2f}  mean {v['mean_px']:6.2f}  p90 {v['p90_px']:6.2f}  "
            f"detected {100 * v['detected']:5.1f} %"
        )
    for label, cfg in (("default", TriangulateConfig()), ("fixed gate", TriangulateConfig(adaptive_gate=False))):
        for n in (int(c) for c in args.cams.split(",")):
            c = capture(man, det, gt_kp, min(n, len(man.rig.fit_cameras)), cfg)
            result["capture"][f"{label}/{n}"] = c
            print(
                f"  {label:10s} {n} cams: body {c['body25_mm']:.1f} hands {c['hand_left_mm']:.1f}/"
                f"{c['hand_right_mm']:.1f} face {c['face70_mm']:.1f} mm; frames with all limbs "
                f"{100 * c['frames_all_limbs']:.0f} %; reprojection median {c['reproj_median_px']:.2f} px"
            )
    if args.fit:
        result["fit"] = {}
        for n in (int(c) for c in args.cams.split(",")):
            n = min(n, len(man.rig.fit_cameras))
            r = result["fit"][str(n)] = fit_run(dst, work, n, args.workers)
            for stage in ("triangulate", "fit_keypoints"):
                s = r[stage]
                print(
                    f"  run {n} cams {stage:13s}: frames with all limbs {s['frames_all_limbs_pct']:.1f} %, failed "
                    f"{s['failed_frames']}/{s['frames_asked']} ({s['failed_pct']:.1f} %), reprojection median "
                    f"{s['reproj_all_median_px']:.2f} px (body {s['reproj_body_px']:.2f}, hands "
                    f"{s['reproj_hands_px']:.2f}, face {s['reproj_face_px']:.2f}); body {s.get('body_mm', np.nan):.1f}"
                    f" hands {s.get('hands_mm', np.nan):.1f} face {s.get('face_mm', np.nan):.1f} mm"
                )
    result["wall_s"] = time.perf_counter() - started
    result["load_average_at_end"] = list(os.getloadavg())
    out = Path(args.out) if args.out else work / "detector_accuracy.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
