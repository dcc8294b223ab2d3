"""The fitted joints' uncertainty (`tasks.capture.joint_uncertainty`) on the default Frankenstein: the Jacobian it
propagates through, the closed form when the fit's weights are the true noise, a Monte Carlo of the fit itself, the
calibration formula, the misfit estimate, the held identity and unobserved keypoints."""

import numpy as np
import pytest
from jacobian_checks import finite_difference
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.config import FitWeightsConfig
from totalcapture.schemas.joint_uncertainty import JointUncertaintyConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import FitModel, FitPhase, fit_frame, keypoint_state
from totalcapture.tasks.capture.joint_uncertainty import joint_covariance
from totalcapture.tasks.capture.solver import LMSettings
from totalcapture.tasks.models import lbs

RAW = JointUncertaintyConfig(scale=1.0, bias_factor=(0.0, 0.0, 0.0), floor_m=(0.0, 0.0, 0.0))
"""No calibration: std is the propagated noise alone."""


@pytest.fixture(scope="module")
def fm():
    model, frank = get_model("frankenstein")
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, frank.icp_mask, frank.seam_map(), 400)


def _pose(fm, seed=0):
    rng = np.random.default_rng(seed)
    x = fm.model.default_params()
    ps = fm.model.param_slices
    x[ps["global_rotation"]] = [np.pi, 0.4, 0.1]
    x[ps["translation"]] = [0.2, -1.0, 0.1]
    x[ps["body_pose"]] += rng.normal(0, 0.15, x[ps["body_pose"]].size)
    for side in ("left", "right"):
        x[ps[f"hand_{side}_pose"]] += rng.normal(0, 0.2, x[ps[f"hand_{side}_pose"]].size)
    return x


def _exact_targets(fm, x, conf=1.0):
    tg = np.full((len(TOTAL_137), 4), np.nan)
    tg[fm.keypoint_target_index, :3] = keypoint_state(fm, x).keypoints
    tg[:, 3] = conf
    return tg


def _sigma_of(fm, w: FitWeightsConfig) -> np.ndarray:
    """(K_target,) the fit's sigma of each target keypoint (metres)."""
    sig = np.array([w.sigma_body, w.sigma_hand, w.sigma_face])[fm.keypoint_group]
    sig = np.where(fm.keypoint_contour, w.sigma_face_contour, sig)
    out = np.full(len(TOTAL_137), np.nan)
    out[fm.keypoint_target_index] = sig
    return out


def test_the_propagated_jacobian_is_the_keypoints_derivative(fm):
    """The analytic keypoint Jacobian at `keypoint_state` (what the stage propagates through) against central
    differences of the keypoints themselves."""
    x = _pose(fm, 1)
    jac = lbs.keypoint_jacobian(fm.model, keypoint_state(fm, x))
    fd = finite_difference(lambda p: keypoint_state(fm, p).keypoints, x, h=1e-6)
    assert np.abs(jac - fd).max() <= 1e-6 * max(1.0, np.abs(fd).max())


def test_with_the_fits_weights_as_the_noise_the_sandwich_is_the_gauss_newton_covariance(fm):
    """Known answer: when each target's per-axis noise is the fit's own sigma (confidence 1, residuals 0 so no
    misfit and Cauchy weights 1), H^-1 (J^T W N W J + H_reg) H^-1 = H^-1 exactly."""
    w = FitWeightsConfig()
    x = _pose(fm, 2)
    tg = _exact_targets(fm, x)
    res = joint_covariance(fm, x, tg, np.sqrt(3.0) * _sigma_of(fm, w), w, RAW)
    ok = np.isfinite(res.gauss_newton)
    assert ok.sum() == 3 * fm.model.num_keypoints
    np.testing.assert_allclose(np.diagonal(res.propagated, axis1=1, axis2=2)[ok], res.gauss_newton[ok], rtol=1e-6)
    np.testing.assert_allclose(res.std[ok] ** 2, res.gauss_newton[ok], rtol=1e-5)  # float32-free: std is float64
    assert np.all(res.misfit == 0.0)
    # the keypoints' covariance blocks are symmetric positive semi-definite
    p = res.propagated[fm.keypoint_target_index]
    np.testing.assert_allclose(p, np.swapaxes(p, 1, 2), atol=1e-14)
    assert np.linalg.eigvalsh(p).min() > -1e-12


