"""Config of the multiview studio simulator (`totalcapture simulate`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel


class SimulationConfig(StrictModel):
    """A simulated capture: subject, motion, camera dome, rendering, detection and point-cloud noise.

    Pixel noise figures apply at `reference_width_px` and scale with the image width and by `noise_scale`.
    """

    frames: int = Field(60, ge=1)
    """Number of frames to simulate."""
    fps: float = Field(30.0, gt=0.0)
    """Frame rate of the motion, frames per second."""
    views: int = Field(16, ge=2)
    """Fitting cameras (their detections and depth maps feed the pipeline)."""
    eval_views: int = Field(5, ge=0)
    """Held-out evaluation cameras (images, detections and ground-truth masks; not used for fitting)."""
    width: int = Field(960, ge=64, le=8192)
    """Image width, pixels."""
    height: int = Field(540, ge=64, le=8192)
    """Image height, pixels."""
    seed: int = Field(0, ge=0)
    """Seed of every random choice (identity, clothing, cameras, motion phases, noise)."""
    motion: Literal["gesture", "static", "hands"] = "gesture"
    """Motion preset: arm gestures with torso twist, head turns and a weight shift; standing still; or close-up
    finger work. Fingers and face move in every preset."""
    clothing: bool = True
    """Dress the subject (shirt, trousers or skirt, hair) as displacement fields over the body."""
    noise_scale: float = Field(1.0, ge=0.0)
    """Multiplier of every 2D detection noise sigma (0 = exact projections, outliers still drawn)."""

    # ---- subject
    identity_scale: float = Field(0.8, ge=0.0, le=3.0)
    """Standard deviation of the random identity coefficients (the model's basis has unit variance)."""
    clothing_thickness_m: tuple[float, float] = (0.01, 0.04)
    """Range of cloth and hair thickness (displacement along the rest normals), metres."""

    # ---- cameras
    dome_radius_m: tuple[float, float] = (2.5, 3.0)
    """Range of camera distances from the dome centre, metres."""
    focal_px: tuple[float, float] = (1100.0, 1250.0)
    """Range of focal lengths at `reference_width_px`, pixels (scaled to `width`)."""
    max_distortion_k1: float = Field(0.05, ge=0.0, le=0.5)
    """Radial distortion k1 is drawn in [-value, value / 2]; k2 and the tangential terms are smaller."""

    # ---- rendering
    image_format: Literal["jpg", "png"] = "jpg"
    """Format of the colour images under hdImgs/."""
    jpeg_quality: int = Field(92, ge=50, le=100)
    """JPEG quality of the colour images."""
    sensor_noise: float = Field(2.0, ge=0.0)
    """Standard deviation of the additive sensor noise, in 8-bit grey levels."""

    # ---- 2D detections
    reference_width_px: float = Field(1920.0, gt=0.0)
    """Image width at which the pixel noise figures below apply."""
    sigma_body_px: float = Field(2.0, ge=0.0)
    """Detection noise of BODY_25 keypoints, pixels at `reference_width_px`."""
    sigma_hand_px: float = Field(1.5, ge=0.0)
    """Detection noise of HAND_21 keypoints, pixels at `reference_width_px`."""
    sigma_face_px: float = Field(1.0, ge=0.0)
    """Detection noise of FACE_70 keypoints, pixels at `reference_width_px`."""
    outlier_rate: float = Field(0.02, ge=0.0, le=1.0)
    """Fraction of reported keypoints that are outliers (large offsets or left/right swaps)."""
    swap_fraction: float = Field(0.3, ge=0.0, le=1.0)
    """Share of the outliers that are left/right swaps (the keypoint reported at its mirror's position)."""
    outlier_offset_px: tuple[float, float] = (60.0, 300.0)
    """Range of outlier offsets, pixels at `reference_width_px`."""
    occlusion_margin_m: float = Field(0.015, ge=0.0)
    """A keypoint is occluded in a view when the ray to it hits the mesh more than this (plus the keypoint's
    depth below the surface) in front of it, metres."""
    occluded_drop_rate: float = Field(0.6, ge=0.0, le=1.0)
    """Probability that an occluded keypoint is not reported at all."""
    occluded_max_confidence: float = Field(0.3, gt=0.0, le=1.0)
    """Occluded keypoints that are reported get confidences up to this value (and 3x the pixel noise)."""
    part_drop_occluded_fraction: float = Field(0.5, ge=0.0, le=1.0)
    """A hand or the face whose keypoints are occluded beyond this fraction is dropped with probability 1/2."""

    # ---- point clouds
    point_stride_px: int = Field(2, ge=1, le=16)
    """Depth maps of the fitting views are sampled every this many pixels before fusion."""
    voxel_size_m: float = Field(0.008, gt=0.0)
    """Voxel size of the fused point cloud, metres."""
    point_min_views: int = Field(3, ge=1)
    """Voxels seen by fewer fitting views than this are dropped (holes where few views see the surface)."""
    point_sigma_m: float = Field(0.003, ge=0.0)
    """Isotropic noise of the fused points, metres."""
    point_outlier_rate: float = Field(0.01, ge=0.0, le=1.0)
    """Fraction of the fused points that are outliers scattered around the subject."""
    point_keep_hands: float = Field(0.35, ge=0.0, le=1.0)
    """Fraction of the hand points kept (MVS is sparser on hands)."""
    point_keep_face: float = Field(0.6, ge=0.0, le=1.0)
    """Fraction of the face points kept (MVS is sparser on faces)."""
    normal_noise_rad: float = Field(0.08, ge=0.0)
    """Standard deviation of the point-normal perturbation, radians."""

    # ---- realism (issue 12): every option below defaults to the legacy behaviour, so the built-in demo's
    # simulated sample keeps its bytes; `realistic_config()` turns them all on (the benchmark's "realistic" noise)
    keypoint_definition: Literal["model", "simulator"] = "model"
    """"model": detection keypoints are the ground-truth model's regressor keypoints (the fitter's own definition,
    legacy); "simulator": the simulator's own definition (`tasks.sim.keypoints`: skeleton joint centres with
    anatomical offsets, its own surface landmarks, view-dependent jaw contour), also written as the ground truth."""
    detector_noise: Literal["gaussian", "detector"] = "gaussian"
    """"gaussian": independent Gaussian pixel noise with an error-derived confidence (legacy); "detector": the
    detector-like model of `tasks.sim.detector_noise` (heavy tails, limb- and time-correlated errors, whole-limb
    and whole-hand swaps, size- and blur-dependent misses of hands and face, confidence not from the error)."""
    calibration_rotation_deg: float = Field(0.0, ge=0.0, le=5.0)
    """Standard deviation of the written calibration's rotation error about each axis, degrees (the images are
    rendered with the true cameras)."""
    calibration_translation_m: float = Field(0.0, ge=0.0, le=0.1)
    """Standard deviation of the written calibration's camera-centre error per axis, metres."""
    calibration_focal_frac: float = Field(0.0, ge=0.0, le=0.1)
    """Standard deviation of the written calibration's relative focal-length error."""
    time_offset_frames: float = Field(0.0, ge=0.0, le=0.5)
    """Fitting view v sees the subject at frame f + d_v, d_v uniform in [-value, value] (sub-frame
    synchronisation error; held-out views stay synchronised with the ground truth). Images and clouds follow
    always, the detections with `detector_noise = "detector"` only."""
    cloud_normals: Literal["mesh", "estimated"] = "mesh"
    """"mesh": the point normals are the (tilted) mesh normals (legacy); "estimated": PCA normals of the fused
    cloud's neighbourhoods, oriented towards the cameras that saw each voxel."""
    cloud_floor: bool = False
    """Add floor points (the plane y = 0 around the subject) to the clouds."""
    cloud_clutter_objects: int = Field(0, ge=0, le=20)
    """Number of static clutter objects (boxes) near the subject whose points are added to the clouds."""
    population: Literal["model", "wide"] = "model"
    """"model": identity coefficients from N(0, identity_scale^2) (legacy, near the mean); "wide": heights drawn
    uniformly in `height_range_m` and the other identity directions with 1.5x `identity_scale`."""
    height_range_m: tuple[float, float] = (1.50, 2.00)
    """Height range of the "wide" population, metres."""
    background_frames: int = Field(0, ge=0, le=100)
    """Empty-studio frames written per held-out camera under background/<cam>/ (the background model of the
    silhouette evaluation, paper §6.1)."""
    background_fit_views: bool = False
    """Write the empty-studio frames of the fitting cameras too (their silhouettes by background subtraction, the
    `silhouettes` stage)."""

    drop_frames: tuple[int, int] | None = None
    """(first frame, count): no detection at all in these frames (every view's OpenPose file lists no person), so
    gap filling is exercised; images and clouds are still written."""
    drop_camera: tuple[int, int, int] | None = None
    """(fitting view index, first frame, count): that view has no detection for a stretch of frames."""

    def detections_dropped(self, view: int, frame: int) -> bool:
        """Whether the detections of fitting view `view` at `frame` are dropped by `drop_frames` / `drop_camera`."""
        if self.drop_frames is not None and self.drop_frames[0] <= frame < sum(self.drop_frames):
            return True
        if self.drop_camera is not None:
            cam, first, count = self.drop_camera
            return view == cam and first <= frame < first + count
        return False

    @model_validator(mode="after")
    def _check(self) -> SimulationConfig:
        if self.drop_frames is not None and (self.drop_frames[0] < 0 or self.drop_frames[1] < 1):
            raise ValueError(f"drop_frames: expected (first >= 0, count >= 1), got {self.drop_frames}")
        if self.drop_camera is not None:
            cam, first, count = self.drop_camera
            if not 0 <= cam < self.views or first < 0 or count < 1:
                raise ValueError(
                    f"drop_camera: expected (view in 0..{self.views - 1}, first >= 0, count >= 1), got {self.drop_camera}"
                )
        for name in ("clothing_thickness_m", "dome_radius_m", "focal_px", "outlier_offset_px", "height_range_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: expected 0 < low <= high, got ({lo}, {hi})")
        if self.point_min_views > self.views:
            raise ValueError(
                f"point_min_views = {self.point_min_views} exceeds views = {self.views}: no point could be fused; "
                "lower point_min_views or add views"
            )
        return self


REALISTIC: dict = {
    "keypoint_definition": "simulator",
    "detector_noise": "detector",
    "calibration_rotation_deg": 0.05,
    "calibration_translation_m": 0.002,
    "calibration_focal_frac": 0.002,
    "time_offset_frames": 0.25,
    "cloud_normals": "estimated",
    "cloud_floor": True,
    "cloud_clutter_objects": 3,
    "population": "wide",
    "background_frames": 8,
}
"""The `realistic` preset: every realism option of issue 12 on (values justified in
docs/accuracy.md#realistic-simulation: calibration errors of a well-calibrated dome, about 0.5 px at 960 px; a
quarter-frame sync error)."""

PRESETS: dict[str, dict] = {"legacy": {}, "realistic": REALISTIC}
"""Named presets of `SimulationConfig` fields: "legacy" (the defaults) and "realistic"."""


def preset_config(name: str, **fields) -> SimulationConfig:
    """The `SimulationConfig` of preset `name` ("legacy" | "realistic") with `fields` overriding it."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r}: expected one of {sorted(PRESETS)}")
    return SimulationConfig(**{**PRESETS[name], **fields})
