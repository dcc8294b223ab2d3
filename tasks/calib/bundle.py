"""Sparse bundle adjustment of camera poses and 3D points with a robust loss.

Residuals: for observation o of point p in camera c, ``s_c (pi(R_c X_p + t_c) - x_o)`` where ``pi`` is the pinhole
projection to normalized coordinates, ``x_o`` the undistorted normalized detection (the intrinsics are fixed, so
the distortion is removed once), and ``s_c`` the camera's focal length over its image-diagonal scale: residuals
are in pixels of a 1920x1080 image, so one robust-loss scale fits every camera. Parameters: a rotation vector and
a translation per camera and 3 coordinates per point. The gauge is held: the cameras in `fixed` keep their pose,
and the translation component of largest magnitude of camera `scale_camera` is held, which fixes the unit (the
scale is set afterwards from the person, `tasks.calib.world`).

**Rigid objects** (`RigidObjects`, a calibration board at each moment it was seen): a second kind of structure in
the same problem. An object carries known points in its own frame (the board's corners, metres); its parameters
are a pose, a rotation vector and a translation (object -> world: ``X = Q(w) P + d``), 6 per object, and each of
its observations residual ``s_c (pi(R_c (Q P + d) + t_c) - x_o)``. Points and objects may be mixed in one problem
(the board and the people refining one rig); objects carry their unit (metres), so no `scale_camera` is needed
then. Per-observation `weight`s multiply the residuals (a board corner is located far better than a body
keypoint); the residuals returned are unweighted.

The Jacobian has 6 + 3 non-zeros per residual row of a point, 6 + 6 of an object. Solvers (`method`):

- ``"analytic"`` (the default): scipy.optimize.least_squares (trf, lsmr) with the closed-form sparse Jacobian;
- ``"schur"``: the project's own Levenberg-Marquardt on the normal equations with the points eliminated (the Schur
  complement: a 6-per-camera reduced system, the points' 3 x 3 blocks inverted in closed form), the robust loss by
  iteratively reweighted least squares on each observation's 2D residual norm. Measured
  (`benchmarks/bench_calib.py`, 4 cameras x 100 frames) it costs about as much per iteration as least_squares but
  needs more iterations (reweighting converges linearly), so it is not the default; points only (no objects);
- ``"sparsity"``: least_squares given the sparsity pattern, differencing grouped columns;
- ``"dense"``: least_squares given nothing (dense finite differences, exact trust-region solves): the baseline of
  `benchmarks/bench_calib.py`.

least_squares applies its loss to each residual component; the Schur solver to each observation's norm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from totalcapture.tasks.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat, rotvec_to_rotmat_derivative


@dataclass(frozen=True)
class BundleResult:
    R: np.ndarray
    """(view, 3, 3) world-to-camera rotations."""
    t: np.ndarray
    """(view, 3) translations (the reconstruction's unit)."""
    X: np.ndarray
    """(point, 3) points."""
    residual: np.ndarray
    """(observation,) reprojection error, pixels at the reference diagonal (before the robust loss)."""
    cost: float
    nfev: int
    seconds: float
    status: int
    Q: np.ndarray | None = None
    """(object, 3, 3) object-to-world rotations of the rigid objects (None without objects)."""
    d: np.ndarray | None = None
    """(object, 3) object-to-world translations (the objects' unit: metres for a board)."""
    object_residual: np.ndarray | None = None
    """(object observation,) reprojection error of the objects' points, pixels at the reference diagonal."""


@dataclass(frozen=True)
class RigidObjects:
    """Observations of rigid objects of known shape (a calibration board at each moment it was seen)."""

    Q0: np.ndarray
    """(object, 3, 3) initial object-to-world rotations."""
    d0: np.ndarray
    """(object, 3) initial object-to-world translations."""
    cam: np.ndarray
    """(obs,) int camera of each observation."""
    obj: np.ndarray
    """(obs,) int object of each observation."""
    P: np.ndarray
    """(obs, 3) the observed point in its object's frame (metres for a board)."""
    xn: np.ndarray
    """(obs, 2) undistorted normalized observations."""
    weight: float | np.ndarray = 1.0
    """Scalar or (obs,): multiplies the residuals (relative to the points' observations)."""


class _Problem:
    """Observations, the fixed parameters and the map between the parameter vector and (cameras, points, objects).

    Parameter vector: the free camera parameters, then 3 per point, then 6 per object (rotation vector,
    translation). Residual rows: the points' observations (2 each), then the objects' observations.
    """

    def __init__(self, cam, pt, xn, s_obs, R0, t0, X0, cam_mask, objects: RigidObjects | None = None, s_obj=None):
        self.cam, self.pt, self.xn, self.s = cam, pt, xn, s_obs
        self.n_view, self.n_pt = len(R0), len(X0)
        self.cam_mask = np.asarray(cam_mask, bool)  # (view, 6): which camera parameters are free
        self.n_cam_par = int(self.cam_mask.sum())
        col = np.full((self.n_view, 6), -1)
        col[self.cam_mask] = np.arange(self.n_cam_par)
        self.cam_col = col  # (view, 6) column of each camera parameter, -1 when held
        self.cam0 = np.concatenate([rotmat_to_rotvec(R0), t0], axis=1)  # (view, 6) values of the held ones
        self.objects = objects
        self.n_obj = 0 if objects is None else len(objects.d0)
        self.s_obj = s_obj  # (object obs,) pixel scale times weight
        self.obj0 = (
            np.zeros((0, 6)) if objects is None else np.concatenate([rotmat_to_rotvec(objects.Q0), objects.d0], axis=1)
        )
        self.n_par = self.n_cam_par + 3 * self.n_pt + 6 * self.n_obj

    def pack(self, cams: np.ndarray, X: np.ndarray, O: np.ndarray | None = None) -> np.ndarray:
        O = self.obj0 if O is None else O
        return np.concatenate([cams[self.cam_mask], X.ravel(), O.ravel()])

    def unpack(self, x):
        cams = self.cam0.copy()
        cams[self.cam_mask] = x[: self.n_cam_par]
        end = self.n_cam_par + 3 * self.n_pt
        return cams, x[self.n_cam_par : end].reshape(self.n_pt, 3)

    def unpack_objects(self, x) -> np.ndarray:
        """(object, 6) rotation vectors and translations."""
        return x[self.n_cam_par + 3 * self.n_pt :].reshape(self.n_obj, 6)

    def camera_points(self, x):
        cams, X = self.unpack(x)
        R = rotvec_to_rotmat(cams[:, :3])
        Xc = np.einsum("nij,nj->ni", R[self.cam], X[self.pt]) + cams[self.cam, 3:]
        return cams, R, X, Xc

    def _object_points(self, x, cams, R):
        """World and camera coordinates of the objects' observed points: Xw, Xc (obs, 3); and Q's derivative."""
        o = self.objects
        O = self.unpack_objects(x)
        Q, dQ = rotvec_to_rotmat_derivative(O[:, :3])  # (object, 3, 3), (object, k, 3, 3)
        Xw = np.einsum("nij,nj->ni", Q[o.obj], o.P) + O[o.obj, 3:]
        Xc = np.einsum("nij,nj->ni", R[o.cam], Xw) + cams[o.cam, 3:]
        return Xw, Xc, dQ

    def residuals(self, x) -> np.ndarray:
        """(obs + object obs, 2) pixels at the reference diagonal (times the weights)."""
        cams, R, _, Xc = self.camera_points(x)
        r = self.s[:, None] * (Xc[:, :2] / Xc[:, 2:3] - self.xn)
        if self.objects is None:
            return r
        _, Xo, _ = self._object_points(x, cams, R)
        ro = self.s_obj[:, None] * (Xo[:, :2] / Xo[:, 2:3] - self.objects.xn)
        return np.concatenate([r, ro])

    @staticmethod
    def _projection_blocks(Xc, Xw, s, dR, cam):
        """d r / d camera (obs, 2, 6) and d r / d x_cam (obs, 2, 3), scaled by s (obs,)."""
        iz = 1.0 / Xc[:, 2]
        dp = np.zeros((len(cam), 2, 3))  # d (x/z, y/z) / d x_cam, times the pixel scale
        dp[:, 0, 0] = iz
        dp[:, 1, 1] = iz
        dp[:, 0, 2] = -Xc[:, 0] * iz * iz
        dp[:, 1, 2] = -Xc[:, 1] * iz * iz
        dp *= s[:, None, None]
        dRX = np.einsum("nkij,nj->nik", dR[cam], Xw)  # (obs, xyz, k): d x_cam / d rotvec_k
        return np.concatenate([dp @ dRX, dp], axis=2), dp

    def blocks(self, x):
        """Residuals (obs, 2) and the Jacobian blocks of the points' observations: d r / d camera (obs, 2, 6),
        d r / d point (obs, 2, 3)."""
        cams, R, X, Xc = self.camera_points(x)
        dR = rotvec_to_rotmat_derivative(cams[:, :3])[1]  # (view, k, 3, 3)
        J_cam, dp = self._projection_blocks(Xc, X[self.pt], self.s, dR, self.cam)
        J_pt = dp @ R[self.cam]  # (obs, 2, 3)
        r = self.s[:, None] * (Xc[:, :2] / Xc[:, 2:3] - self.xn)
        return r, J_cam, J_pt

    def object_blocks(self, x):
        """The objects' observations: residuals (obs, 2), d r / d camera (obs, 2, 6), d r / d object (obs, 2, 6)."""
        o = self.objects
        cams, X = self.unpack(x)
        R, dR = rotvec_to_rotmat_derivative(cams[:, :3])
        Xw, Xc, dQ = self._object_points(x, cams, R)
        J_cam, dp = self._projection_blocks(Xc, Xw, self.s_obj, dR, o.cam)
        dQP = np.einsum("nkij,nj->nik", dQ[o.obj], o.P)  # (obs, xyz, k): d X / d object rotvec_k
        dX = np.concatenate([dQP, np.broadcast_to(np.eye(3), dQP.shape)], axis=2)  # (obs, 3, 6)
        J_obj = dp @ R[o.cam] @ dX
        r = self.s_obj[:, None] * (Xc[:, :2] / Xc[:, 2:3] - o.xn)
        return r, J_cam, J_obj

    def _triplets(self, J_cam, J_st, cam, col0, index, k, row0):
        """Rows, columns and values of one kind of observation's Jacobian (structure blocks of k columns)."""
        n = len(cam)
        rows2 = row0 + 2 * np.arange(n)[:, None] + np.arange(2)[None, :]  # (obs, 2)
        col_c = self.cam_col[cam]  # (obs, 6)
        rc = np.broadcast_to(rows2[:, :, None], J_cam.shape)
        cc = np.broadcast_to(col_c[:, None, :], J_cam.shape)
        keep = cc >= 0
        cp = col0 + k * index[:, None, None] + np.arange(k)[None, None, :]
        rp = np.broadcast_to(rows2[:, :, None], J_st.shape)
        rows = np.concatenate([rc[keep], rp.ravel()])
        cols = np.concatenate([cc[keep], np.broadcast_to(cp, J_st.shape).ravel()])
        vals = np.concatenate([J_cam[keep], J_st.ravel()])
        return rows, cols, vals

    def jacobian(self, x) -> sp.csr_matrix:
        """The sparse Jacobian (2 obs + 2 object obs, free camera parameters + 3 points + 6 objects), closed form."""
        _, J_cam, J_pt = self.blocks(x)
        n = len(self.cam)
        rows, cols, vals = self._triplets(J_cam, J_pt, self.cam, self.n_cam_par, self.pt, 3, 0)
        n_rows = 2 * n
        if self.objects is not None:
            _, Jo_cam, J_obj = self.object_blocks(x)
            col0 = self.n_cam_par + 3 * self.n_pt
            ro, co, vo = self._triplets(Jo_cam, J_obj, self.objects.cam, col0, self.objects.obj, 6, 2 * n)
            rows, cols, vals = np.concatenate([rows, ro]), np.concatenate([cols, co]), np.concatenate([vals, vo])
            n_rows += 2 * len(self.objects.cam)
        return sp.csr_matrix((vals, (rows, cols)), shape=(n_rows, self.n_par))

    def pattern(self) -> sp.csr_matrix:
        O = self.obj0.copy()
        O[:, 3:] = [0.0, 0.0, 1.0]
        J = self.jacobian(self.pack(self.cam0, np.zeros((self.n_pt, 3)) + [0.0, 0.0, 1.0], O))
        J.data[:] = 1.0
        return J


_LOSSES = {
    # rho(z) and rho'(z) of z = |r|^2 / f^2 (scipy's definitions)
    "linear": (lambda z: z, lambda z: np.ones_like(z)),
    "huber": (lambda z: np.where(z <= 1, z, 2 * np.sqrt(z) - 1), lambda z: np.where(z <= 1, 1.0, 1 / np.sqrt(z))),
    "soft_l1": (lambda z: 2 * (np.sqrt(1 + z) - 1), lambda z: 1 / np.sqrt(1 + z)),
    "cauchy": (np.log1p, lambda z: 1 / (1 + z)),
}


def _schur_lm(prob: _Problem, x0: np.ndarray, loss: str, f_scale: float, max_iter: int, ftol: float):
    """Levenberg-Marquardt with the points eliminated; returns x, cost, iterations, status (1 converged)."""
    rho, drho = _LOSSES[loss]
    f2 = f_scale**2
    n_view, n_pt = prob.n_view, prob.n_pt
    cam, pt = prob.cam, prob.pt
    free = prob.cam_mask.ravel()

    def cost_of(r):
        return 0.5 * f2 * float(rho((r * r).sum(axis=1) / f2).sum())

    x = x0.copy()
    r, J_c, J_p = prob.blocks(x)
    cost = cost_of(r)
    lam, status, it = 1e-3, 0, 0
    eye6, eye3 = np.eye(6), np.eye(3)
    for it in range(1, max_iter + 1):
        w = drho((r * r).sum(axis=1) / f2)  # IRLS weights per observation
        a0, a1 = J_c[:, 0] * w[:, None], J_c[:, 1] * w[:, None]  # weighted rows (obs, 6)
        b0, b1 = J_p[:, 0] * w[:, None], J_p[:, 1] * w[:, None]  # (obs, 3)
        # J^T W J blocks as sums of the two rows' outer products (faster than batched 2-deep matmuls)
        U = _sum_by(cam, a0[:, :, None] * J_c[:, 0, None, :] + a1[:, :, None] * J_c[:, 1, None, :], n_view)
        V = _sum_by(pt, b0[:, :, None] * J_p[:, 0, None, :] + b1[:, :, None] * J_p[:, 1, None, :], n_pt)
        gc = _sum_by(cam, a0 * r[:, :1] + a1 * r[:, 1:], n_view)  # (view, 6)
        gp = _sum_by(pt, b0 * r[:, :1] + b1 * r[:, 1:], n_pt)  # (pt, 3)
        Wo = a0[:, :, None] * J_p[:, 0, None, :] + a1[:, :, None] * J_p[:, 1, None, :]  # (obs, 6, 3)
        Wp = _sum_by(pt * n_view + cam, Wo, n_pt * n_view).reshape(n_pt, n_view, 6, 3)
        Wf = Wp.transpose(1, 2, 0, 3).reshape(6 * n_view, 3 * n_pt)  # (6 view, 3 pt)
        while True:
            Ud = U + lam * np.einsum("vii->vi", U)[:, :, None] * eye6
            Vd = V + lam * np.einsum("pii->pi", V)[:, :, None] * eye3 + 1e-12 * eye3
            Vinv = np.linalg.inv(Vd)
            Y = Wp @ Vinv[:, None]  # W V^-1 (pt, view, 6, 3)
            Yf = Y.transpose(1, 2, 0, 3).reshape(6 * n_view, 3 * n_pt)
            S = _block_diag(Ud) - Yf @ Wf.T
            b = -gc.ravel() + Yf @ gp.ravel()
            dc = np.zeros(6 * n_view)
            Sf = S[np.ix_(free, free)]
            try:
                dc[free] = np.linalg.solve(Sf, b[free])
            except np.linalg.LinAlgError:
                dc[free] = np.linalg.lstsq(Sf, b[free], rcond=None)[0]
            dp = -(Vinv @ (gp + (Wf.T @ dc).reshape(n_pt, 3))[:, :, None])[..., 0]
            x_new = np.concatenate([dc[free], dp.ravel()]) + x
            r_new = prob.residuals(x_new)
            new_cost = cost_of(r_new) if np.all(np.isfinite(r_new)) else np.inf
            if new_cost < cost:
                break
            lam *= 10.0
            if lam > 1e10:
                return x, cost, it, 2  # no step lowers the cost: at a minimum to numerical precision
        x = x_new
        rel = (cost - new_cost) / max(cost, 1e-300)
        cost = new_cost
        lam = max(lam / 10.0, 1e-9)
        r, J_c, J_p = prob.blocks(x)
        if rel < ftol:
            status = 1
            break
    return x, cost, it, status


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """out[i] = sum of values[o] over the o with index[o] == i; values (obs, ...) -> (n, ...)."""
    m = int(np.prod(values.shape[1:], dtype=np.int64))
    flat = (index[:, None] * m + np.arange(m)[None]).ravel()
    return np.bincount(flat, weights=values.reshape(-1), minlength=n * m).reshape((n,) + values.shape[1:])


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    n, k, _ = blocks.shape
    out = np.zeros((n * k, n * k))
    for v in range(n):
        out[v * k : (v + 1) * k, v * k : (v + 1) * k] = blocks[v]
    return out


def gauge_mask(t0: np.ndarray, fixed: tuple[int, ...], scale_camera: int | None) -> np.ndarray:
    """(view, 6) free camera parameters: none of the `fixed` cameras, and not the largest translation component of
    `scale_camera` (which holds the unit)."""
    mask = np.ones((len(t0), 6), bool)
    mask[list(fixed)] = False
    if scale_camera is not None:
        mask[scale_camera, 3 + int(np.argmax(np.abs(t0[scale_camera])))] = False
    return mask


def bundle_adjust(
    R0: np.ndarray,
    t0: np.ndarray,
    X0: np.ndarray,
    cam: np.ndarray,
    pt: np.ndarray,
    xn: np.ndarray,
    scale: np.ndarray,
    fixed: tuple[int, ...] = (0,),
    scale_camera: int | None = None,
    loss: str = "soft_l1",
    f_scale: float = 3.0,
    max_nfev: int = 60,
    method: Literal["analytic", "schur", "sparsity", "dense"] = "analytic",
    ftol: float = 1e-8,
    objects: RigidObjects | None = None,
    weight: float | np.ndarray = 1.0,
) -> BundleResult:
    """Refine camera poses and points by robust least squares on the reprojection error.

    Args:
        R0, t0: (view, 3, 3), (view, 3) initial poses. X0: (point, 3) initial points (each observed at least twice).
        cam, pt: (obs,) int camera and point of each observation. xn: (obs, 2) normalized observations.
        scale: (view,) pixels per normalized unit of each camera (focal / diagonal scale).
        fixed: cameras whose pose is held. scale_camera: the camera one of whose translation components is held
            (the unit); None leaves the scale free.
        loss, f_scale: the robust loss (linear, huber, soft_l1, cauchy) and its scale (pixels).
        max_nfev: iterations (schur) or function evaluations (least_squares).
        method: see the module docstring.
        objects: rigid objects seen by the cameras (their poses are refined too; `BundleResult.Q`, `.d`).
        weight: scalar or (obs,): multiplies the points' residuals.
    """
    cam = np.asarray(cam, np.int64)
    pt = np.asarray(pt, np.int64)
    R0, t0, X0 = (np.asarray(a, np.float64) for a in (R0, t0, X0))
    X0 = X0.reshape(-1, 3)
    scale = np.asarray(scale, np.float64)
    w_pt = np.broadcast_to(np.asarray(weight, np.float64), cam.shape)
    s_obs = scale[cam] * w_pt
    s_obj = w_obj = None
    if objects is not None:
        objects = RigidObjects(
            *(np.asarray(a, np.float64) for a in (objects.Q0, objects.d0)),
            np.asarray(objects.cam, np.int64),
            np.asarray(objects.obj, np.int64),
            np.asarray(objects.P, np.float64),
            np.asarray(objects.xn, np.float64),
            objects.weight,
        )
        w_obj = np.broadcast_to(np.asarray(objects.weight, np.float64), objects.cam.shape)
        s_obj = scale[objects.cam] * w_obj
    prob = _Problem(
        cam, pt, np.asarray(xn, np.float64), s_obs, R0, t0, X0, gauge_mask(t0, fixed, scale_camera), objects, s_obj
    )
    x0 = prob.pack(prob.cam0, X0)
    start = time.perf_counter()
    if method == "schur" and objects is not None:
        raise ValueError("method schur: points only; use analytic (or sparsity, dense) with rigid objects")
    if method == "schur":
        x, cost, nfev, status = _schur_lm(prob, x0, loss, f_scale, max_nfev, ftol)
    else:
        kw = {"loss": loss, "f_scale": f_scale, "max_nfev": max_nfev, "ftol": ftol, "xtol": 1e-10, "method": "trf"}

        def fun(x):
            return prob.residuals(x).ravel()

        if method == "analytic":
            res = least_squares(fun, x0, jac=prob.jacobian, x_scale="jac", tr_solver="lsmr", **kw)
        elif method == "sparsity":
            res = least_squares(fun, x0, jac_sparsity=prob.pattern(), x_scale="jac", tr_solver="lsmr", **kw)
        elif method == "dense":
            res = least_squares(fun, x0, x_scale="jac", tr_solver="exact", **kw)
        else:
            raise ValueError(f"method: expected schur, analytic, sparsity or dense, got {method!r}")
        x, cost, nfev, status = res.x, float(res.cost), int(res.nfev), int(res.status)
    seconds = time.perf_counter() - start
    cams, X = prob.unpack(x)
    r_all = np.linalg.norm(prob.residuals(x), axis=1)
    resid = r_all[: len(cam)] / np.where(w_pt > 0, w_pt, 1.0)
    R, t = rotvec_to_rotmat(cams[:, :3]), cams[:, 3:].copy()
    if objects is None:
        return BundleResult(R, t, X.copy(), resid, cost, nfev, seconds, status)
    O = prob.unpack_objects(x)
    r_obj = r_all[len(cam) :] / np.where(w_obj > 0, w_obj, 1.0)
    return BundleResult(
        R, t, X.copy(), resid, cost, nfev, seconds, status, rotvec_to_rotmat(O[:, :3]), O[:, 3:].copy(), r_obj
    )


__all__ = ["BundleResult", "RigidObjects", "bundle_adjust", "gauge_mask"]
