"""Per-keypoint uncertainty: the predicted 3D error matches the error the triangulation actually makes under known
detection noise (Monte Carlo), the camera Jacobian matches finite differences, and jitter has its known answer."""

from __future__ import annotations

import numpy as np
import pytest
from rig_toys import cams as _cams
from rig_toys import detect as _detect
from rig_toys import rig as _rig
from totalcapture.schemas.config import TriangulateConfig, UncertaintyConfig
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_HAND
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.capture.uncertainty import keypoint_uncertainty, point_jacobians, stencil_jitter
from totalcapture.tasks.geometry.camera import project_points


def test_point_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    K, _, R, t, width = _rig(rng, 5, distortion=False)
    cams = _cams(K, np.zeros((5, 5)), R, t, width)
    pts = rng.normal(0, 0.3, size=(4, 3))
    J = point_jacobians(pts, cams)  # (V, 4, 2, 3)
    eps = 1e-6
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = eps
        hi = project_points(pts + step, cams.K, cams.dist, cams.R, cams.t).uv
        lo = project_points(pts - step, cams.K, cams.dist, cams.R, cams.t).uv
        np.testing.assert_allclose(J[..., axis], (hi - lo) / (2 * eps), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("n_view", "noise_px"), [(4, 2.0), (8, 5.0)])
def test_predicted_sigma_matches_the_triangulation_error(n_view, noise_px):
    """Points seen by `n_view` cameras, Gaussian pixel noise: the RMS 3D error of the project's triangulation over
    many frames is the predicted sigma within 15 %, per point (the views and geometry differ per point)."""
    rng = np.random.default_rng(7 + n_view)
    K, dist, R, t, width = _rig(rng, n_view)
    cams = _cams(K, dist, R, t, width)
    n_kp, n_trial = 40, 300
    truth = rng.normal(0, 0.4, size=(n_kp, 3))
    clean = _detect(np.broadcast_to(truth, (n_trial, n_kp, 3)), K, dist, R, t)  # (trial, view, kp, 3)
    noisy = clean.copy()
    noisy[..., :2] += rng.normal(0, noise_px, size=noisy[..., :2].shape)
    group = np.full(n_kp, GROUP_BODY, np.int8)
    tri = triangulate(noisy, cams, group, TriangulateConfig())
    err = np.linalg.norm(tri.xyz - truth, axis=-1)  # (trial, kp)
    assert np.isfinite(err).all()
    # the trials as persons of one frame: each gets its own noise estimate from its own residuals
    res = keypoint_uncertainty(tri.xyz, noisy, group, cams, UncertaintyConfig(), tri.reprojection_error)
    assert (res.views == tri.inlier_views).mean() > 0.9  # the gate finds (nearly) the triangulation's own inliers
    assert np.nanmedian(res.pixel_sigma) == pytest.approx(noise_px, rel=0.1)
    actual = np.sqrt(np.mean(err**2, axis=0))  # (kp,)
    predicted = np.sqrt(np.mean(res.sigma**2, axis=0))
    ratio = actual / predicted
    assert np.median(ratio) == pytest.approx(1.0, abs=0.1), ratio
    assert (np.abs(ratio - 1) < 0.25).mean() > 0.9, ratio


def test_fewer_or_worse_views_mean_more_uncertainty_and_missing_points_are_nan():
    rng = np.random.default_rng(11)
    K, dist, R, t, width = _rig(rng, 6)
    cams = _cams(K, dist, R, t, width)
    truth = rng.normal(0, 0.3, size=(1, 6, 3))
    det = _detect(truth, K, dist, R, t)  # (1, view, kp, 3)
    det[..., :2] += rng.normal(0, 2.0, size=det[..., :2].shape)
    det[0, 2:, 1, 2] = 0.0  # keypoint 1: two views only
    det[0, :, 2, 2] = 0.0  # keypoint 2: no view
    group = np.array([GROUP_BODY] * 3 + [GROUP_HAND] * 3, np.int8)
    tri = triangulate(det, cams, group, TriangulateConfig())
    res = keypoint_uncertainty(tri.xyz, det, group, cams, UncertaintyConfig(), tri.reprojection_error)
    assert res.views[0, 0] == 6 and res.views[0, 1] == 2 and res.views[0, 2] == 0
    assert res.sigma[0, 1] > 1.3 * res.sigma[0, 0]
    assert np.isnan(res.sigma[0, 2]) and np.isfinite(res.sigma[0, [0, 1, 3, 4, 5]]).all()
    far = det.copy()
    far[0, 0, 0, :2] += 500.0  # an outlier far outside the gate does not support the point
    res_far = keypoint_uncertainty(tri.xyz, far, group, cams, UncertaintyConfig(), tri.reprojection_error)
    assert res_far.views[0, 0] == 5


def test_stencil_jitter_known_answer():
    prev = np.zeros((1, 2, 4))
    cur = np.zeros((1, 2, 4))
    nxt = np.zeros((1, 2, 4))
    cur[0, 0, :3] = (0.0, 0.003, 0.004)  # 5 mm off the neighbours' midpoint
    nxt[0, 1, :3] = (0.02, 0.0, 0.0)  # moving uniformly? no: midpoint 1 cm away from cur
    np.testing.assert_allclose(stencil_jitter(prev, cur, nxt), [[0.005, 0.01]])
    assert np.isnan(stencil_jitter(None, cur, nxt)).all() and stencil_jitter(prev, cur, None).shape == (1, 2)
