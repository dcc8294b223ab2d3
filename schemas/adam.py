"""Config of the Adam build (paper §5): the build stages `adam_*` (section `adam` of `PipelineConfig`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel

AdamFitModel = Literal["frankenstein", "body_only"]
"""The bundled fit models an Adam build can start from (`schemas.config.BUNDLED_FIT_MODELS`)."""


class AdamTargetsConfig(StrictModel):
    """Learning the detection targets (paper §5.1, stage `adam_targets`): per keypoint a sparse, non-negative,
    sum-to-one combination of fitted-mesh vertices that predicts the triangulated detections of the population."""

    max_support: int = Field(32, ge=1, le=256)
    """Most vertices per keypoint (SMPL's regressor uses a few tens)."""
    radius: float = Field(0.15, gt=0)
    """Metres: a keypoint's candidate vertices lie this close to its mean detected position (subjects aligned);
    deep joints (hips) lie about 0.1 m under the skin: on 12 simulated subjects x 3 poses, 0.1 gave held-out hip
    errors of 25-35 mm, 0.15 gave 8-16 mm (`benchmarks/bench_adam_build.py`)."""
    max_candidates: int = Field(256, ge=1)
    """Nearest candidates within `radius` the first non-negative solve considers."""
    hand_radius: float | None = Field(None, gt=0)
    """Metres: `radius` for the hands' keypoints (None: `radius`). A finger joint lies 5-10 mm under the skin; with
    the body's 0.15 m its learned row mixes vertices of other fingers and the palm, 25-40 mm away, and follows the
    hand's pose."""
    candidates: Literal["mean_mesh", "per_sample"] = "mean_mesh"
    """How "nearest" is measured (`tasks.adam.regressor.learn_keypoint_regressor`): on the samples' mean mesh
    (aligned rigidly), or as the median over samples of each vertex's distance to that sample's detection, which
    keeps to the vertices near a finger joint in every pose rather than the blur of hands in different poses."""
    min_samples: int = Field(5, ge=1)
    """Frames with a valid detection a keypoint needs; keypoints with fewer are not learned (their rows empty)."""
    min_confidence: float = Field(0.0, ge=0)
    """Triangulated keypoints with a confidence at or below this are not used."""
    max_fit_error_m: float = Field(0.05, gt=0)
    """A frame whose fit misses its triangulated body keypoints by more than this (median, metres) is a failed fit
    and not used; a subject without any usable frame is excluded (listed)."""
    learn_contour: bool = False
    """Also learn the face's jaw line (FACE_70 Jaw0..Jaw16). Off: a detector's jaw line is the silhouette contour,
    a different surface point in each view, so a learned fixed combination of vertices lands where the contours
    triangulate on average -- off the jaw -- and the model's own jaw landmarks stay. On the benchmark suite's dev
    and test sequences (realistic noise), the learned jaw targets of a build with them ended 11-14 mm from the true
    jaw, the Frankenstein's landmarks 8-9 mm."""
    cv_folds: int = Field(5, ge=0)
    """Folds of subjects for the check of each learned target (0 = no check: every keypoint with enough samples
    is learned): learned on the other folds, a target replaces the model's own keypoint only where it predicts the
    held-out subjects' detections better (RMS) than the fit's own keypoints do on the same samples. Where the
    model's keypoint already is the detector's (a simulation that projects the model's keypoints), a learned
    one only approaches it, and the model's stays."""

    @model_validator(mode="after")
    def _check(self) -> AdamTargetsConfig:
        if self.max_candidates < self.max_support:
            raise ValueError(f"max_candidates ({self.max_candidates}) must be >= max_support ({self.max_support})")
        return self


class AdamDeltaConfig(StrictModel):
    """Fitting clothes and hair (paper §5.2, stage `adam_delta`, per frame): the displacement along each vertex
    normal that brings the fitted surface onto the point cloud (eq. 11, `tasks.adam.clothing`)."""

    max_distance: float = Field(0.05, gt=0)
    """Metres: cloud correspondences farther than this are ignored."""
    max_normal_angle_deg: float = Field(60.0, gt=0, le=180)
    """Correspondences whose cloud normal is farther than this from the vertex normal are ignored."""
    smoothing_length: float = Field(0.02, ge=0)
    """Metres: length of the Laplace-Beltrami smoothness (0 = off)."""
    keep_weight: float = Field(1e3, ge=0)
    """W: weight holding the face and hand vertices (coarse in the clouds) on the model, against a data term's 1."""
    smooth_scalar: bool = True
    """Smooth the scalar offset field (True) or the paper's displacement field N delta, which also penalises a
    uniform layer on a curved surface (a sleeve on an arm): `tasks.adam.clothing.fit_normal_offsets`."""


class AdamShapeConfig(StrictModel):
    """The shape space (paper §5.3, stage `adam_shape`, over the dataset): every Δ-fitted surface unposed by
    inverse LBS, then a PCA over all of them."""

    components: int = Field(40, ge=1, le=400)
    """K, the identity components kept (the paper: 40); needs at least K + 1 unposed meshes."""


class AdamConfig(StrictModel):
    """Building Adam from a captured population (paper §5): dataset reductions run by `totalcapture run DATASET.yaml`
    after the Frankenstein fits of every sequence. Off by default (the single-sequence run is unchanged)."""

    build: bool = False
    """Run the Adam build stages (`adam: {build: true}`)."""
    model: AdamFitModel = "frankenstein"
    """The model the fit stages fit (its faces, parts and skinning); must be theirs when `build` is on."""
    targets: AdamTargetsConfig = AdamTargetsConfig()
    """Stage `adam_targets` (learned detection targets)."""
    delta: AdamDeltaConfig = AdamDeltaConfig()
    """Stage `adam_delta` (clothes and hair)."""
    shape: AdamShapeConfig = AdamShapeConfig()
    """Stage `adam_shape` (unposing and PCA)."""