def test_the_propagated_std_matches_a_monte_carlo_of_the_fit(fm):
    """Refit 40 noisy copies of exact targets (Gaussian, 4 mm per axis, not the fit's sigmas) with one plain solve:
    the spread of the fitted keypoints about their mean is what the sandwich of the targets' noise predicts (the
    trials draw no prior spread, so `prior_spread` is off; with it on, the prediction can only be wider)."""
    w = FitWeightsConfig()
    rng = np.random.default_rng(3)
    x = _pose(fm, 3)
    exact = _exact_targets(fm, x)
    tau = 0.004
    phase = FitPhase(weights=w, settings=LMSettings(max_iterations=15, ftol=1e-10), irls_rounds=1)
    fits = []
    for _ in range(40):
        tg = exact.copy()
        tg[:, :3] += rng.normal(0, tau, tg[:, :3].shape)
        fits.append(fit_frame(fm, tg, TOTAL_137.names, x, phase).keypoints)
    mc = np.std(np.asarray(fits), axis=0, ddof=1)  # (K, 3)
    sig = np.full(len(TOTAL_137), np.sqrt(3.0) * tau)
    res = joint_covariance(fm, x, exact, sig, w, RAW.model_copy(update={"prior_spread": False}))
    wide = joint_covariance(fm, x, exact, sig, w, RAW)
    for g in range(3):
        sel = TOTAL_137.group == g
        ratio = np.sqrt(np.nanmean(mc[sel] ** 2) / np.nanmean(res.std[sel] ** 2))
        assert 0.85 <= ratio <= 1.15, (g, ratio)  # 40 trials: the std of a std is ~11 % / sqrt(3 K) per group
        assert np.all(wide.std[sel] >= res.std[sel] * (1 - 1e-9))


def test_the_calibration_formula(fm):
    w = FitWeightsConfig()
    x = _pose(fm, 4)
    tg = _exact_targets(fm, x)
    rng = np.random.default_rng(4)
    tg[:, :3] += rng.normal(0, 0.01, tg[:, :3].shape)
    sig = np.full(len(TOTAL_137), 0.005)
    raw = joint_covariance(fm, x, tg, sig, w, RAW)
    cal = JointUncertaintyConfig(scale=1.7, bias_factor=(0.5, 0.9, 1.3), floor_m=(0.002, 0.001, 0.0005))
    res = joint_covariance(fm, x, tg, sig, w, cal)
    g = TOTAL_137.group
    var = np.diagonal(raw.propagated, axis1=1, axis2=2)
    bias = np.asarray(cal.bias_factor)[g, None] * raw.misfit[g, None]
    want = np.sqrt(cal.scale**2 * var + bias**2 + np.asarray(cal.floor_m)[g, None] ** 2)
    ok = np.isfinite(want)
    np.testing.assert_allclose(res.std[ok], want[ok], rtol=1e-10)
    np.testing.assert_array_equal(res.misfit, raw.misfit)


def test_the_misfit_is_the_residual_spread_the_targets_noise_does_not_explain(fm):
    """Body targets 15 mm per axis off (independent per keypoint, declared sigma 1 mm): the body's misfit comes out
    near 15 mm less what the fit absorbs; hands and face, exact, have none."""
    w = FitWeightsConfig()
    x = _pose(fm, 5)
    tg = _exact_targets(fm, x)
    body = TOTAL_137.group == 0
    tg[body, :3] += np.random.default_rng(5).normal(0, 0.015, (body.sum(), 3))
    res = joint_covariance(fm, x, tg, np.full(len(TOTAL_137), 0.001), w, RAW)
    assert 0.007 <= res.misfit[0] <= 0.02, res.misfit
    assert res.misfit[1] == 0.0 and res.misfit[2] == 0.0
    # the misfit enters the targets' noise: the body's propagated std grows with it (the targets' part alone)
    targets_only = RAW.model_copy(update={"prior_spread": False})
    noisy = joint_covariance(fm, x, tg, np.full(len(TOTAL_137), 0.001), w, targets_only)
    clean = joint_covariance(fm, x, _exact_targets(fm, x), np.full(len(TOTAL_137), 0.001), w, targets_only)
    assert np.nanmedian(noisy.std[body]) > 3 * np.nanmedian(clean.std[body])


def test_a_held_identity_and_unobserved_hands(fm):
    w = FitWeightsConfig()
    x = _pose(fm, 6)
    tg = _exact_targets(fm, x)
    sig = np.full(len(TOTAL_137), 0.01)
    free = joint_covariance(fm, x, tg, sig, w, RAW)
    held = joint_covariance(fm, x, tg, sig, w, RAW, identity_fixed=True)
    body = TOTAL_137.group == 0
    assert np.nanmedian(held.std[body]) < np.nanmedian(free.std[body])  # the shape no longer moves per frame
    # no left-hand targets: the left hand's keypoints are as unsure as the hand-pose prior lets them be
    missing = tg.copy()
    missing[TOTAL_137.slices["hand_left"], :3] = np.nan
    res = joint_covariance(fm, x, missing, sig, w, RAW)
    tips = [TOTAL_137.names.index(f"hand_left.{f}4") for f in ("Index", "Middle", "Ring", "Little")]
    assert np.all(res.std[tips] > 5 * free.std[tips])
    assert np.all(res.std[tips] > 0.01)
    assert np.isnan(res.residual[TOTAL_137.slices["hand_left"]]).all()
