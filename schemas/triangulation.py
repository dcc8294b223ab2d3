"""Settings of the robust multiview triangulation (`tasks.capture.triangulation`); re-exported by `schemas.config`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from totalcapture.schemas.base import StrictModel


class TriangulateConfig(StrictModel):
    """Robust multiview triangulation of 2D detections into 3D keypoints."""

    min_confidence: float = Field(0.1, ge=0.0, le=1.0)
    """Detections with confidence below this are ignored."""
    inlier_threshold_px: float = Field(12.0, gt=0.0)
    """RANSAC inlier reprojection threshold in pixels for a 1920x1080 image; scaled per camera by its image
    diagonal / `reference_diagonal_px` (so a portrait 1088x1920 camera gets the same gate as a landscape one). With
    `adaptive_gate` it is the smallest gate."""
    reference_diagonal_px: float = Field(2202.9, gt=0.0)
    """Image diagonal at which the pixel thresholds apply (1920x1080)."""
    adaptive_gate: bool = True
    """Adapt the gate to the residuals: a first pass with `max_gate_px`, then per keypoint group and camera
    gate = clip(`adaptive_gate_factor` x median residual of that group in that camera, inlier_threshold_px,
    max_gate_px), so the same defaults hold for 1 px and 30 px detector noise."""
    adaptive_gate_factor: float = Field(2.5, gt=0.0)
    """Gate / median residual (2.5 keeps ~99 % of Gaussian 2D errors)."""
    max_gate_px: float = Field(60.0, gt=0.0)
    """Largest gate (pixels at `reference_diagonal_px`), and the gate of the first pass."""
    min_angle_deg: float = Field(2.0, ge=0.0, lt=90.0)
    """A point seen by only 2 inlier views needs at least this angle between their rays (else unsupported)."""
    max_pairs: int = Field(64, ge=1)
    """At most this many view pairs (the most confident ones) are tried as RANSAC hypotheses per keypoint."""
    ransac_success_probability: float = Field(0.999, gt=0.0, lt=1.0)
    """Adaptive RANSAC stops trying pairs (most confident first) once an all-inlier pair would have been drawn
    with this probability given the best inlier ratio w so far, i.e. after log(1 - p) / log(1 - w^2) pairs."""
    gauss_newton_iterations: int = Field(3, ge=0, le=50)
    """Gauss-Newton refinement steps on the reprojection error after the weighted DLT."""
    undistort_iterations: int = Field(10, ge=1, le=100)
    """Fixed-point iterations used to undistort detections."""
    min_views_body: int = Field(2, ge=2)
    """Minimum inlier views for a BODY_25 keypoint."""
    min_views_hand: int = Field(2, ge=2)
    """Minimum inlier views for a HAND_21 keypoint."""
    min_views_face: int = Field(2, ge=2)
    """Minimum inlier views for a FACE_70 keypoint."""
    max_face_offset_m: float = Field(0.3, gt=0.0)
    """A frame's triangulated face is dropped (logged) where the centre of its keypoints lies farther than this from
    the body's nose: the views agreed on a face that is not this person's (a detector's face on the back of a head
    or on another person); on the simulator's renders the centre sits 7-14 cm from the nose."""
    max_hand_offset_m: float = Field(0.3, gt=0.0)
    """The same for each hand, from the body's wrist on its side."""
    max_face_head_gap_m: float = Field(0.06, gt=0.0)
    """A frame's triangulated face is also dropped (logged) where its nose tip and pupils lie farther than this (the
    median of the three distances) from the body's nose and eyes (`tasks.capture.triangulation.face_head_gap`): two
    views agreed on a face centimetres off in depth. On the dev seeds' 1080p renders through the built-in detector
    the faces kept lie 15-42 mm from the head by this measure."""
    max_face_view_angle_deg: float = Field(45.0, gt=0.0, le=180.0)
    """A face keypoint that `min_views_face` views within this angle of the face's front detect (the angle at the
    nose between the face's forward direction, nose minus the middle of the ears, and the camera) is triangulated
    from them, and from the other views only where their detection lies within `inlier_threshold_px` of that point:
    a face detector's keypoints on a profile or the back of a head can be tens of pixels off
    (`tasks.capture.triangulation.retriangulate_face_from_front`), where those views span at least
    `FRONT_SPAN_DEG` (30) at the nose (two close cameras fix the depth worse than the others). 180 keeps every view."""
    detector_offsets: tuple[Literal["hands", "face"], ...] = ("hands",)
    """Where the built-in detector made the detections (the `detect` stage fed the run), move its triangulated
    keypoints of these parts back by its learned constant offsets in the palm's and the head's own frames
    (`tasks.capture.detector_offsets`, the bundled `assets/detector_offsets.npz`; with "face", the face's 2D
    detections in `face_views` too): its knuckles and face landmarks lie by its own definition, the same way on
    every subject. `[]`: off. OpenPose files are left as they are. Dev seeds at 1080p, `flow_3`, mean of 101-106:
    hands 11.38 -> 8.30 mm with "hands", body 21.62 -> 21.47, face and surface level; "face" too lowered the
    triangulated face (101-103: 16.0 -> 9.7 mm) but not the fitted one (9.39 -> 9.57; docs/capture.md)."""
    detector_offsets_file: Path | None = None
    """The offsets file `detector_offsets` takes off: one learned for this rig's cameras and resolution with
    `python -m totalcapture.pipeline.build.detector_offsets` (docs/capture.md); None: the bundled one, learned on
    1920 x 1080 renders. A relative path is taken from the working directory. The file's sha256 is part of the
    stage's cache key, so a file learned anew (at the same path) triangulates again."""
    hand_views: bool = True
    """Hand the fits the hand detections of the views whose detection hangs from the body's wrist for the hand
    keypoints left without a 3D point (in the `face_views` output, beside the face's;
    `tasks.capture.triangulation.hand_views`; the fits' `weights.sigma_hand_px`): on a rig of a few cameras that
    shows a hand to one of them, the hand is still fitted. Four videos at 1920 x 1088 (`benchmarks/bench_real_job.py`,
    `flow_3`): hands 48.9 -> 41.2 mm on dev seed 101 (40 frames), 27.2 -> 23.0 on seed 31 (100 frames), body +0.3
    mm (docs/capture.md). False: such a hand follows its pose prior on the wrist."""
    face_views: bool = True
    """Hand the fits the face detections of the views within `max_face_view_angle_deg` of the face's front for the
    face keypoints left without a 3D point (the `face_views` output; the fits match them in 2D,
    `tasks.capture.reprojection`): on a rig that shows the face to one camera from the front the face is still
    fitted. False: such a face follows the head."""


__all__ = ["TriangulateConfig"]
