"""Camera and camera-rig contracts (OpenCV / Panoptic model, metres)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field, field_validator, model_validator
from totalcapture.schemas.base import StrictModel

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


class Camera(StrictModel):
    """A calibrated pinhole camera with OpenCV distortion.

    `x_cam = R X + t`, pixel = `K · distort(x_cam / z)`, distortion `(k1, k2, p1, p2, k3)`; t in metres.
    """

    name: str = Field(min_length=1)
    """Camera name, e.g. '00_03' (Panoptic panel_node)."""
    K: Matrix3
    """Intrinsic matrix (3x3), pixels."""
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """OpenCV distortion coefficients k1, k2, p1, p2, k3."""
    R: Matrix3
    """World-to-camera rotation (3x3)."""
    t: tuple[float, float, float]
    """World-to-camera translation, metres."""
    resolution: tuple[int, int]
    """Image width, height in pixels."""

    @field_validator("K", "R", "t", "distortion")
    @classmethod
    def _finite(cls, v, info):
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{info.field_name} contains NaN or infinite values: {arr.tolist()}")
        return v

    @field_validator("resolution")
    @classmethod
    def _positive_resolution(cls, v):
        if v[0] <= 0 or v[1] <= 0:
            raise ValueError(f"resolution must be positive (width, height), got {v}")
        return v

    @model_validator(mode="after")
    def _check_geometry(self) -> Camera:
        K = np.asarray(self.K, dtype=float)
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(
                f"camera {self.name!r}: K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}"
            )
        if not np.allclose(K[2], [0, 0, 1], atol=1e-9) or abs(K[1, 0]) > 1e-9:
            raise ValueError(
                f"camera {self.name!r}: K must be upper triangular with last row [0, 0, 1], got {K.tolist()}"
            )
        R = np.asarray(self.R, dtype=float)
        ortho_err = float(np.abs(R @ R.T - np.eye(3)).max())
        det = float(np.linalg.det(R))
        if ortho_err > 1e-4 or not math.isclose(det, 1.0, abs_tol=1e-4):
            raise ValueError(
                f"camera {self.name!r}: R is not a rotation (max |R R^T - I| = {ortho_err:.2e}, det = {det:.6f})"
            )
        return self

    @property
    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)

    @property
    def R_array(self) -> np.ndarray:
        return np.asarray(self.R, dtype=np.float64)

    @property
    def t_array(self) -> np.ndarray:
        return np.asarray(self.t, dtype=np.float64)

    @property
    def center_world(self) -> np.ndarray:
        """Camera centre (3,), metres, world frame."""
        return -self.R_array.T @ self.t_array


class CameraRig(StrictModel):
    """All cameras of a sequence, with the subsets used for fitting and for evaluation."""

    cameras: tuple[Camera, ...] = Field(min_length=1)
    fit_cameras: tuple[str, ...]
    """Names of the cameras whose detections are used for fitting."""
    eval_cameras: tuple[str, ...] = ()
    """Names of held-out cameras used only for evaluation."""

    @model_validator(mode="after")
    def _check_names(self) -> CameraRig:
        names = [c.name for c in self.cameras]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"camera names must be unique; duplicated: {dupes}")
        known = set(names)
        for field in ("fit_cameras", "eval_cameras"):
            unknown = [n for n in getattr(self, field) if n not in known]
            if unknown:
                raise ValueError(f"{field} names cameras the calibration lacks: {unknown}; known: {sorted(known)}")
        if not self.fit_cameras:
            raise ValueError("fit_cameras is empty: at least two cameras are needed for fitting")
        overlap = sorted(set(self.fit_cameras) & set(self.eval_cameras))
        if overlap:
            raise ValueError(f"cameras cannot be both fitting and evaluation cameras: {overlap}")
        return self

    def by_name(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"unknown camera {name!r}; known: {[c.name for c in self.cameras]}")

    def subset(self, names: tuple[str, ...] | list[str]) -> list[Camera]:
        return [self.by_name(n) for n in names]

    def arrays(self, names: tuple[str, ...] | list[str]) -> dict[str, np.ndarray]:
        """Stacked camera arrays for `names`: K (V,3,3), dist (V,5), R (V,3,3), t (V,3) metres, size (V,2) px."""
        cams = self.subset(names)
        return {
            "K": np.stack([c.K_array for c in cams]),
            "dist": np.asarray([c.distortion for c in cams], dtype=np.float64),
            "R": np.stack([c.R_array for c in cams]),
            "t": np.stack([c.t_array for c in cams]),
            "size": np.asarray([c.resolution for c in cams], dtype=np.int64),
        }
