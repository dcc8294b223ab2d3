"""One config model per stage, gathered in `PipelineConfig` (loadable from YAML)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import Field, ValidationError, model_validator

from schemas.base import StrictModel


class IngestConfig(StrictModel):
    """Reading a sequence from disk into `detections2d`."""

    person_selection: Literal["highest_mean_body_confidence"] = "highest_mean_body_confidence"
    """Which OpenPose `people` entry to keep when a view sees several."""
    require_all_views: bool = False
    """Fail a frame when a fitting camera has no OpenPose file for it (otherwise the view is treated as empty)."""


class TriangulateConfig(StrictModel):
    """Robust multiview triangulation of 2D detections into 3D keypoints."""

    min_confidence: float = Field(0.1, ge=0.0, le=1.0)
    """Detections with confidence below this are ignored."""
    inlier_threshold_px: float = Field(12.0, gt=0.0)
    """RANSAC inlier reprojection threshold in pixels for a 1920-px-wide image; scaled by width / 1920."""
    reference_width_px: float = Field(1920.0, gt=0.0)
    """Image width at which `inlier_threshold_px` applies."""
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


class PipelineConfig(StrictModel):
    """Every stage's config; each stage receives only its own section."""

    ingest: IngestConfig = IngestConfig()
    triangulate: TriangulateConfig = TriangulateConfig()

    @model_validator(mode="after")
    def _check(self) -> PipelineConfig:
        return self

    @classmethod
    def from_yaml(cls, path: str | Path) -> PipelineConfig:
        """Load a config file; errors name the file and the offending field."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config file ({exc.strerror or exc})") from exc
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of stage name -> settings, got {type(data).__name__}")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"{path}: invalid config:\n{format_validation_error(exc)}") from exc

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


class ConfigError(ValueError):
    """A config file or value is invalid."""


def format_validation_error(exc: ValidationError) -> str:
    """One line per problem: dotted field path, message, offending input."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        lines.append(f"  {loc}: {err['msg']} (got {err.get('input')!r})")
    return "\n".join(lines)
