"""The joint_uncertainty stage adapter: how sure each fitted joint of the final fit is
(`tasks.capture.joint_uncertainty`)."""

from __future__ import annotations

import numpy as np
from totalcapture.pipeline.engine.errors import FrameSkipped
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.schemas.config import FlowConfig
from totalcapture.schemas.joint_uncertainty import JointUncertaintyConfig
from totalcapture.schemas.keypoints import TOTAL_137

CALIBRATION = JointUncertaintyConfig()
"""The calibration the stage applies (its defaults, set on the dev seeds: docs/accuracy.md#how-sure-each-joint-is);
part of the stage's code, so a change is a version bump."""


def joint_uncertainty_frame(
    params: np.ndarray,
    keypoints3d: np.ndarray | None,
    sigma: np.ndarray | None,
    config: FlowConfig,
    identity_fixed: np.ndarray | None = None,
    identity_track: np.ndarray | None = None,
    track_id: np.ndarray | None = None,
    track_frames: np.ndarray | None = None,
    frame: int | None = None,
    detected: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per-axis std of every fitted keypoint of one frame.

    Args:
        params: (person, param) the final fit's parameters (NaN = an empty slot).
        keypoints3d: (person, keypoint, xyzc) the triangulated targets, metres (None where the triangulation failed:
            the frame is skipped, as there is no measurement to propagate; flow fills such frames from neighbours).
        sigma: (person, keypoint) metres, the `uncertainty` stage's expected RMS 3D error of each target.
        config: the final fit's section (`flow`): its model and term sigmas.
        identity_fixed, identity_track, track_id, track_frames, frame: whether the fit held the sequence identity
            (`stages.fit.identity_here`).
        detected: the `detect` stage's people counts where it ran (the fit matched the built-in detector's
            detection targets: `fit_model`'s `detector`), else None.
    Returns std (person, keypoint, xyz) float32 metres, per axis of the world frame (NaN where there is no fit or
    the model has no such keypoint), misfit (person, group) float32 metres.
    """
    from totalcapture.pipeline.stages.fit import fit_model, identity_here, model_source
    from totalcapture.tasks.capture.joint_uncertainty import joint_covariance

    fm = fit_model(config.model, 1, model_source(config), detected is not None)
    fixed = identity_here(identity_fixed, identity_track, track_id, track_frames, frame)
    n_person, n_kp = params.shape[0], len(TOTAL_137)
    std = np.full((n_person, n_kp, 3), np.nan, np.float32)
    misfit = np.full((n_person, 3), np.nan, np.float32)
    if keypoints3d is None:
        raise FrameSkipped("no triangulation in this frame: no measurement to propagate")
    if not np.isfinite(params).all(axis=1).any():
        raise FrameSkipped("no fit in this frame")
    for p in range(n_person):
        if not np.isfinite(params[p]).all():
            continue
        res = joint_covariance(
            fm,
            params[p],
            keypoints3d[p],
            None if sigma is None else sigma[p],
            config.weights,
            CALIBRATION,
            identity_fixed=fixed is not None and bool(fixed[p]),
        )
        std[p] = res.std
        misfit[p] = res.misfit
    return {"std": std, "misfit": misfit}


def _joint_uncertainty_sizes(ctx: RunContext, config: FlowConfig) -> dict[str, int]:
    return {"keypoint": len(TOTAL_137), "group": 3}


def summarize_joint_uncertainty(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """Median per-axis std (mm) per keypoint group over finished frames."""
    if not done.any():
        return {"frames": 0}
    std = inst.read_all("std")[done]
    out: dict[str, float] = {"frames": int(done.sum())}
    for name, sl in TOTAL_137.slices.items():
        s = std[..., sl, :]
        out[f"std_{name}_mm"] = float(np.nanmedian(s) * 1e3) if np.isfinite(s).any() else float("nan")
    return out
