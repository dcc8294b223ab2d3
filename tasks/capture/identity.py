"""One identity per person and sequence (shape, face identity, hand bone scales) from a few key frames, jointly.

Per-frame fits trade identity against pose, so their identities wander from frame to frame (bone lengths vary by
several percent). The sequence identity is the minimum of ``sum_f E_f(pose_f, identity)`` over K key frames with the
same terms as the per-frame fits (keypoints, ICP with correspondences fixed per solve, seams, priors — the identity
prior counted once), solved by Levenberg–Marquardt on the joint normal equations: every frame's ``J^T J`` is
scattered into one (n_id + K n_pose) square system whose identity block couples the frames.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.tasks.capture.fitting import (
    IDENTITY_BLOCKS,
    FitError,
    FitModel,
    FitPhase,
    _keypoint_scale,
    _Problem,
    attach_silhouettes,
    icp_correspondences,
)
from totalcapture.tasks.capture.solver import NormalEquations, levenberg_marquardt
from totalcapture.tasks.geometry.mesh import vertex_normals
from totalcapture.tasks.models import lbs


def identity_columns(fm: FitModel) -> np.ndarray:
    """(n_id,) int64 parameter columns of `IDENTITY_BLOCKS` present in the model."""
    ps = fm.model.param_slices
    cols = [np.arange(ps[b].start, ps[b].stop) for b in IDENTITY_BLOCKS if b in ps]
    return np.concatenate(cols).astype(np.int64) if cols else np.zeros(0, np.int64)


def choose_key_frames(keypoints3d: np.ndarray, usable: np.ndarray, count: int) -> np.ndarray:
    """Indices of up to `count` key frames: the frames split into `count` equal runs of time, in each the usable
    frame with the most confidence-weighted triangulated keypoints (well-triangulated and spread over the motion).

    keypoints3d: (frame, keypoint, xyzc); usable: (frame,) bool.
    """
    score = np.where(np.isfinite(keypoints3d[..., :3]).all(-1), np.nan_to_num(keypoints3d[..., 3]), 0.0).sum(-1)
    score = np.where(usable, score, -1.0)
    picks = []
    for run in np.array_split(np.arange(len(score)), max(1, min(count, int(usable.sum())))):
        if run.size and score[run].max() >= 0:
            picks.append(run[np.argmax(score[run])])
    return np.asarray(sorted(set(picks)), np.int64)


@dataclasses.dataclass(frozen=True)
class SequenceIdentity:
    params: np.ndarray
    """(P,) a parameter vector whose identity columns hold the sequence identity (the rest is the first key frame's)."""
    key_params: np.ndarray
    """(K, P) the key frames' parameters at the joint optimum."""
    cost: float
    iterations: int


def fit_sequence_identity(fm: FitModel, targets: np.ndarray, x0: np.ndarray, phase: FitPhase,
                          clouds: list[tuple[np.ndarray, np.ndarray] | None] | None = None,
                          rounds: int = 2, silhouettes: list | None = None) -> SequenceIdentity:  # fmt: skip
    """Joint fit of one identity and K per-frame poses.

    Args:
        targets: (K, K_target, 4) keypoints xyz (metres) + confidence of the key frames in the fit's target layout.
        x0: (K, P) start (the per-frame fits); the identity starts at their per-column median.
        phase: the terms' weights and solver settings (the identity prior is applied once, not K times).
        clouds: per key frame (points (N, 3), normals (N, 3)) for the ICP term, or None.
        rounds: solves, each with fresh ICP correspondences and Cauchy weights from the previous solution.
        silhouettes: per key frame its `tasks.capture.silhouette.SilhouetteTargets` for the silhouette term, or None
            (then at least the targets' `rounds` solves, each with fresh contour vertices).
    """
    model = fm.model
    n_k, n_p = x0.shape
    if n_k == 0:
        raise FitError("no key frame to estimate the identity from")
    id_cols = identity_columns(fm)
    pose_cols = np.setdiff1d(np.arange(n_p), id_cols)
    n_id, n_pose = id_cols.size, pose_cols.size
    # joint vector z = [identity, pose_0, ..., pose_{K-1}]; frame k's x = z[index[k]]
    index = np.empty((n_k, n_p), np.int64)
    index[:, id_cols] = np.arange(n_id)
    index[:, pose_cols] = n_id + np.arange(n_k)[:, None] * n_pose + np.arange(n_pose)
    z = np.empty(n_id + n_k * n_pose)
    z[:n_id] = np.median(x0[:, id_cols], axis=0)
    z[n_id:] = x0[:, pose_cols].ravel()
    no_id_prior = phase.weights.model_copy(update={"sigma_identity": np.inf, "sigma_hand_scale": np.inf})
    tgt = np.asarray(targets, np.float64)[:, fm.keypoint_target_index]  # (K, K_model, 4)
    clouds = clouds or [None] * n_k
    silhouettes = silhouettes or [None] * n_k
    rounds = max([rounds] + [s.rounds for s in silhouettes if s is not None])
    iterations = 0
    cost = np.nan
    for round_ in range(max(1, rounds)):
        problems = []
        for k in range(n_k):
            x = z[index[k]]
            out = lbs.forward(model, x)
            w = phase.weights if k == 0 else no_id_prior  # priors on identity once, on pose per frame
            base = _keypoint_scale(fm, tgt[k, :, :3], tgt[k, :, 3], w)
            d = np.linalg.norm(out.keypoints - tgt[k, :, :3], axis=1)
            robust = 1.0 / np.sqrt(1.0 + (np.nan_to_num(d, nan=0.0) / w.robust_scale) ** 2)
            if round_ == 0 and rounds > 1:
                robust = np.ones_like(robust)
            prob = _Problem(fm, w, np.nan_to_num(tgt[k, :, :3]), base * robust, use_prior=phase.use_prior)
            if clouds[k] is not None:
                vn = vertex_normals(out.verts, model.faces)[fm.icp_vertices]
                rows, pts, nrm = icp_correspondences(out.verts[fm.icp_vertices], vn, clouds[k][0], clouds[k][1],
                                                     phase.icp_max_distance, phase.icp_max_normal_angle_deg)  # fmt: skip
                prob.icp_rows, prob.icp_points, prob.icp_normals = rows, pts, nrm
            if silhouettes[k] is not None:
                attach_silhouettes(prob, out.verts, silhouettes[k])
                prob.structured = True  # the silhouette rows are many: J^T J per group of rows
            problems.append(prob)

        def joint(zz: np.ndarray, want_jac: bool, problems=problems):
            rs, jtj, jtr = [], None, None
            if want_jac:
                jtj = np.zeros((zz.size, zz.size))
                jtr = np.zeros(zz.size)
            for k, prob in enumerate(problems):
                r, ne = prob.normal_equations(zz[index[k]], want_jac)
                rs.append(r)
                if want_jac:
                    idx = index[k]
                    jtj[np.ix_(idx, idx)] += ne.jtj
                    jtr[idx] += ne.jtr
            r_all = np.concatenate(rs)
            return r_all, (NormalEquations(jtj, jtr) if want_jac else None)

        res = levenberg_marquardt(joint, z, phase.settings)
        z, cost = res.x, res.cost
        iterations += res.iterations
    key = z[index]  # (K, P)
    params = key[0].copy()
    return SequenceIdentity(params, key, float(cost), iterations)
