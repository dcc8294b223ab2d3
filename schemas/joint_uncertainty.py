"""Calibration of the fitted joints' uncertainty (`tasks.capture.joint_uncertainty`, stage `joint_uncertainty`).

The stage's config section is the final fit's (`flow`: its model and term sigmas are what the uncertainty is of);
these constants are the calibration, set on the simulator's dev seeds (docs/accuracy.md#how-sure-each-joint-is) and
versioned with the stage."""

from __future__ import annotations

from pydantic import Field
from totalcapture.schemas.base import StrictModel

Triple = tuple[float, float, float]


class JointUncertaintyConfig(StrictModel):
    """Per-axis std of a fitted keypoint: ``sqrt(scale^2 * propagated + bias_factor_g^2 * misfit_g^2 + floor_g^2)``,
    per group g (body, hands, face); see `tasks.capture.joint_uncertainty`."""

    scale: float = Field(1.55, gt=0)
    """Multiplies the noise propagated through the fit (the sandwich covariance). 1.55 and `bias_factor` 0.8: the
    dev seeds' 95 % per-axis coverage of body, hands and face closest to 0.95 (realistic noise, docs/accuracy.md)."""
    bias_factor: Triple = (0.8, 0.8, 0.8)
    """Share of the group's per-frame misfit (RMS per axis, metres) that a fitted keypoint keeps as its own error
    (body, hands, face)."""
    floor_m: Triple = (0.0, 0.0, 0.0)
    """Smallest per-axis std, metres (body, hands, face)."""
    default_target_sigma: Triple = (0.03, 0.012, 0.01)
    """Expected RMS 3D error of a target without an `uncertainty` figure, metres (body, hands, face)."""
    default_misfit: Triple = (0.015, 0.006, 0.004)
    """Per-axis misfit of a group with fewer than `min_group_targets` targets in the frame, metres."""
    prior_spread: bool = True
    """Count the priors' and seams' own spread (their information at their sigmas) in the propagated noise: a joint
    no target constrains then keeps its prior's spread (the Laplace limit). False propagates the targets' noise
    alone (what refitting noisy copies of fixed targets spreads; the Monte Carlo test)."""
    min_group_targets: int = Field(4, ge=1)
    """Targets a group needs in a frame for its misfit to be estimated from its residuals."""


__all__ = ["JointUncertaintyConfig"]
