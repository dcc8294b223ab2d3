"""Settings of the per-keypoint uncertainty (`tasks.capture.uncertainty`, stage `uncertainty`); re-exported by
`schemas.config`."""

from __future__ import annotations

from pydantic import Field
from totalcapture.schemas.base import StrictModel


class UncertaintyConfig(StrictModel):
    """How sure each triangulated keypoint is: 3D uncertainty from the supporting views, and jitter."""

    min_confidence: float = Field(0.1, ge=0.0, le=1.0)
    """Detections below this confidence do not support a point (as `triangulate.min_confidence`)."""
    gate_px: float = Field(12.0, gt=0.0)
    """A detection supports the point when it lies within max(gate_px, gate_factor x the point's mean reprojection
    error) of its projection; pixels at `reference_diagonal_px`, scaled by each camera's image diagonal."""
    gate_factor: float = Field(2.5, gt=0.0)
    """See `gate_px` (as the triangulation's `adaptive_gate_factor`, which multiplies a median residual)."""
    reference_diagonal_px: float = Field(2202.9, gt=0.0)
    """Image diagonal at which `gate_px` applies (1920x1080)."""
    pixel_sigma_floor_px: float = Field(0.5, gt=0.0)
    """Smallest per-axis detection noise assumed, pixels (residuals of few views understate the noise)."""


__all__ = ["UncertaintyConfig"]
