"""Settings of the person silhouettes (stage `silhouettes`) and of the silhouette term of the fits
(`tasks.capture.silhouette`); re-exported by `schemas.config`."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from totalcapture.schemas.base import StrictModel


class SilhouettesConfig(StrictModel):
    """A person mask per frame and fitting view (issue 28 §2): the surface cue of a rig without point clouds."""

    mode: Literal["auto", "always", "off"] = "auto"
    """`auto`: the stage runs on sequences without point clouds (`ptclouds/`); `always`: on every sequence (both
    cues where both exist, with `fit_icp.silhouette.with_cloud`); `off`: never."""
    source: Literal["auto", "background", "segmentation"] = "auto"
    """`background`: subtraction of a per-pixel Gaussian model of the camera's empty-studio frames
    (`background/<cam>/`, at least two); `segmentation`: MediaPipe Pose's bundled person segmentation; `auto`: the
    first where the camera has empty-studio frames, else the second. A view with neither has no silhouette."""
    reduction: int = Field(2, ge=1, le=16)
    """Masks are stored at the image size divided by this (960x540 -> 480x270 at 2)."""
    threshold: float = Field(60.0, gt=0.0)
    """Background subtraction: foreground where the chi-square distance to the background model exceeds this."""
    min_sigma: float = Field(3.0, gt=0.0)
    """Background subtraction: floor of the model's per-pixel deviation, grey levels (of the reduced image)."""
    segmentation_threshold: float = Field(0.5, gt=0.0, lt=1.0)
    """Segmentation: foreground where MediaPipe's person probability exceeds this."""


class SilhouetteTermConfig(StrictModel):
    """The silhouette term of `fit_icp` (and `identity`): each view's contour-generator vertices held to the mask's
    contour by a distance transform (`tasks.capture.silhouette.SilhouetteTargets`)."""

    sigma_px: float = Field(4.0, gt=0.0)
    """Image pixels at `reference_width_px`: a contour vertex this far from the mask's contour is one sigma (scaled
    by each camera's image width)."""
    reference_width_px: float = Field(960.0, gt=0.0)
    """Image width at which `sigma_px`, `max_inside_px` and `robust_px` apply."""
    max_inside_px: float = Field(15.0, gt=0.0)
    """Contour vertices deeper inside the mask than this are left out for the solve (pixels at the reference width)."""
    robust_px: float = Field(10.0, gt=0.0)
    """Cauchy scale of the per-solve weights (pixels at the reference width)."""
    max_pairs_per_view: int = Field(400, ge=10)
    """At most this many contour vertices per view and solve (an even subset)."""
    rounds: int = Field(3, ge=1, le=10)
    """Solves per fit phase with the term, each with fresh contour vertices."""
    max_iterations: int = Field(10, ge=1, le=500)
    """Levenberg-Marquardt iterations per solve with the term (in place of the section's `max_iterations`). Each
    solve's pairs are fixed while the contour moves with the pose, and the bilinear distance field's gradient is
    piecewise constant, so LM creeps (relative decreases of 1e-4..1e-2 per step): at the section's 30 iterations and
    ftol 1e-5, most solves ran to the limit (fit_icp_1: 88 iterations a frame over 3 solves). On the dev seed
    (`benchmarks/bench_silhouettes.py`, seed 101) 10 iterations and ftol 1e-3 cut identity + fit_icp_1 + fit_icp_2
    from 23.5 to 10.3 s at surface 11.19 -> 11.33 mm, IoU 0.883 -> 0.882, body 29.8 -> 29.3 mm; 6 iterations: 11.54
    mm; 2 rounds of 10: 11.65 mm."""
    ftol: float = Field(1e-3, gt=0)
    """Relative cost decrease that ends a solve with the term (in place of the section's `ftol`)."""
    with_cloud: bool = False
    """Also use the silhouettes in frames with a usable cloud (both cues); off: only where the cloud is missing."""


__all__ = ["SilhouetteTermConfig", "SilhouettesConfig"]
