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
    out = {
        m: B.bundle_adjust(
            R0, t0, X0, cam, pt, xn, np.full(3, 1000.0), scale_camera=1, loss=loss, max_nfev=200, method=m
        )
        for m in ("schur", "analytic", "sparsity", "dense")
    }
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


def _board_problem(seed=2, n_view=3, n_obj=5):
    """Cameras of `_problem` seeing a 4 x 5 grid of 0.1 m squares (a board) at n_obj poses, plus free points."""
    rng = np.random.default_rng(seed)
    R, t, X, cam, pt, xn = _problem(seed, n_view, 20)
    g = np.stack(np.meshgrid(np.arange(4), np.arange(5)), -1).reshape(-1, 2) * 0.1
    P = np.concatenate([g, np.zeros((len(g), 1))], axis=1)
    Q = rotvec_to_rotmat(rng.normal(scale=0.3, size=(n_obj, 3)))
    d = rng.normal(scale=0.3, size=(n_obj, 3))
    oc, oo, op = np.meshgrid(np.arange(n_view), np.arange(n_obj), np.arange(len(P)), indexing="ij")
    oc, oo, op = oc.ravel(), oo.ravel(), op.ravel()
    Xw = np.einsum("nij,nj->ni", Q[oo], P[op]) + d[oo]
    Xc = np.einsum("nij,nj->ni", R[oc], Xw) + t[oc]
    oxn = Xc[:, :2] / Xc[:, 2:3] + rng.normal(scale=2e-4, size=(len(oc), 2))
    return R, t, X, cam, pt, xn, Q, d, oc, oo, P[op], oxn


def test_rigid_objects_jacobian_matches_finite_differences():
    from scipy.optimize._numdiff import approx_derivative

    R, t, X, cam, pt, xn, Q, d, oc, oo, P, oxn = _board_problem(n_obj=2)
    R0, t0, X0 = _perturbed(R, t, X)
    objs = B.RigidObjects(Q @ rotvec_to_rotmat(np.full((2, 3), 0.02)), d + 0.01, oc, oo, P, oxn)
    prob = B._Problem(
        cam, pt, xn, np.full(len(cam), 500.0), R0, t0, X0, B.gauge_mask(t0, (0,), None), objs, np.full(len(oc), 700.0)
    )
    x0 = prob.pack(prob.cam0, X0)
    num = approx_derivative(lambda x: prob.residuals(x).ravel(), x0, method="3-point")
    ana = prob.jacobian(x0).toarray()
    assert ana.shape == (2 * len(cam) + 2 * len(oc), 2 * 6 + 3 * len(X) + 6 * 2)
    np.testing.assert_allclose(ana, num, atol=1e-6 * np.abs(num).max())
    pattern = prob.pattern().toarray()
    assert np.all(pattern[np.abs(num) > 0] == 1)


@pytest.mark.parametrize("method", ["analytic", "sparsity"])
def test_cameras_and_board_poses_recovered_in_metres(method):
    R, t, X, cam, pt, xn, Q, d, oc, oo, P, oxn = _board_problem()
    R0, t0, _ = _perturbed(R, t, X)
    rng = np.random.default_rng(5)
    Q0 = Q @ rotvec_to_rotmat(rng.normal(scale=0.02, size=(len(Q), 3)))
    d0 = d + rng.normal(scale=0.02, size=d.shape)
    none = np.zeros(0, int)
    res = B.bundle_adjust(
        R0,
        t0,
        np.zeros((0, 3)),
        none,
        none,
        np.zeros((0, 2)),
        np.full(3, 1000.0),
        scale_camera=None,
        objects=B.RigidObjects(Q0, d0, oc, oo, P, oxn),
        method=method,
        max_nfev=200,
    )
    # the board holds the unit: no scale gauge, yet the translations come back in metres
    np.testing.assert_allclose(res.t, t, atol=2e-3)
    np.testing.assert_allclose(res.d, d, atol=2e-3)
    angle = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", res.Q, Q) - 1) / 2, -1, 1)))
    assert angle.max() < 0.3  # a 0.3 x 0.4 m board 4 m away, 0.2 px noise
    assert np.median(res.object_residual) < 0.5 and res.residual.shape == (0,)
    # points and the board together, the board weighted: the same cameras, and the points too
    X0 = X + rng.normal(scale=0.02, size=X.shape)
    both = B.bundle_adjust(
        R0,
        t0,
        X0,
        cam,
        pt,
        xn,
        np.full(3, 1000.0),
        scale_camera=None,
        objects=B.RigidObjects(Q0, d0, oc, oo, P, oxn, weight=5.0),
        method=method,
        max_nfev=200,
    )
    np.testing.assert_allclose(both.t, t, atol=2e-3)
    np.testing.assert_allclose(both.X, X, atol=1.5e-2)  # 1 px noise at 4 m: a few mm per view
    assert np.median(both.residual) < 1.5 and np.median(both.object_residual) < 0.5  # unweighted pixels
    with pytest.raises(ValueError, match="schur: points only"):
        B.bundle_adjust(
            R0, t0, X0, cam, pt, xn, np.full(3, 1000.0), objects=B.RigidObjects(Q0, d0, oc, oo, P, oxn), method="schur"
        )
