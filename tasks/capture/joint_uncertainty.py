"""How sure each fitted joint is: a per-axis 3D standard deviation of the final fit's keypoints (issue 28 §4).

The fit (`tasks.capture.fitting`) minimises whitened residuals; linearised at its solution ``x``, the keypoint term
gives ``r_k = s_k (m_k(x) - y_k)`` with ``s_k = sqrt(c_k) w_k / sigma_group`` (confidence, Cauchy weight, the
fit's sigma) and the Gauss-Newton information is

    H = sum_k s_k^2 J_k^T J_k + H_seam + H_prior        (P_free, P_free)

with ``J_k = d m_k / d x`` (3, P) the analytic keypoint Jacobian of `tasks.models.lbs` at ``x`` (on the parameters
the fit moved: the sequence identity, when held, is left out). The ICP and flow-vertex terms are left out of ``H``:
dropping information can only enlarge the covariance, so the result is a bound from above on what those terms add
(they mostly pin the surface, which the keypoints already pin).

Measurement noise: a target's true noise is not the fit's ``sigma_group`` (a weight, not a measurement), so the
parameters' covariance is the sandwich of the weighted least-squares estimator,

    cov_x = H^-1 (sum_k s_k^4 J_k^T N_k J_k + H_seam + H_prior) H^-1,      N_k = tau_k^2 I_3,

(the seams and priors count as measurements at their own sigmas: a joint no target constrains keeps its prior's
spread, as in the Laplace covariance ``H^-1``, which this equals when the weights are the true noise) with
``tau_k^2`` the per-axis variance of target k: its triangulation's (``sigma_k^2 / 3``, the `uncertainty`
stage's expected RMS 3D error spread over three axes) plus the per-frame, per-group misfit variance estimated from
the fit's residuals (what the triangulation's noise does not explain: the model's keypoint definitions against the
detector's, swaps the robust fit ignored). The fitted keypoint's covariance is ``J_k cov_x J_k^T`` and its
per-axis variance is

    std_k,a^2 = scale^2 * (J_k cov_x J_k^T)_aa + bias_g^2 * misfit_g^2 + floor_g^2

where the last two terms are the part of the misfit that does not average out over keypoints (a keypoint's
definition offset follows it through the fit: its error is not reduced by the other keypoints), and the calibration
constants ``scale``, ``bias_g``, ``floor_g`` are set on the simulator's dev seeds (docs/accuracy.md).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
from totalcapture.schemas.config import FitWeightsConfig
from totalcapture.schemas.joint_uncertainty import JointUncertaintyConfig
from totalcapture.tasks.capture.fitting import IDENTITY_BLOCKS, FitModel, _keypoint_scale, _prior_layout, keypoint_state
from totalcapture.tasks.models import lbs

GROUP_NAMES = ("body", "hands", "face")
"""Keypoint groups (`FitModel.keypoint_group` 0, 1, 2), in the order of the config's per-group lists."""
CHI2_3_MEDIAN_OVER_3 = 0.78868
"""Median of chi2(3) / 3: the median of |r|^2 / 3 for an isotropic Gaussian residual of unit per-axis variance."""


class JointCovariance(NamedTuple):
    """The pieces of one person's fitted-keypoint uncertainty in the target layout (K_target keypoints)."""

    std: np.ndarray
    """(K, 3) float64 metres: calibrated per-axis standard deviation; NaN where the model has no such keypoint."""
    propagated: np.ndarray
    """(K, 3, 3) float64 m^2: ``J_k cov_x J_k^T`` (noise propagated through the fit, before calibration)."""
    gauss_newton: np.ndarray
    """(K, 3) float64 m^2: the per-axis diagonal of ``J_k H^-1 J_k^T``, the plain Gauss-Newton (Laplace) covariance
    in the fit's own sigmas (for comparison: it treats the fit's weights as the noise)."""
    misfit: np.ndarray
    """(3,) float64 metres: per-axis RMS misfit per group (body, hands, face) not explained by the targets' noise;
    NaN for a group without targets."""
    residual: np.ndarray
    """(K, 3) float64 metres: model keypoint minus target (NaN where the target is missing)."""
    keypoints: np.ndarray
    """(K, 3) float64 metres: the model keypoints at the fitted parameters."""


