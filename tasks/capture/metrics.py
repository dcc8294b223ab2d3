"""Accuracy metrics against ground truth: keypoint errors per group and surface distances."""

from __future__ import annotations

import numpy as np
from totalcapture.tasks.geometry.mesh import point_to_surface


def keypoint_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean errors (frame, keypoint), metres; NaN where either side is missing.

    Args:
        estimate, truth: (frame, keypoint, 3) metres, same frames and layout.
    """
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.shape != truth.shape or estimate.shape[-1] != 3:
        raise ValueError(f"estimate {estimate.shape} and truth {truth.shape} must both be (frame, keypoint, 3)")
    return np.linalg.norm(estimate - truth, axis=-1)


def surface_distances(fit_verts: np.ndarray, fit_faces: np.ndarray, gt_verts: np.ndarray, gt_faces: np.ndarray,
                      mask_fit: np.ndarray | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """Distances from ground-truth surface points to the fitted surface and back (metres).

    The mesh vertices serve as surface samples (both meshes are roughly uniform). `mask_fit` (V_fit,) limits the
    fitted samples (e.g. to drop vertices the ground truth does not cover).
    Returns {"gt_to_fit": (V_gt,), "fit_to_gt": (V_fit',)}.
    """
    fit_pts = fit_verts if mask_fit is None else fit_verts[mask_fit]
    return {
        "gt_to_fit": point_to_surface(gt_verts, fit_verts, fit_faces),
        "fit_to_gt": point_to_surface(fit_pts, gt_verts, gt_faces),
    }


def summarize_distances(d: np.ndarray) -> tuple[float, float]:
    """(mean, 90th percentile) of distances, in millimetres."""
    d = np.asarray(d, np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return float("nan"), float("nan")
    return float(d.mean() * 1000), float(np.percentile(d, 90) * 1000)
