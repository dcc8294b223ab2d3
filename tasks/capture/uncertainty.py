"""How sure each triangulated keypoint is: its 3D position uncertainty propagated from the 2D detection noise through
the views that support it, and its frame-to-frame jitter.

The noise of a detection is estimated from the residuals themselves (pooled over a keypoint group of one person in
one frame, floored), and propagated through the first-order camera Jacobians of the supporting views: for the
weighted least-squares point (weights = detection confidences, as the triangulation's Gauss-Newton),
``cov = A^-1 (J^T W^2 J) A^-1 sigma^2`` with ``A = J^T W J``. The reported figure is ``sqrt(trace(cov))``: the
expected RMS distance of the keypoint from its true position, metres.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.uncertainty import UncertaintyConfig
from totalcapture.tasks.geometry.camera import project_points


class KeypointUncertainty(NamedTuple):
    sigma: np.ndarray
    """(person, keypoint) float64 metres: expected RMS 3D error of each keypoint; NaN where not triangulated."""
    views: np.ndarray
    """(person, keypoint) int16: views whose detection supports the point (within the gate)."""
    pixel_sigma: np.ndarray
    """(person, keypoint) float64 pixels: the per-axis detection noise used (pooled over the keypoint's group)."""


def point_jacobians(points: np.ndarray, cameras: CameraArrays) -> np.ndarray:
    """(view, ..., 2, 3) d(pixel)/d(world point) of the pinhole projection (distortion left out: it changes the
    Jacobian by well under its own size near the image centre) at `points` (..., 3) metres."""
    pts = np.asarray(points, dtype=np.float64)
    cam = np.einsum("vij,...j->v...i", cameras.R, pts) + cameras.t.reshape((-1,) + (1,) * (pts.ndim - 1) + (3,))
    X, Y, Z = cam[..., 0], cam[..., 1], cam[..., 2]
    shape = (-1,) + (1,) * (pts.ndim - 1)
    fx, s = (cameras.K[:, 0, i].reshape(shape) for i in range(2))
    fy = cameras.K[:, 1, 1].reshape(shape)
    with np.errstate(all="ignore"):
        iz = 1.0 / Z
        d_cam = np.zeros(cam.shape[:-1] + (2, 3))
        d_cam[..., 0, 0] = fx * iz
        d_cam[..., 0, 1] = s * iz
        d_cam[..., 0, 2] = -(fx * X + s * Y) * iz**2
        d_cam[..., 1, 1] = fy * iz
        d_cam[..., 1, 2] = -fy * Y * iz**2
    R = cameras.R.reshape((-1,) + (1,) * (pts.ndim - 1) + (3, 3))
    return d_cam @ R


def keypoint_uncertainty(
    keypoints3d: np.ndarray,
    detections2d: np.ndarray,
    group: np.ndarray,
    cameras: CameraArrays,
    config: UncertaintyConfig,
    reprojection_error: np.ndarray | None = None,
) -> KeypointUncertainty:
    """Per keypoint of one frame.

    Args:
        keypoints3d: (person, keypoint, 3+) metres, world (NaN = not triangulated).
        detections2d: (person, view, keypoint, xyc) pixels (distorted image) + confidence, the same person order.
        group: (keypoint,) int group label (body / hand / face): the noise is pooled per person and group.
        cameras: the views of `detections2d`.
        reprojection_error: (person, keypoint) pixels, the triangulation's mean residual over its inliers (NaN
            where none): widens the gate to `config.gate_factor` times it (see `UncertaintyConfig.gate_px`).
    """
    xyz = np.asarray(keypoints3d, dtype=np.float64)[..., :3]  # (P, K, 3)
    det = np.asarray(detections2d, dtype=np.float64)  # (P, V, K, 3)
    n_person, n_kp = xyz.shape[:2]
    uv = project_points(xyz, cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (V, P, K, 2)
    uv = np.moveaxis(uv, 0, 1)  # (P, V, K, 2)
    resid = det[..., :2] - uv
    dist2 = np.sum(resid**2, axis=-1)  # (P, V, K)
    conf = det[..., 2]
    scale = np.ones(cameras.K.shape[0])
    if cameras.size is not None:
        scale = np.hypot(cameras.size[:, 0], cameras.size[:, 1]) / config.reference_diagonal_px
    gate = np.broadcast_to((config.gate_px * scale)[None, :, None], dist2.shape)
    if reprojection_error is not None:
        wide = config.gate_factor * np.nan_to_num(np.asarray(reprojection_error, dtype=np.float64), nan=0.0)
        gate = np.maximum(gate, wide[:, None, :])
    with np.errstate(invalid="ignore"):
        used = np.isfinite(dist2) & (conf >= config.min_confidence) & (conf > 0) & (dist2 <= gate**2)
    views = used.sum(axis=1)  # (P, K)
    ok = np.all(np.isfinite(xyz), axis=-1) & (views >= 2)

    # pooled per-axis noise per person and group: sum r^2 / (2 n - 3) over the group's supported keypoints
    r2 = np.where(used, dist2, 0.0).sum(axis=1)  # (P, K)
    dof = np.where(ok, 2 * views - 3, 0)
    groups = np.unique(group)
    pixel_sigma = np.full((n_person, n_kp), np.nan)
    for g in groups:  # three groups: a loop over labels, not over keypoints
        sel = group == g
        num = np.where(ok[:, sel], r2[:, sel], 0.0).sum(axis=1)
        den = dof[:, sel].sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.sqrt(num / den)
        s = np.where(den > 0, np.maximum(s, config.pixel_sigma_floor_px), np.nan)
        pixel_sigma[:, sel] = s[:, None]

    J = np.moveaxis(point_jacobians(np.where(ok[..., None], xyz, 0.0), cameras), 0, 1)  # (P, V, K, 2, 3)
    w = np.where(used, conf, 0.0)[..., None, None]  # (P, V, K, 1, 1)
    JtJ = np.swapaxes(J, -1, -2) @ J  # (P, V, K, 3, 3)
    A = np.sum(w * JtJ, axis=1)  # (P, K, 3, 3)
    B = np.sum(w**2 * JtJ, axis=1)
    A[~ok] = np.eye(3)
    B[~ok] = np.eye(3)
    A_inv = np.linalg.inv(A)
    cov = A_inv @ B @ A_inv
    sigma = np.sqrt(np.trace(cov, axis1=-2, axis2=-1)) * pixel_sigma
    sigma[~ok] = np.nan
    return KeypointUncertainty(sigma=sigma, views=views.astype(np.int16), pixel_sigma=np.where(ok, pixel_sigma, np.nan))


def stencil_jitter(previous: np.ndarray | None, current: np.ndarray, following: np.ndarray | None) -> np.ndarray:
    """(person, keypoint) metres: distance of each keypoint from the midpoint of its neighbours in time,
    |x_t - (x_{t-1} + x_{t+1}) / 2| (half the second difference); NaN at the sequence ends or where a neighbour is
    missing. Inputs (person, keypoint, 3+) metres."""
    cur = np.asarray(current, dtype=np.float64)[..., :3]
    if previous is None or following is None:
        return np.full(cur.shape[:-1], np.nan)
    mid = 0.5 * (np.asarray(previous, dtype=np.float64)[..., :3] + np.asarray(following, dtype=np.float64)[..., :3])
    return np.linalg.norm(cur - mid, axis=-1)
