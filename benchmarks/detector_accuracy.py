"""Built-in detector (MediaPipe Holistic) on the simulator's renders: 2D error against the projected ground truth,
and the triangulation that results with the first 4 and all fitting cameras.

    python benchmarks/detector_accuracy.py SEQ [--work DIR] [--cams 4,8] [--skip-detect]

SEQ is a `totalcapture simulate` output (images + gt/). The sequence is copied to DIR/seq without its OpenPose
files, detected there (`totalcapture detect`), then measured. Prints a table; writes DIR/detector_accuracy.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_detections
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.geometry.camera import project_points

GROUPS = ("body25", "hand_left", "hand_right", "face70")
LIMBS = np.array([2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14])  # BODY_25 shoulders .. ankles


def _gt(seq: Path) -> tuple[np.ndarray, np.ndarray]:
    d = np.load(seq / "gt" / "keypoints3d.npz")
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
        out[g] = {"median_px": float(np.median(e)) if e.size else float("nan"),
                  "mean_px": float(np.mean(e)) if e.size else float("nan"),
                  "p90_px": float(np.percentile(e, 90)) if e.size else float("nan"),
                  "detected": float(found.mean())}  # fmt: skip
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("seq")
    ap.add_argument("--work", default="detector_work")
    ap.add_argument("--cams", default="4,8")
    ap.add_argument("--skip-detect", action="store_true")
    args = ap.parse_args(argv)
    seq, work = Path(args.seq), Path(args.work)
    dst = work / "seq"
    if not args.skip_detect:
        from totalcapture.pipeline.detect.holistic import DetectorSettings, detect_sequence

        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(seq, dst, ignore=shutil.ignore_patterns("openpose", "ptclouds"))
        rep = detect_sequence(discover_sequence(dst), settings=DetectorSettings())
        print(rep.summary())
    man = discover_sequence(dst)
    _, gt_kp = _gt(seq)
    e2d, det = errors_2d(man, gt_kp)
    result = {"detector_2d": e2d, "capture": {}}
    print("2D error vs projected ground truth (px):")
    for g, v in e2d.items():
        print(f"  {g:10s} median {v['median_px']:6.2f}  mean {v['mean_px']:6.2f}  p90 {v['p90_px']:6.2f}  "
              f"detected {100 * v['detected']:5.1f} %")  # fmt: skip
    for label, cfg in (("default", TriangulateConfig()), ("fixed gate", TriangulateConfig(adaptive_gate=False))):
        for n in (int(c) for c in args.cams.split(",")):
            c = capture(man, det, gt_kp, min(n, len(man.rig.fit_cameras)), cfg)
            result["capture"][f"{label}/{n}"] = c
            print(f"  {label:10s} {n} cams: body {c['body25_mm']:.1f} hands {c['hand_left_mm']:.1f}/"
                  f"{c['hand_right_mm']:.1f} face {c['face70_mm']:.1f} mm; frames with all limbs "
                  f"{100 * c['frames_all_limbs']:.0f} %; reprojection median {c['reproj_median_px']:.2f} px")  # fmt: skip
    (work / "detector_accuracy.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
