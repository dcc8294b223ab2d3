"""Configs of multi-person capture: the crowd simulator, cross-view association and tracking over time."""

from __future__ import annotations

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel
from totalcapture.schemas.triangulation import TriangulateConfig


class CrowdConfig(StrictModel):
    """A keypoint-level simulation of several people walking around each other in the dome (`tasks.sim.crowd`).

    Pixel figures apply at `reference_width_px` and scale with each camera's image width.
    """

    people: int = Field(3, ge=1, le=16)
    """Number of people."""
    frames: int = Field(60, ge=1)
    """Number of frames."""
    fps: float = Field(30.0, gt=0.0)
    """Frame rate, frames per second."""
    height_m: tuple[float, float] = (1.55, 1.95)
    """Range of statures; the people get evenly spread heights in it (shuffled), metres."""
    arena_radius_m: float = Field(1.2, gt=0.0)
    """The people's paths stay within this distance of the dome axis, metres."""
    speed_m_s: tuple[float, float] = (0.5, 1.1)
    """Range of walking speeds, metres per second."""
    min_separation_m: float = Field(0.5, ge=0.0)
    """Paths are redrawn until every two pelvises stay this far apart at every frame, metres."""
    noise_scale: float = Field(1.0, ge=0.0)
    """Multiplier of the detector-like 2D errors of `tasks.sim.detector_noise` (0 = exact projections)."""
    limb_swaps: bool = True
    """Whole-limb left/right swaps of the detector model (arms, legs, hands), independent of `noise_scale`."""
    reference_width_px: float = Field(1920.0, gt=0.0)
    """Image width at which the pixel figures apply."""
    min_body_keypoints: int = Field(6, ge=1, le=25)
    """A person is reported in a view only with at least this many body keypoints inside the image."""
    occluded_fraction: float = Field(0.6, gt=0.0, le=1.0)
    """A person whose body box is covered by this fraction by a nearer person's box is not reported."""
    occluded_keypoint_drop: float = Field(0.5, ge=0.0, le=1.0)
    """Keypoints of a partly occluded person inside a nearer person's box are dropped with this probability (the
    others get twice the noise and a lower confidence)."""
    false_per_view: float = Field(0.15, ge=0.0)
    """Mean number of false detections (ghost skeletons) per view and frame (Poisson)."""
    max_false_per_view: int = Field(2, ge=0)
    """At most this many false detections per view and frame."""
    mixup_radius_px: float = Field(80.0, ge=0.0)
    """A hand is a mix-up candidate when another person's hand lies within this image distance of its wrist."""
    mixup_probability: float = Field(0.3, ge=0.0, le=1.0)
    """Probability that a candidate hand is reported with the other person's hand keypoints."""

    @model_validator(mode="after")
    def _check_ranges(self) -> CrowdConfig:
        for name in ("height_m", "speed_m_s"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: expected 0 < low <= high, got ({lo}, {hi})")
        return self


class AssociationConfig(StrictModel):
    """Grouping the 2D people of all views into 3D persons, per frame (`tasks.capture.association`)."""

    min_confidence: float = Field(0.1, ge=0.0, le=1.0)
    """Body keypoints below this confidence are not used for the affinities."""
    min_body_keypoints: int = Field(5, ge=1, le=25)
    """A detection needs at least this many confident body keypoints; others are ignored (and counted)."""
    ray_distance_m: float = Field(0.15, gt=0.0)
    """A keypoint pair of two views adds affinity 1 - d / ray_distance_m for rays d metres apart (0 beyond)."""
    min_common_keypoints: int = Field(4, ge=1, le=25)
    """Two detections with fewer body keypoints confident in both have no affinity (unknown, not zero)."""
    min_affinity: float = Field(0.35, gt=0.0, le=1.0)
    """Greedy merging stops when the best mean affinity between two clusters falls below this."""
    min_cluster_affinity: float = Field(0.5, ge=0.0, le=1.0)
    """A cluster's mean pairwise affinity must reach this: a real person's views agree better than the merging
    threshold demands (about 0.7 with the detector-like noise of the simulator, against 0.4-0.55 for two or three
    false detections that agree by chance)."""
    min_views: int = Field(2, ge=2)
    """A 3D person needs this many views whose body triangulates consistently; fewer = rejected."""
    min_view_fraction: float = Field(0.3, ge=0.0, le=1.0)
    """A person detected in fewer than this fraction of the views that should see it (its body projects inside
    the image, in front of the camera, with less than half of its box covered by a nearer person) is rejected:
    two false detections agreeing by chance are not seen by the other cameras."""
    min_inlier_fraction: float = Field(0.5, gt=0.0, le=1.0)
    """A view stays in its person when at least this fraction of its confident body keypoints are triangulation
    inliers; otherwise the detection is taken out (and may be re-attached elsewhere)."""
    min_body_keypoints_3d: int = Field(6, ge=1, le=25)
    """A person needs this many triangulated body keypoints."""
    bone_scale_range: tuple[float, float] = (0.5, 1.6)
    """A person's median ratio of bone lengths (torso, shoulders, hips, arms, legs) to typical adult ones must lie
    in this range."""
    duplicate_distance_m: float = Field(0.2, gt=0.0)
    """Two persons of a frame whose triangulated bodies are this close (mean over body keypoints) are merged, the
    one with more views keeping its detections where both have one, metres."""
    attach_gate_px: float = Field(40.0, gt=0.0)
    """In a view it lacks, a person takes the left-over detection, or one of a person with fewer views, whose body
    keypoints lie closest to its reprojected body if their median distance is below this (pixels at 1920 px
    width)."""
    hand_wrist_gate_m: float = Field(0.07, gt=0.0)
    """A view's hand is dropped when its wrist's ray passes farther than this from the body's 3D wrist, metres."""
    triangulate: TriangulateConfig = TriangulateConfig()
    """Triangulation of the persons (consistency check and final 3D keypoints)."""


class TrackingConfig(StrictModel):
    """Linking 3D persons across frames into stable identities (`tasks.capture.tracking`)."""

    max_people: int = Field(4, ge=1)
    """At most this many people at once (the person axis of the artifacts); extra persons of a frame are dropped,
    the least supported first, and reported."""
    gate_m: float = Field(0.4, gt=0.0)
    """A person matches a track only if the mean distance of their body keypoints to the track's prediction is
    below this, metres."""
    gate_growth_m: float = Field(0.1, ge=0.0)
    """The gate grows by this much per frame the track has been missed, metres."""
    max_missed_frames: int = Field(15, ge=0)
    """A track survives this many frames without a match (occlusion) before it ends."""
    velocity_smoothing: float = Field(0.5, ge=0.0, lt=1.0)
    """Exponential smoothing of the track velocity (0 = last displacement only)."""
    max_speed_m_s: float = Field(3.0, gt=0.0)
    """Velocities are clipped to this speed before prediction, metres per second."""
    fps: float = Field(30.0, gt=0.0)
    """Frame rate, frames per second (for `max_speed_m_s`)."""
    min_body_keypoints: int = Field(4, ge=1, le=25)
    """A person with fewer triangulated body keypoints is not tracked."""
    split: bool = True
    """Undo merges where the views allow it (`tasks.capture.tracking`, step 6): the views of a person that two
    tracks' people were seen as are shared between the two tracks by their predictions (needs the detections)."""
    split_gate_px: float = Field(40.0, gt=0.0)
    """A view goes to the track whose predicted body lies within this median distance of its detection's body
    keypoints, pixels at 1920 px image width."""
    split_margin: float = Field(1.5, ge=1.0)
    """... and only when the other track's predicted body lies this many times as far (else neither takes it)."""
    split_min_views: int = Field(3, ge=2)
    """A split needs this many views for each of the two tracks."""
