"""How often the built-in detector finds a face, and how far off, by how far the camera looks off the face's front.

    python benchmarks/bench_face_views.py OUT [OUT ...] [--json FILE]

OUT is a `totalcapture benchmark` output directory of a run with the built-in detector (`detect: {mode: always}`):
its `sequences/<name>/gt` holds the truth and `work/<name>/store.zarr` the `detect` stage's detections. For every
sequence, frame and fitting view it takes the angle between the truth face's forward direction and the camera
(`tasks.capture.triangulation.face_view_angles` on the truth's nose and ears), whether the detector returned a face
there, and the median distance of its 68 iBUG points from the projected truth (pixels, judged at 1080 rows like the
report). Prints and writes one row per 15-degree bin: camera-frames, the fraction with a face, the median error.

The figures say how much of issue 28's face target the triangulation can reach: a face keypoint needs two views
within `triangulate.max_face_view_angle_deg` (45) that detect it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from totalcapture.pipeline.engine.store import ArtifactStore
from totalcapture.pipeline.io.panoptic import discover_sequence
from totalcapture.pipeline.report.evaluate_people import load_gt_people
from totalcapture.schemas.keypoints import GROUP_FACE, TOTAL_137
from totalcapture.tasks.capture.triangulation import face_view_angles
from totalcapture.tasks.geometry.camera import project_points

BIN_DEG = 15.0
FACE68 = np.nonzero(TOTAL_137.group == GROUP_FACE)[0][:68]


def face_view_rows(seq_dir: Path, store_dir: Path) -> np.ndarray:
    """`view_rows` of one benchmark sequence: its truth (`gt/`) and its `detect` stage's detections (person 0)."""
    man = discover_sequence(seq_dir)
    frames, gt = load_gt_people(seq_dir / "gt")
    store = ArtifactStore(str(store_dir), create=False, check_writable=False)
    insts = store.instances("detect")
    if not insts:
        raise SystemExit(f"{store_dir}: no detect stage instance (was the benchmark run with detect: mode: always?)")
    inst = insts[0]
    kp = inst.read_all("keypoints2d")[:, :, 0].astype(np.float64)  # (F, V, 137, 3), the first person
    truth = gt[np.searchsorted(frames, np.asarray(inst.frames)), 0]  # (F, 137, 3)
    return view_rows(kp, truth, man.rig.arrays(man.rig.fit_cameras))


def view_rows(keypoints2d: np.ndarray, truth: np.ndarray, cams) -> np.ndarray:
    """(frame * view, 4) float64: angle off the face's front (degrees), face found (0/1), median px error of the 68
    points at 1080 rows (NaN where not found), whether the frame has two or more views within 45 degrees that
    found a face (the same for each row of a frame; 0/1).

    Args:
        keypoints2d: (frame, view, 137, 3) TOTAL_137 detections, pixels + confidence (NaN or 0: missing).
        truth: (frame, 137, 3) the truth keypoints, metres.
        cams: the views' `CameraArrays`, with their image sizes.
    """
    angles = face_view_angles(truth, TOTAL_137.names, cams.centres_world)  # (F, V)
    uv = project_points(truth[:, FACE68], cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 0, 2, 3)  # (F, V, 68, 2)
    d = keypoints2d[:, :, FACE68]
    present = np.isfinite(d).all(axis=-1) & (d[..., 2] > 0)  # (F, V, 68)
    found = present.any(axis=-1)  # (F, V)
    err = np.where(present, np.linalg.norm(d[..., :2] - uv, axis=-1), np.nan)
    heights = cams.image_sizes()[:, 1].astype(np.float64)
    with np.errstate(invalid="ignore"):
        med = np.full(found.shape, np.nan)
        med[found] = np.nanmedian(err[found], axis=-1)
        med *= 1080.0 / heights
        two_front = ((angles <= 45.0) & found).sum(axis=1) >= 2  # (F,)
    return np.stack(
        [angles.ravel(), found.ravel().astype(float), med.ravel(), np.repeat(two_front, angles.shape[1]).astype(float)],
        axis=1,
    )


def table(rows: np.ndarray) -> list[dict]:
    """One dict per BIN_DEG bin of the angle: camera-frames, found fraction, median error (px at 1080 rows)."""
    out = []
    for lo in np.arange(0.0, 180.0, BIN_DEG):
        sel = (rows[:, 0] >= lo) & (rows[:, 0] < lo + BIN_DEG)
        if not sel.any():
            continue
        e = rows[sel, 2][np.isfinite(rows[sel, 2])]
        out.append(
            {
                "angle_deg": [float(lo), float(lo + BIN_DEG)],
                "camera_frames": int(sel.sum()),
                "found": float(rows[sel, 1].mean()),
                "median_px_1080": float(np.median(e)) if e.size else None,
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="+", type=Path, help="benchmark output directories")
    ap.add_argument("--json", type=Path, help="write the table and per-sequence figures here")
    args = ap.parse_args(argv)
    per_seq, all_rows = {}, []
    for out in args.out:
        for seq_dir in sorted((out / "sequences").iterdir()):
            store_dir = out / "work" / seq_dir.name / "store.zarr"
            if not store_dir.exists():
                continue
            rows = face_view_rows(seq_dir, store_dir)
            all_rows.append(rows)
            n_view = len(discover_sequence(seq_dir).rig.fit_cameras)
            per_seq[seq_dir.name] = {
                "found_within_45_deg": float(rows[rows[:, 0] <= 45.0, 1].mean()),
                "frames_with_two_front_faces": float(rows[::n_view, 3].mean()),
                "views_within_45_deg_per_frame": float((rows[:, 0] <= 45.0).sum() / (len(rows) / n_view)),
            }
    if not all_rows:
        raise SystemExit("no sequence with a detect store under " + ", ".join(map(str, args.out)))
    rows = np.concatenate(all_rows)
    result = {"bins": table(rows), "sequences": per_seq}
    print(f"{'angle off the front':>20} {'camera-frames':>14} {'face found':>11} {'median px @1080':>16}")
    for b in result["bins"]:
        med = "-" if b["median_px_1080"] is None else f"{b['median_px_1080']:.1f}"
        print(
            f"{b['angle_deg'][0]:>9.0f}-{b['angle_deg'][1]:<3.0f} deg {b['camera_frames']:>14d} {b['found']:>11.2f} {med:>16}"
        )
    for name, s in per_seq.items():
        print(
            f"{name}: {s['views_within_45_deg_per_frame']:.1f} views a frame within 45 deg, {s['found_within_45_deg']:.2f}"
            f" of them with a face; frames with two such faces {s['frames_with_two_front_faces']:.2f}"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
