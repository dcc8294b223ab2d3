"""Camera and camera-rig contracts (OpenCV / Panoptic model, metres)."""

from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True, eq=False)
class CameraArrays:
    """Cameras stacked over `view`, as the task functions take them (the `Camera` model, float64 arrays).

    Built by `CameraRig.arrays` / `CameraArrays.from_cameras`, or from arrays (checked: shapes, finiteness).
    """

    K: np.ndarray
    """(view, 3, 3) intrinsics, pixels."""
    dist: np.ndarray
    """(view, 5) distortion (k1, k2, p1, p2, k3); None at construction means none (zeros)."""
    R: np.ndarray
    """(view, 3, 3) world-to-camera rotations."""
    t: np.ndarray
    """(view, 3) world-to-camera translations, metres."""
    size: np.ndarray | None = None
    """(view, 2) int64 image width, height in pixels; None where no image size is known."""

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.ndim != 3 or K.shape[1:] != (3, 3):
            raise ValueError(f"K: expected shape (view, 3, 3), got {K.shape}")
        n_view = K.shape[0]
        arrays = {"K": K}
        dist = np.zeros((n_view, 5)) if self.dist is None else self.dist
        for name, value, shape, shape_text in (
            ("dist", dist, (n_view, 5), "(view, 5)"),
            ("R", self.R, (n_view, 3, 3), "(view, 3, 3)"),
            ("t", self.t, (n_view, 3), "(view, 3)"),
        ):
            a = np.asarray(value, dtype=np.float64)
            if a.shape != shape:
                raise ValueError(
                    f"{name}: expected shape {shape_text} = {shape} (view = {n_view} from K), got {a.shape}"
                )
            arrays[name] = a
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: camera arrays must be finite, got NaN or inf")
        if self.size is not None:
            size = np.asarray(self.size)
            if size.shape != (n_view, 2) or not np.all(size > 0):
                raise ValueError(f"size: expected (view, 2) = ({n_view}, 2) positive pixel sizes, got {size.tolist()}")
            arrays["size"] = size.astype(np.int64)
        for name, a in arrays.items():
            object.__setattr__(self, name, a)

    @classmethod
    def from_cameras(cls, cameras: list[Camera] | tuple[Camera, ...]) -> CameraArrays:
        """Stack `Camera` models (in order)."""
        return cls(
            K=np.stack([c.K_array for c in cameras]),
            dist=np.asarray([c.distortion for c in cameras], dtype=np.float64),
            R=np.stack([c.R_array for c in cameras]),
            t=np.stack([c.t_array for c in cameras]),
            size=np.asarray([c.resolution for c in cameras], dtype=np.int64),
        )

    def to_cameras(self, names: list[str] | tuple[str, ...]) -> list[Camera]:
        """The inverse of `from_cameras`: one `Camera` per view, named `names` (the image sizes must be known)."""
        sizes = self.image_sizes()
        return [
            Camera(
                name=n,
                K=self.K[i].tolist(),
                distortion=tuple(self.dist[i]),
                R=self.R[i].tolist(),
                t=tuple(self.t[i]),
                resolution=(int(sizes[i, 0]), int(sizes[i, 1])),
            )
            for i, n in enumerate(names)
        ]

    @property
    def n_views(self) -> int:
        return int(self.K.shape[0])

    @property
    def image_width(self) -> np.ndarray:
        """(view,) float64 image widths, pixels."""
        return self.image_sizes()[:, 0].astype(np.float64)

    def image_size(self, view: int = 0) -> tuple[int, int]:
        """(width, height) of one view, pixels."""
        w, h = self.image_sizes()[view]
        return int(w), int(h)

    def image_sizes(self) -> np.ndarray:
        """(view, 2) int64 width, height per view, pixels (an error when no size is known)."""
        if self.size is None:
            raise ValueError("cameras: no image size given (CameraArrays.size is None)")
        return self.size

    @property
    def centres_world(self) -> np.ndarray:
        """(view, 3) camera centres ``-R^T t``, metres, world frame."""
        return -np.einsum("vba,vb->va", self.R, self.t)

    def select(self, index) -> CameraArrays:
        """The cameras at `index` (an int, a sequence of ints, or a (view,) bool mask), keeping the view axis."""
        ix = np.atleast_1d(np.asarray(index))
        return CameraArrays(
            self.K[ix], self.dist[ix], self.R[ix], self.t[ix], None if self.size is None else self.size[ix]
        )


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

    def arrays(self, names: tuple[str, ...] | list[str]) -> CameraArrays:
        """The cameras `names`, stacked in that order."""
        return CameraArrays.from_cameras(self.subset(names))