def information_matrix(
    fm: FitModel, scale: np.ndarray, weights: FitWeightsConfig, free: np.ndarray, jac: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton information on the free columns: the keypoint term's ``sum_k s_k^2 J_k^T J_k`` and the seam +
    prior terms' (constant), each (F, F).

    Args:
        scale: (K_model,) the keypoint term's whitening ``s_k`` (1/metres; 0 = unused).
        free: (P,) bool, the parameters the fit moved.
        jac: (K_model, 3, P) keypoint Jacobian at the fitted parameters.
    """
    model = fm.model
    jf = (jac[:, :, free] * scale[:, None, None]).reshape(-1, int(free.sum()))  # (3K, F)
    h_reg = np.zeros((model.num_params, model.num_params))
    if fm.seam_jtj is not None:
        inv = 1.0 / weights.sigma_seam
        h_reg[np.ix_(fm.seam_cols, fm.seam_cols)] += fm.seam_jtj * (inv * inv)
    idx, inv, _ = _prior_layout(model, weights)
    h_reg[idx, idx] += inv * inv
    return jf.T @ jf, h_reg[np.ix_(free, free)]


def free_columns(fm: FitModel, identity_fixed: bool) -> np.ndarray:
    """(P,) bool: every parameter, less the identity blocks when the sequence identity is held fixed."""
    free = np.ones(fm.model.num_params, bool)
    if identity_fixed:
        for b in IDENTITY_BLOCKS:
            if b in fm.model.param_slices:
                free[fm.model.param_slices[b]] = False
    return free


def joint_covariance(
    fm: FitModel,
    params: np.ndarray,
    targets: np.ndarray,
    target_sigma: np.ndarray | None,
    weights: FitWeightsConfig,
    config: JointUncertaintyConfig,
    identity_fixed: bool = False,
) -> JointCovariance:
    """Per-axis uncertainty of one person's fitted keypoints.

    Args:
        fm: the fitted model (`FitModel.build` on the target layout).
        params: (P,) the final fit's parameters.
        targets: (K_target, 4) the triangulated keypoints (metres, world) + confidence; NaN xyz = missing.
        target_sigma: (K_target,) metres, the `uncertainty` stage's expected RMS 3D error of each target (NaN =
            unknown: `config.default_target_sigma` is used); None = all unknown.
        weights: the last fit's term sigmas (its keypoint whitening and priors).
        identity_fixed: the fit held the sequence identity fixed (its columns carry no per-frame uncertainty).
    """
    model = fm.model
    x = np.asarray(params, dtype=np.float64)
    n_t = targets.shape[0]
    tgt = np.asarray(targets, dtype=np.float64)[fm.keypoint_target_index]  # (K_model, 4)
    state = keypoint_state(fm, x)
    kp = state.keypoints  # (K_model, 3)
    jac = lbs.keypoint_jacobian(model, state)  # (K_model, 3, P)
    base = _keypoint_scale(fm, tgt[:, :3], tgt[:, 3], weights)
    resid = kp - tgt[:, :3]
    dist = np.linalg.norm(np.nan_to_num(resid), axis=1)
    scale = base / np.sqrt(1.0 + (dist / weights.robust_scale) ** 2)  # the fit's Cauchy weights at its solution
    used = scale > 0
    free = free_columns(fm, identity_fixed)
    h_kp, h_reg = information_matrix(fm, scale, weights, free, jac)
    h = h_kp + h_reg

    # targets' per-axis noise: triangulation (sigma^2 / 3) + the group's misfit the triangulation does not explain
    group = fm.keypoint_group.astype(np.int64)
    sig = np.full(model.num_keypoints, np.nan) if target_sigma is None else np.asarray(target_sigma, np.float64)
    sig = sig[fm.keypoint_target_index] if target_sigma is not None else sig
    default = np.asarray(config.default_target_sigma, np.float64)[group]
    tri_var = np.where(np.isfinite(sig), sig, default) ** 2 / 3.0  # (K_model,)
    r2 = np.where(used, np.sum(np.nan_to_num(resid) ** 2, axis=1), 0.0) / 3.0  # per-axis squared residual
    misfit = np.full(3, np.nan)
    excess = np.zeros(model.num_keypoints)
    for g in range(3):  # three groups: a loop over labels
        sel = used & (group == g)
        if sel.sum() >= config.min_group_targets:
            # a robust pooled per-axis misfit: the median of the excess r^2 over chi2(3)/3's median
            m2 = np.median(r2[sel] - tri_var[sel]) / CHI2_3_MEDIAN_OVER_3
            misfit[g] = np.sqrt(max(m2, 0.0))
            excess[group == g] = max(m2, 0.0)
    misfit_fill = np.where(np.isfinite(misfit), misfit, np.asarray(config.default_misfit, np.float64))
    excess = np.where(np.isfinite(misfit[group]), excess, misfit_fill[group] ** 2)
    noise = tri_var + excess  # (K_model,) per-axis variance of each target

    jf = jac[:, :, free]  # (K, 3, F)
    w = scale**2
    js = jf * (w * np.sqrt(noise))[:, None, None]
    js = js.reshape(-1, jf.shape[-1])
    b = js.T @ js  # sum_k s_k^4 tau_k^2 J_k^T J_k
    if config.prior_spread:
        b = b + h_reg  # the priors and seams at their own sigmas
    try:
        h_inv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(h, lower=True), np.eye(h.shape[0]))
    except np.linalg.LinAlgError:  # not positive definite (a degenerate frame): the pseudo-inverse
        h_inv = np.linalg.pinv(h)
    cov_x = h_inv @ b @ h_inv
    flat = jf.reshape(-1, jf.shape[-1])  # (3K, F)
    gn = np.sum((flat @ h_inv) * flat, axis=1).reshape(-1, 3)  # (K, 3): diagonals of J_k H^-1 J_k^T
    prop = (flat @ cov_x).reshape(jf.shape) @ np.swapaxes(jf, 1, 2)  # (K, 3, 3): J_k cov_x J_k^T
    var = np.diagonal(prop, axis1=1, axis2=2)  # (K, 3)
    bias = np.asarray(config.bias_factor, np.float64)[group]
    floor = np.asarray(config.floor_m, np.float64)[group]
    std_model = np.sqrt(config.scale**2 * var + (bias**2 * misfit_fill[group] ** 2 + floor**2)[:, None])

    std = np.full((n_t, 3), np.nan)
    std[fm.keypoint_target_index] = std_model
    propagated = np.full((n_t, 3, 3), np.nan)
    propagated[fm.keypoint_target_index] = prop
    gauss_newton = np.full((n_t, 3), np.nan)
    gauss_newton[fm.keypoint_target_index] = gn
    residual = np.full((n_t, 3), np.nan)
    residual[fm.keypoint_target_index] = resid
    keypoints = np.full((n_t, 3), np.nan)
    keypoints[fm.keypoint_target_index] = kp
    return JointCovariance(std, propagated, gauss_newton, misfit, residual, keypoints)
