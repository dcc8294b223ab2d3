"""Small multiview-geometry kernels of the calibration, vectorized over points: normalized observations, linear
triangulation, similarity transforms, rig comparisons.

Conventions of `tasks.geometry.camera`: ``x_cam = R X + t``, normalized coordinates ``x_cam[:2] / z``, OpenCV
distortion (k1, k2, p1, p2, k3). float64 throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from totalcapture.tasks.geometry.camera import project_points, undistort_pixels
from totalcapture.tasks.geometry.rotations import procrustes


def normalized_observations(detections: np.ndarray, K: np.ndarray, dist: np.ndarray, min_confidence: float):
    """Undistorted normalized coordinates of detections, and which are usable.

    Args:
        detections: (frame, view, keypoint, 3) pixel x, y, confidence (NaN / 0 = missing).
        K: (view, 3, 3). dist: (view, 5).
    Returns:
        xn (frame, view, keypoint, 2) float64 (NaN where unusable) and ok (frame, view, keypoint) bool.
    """
    det = np.asarray(detections, dtype=np.float64)
    ok = np.isfinite(det[..., 0]) & np.isfinite(det[..., 1]) & (np.nan_to_num(det[..., 2]) >= min_confidence)
    ok &= det[..., 2] > 0
    uv = np.where(ok[..., None], det[..., :2], 0.0)
    xn = undistort_pixels(np.moveaxis(uv, 1, 0), K, dist)  # (view, frame, keypoint, 2)
    xn = np.moveaxis(xn, 0, 1)
    ok &= np.all(np.isfinite(xn), axis=-1)
    xn[~ok] = np.nan
    return xn, ok


def triangulate_normalized(xn: np.ndarray, ok: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of every point from the views where it is `ok`, all points at once.

    Args:
        xn: (point, view, 2) normalized coordinates. ok: (point, view) bool (points with < 2 views: NaN).
        R: (view, 3, 3). t: (view, 3).
    Returns:
        (point, 3) float64 world points.
    """
    P = np.concatenate([R, t[:, :, None]], axis=2)  # (view, 3, 4)
    x = np.nan_to_num(xn[..., 0])[..., None]
    y = np.nan_to_num(xn[..., 1])[..., None]
    a1 = x * P[None, :, 2] - P[None, :, 0]  # (point, view, 4)
    a2 = y * P[None, :, 2] - P[None, :, 1]
    w = ok.astype(np.float64)[..., None]
    a1, a2 = a1 * w, a2 * w
    M = np.einsum("pvi,pvj->pij", a1, a1) + np.einsum("pvi,pvj->pij", a2, a2)
    _, vec = np.linalg.eigh(M)
    X = vec[:, :, 0]
    with np.errstate(all="ignore"):
        X = X[:, :3] / X[:, 3:4]
    X[ok.sum(axis=1) < 2] = np.nan
    return X


