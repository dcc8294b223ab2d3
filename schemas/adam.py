"""Config of the Adam build (paper §5): the dataset reductions `adam_*` (section `adam` of `PipelineConfig`)."""

from __future__ import annotations

from pydantic import Field, model_validator
from totalcapture.schemas.base import StrictModel


class AdamTargetsConfig(StrictModel):
    """Learning the detection targets (paper §5.1, stage `adam_targets`): per keypoint a sparse, non-negative,
    sum-to-one combination of fitted-mesh vertices that predicts the triangulated detections of the population."""

    max_support: int = Field(32, ge=1, le=256)
    """Most vertices per keypoint (SMPL's regressor uses a few tens)."""
    radius: float = Field(0.1, gt=0)
    """Metres: a keypoint's candidate vertices lie this close to its mean detected position (subjects aligned)."""
    max_candidates: int = Field(256, ge=1)
    """Nearest candidates within `radius` the first non-negative solve considers."""
    min_samples: int = Field(5, ge=1)
    """Frames with a valid detection a keypoint needs; keypoints with fewer are not learned (their rows empty)."""
    min_confidence: float = Field(0.0, ge=0)
    """Triangulated keypoints with a confidence at or below this are not used."""
    max_fit_error_m: float = Field(0.05, gt=0)
    """A frame whose fit misses its triangulated body keypoints by more than this (median, metres) is a failed fit
    and not used; a subject without any usable frame is excluded (listed)."""

    @model_validator(mode="after")
    def _check(self) -> AdamTargetsConfig:
        if self.max_candidates < self.max_support:
            raise ValueError(f"max_candidates ({self.max_candidates}) must be >= max_support ({self.max_support})")
        return self


class AdamConfig(StrictModel):
    """Building Adam from a captured population (paper §5): dataset reductions run by `totalcapture run DATASET.yaml`
    after the Frankenstein fits of every sequence. Off by default (the single-sequence run is unchanged)."""

    build: bool = False
    """Run the Adam build stages (`adam: {build: true}`)."""
    targets: AdamTargetsConfig = AdamTargetsConfig()
    """Stage `adam_targets` (learned detection targets)."""
