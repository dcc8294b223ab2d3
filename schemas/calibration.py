"""Settings of rig calibration (`tasks.calib`, `totalcapture calib compute` / `calib sync`): camera poses from the
people in the scene, intrinsics from a board, frame offsets from motion."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel

BODY_KEYPOINTS_DEFAULT = tuple(range(25))
"""BODY_25 indices used as correspondences by default (all of them)."""


class ExtrinsicsConfig(StrictModel):
    """Camera poses from synchronized 2D body keypoints (`tasks.calib.extrinsics`)."""

    keypoints: tuple[int, ...] = BODY_KEYPOINTS_DEFAULT
    """Keypoint indices (into the detections' keypoint axis; BODY_25 order) used as correspondences."""
    min_confidence: float = Field(0.4, ge=0.0, le=1.0)
    """Detections below this confidence are not correspondences."""
    min_shared: int = Field(40, ge=8)
    """A camera pair is an edge of the camera graph when it shares at least this many essential-matrix inliers."""
    ransac_threshold_px: float = Field(6.0, gt=0.0)
    """Essential-matrix RANSAC threshold, pixels at `reference_diagonal_px` (scaled by each image's diagonal)."""
    reference_diagonal_px: float = Field(2202.9, gt=0.0)
    """Image diagonal (1920x1080) at which the pixel thresholds apply."""
    loss: Literal["linear", "huber", "soft_l1", "cauchy"] = "soft_l1"
    """Robust loss of the bundle adjustment (scipy.optimize.least_squares)."""
    loss_scale_px: float = Field(3.0, gt=0.0)
    """Residual (pixels at the reference diagonal) where the robust loss starts to down-weight."""
    outlier_px: float = Field(15.0, gt=0.0)
    """Observations with a reprojection error above max(this, 4 x the median) after a bundle-adjustment round are
    dropped before the next (pixels at the reference diagonal)."""
    rounds: int = Field(3, ge=1, le=10)
    """Bundle-adjustment rounds (each after dropping the previous round's outliers)."""
    max_nfev: int = Field(60, ge=1)
    """Iterations (function evaluations with least_squares) per bundle-adjustment round."""
    ftol: float = Field(1e-6, gt=0.0)
    """A bundle-adjustment round stops when an iteration lowers the cost by less than this fraction."""
    max_frames: int = Field(400, ge=2)
    """At most this many frames (evenly spread) enter the bundle adjustment."""
    min_frames: int = Field(20, ge=2)
    """Fewer frames with a person seen by two cameras is too short to calibrate from."""
    min_motion: float = Field(0.15, gt=0.0)
    """The person's 2D path must span at least this fraction of their image height in some camera (else: a
    degenerate motion, the person never moves)."""
    min_flatness: float = Field(0.08, gt=0.0)
    """Smallest / largest standard deviation of the reconstructed points: below, the points are nearly planar."""


class BoardExtrinsicsConfig(StrictModel):
    """Camera poses from a board seen by several cameras at the same moments (`tasks.calib.board_extrinsics`)."""

    min_shared_views: int = Field(1, ge=1)
    """A camera pair is an edge of the camera graph when at least this many moments show the board to both."""
    max_view_rms_px: float = Field(3.0, gt=0.0)
    """A view whose board pose (PnP) leaves its corners with a larger RMS error (pixels) is dropped."""
    reference_diagonal_px: float = Field(2202.9, gt=0.0)
    """Image diagonal (1920x1080) at which the bundle adjustment's pixel scales apply."""
    loss: Literal["linear", "huber", "soft_l1", "cauchy"] = "soft_l1"
    loss_scale_px: float = Field(1.0, gt=0.0)
    """Residual (pixels at the reference diagonal) where the robust loss starts to down-weight a corner."""
    outlier_view_px: float = Field(1.5, gt=0.0)
    """After a round, views whose RMS exceeds max(this, 4 x the median view RMS) (pixels) are left out."""
    rounds: int = Field(2, ge=1, le=10)
    max_nfev: int = Field(100, ge=1)
    ftol: float = Field(1e-8, gt=0.0)
    max_board_weight: float = Field(100.0, ge=1.0)
    """Refined with the people: the board's corners weigh (keypoint median residual / corner median residual),
    at most this, relative to a keypoint."""
    world_moment: str | None = None
    """The moment (file name without extension, or frame) whose board sets the world frame when no person is
    seen: default the first one seen by the most cameras."""


class WorldConfig(StrictModel):
    """Where the world frame and its scale come from (`tasks.calib.world`)."""

    person_height_m: float | None = Field(None, gt=0.5, lt=2.6)
    """The person's standing height, metres: sets the scale. None: the population prior of bone lengths."""
    eye_height_ratio: float = Field(0.934, gt=0.8, lt=1.0)
    """Standing eye height / stature (anthropometric surveys: 0.93-0.94)."""
    prior_stature_m: float = Field(1.70, gt=1.0, lt=2.5)
    """Stature of the population prior (adults, both sexes), metres; its bone lengths are fractions of it."""
    foot_keypoint_height_m: float = Field(0.02, ge=0.0, lt=0.2)
    """Height of the lowest foot keypoints (heels, toes) above the floor, metres."""


class BoardConfig(StrictModel):
    """A calibration board (`tasks.calib.board`)."""

    kind: Literal["checkerboard", "charuco"] = "checkerboard"
    corners: tuple[int, int] = (4, 7)
    """Inner corners (columns, rows) of a checkerboard; for ChArUco the squares (columns, rows)."""
    square_mm: float = Field(60.0, gt=0.0)
    """Side of one square, millimetres."""
    marker_mm: float | None = Field(None, gt=0.0)
    """ChArUco: side of one marker, millimetres (default 0.75 x square)."""
    aruco_dict: str = "DICT_4X4_50"
    """ChArUco: the OpenCV ArUco dictionary name."""
    min_views: int = Field(6, ge=3)
    """A camera needs at least this many usable board views."""
    min_sharpness: float = Field(0.25, ge=0.0)
    """Views whose board corners are blurred (mean gradient magnitude across the corners / contrast below this)
    are rejected."""
    video_every: int = Field(10, ge=1)
    """From a video, every N-th frame is tried."""
    max_views: int = Field(40, ge=3)
    """At most this many views (the most spread over the image) enter cv2.calibrateCamera."""
    k3: bool = False
    """Also estimate k3 (else k1 k2 p1 p2)."""

    @model_validator(mode="after")
    def _check(self) -> BoardConfig:
        if min(self.corners) < 2:
            raise ValueError(f"corners: expected at least 2 x 2, got {self.corners}")
        if self.marker_mm is not None and self.marker_mm >= self.square_mm:
            raise ValueError(f"marker_mm ({self.marker_mm}) must be smaller than square_mm ({self.square_mm})")
        return self


class SyncConfig(StrictModel):
    """Frame offsets between cameras from the people's motion (`tasks.calib.sync`)."""

    max_offset: int = Field(60, ge=0)
    """Largest offset tried, frames (either way); at most a third of the frames."""
    min_confidence: float = Field(0.4, ge=0.0, le=1.0)
    refine_radius: int = Field(3, ge=0)
    """In windows (`window`), offsets within this many frames of the whole sequence's are scored."""
    min_overlap: int = Field(20, ge=5)
    """At least this many frames must overlap at an offset for it to be scored."""
    window: int = Field(0, ge=0)
    """> 0: also estimate the offsets in windows of this many frames (drift report)."""


__all__ = ["BoardConfig", "BoardExtrinsicsConfig", "ExtrinsicsConfig", "SyncConfig", "WorldConfig"]