def reprojection_normalized(X: np.ndarray, xn: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple:
    """Per-observation normalized reprojection error and depth.

    X: (point, 3); xn: (point, view, 2). Returns err (point, view) and depth (point, view); NaN where missing.
    """
    Xc = np.einsum("vij,pj->pvi", R, X) + t[None]
    with np.errstate(all="ignore"):
        proj = Xc[..., :2] / Xc[..., 2:3]
    return np.linalg.norm(proj - xn, axis=-1), Xc[..., 2]


def reprojection_pixels(X: np.ndarray, detections_uv: np.ndarray, K, dist, R, t) -> np.ndarray:
    """Distance in the (distorted) image between projected world points and detections.

    X: (point, 3); detections_uv: (point, view, 2). Returns (point, view) pixels, NaN where either is missing.
    """
    uv = project_points(X, K, dist, R, t).uv  # (view, point, 2)
    return np.linalg.norm(np.moveaxis(uv, 0, 1) - detections_uv, axis=-1)


def centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(view, 3) camera centres -R^T t."""
    return -np.einsum("vba,vb->va", R, t)


@dataclass(frozen=True)
class Similarity:
    """x' = s Q x + d."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x) @ self.rotation.T + self.translation

    def apply_to_cameras(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same cameras in the transformed world: R' = R Q^T, t' = s t - R' d."""
        R2 = R @ self.rotation.T
        t2 = self.scale * t - np.einsum("vij,j->vi", R2, self.translation)
        return R2, t2


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """The similarity (or rigid motion) minimising sum |s Q src + d - dst|^2 (Umeyama 1991). src, dst: (n, 3)."""
    scale, rot, t, _ = procrustes(src, dst, with_scale=with_scale)
    return Similarity(float(scale), rot, t)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(...,) angle of Ra Rb^T, degrees."""
    M = Ra @ np.swapaxes(Rb, -1, -2)
    c = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(c))


@dataclass(frozen=True)
class RigComparison:
    """An estimated rig against a reference, after the similarity that best maps the estimated camera centres
    onto the reference's."""

    rotation_deg: np.ndarray
    """(view,) rotation error, degrees."""
    centre_mm: np.ndarray
    """(view,) centre error after the similarity, millimetres."""
    centre_rigid_mm: np.ndarray
    """(view,) centre error after a rigid motion only (the estimated scale kept), millimetres."""
    focal_pct: np.ndarray
    """(view,) |f_est / f_ref - 1| (mean of fx, fy), percent."""
    scale: float
    """Scale of the similarity (1 = the estimated rig had the right size)."""


def compare_rigs(K, R, t, K_ref, R_ref, t_ref) -> RigComparison:
    """Errors of the cameras (K, R, t) against (K_ref, R_ref, t_ref) after a similarity of the centres (with
    fewer than 3 cameras the similarity is taken from the centres and the first camera's orientation)."""
    c, c_ref = centres(R, t), centres(R_ref, t_ref)
    sim = umeyama(c, c_ref, with_scale=True)
    R2, t2 = sim.apply_to_cameras(R, t)
    rigid = umeyama(c, c_ref, with_scale=False)
    f = (K[:, 0, 0] + K[:, 1, 1]) / 2.0
    f_ref = (K_ref[:, 0, 0] + K_ref[:, 1, 1]) / 2.0
    return RigComparison(
        rotation_deg=rotation_angle_deg(R2, R_ref),
        centre_mm=1000.0 * np.linalg.norm(centres(R2, t2) - c_ref, axis=1),
        centre_rigid_mm=1000.0 * np.linalg.norm(rigid.apply(c) - c_ref, axis=1),
        focal_pct=100.0 * np.abs(f / f_ref - 1.0),
        scale=sim.scale,
    )


def triangulation_reprojection(detections: np.ndarray, cameras, keypoints: tuple[int, ...] = tuple(range(25))):
    """The project's robust triangulation (`tasks.capture.triangulation`, default settings) of the detections
    with `cameras`, and its reprojection error: returns (mean over the points, (view,) mean per camera of the
    inlier detections), pixels."""
    from totalcapture.schemas.triangulation import TriangulateConfig
    from totalcapture.tasks.capture.triangulation import triangulate

    det = np.asarray(detections, np.float64)[:, :, list(keypoints)]
    res = triangulate(det, cameras, np.zeros(det.shape[2], np.int8), TriangulateConfig())
    err_pt = res.reprojection_error[np.isfinite(res.reprojection_error)]
    F, V, Kp = det.shape[:3]
    X = res.xyz.reshape(-1, 3)
    uv = np.moveaxis(det[..., :2], 1, 2).reshape(-1, V, 2)
    e = reprojection_pixels(X, uv, cameras.K, cameras.dist, cameras.R, cameras.t)  # (F*Kp, V)
    mask = np.moveaxis(res.inlier_mask, 1, 2).reshape(-1, V)
    with np.errstate(all="ignore"):
        per_view = np.nansum(np.where(mask, e, 0.0), axis=0) / mask.sum(axis=0)
    return float(np.mean(err_pt)) if err_pt.size else float("nan"), per_view


__all__ = [
    "RigComparison",
    "Similarity",
    "centres",
    "compare_rigs",
    "normalized_observations",
    "reprojection_normalized",
    "reprojection_pixels",
    "rotation_angle_deg",
    "triangulate_normalized",
    "triangulation_reprojection",
    "umeyama",
]
