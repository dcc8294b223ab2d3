"""One identity per person and sequence (shape, face identity, hand bone scales) from a few key frames, jointly.

Per-frame fits trade identity against pose, so their identities wander from frame to frame (bone lengths vary by
several percent). The sequence identity is the minimum of ``sum_f E_f(pose_f, identity)`` over K key frames with the
same terms as the per-frame fits (keypoints, ICP with correspondences fixed per solve, seams, priors — the identity
prior counted once), solved by Levenberg–Marquardt on the joint normal equations: a block-arrow system (each
frame's pose block, its coupling to the identity, the identity block summed over the frames) solved by the Schur
complement of the pose blocks, K Cholesky factorisations of n_pose and one of n_id, instead of a dense Cholesky of
the (n_id + K n_pose) square system (a tenth of the arithmetic at 8 key frames).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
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


def fit_sequence_identity(
    fm: FitModel,
    targets: np.ndarray,
    x0: np.ndarray,
    phase: FitPhase,
    clouds: list[tuple[np.ndarray, np.ndarray] | None] | None = None,
    rounds: int = 2,
    silhouettes: list | None = None,
) -> SequenceIdentity:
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
    settings = phase.settings
    with_sil = [s for s in silhouettes if s is not None]
    if with_sil:
        settings = with_sil[0].solver_settings(settings)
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
                rows, pts, nrm = icp_correspondences(
                    out.verts[fm.icp_vertices],
                    vn,
                    clouds[k][0],
                    clouds[k][1],
                    phase.icp_max_distance,
                    phase.icp_max_normal_angle_deg,
                )
                prob.icp_rows, prob.icp_points, prob.icp_normals = rows, pts, nrm
            if silhouettes[k] is not None:
                attach_silhouettes(prob, out.verts, silhouettes[k])
                prob.structured = True  # the silhouette rows are many: J^T J per group of rows
            problems.append(prob)

        def joint(zz: np.ndarray, want_jac: bool, problems=problems):
            rs, blocks = [], []
            for k, prob in enumerate(problems):
                r, ne = prob.normal_equations(zz[index[k]], want_jac)
                rs.append(r)
                if want_jac:
                    blocks.append(ne)
            r_all = np.concatenate(rs)
            if not want_jac:
                return r_all, None
            jtr = np.concatenate([sum(ne.jtr[id_cols] for ne in blocks), *[ne.jtr[pose_cols] for ne in blocks]])
            return r_all, NormalEquations(_ArrowNormal.of(blocks, id_cols, pose_cols), jtr)

        res = levenberg_marquardt(joint, z, settings)
        z, cost = res.x, res.cost
        iterations += res.iterations
    key = z[index]  # (K, P)
    params = key[0].copy()
    return SequenceIdentity(params, key, float(cost), iterations)


@dataclasses.dataclass(frozen=True)
class _ArrowNormal:
    """J^T J of K frames sharing the identity, kept as blocks (a block-arrow matrix, `solver.StructuredNormal`):
    the identity block summed over the frames, each frame's identity-pose coupling and its own pose block (frames
    do not couple otherwise). Order of the joint vector: identity, then each frame's pose."""

    ii: np.ndarray
    """(n_id, n_id) sum over frames of J^T J on the identity columns."""
    ip: np.ndarray
    """(K, n_id, n_pose) each frame's identity-pose block."""
    pp: np.ndarray
    """(K, n_pose, n_pose) each frame's pose block."""

    @classmethod
    def of(cls, blocks: list[NormalEquations], id_cols: np.ndarray, pose_cols: np.ndarray) -> _ArrowNormal:
        ii = sum(ne.jtj[np.ix_(id_cols, id_cols)] for ne in blocks)
        ip = np.stack([ne.jtj[np.ix_(id_cols, pose_cols)] for ne in blocks])
        pp = np.stack([ne.jtj[np.ix_(pose_cols, pose_cols)] for ne in blocks])
        return cls(ii, ip, pp)

    def dense(self) -> np.ndarray:
        """(n_id + K n_pose) square: the same matrix, dense (for tests)."""
        n_id, (n_k, _, n_pose) = self.ii.shape[0], self.pp.shape
        out = np.zeros((n_id + n_k * n_pose,) * 2)
        out[:n_id, :n_id] = self.ii
        for k in range(n_k):
            sl = slice(n_id + k * n_pose, n_id + (k + 1) * n_pose)
            out[:n_id, sl], out[sl, :n_id], out[sl, sl] = self.ip[k], self.ip[k].T, self.pp[k]
        return out

    def diagonal(self) -> np.ndarray:
        return np.concatenate([np.diag(self.ii), np.einsum("kaa->ka", self.pp).ravel()])

    def matvec(self, x: np.ndarray) -> np.ndarray:
        n_id, (n_k, _, n_pose) = self.ii.shape[0], self.pp.shape
        xi, xp = x[:n_id], x[n_id:].reshape(n_k, n_pose)
        yi = self.ii @ xi + np.einsum("kab,kb->a", self.ip, xp)
        yp = np.einsum("kab,a->kb", self.ip, xi) + np.einsum("kab,kb->ka", self.pp, xp)
        return np.concatenate([yi, yp.ravel()])

    def solve_damped(self, damping: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """x with (this + diag(damping)) x = b, by the Schur complement of the pose blocks (each frame's pose block
        factored alone, then the identity's reduced system); None where a block is not positive definite."""
        n_id, (n_k, _, n_pose) = self.ii.shape[0], self.pp.shape
        bi, bp = b[:n_id], b[n_id:].reshape(n_k, n_pose)
        di, dp = damping[:n_id], damping[n_id:].reshape(n_k, n_pose)
        s = self.ii.copy()
        s.flat[:: n_id + 1] += di
        rhs = bi.copy()
        factors = []
        for k in range(n_k):
            c = self.pp[k].copy()
            c.flat[:: n_pose + 1] += dp[k]
            try:
                f = scipy.linalg.cho_factor(c, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                return None
            w = scipy.linalg.cho_solve(f, np.column_stack([self.ip[k].T, bp[k]]), check_finite=False)
            s -= self.ip[k] @ w[:, :n_id]
            rhs -= self.ip[k] @ w[:, n_id]
            factors.append(w)
        try:
            xi = scipy.linalg.cho_solve(
                scipy.linalg.cho_factor(s, lower=True, check_finite=False), rhs, check_finite=False
            )
        except np.linalg.LinAlgError:
            return None
        xp = [w[:, n_id] - w[:, :n_id] @ xi for w in factors]  # C_k^-1 (b_k - B_k^T x_id)
        return np.concatenate([xi, *xp])
