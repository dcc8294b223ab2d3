"""Table 1 of the paper (§6.1) on held-out subjects: silhouette IoU, surface and keypoint errors of fit stages.

`table1` takes, per row, the finished instances of one fit stage over the held-out sequences (simulated: their
`gt/` folder has the true silhouettes, the clothed meshes and the keypoints) and returns, per row, the IoU of the
rendered fit with the true silhouette over every finished frame and held-out view (mean, standard deviation), the
IoU with the background-subtraction silhouette where the capture has empty-studio frames
(`pipeline.report.silhouettes`), the area-weighted surface distance to the clothed ground truth (both directions,
the mean of the two), and the median keypoint error per group. `write_overlay` draws the paper's figure: the true
silhouette in red, the rendered fit in green, the overlap yellow, one panel per row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.runner import read_output
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.io.models import model_of_config
from totalcapture.pipeline.io.panoptic import discover_sequence, image_path
from totalcapture.pipeline.report.silhouettes import _read_mask, _read_rgb, camera_background, subtract_background
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND, TOTAL_137
from totalcapture.tasks.capture.metrics import area_surface_distances, silhouette_iou
from totalcapture.tasks.viz.overlay import render_silhouette_and_shading

GROUPS = {"body": GROUP_BODY, "hands": GROUP_HAND, "face": GROUP_FACE}
ROW_ORDER = ("body_only", "frankenstein", "frankenstein_icp", "adam_icp")
"""The paper's columns: SMPL (here the body-only model, keypoints only), Franken, Franken ICP, Adam ICP."""


def _gt_keypoints(seq: Path) -> np.ndarray:
    gt = np.load(layout.gt_keypoints_file(seq))
    return np.concatenate([gt[part] for part in TOTAL_137.slices], axis=1)  # (F, 137, 3), TOTAL_137 order


def evaluate_row(inst, seqs: dict[str, Path], surface_samples: int) -> tuple[dict, dict]:
    """Per-sample values of one row: IoU (true and background-subtraction silhouettes), surface and keypoint
    errors (the true IoU and the surface also per sequence, under "by_sequence"); and the silhouettes of the first
    frame and view (for the overlay)."""
    model, _ = model_of_config(next(iter(inst.values())).attrs["config"])
    vals = {"iou_bgsub": [], **{f"kp_{g}": [] for g in GROUPS}, "failed": 0}
    by_seq = {name: {"iou_true": [], "surface_mm": []} for name in seqs}
    first = {}
    for name, seq in seqs.items():
        fit = inst[name]
        manifest = discover_sequence(seq)
        gt_kp = _gt_keypoints(seq)
        status = fit.status()
        vals["failed"] += int((status != DONE).sum())
        kps = fit.read_all("keypoints")[:, 0]
        for i, f in enumerate(fit.frames):
            if status[i] != DONE:
                continue
            verts = read_output(fit, "vertices", i)[0].astype(np.float64)
            for g, code in GROUPS.items():
                sel = TOTAL_137.group == code
                d = np.linalg.norm(kps[i][sel] - gt_kp[f][sel], axis=-1)
                vals[f"kp_{g}"].extend(d[np.isfinite(d)].tolist())
            gt_v, gt_f = read_mesh(layout.gt_mesh_file(seq, f))
            d = area_surface_distances(
                verts,
                model.faces,
                np.zeros(len(verts), int),
                gt_v,
                gt_f,
                np.zeros(len(gt_v), int),
                surface_samples,
                seed=f,
            )
            by_seq[name]["surface_mm"].append(500 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()))
            for cam in manifest.rig.eval_cameras:
                fit_mask, _ = render_silhouette_and_shading(verts, model.faces, manifest.rig.arrays([cam]))
                true = _read_mask(layout.gt_mask_file(seq, cam, f))
                if true is not None:
                    by_seq[name]["iou_true"].append(silhouette_iou(fit_mask, true))
                    if not first:
                        first = {"fit": fit_mask, "true": true, "seq": name, "frame": int(f), "camera": cam}
                bg = camera_background(seq, cam)
                img = image_path(seq, cam, f)
                if bg is not None and img is not None:
                    rgb = _read_rgb(Path(img))
                    if rgb is not None:
                        vals["iou_bgsub"].append(silhouette_iou(fit_mask, subtract_background(rgb, *bg)))
    for key in ("iou_true", "surface_mm"):
        vals[key] = [v for per in by_seq.values() for v in per[key]]
    vals["by_sequence"] = by_seq
    return vals, first


def write_overlay(panels: list[tuple[str, dict]], path: Path) -> None:
    import cv2

    tiles = []
    for label, p in panels:
        img = np.zeros((*p["true"].shape, 3), np.uint8)  # BGR: red = truth, green = fit, both = yellow
        img[..., 2] = np.where(p["true"], 255, 0)
        img[..., 1] = np.where(p["fit"], 255, 0)
        cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1))


def table1(rows: dict[str, dict], seqs: dict[str, Path], surface_samples: int = 20000) -> tuple[dict, list]:
    """Table 1 over held-out sequences.

    rows: row name -> {sequence name -> the finished fit stage `Instance` of that row}; seqs: sequence name -> its
    folder. Returns (row -> metrics, [(label, silhouettes of the row's first frame and view)] for `write_overlay`);
    each row's `per_sequence` holds its mean IoU and surface error per held-out sequence.
    """
    table, panels = {}, []
    for row, inst in rows.items():
        vals, first = evaluate_row(inst, seqs, surface_samples)
        entry = {"samples_iou": len(vals["iou_true"]), "failed_frames": vals["failed"]}
        for key in ("iou_true", "iou_bgsub"):
            if vals[key]:
                entry[f"{key}_mean"] = round(float(np.mean(vals[key])), 4)
                entry[f"{key}_std"] = round(float(np.std(vals[key])), 4)
        entry["surface_mm"] = round(float(np.mean(vals["surface_mm"])), 2) if vals["surface_mm"] else None
        for g in GROUPS:
            v = vals[f"kp_{g}"]
            entry[f"keypoints_{g}_median_mm"] = round(float(np.median(v)) * 1000, 2) if v else None
        entry["per_sequence"] = {
            name: {
                "iou_true_mean": round(float(np.mean(per["iou_true"])), 4) if per["iou_true"] else None,
                "surface_mm": round(float(np.mean(per["surface_mm"])), 2) if per["surface_mm"] else None,
            }
            for name, per in vals["by_sequence"].items()
        }
        table[row] = entry
        if first:
            panels.append((f"{row} IoU {silhouette_iou(first['fit'], first['true']):.3f}", first))
    return table, panels
