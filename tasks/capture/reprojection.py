"""The fits' reprojection term: model keypoints held to 2D detections in single views.

A keypoint triangulated from two or more views is fitted in 3D (`tasks.capture.fitting`'s keypoint term). Where too
few views see it to triangulate it — a face that one camera sees from the front and the others in profile, where a
face detector's keypoints lie tens of pixels off (`tasks.capture.triangulation.retriangulate_face_from_front`) —
its detection in a good view still fixes two of its three coordinates, and a face's seventy keypoints together fix
the face's pose and expression against the head the body's keypoints place. A hand that one of a few cameras sees
(`tasks.capture.triangulation.hand_views`) is fitted the same way against the wrist, with its own sigma. For each detection (view c, model
keypoint k) the residuals are ``sqrt(conf) * w * (pi_c(k(x)) - uv) / sigma_px`` (two rows, pixels of the distorted
image), with a Cauchy weight ``w = 1 / sqrt(1 + (d / robust_px)^2)`` of the pixel distance d, fixed per solve
like the keypoint term's. The Jacobian is analytic: the projection's (2, 3) Jacobian (distortion included,
`tasks.geometry.camera.project_with_jacobian`) times the keypoint's (3, P).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.geometry.camera import project_with_jacobian


@dataclasses.dataclass(frozen=True, eq=False)
class KeypointViews:
    """One person's 2D detections for the reprojection term, one row per (view, keypoint) detection."""

    rows: np.ndarray
    """(n,) int64 model keypoint rows (`FitModel.model.keypoint_names` order)."""
    uv: np.ndarray
    """(n, 2) float64 detected pixels (distorted image)."""
    weight: np.ndarray
    """(n,) float64 sqrt(confidence) / sigma_px, per pixel."""
    robust_px: np.ndarray
    """(n,) float64 Cauchy scale of the weights, pixels."""
    K: np.ndarray
    """(n, 3, 3) intrinsics of each detection's view."""
    dist: np.ndarray
    """(n, 5) distortion (k1, k2, p1, p2, k3)."""
    R: np.ndarray
    """(n, 3, 3) world-to-camera rotations."""
    t: np.ndarray
    """(n, 3) world-to-camera translations, metres."""

    @property
    def size(self) -> int:
        return int(self.rows.size)

    @property
    def residual_rows(self) -> np.ndarray:
        """(2n,) the model keypoint of each residual row (u then v of every detection)."""
        return np.repeat(self.rows, 2)

    @staticmethod
    def from_detections(
        detections: np.ndarray,
        cameras: CameraArrays,
        target_index: np.ndarray,
        sigma_px: float | np.ndarray,
        robust_px: float | np.ndarray,
        reference_width_px: float = 1920.0,
    ) -> KeypointViews | None:
        """The term's detections from (view, target keypoint, xyc) pixels + confidence (NaN or confidence 0 =
        none) in the layout the model's keypoints index with `target_index` (K_model,) (`FitModel.keypoint_target_index`).
        `sigma_px` and `robust_px` (scalars, or (target keypoint,) per keypoint) are pixels of a
        `reference_width_px`-wide image, scaled by each view's width. None when no detection is left."""
        det = np.asarray(detections, np.float64)
        if det.ndim != 3 or det.shape[0] != cameras.n_views or det.shape[2] != 3:
            raise ValueError(f"detections: expected ({cameras.n_views}, keypoint, 3), got {det.shape}")
        per_model = det[:, np.asarray(target_index)]  # (view, K_model, 3)
        ok = np.isfinite(per_model).all(axis=-1) & (per_model[..., 2] > 0)
        view, row = np.nonzero(ok)
        if not view.size:
            return None
        px = np.asarray(cameras.image_width, np.float64)[view] / reference_width_px
        conf = np.clip(per_model[view, row, 2], 0.0, 1.0)
        target = np.asarray(target_index)[row]
        sigma = np.broadcast_to(np.asarray(sigma_px, np.float64), det.shape[1:2])[target]
        robust = np.broadcast_to(np.asarray(robust_px, np.float64), det.shape[1:2])[target]
        return KeypointViews(
            rows=row.astype(np.int64),
            uv=per_model[view, row, :2],
            weight=np.sqrt(conf) / (sigma * px),
            robust_px=robust * px,
            K=cameras.K[view],
            dist=cameras.dist[view],
            R=cameras.R[view],
            t=cameras.t[view],
        )

    def pixel_distances(self, keypoints: np.ndarray) -> np.ndarray:
        """(n,) pixels between each detection and its model keypoint's projection (`keypoints` (K_model, 3)
        metres); inf behind the camera."""
        uv, z, _ = project_with_jacobian(keypoints[self.rows], self.K, self.dist, self.R, self.t)
        d = np.linalg.norm(uv - self.uv, axis=1)
        return np.where((z > 0) & np.isfinite(d), d, np.inf)

    def robust_weights(self, keypoints: np.ndarray) -> np.ndarray:
        """(n,) Cauchy weights of the detections at `keypoints` (K_model, 3) metres (0 behind the camera: the
        distance is inf there)."""
        return 1.0 / np.sqrt(1.0 + (self.pixel_distances(keypoints) / self.robust_px) ** 2)

    def residuals(self, keypoints: np.ndarray, scale: np.ndarray, want_jac: bool = False):
        """Residuals (2n,) in sigmas at the model keypoints `keypoints` (K_model, 3) metres, each detection's two
        rows times `scale` (n,) (the weight times its robust weight), and with `want_jac` their gradients (2n, 3)
        with respect to the keypoints of `residual_rows`. A keypoint behind its camera gives zero rows."""
        uv, z, jac = project_with_jacobian(keypoints[self.rows], self.K, self.dist, self.R, self.t, want_jac)
        ok = (z > 0) & np.isfinite(uv).all(axis=1)
        s = np.where(ok, scale, 0.0)
        r = (np.where(ok[:, None], uv - self.uv, 0.0) * s[:, None]).ravel()
        if not want_jac:
            return r, None
        g = np.where(ok[:, None, None], np.nan_to_num(jac), 0.0) * s[:, None, None]  # (n, 2, 3)
        return r, g.reshape(-1, 3)
