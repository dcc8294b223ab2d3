"""The sparse bundle adjustment (`tasks.calib.bundle`): the analytic Jacobian against finite differences, the
gauge held, and the four solvers reaching the same optimum on a small problem."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.tasks.calib import bundle as B
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat


def _problem(seed=0, n_view=3, n_pt=40):
    rng = np.random.default_rng(seed)
    X = rng.normal(scale=0.5, size=(n_pt, 3))
    ang = np.linspace(0, 1.5, n_view)
    R = rotvec_to_rotmat(np.stack([np.zeros(n_view), -ang, np.zeros(n_view)], 1))  # looking at the origin
    C = np.stack([-4 * np.sin(ang), np.zeros(n_view), -4 * np.cos(ang)], 1)
    t = -np.einsum("vij,vj->vi", R, C)
    cam, pt = np.meshgrid(np.arange(n_view), np.arange(n_pt), indexing="ij")
    cam, pt = cam.ravel(), pt.ravel()
    Xc = np.einsum("nij,nj->ni", R[cam], X[pt]) + t[cam]
    xn = Xc[:, :2] / Xc[:, 2:3] + rng.normal(scale=1e-3, size=(len(cam), 2))
    return R, t, X, cam, pt, xn


def _perturbed(R, t, X, seed=1):
    rng = np.random.default_rng(seed)
    R0 = R @ rotvec_to_rotmat(rng.normal(scale=0.01, size=R.shape[:1] + (3,)))
    t0 = t + rng.normal(scale=0.02, size=t.shape)
    X0 = X + rng.normal(scale=0.02, size=X.shape)
    R0[0], t0[0] = R[0], t[0]
    return R0, t0, X0


@pytest.mark.parametrize("loss", ["linear", "soft_l1"])
def test_the_solvers_agree(loss):
    R, t, X, cam, pt, xn = _problem()
    R0, t0, X0 = _perturbed(R, t, X)
    out = {m: B.bundle_adjust(R0, t0, X0, cam, pt, xn, np.full(3, 1000.0), scale_camera=1, loss=loss,
                              max_nfev=200, method=m)
           for m in ("schur", "analytic", "sparsity", "dense")}  # fmt: skip
    ref = out["dense"]
    assert np.median(ref.residual) < 1.5
    for m, res in out.items():
        # least_squares' robust loss acts per residual component, the Schur solver's per observation: with a
        # robust loss their optima differ slightly
        tol = 2e-3 if (m == "schur" and loss != "linear") else 2e-4
        np.testing.assert_allclose(res.t, ref.t, atol=tol, err_msg=m)
        np.testing.assert_allclose(res.X, ref.X, atol=tol, err_msg=m)
        if loss == "linear":
            np.testing.assert_allclose(res.cost, ref.cost, rtol=1e-4, err_msg=m)
    # the gauge: camera 0 and one translation component of camera 1 are held
    assert np.allclose(out["schur"].t[0], t0[0]) and np.allclose(out["schur"].R[0], R0[0])
    k = int(np.argmax(np.abs(t0[1])))
    assert out["schur"].t[1, k] == pytest.approx(t0[1, k])


def test_analytic_jacobian_matches_finite_differences():
    from scipy.optimize._numdiff import approx_derivative

    R, t, X, cam, pt, xn = _problem(n_pt=6)
    R0, t0, X0 = _perturbed(R, t, X)
    prob = B._Problem(cam, pt, xn, np.full(len(cam), 500.0), R0, t0, X0, B.gauge_mask(t0, (0,), 1))
    x0 = prob.pack(prob.cam0, X0)
    num = approx_derivative(lambda x: prob.residuals(x).ravel(), x0, method="3-point")
    ana = prob.jacobian(x0).toarray()
    np.testing.assert_allclose(ana, num, atol=1e-6 * np.abs(num).max())
    pattern = prob.pattern().toarray()
    assert np.all(pattern[np.abs(num) > 0] == 1) and pattern.sum() == 2 * len(cam) * 3 + 2 * 6 * 5 + 2 * 6 * 6
