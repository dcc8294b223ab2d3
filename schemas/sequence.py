"""What was found on disk for a sequence, and the optional `sequence.yaml` overrides."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel
from totalcapture.schemas.camera import CameraRig

UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
Units = Literal["m", "cm", "mm"]


class SequenceOverrides(StrictModel):
    """Keys a `SEQ/sequence.yaml` may set; every key optional (unknown keys are ignored with a warning)."""

    units: Units | None = None
    """Length unit of the calibration, point clouds and Panoptic 3D keypoints (default: the calibration format's:
    cm for Panoptic JSON, m for Pose2Sim TOML and EasyMocap / OpenCV YAML)."""
    fps: float = Field(30.0, gt=0)
    frames: tuple[int, ...] | None = None
    """Frame numbers to use (default: every frame found)."""
    fit_cameras: tuple[str, ...] | None = None
    """Cameras whose detections are fitted (default: every camera with OpenPose detections)."""
    eval_cameras: tuple[str, ...] = ()
    """Held-out cameras used for evaluation only."""
    y_down: bool = True
    """The world's y axis points down (Panoptic convention); recorded, never silently flipped."""
    video_offsets: dict[str, int] = {}
    """Camera -> video frame number of sequence frame 0 (unsynchronized starts); absent cameras: 0."""
    on_bad_video: Literal["fail", "skip"] = "fail"
    """An unreadable or corrupt video: stop with a message naming it, or skip that camera (logged)."""


class Modalities(StrictModel):
    """Which optional inputs the sequence has."""

    openpose: bool
    images: bool
    ptclouds: bool
    panoptic3d: bool
    gt: bool
    videos: bool = False
    """One video per camera (`pipeline.io.video`) instead of (or besides) image folders."""


class SequenceManifest(StrictModel):
    """A sequence as found on disk: cameras (metres), frames, modalities and units."""

    root: str
    """Sequence directory (absolute path)."""
    name: str
    calibration_file: str
    calibration_format: str = "panoptic"
    """Format of `calibration_file` (`pipeline.io.calibration_formats.FORMATS`)."""
    rig: CameraRig
    frames: tuple[int, ...] = Field(min_length=1)
    """Frame numbers, ascending; the frame axis of every artifact follows this order."""
    fps: float
    units: Units
    """Units on disk (converted to metres on reading)."""
    y_down: bool
    modalities: Modalities
    detection_files: int
    """Number of OpenPose files found for the fitting cameras."""
    missing_detection_files: int
    """Fitting-camera × frame combinations with no OpenPose file (treated as empty views)."""
    videos: dict[str, str] = {}
    """Camera -> video file (absolute path), for cameras read from videos."""
    video_offsets: dict[str, int] = {}
    """Camera -> video frame number of sequence frame 0."""
    video_frames: dict[str, int] = {}
    """Camera -> number of frames of its video."""

    @model_validator(mode="after")
    def _sorted_unique(self) -> SequenceManifest:
        if list(self.frames) != sorted(set(self.frames)):
            raise ValueError("frames must be unique and ascending")
        return self

    @property
    def unit_scale(self) -> float:
        """Multiply on-disk lengths by this to get metres."""
        return UNIT_TO_METRES[self.units]
