"""Per-frame fitting of a body model to 3D keypoints and a point cloud (paper §4).

``E = E_keypoints + E_icp + E_seam + E_prior``, every term a sum of squared residuals measured in standard
deviations (a residual of 1 is one sigma), minimised with `tasks.solver.levenberg_marquardt` on the analytic
Jacobians of `tasks.lbs`:

- keypoints: ``sqrt(c_k) * w_k * (J_k V - y_k) / sigma_group`` for the detections present, with robust Cauchy
  weights ``w_k = 1 / sqrt(1 + (d_k / s)^2)`` (iteratively reweighted between solves, `robust_scale` s metres);
- icp: point-to-plane ``n_i^T (v_j - x_i) / sigma_icp`` for model vertex j and its closest cloud point i, found
  with a KD-tree once per solve, kept when within `max_distance` and when the normals agree within
  `max_normal_angle_deg`; hand and face vertices are masked out (paper footnote);
- seam: the last two rings of each grafted part held to their barycentric correspondences on the body's rest
  surface, ``(v_seam - sum_b bary_b v_b - offset_mean) / sigma_seam`` at rest pose, where ``offset_mean`` is
  that difference at mean identity (zero on ring 0; ring 1 sits a few mm inside the replaced body surface);
- prior: standard normal on identity and expression coefficients, zero-mean normal on body and hand joint
  angles (per-joint variance `sigma_*_pose` radians), hand bone scales near 1 (`sigma_hand_scale`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from tasks import lbs
from tasks.body_model import BodyModel
from tasks.render import vertex_normals
from tasks.rotations import rotmat_to_rotvec
from tasks.solver import LMSettings, levenberg_marquardt

TERMS = ("keypoints", "icp", "seam", "prior")
TORSO_KEYPOINTS = ("body25.RShoulder", "body25.LShoulder", "body25.RHip", "body25.LHip")


@dataclasses.dataclass(frozen=True)
class Weights:
    """Sigmas (metres / radians / unitless) of each term; a sigma of inf switches a term off."""

    sigma_body: float = 0.02
    sigma_hand: float = 0.01
    sigma_face: float = 0.006
    robust_scale: float = 0.05
    sigma_icp: float = 0.01
    sigma_seam: float = 0.01
    sigma_identity: float = 1.0
    sigma_expression: float = 1.0
    sigma_body_pose: float = 1.0
    sigma_hand_pose: float = 1.0
    sigma_hand_scale: float = 0.05


@dataclasses.dataclass(frozen=True, eq=False)
class FitModel:
    """A model prepared for fitting: which keypoint rows map to which targets, ICP vertices, seams."""

    model: BodyModel
    keypoint_target_index: np.ndarray
    """(K_model,) int64: row of the target keypoint array each model keypoint is compared with."""
    keypoint_group: np.ndarray
    """(K_model,) int8: 0 body, 1 hand, 2 face (sigma group of each model keypoint)."""
    icp_vertices: np.ndarray
    """(M,) int64 output vertices used by the ICP term."""
    icp_plan: lbs.MapPlan
    seam_rows: sp.csr_array | None = None
    """(S, V) CSR on internal rest vertices: seam vertex minus its body correspondence; None without seams."""
    seam_rest: np.ndarray | None = None
    """(S, 3) the same differences at mean identity: the seam term keeps them (ring 1 lies off the body surface
    by construction, so driving them to zero would fight the shape)."""

    @staticmethod
    def build(model: BodyModel, target_names: tuple[str, ...], target_group: np.ndarray,
              icp_mask: np.ndarray | None = None, seam_map: sp.csr_array | None = None,
              max_icp_vertices: int = 3000) -> FitModel:  # fmt: skip
        """Match the model's keypoints to target names; choose an evenly spread ICP vertex subset."""
        index = {n: i for i, n in enumerate(target_names)}
        names = [str(n) for n in model.keypoint_names]
        unknown = [n for n in names if n not in index]
        if unknown:
            raise ValueError(f"model {model.name!r}: keypoints {unknown[:5]} are not in the target layout")
        tgt = np.asarray([index[n] for n in names], dtype=np.int64)
        mask = np.ones(model.num_verts_out, bool) if icp_mask is None else np.asarray(icp_mask, bool)
        ids = np.flatnonzero(mask)
        if ids.size > max_icp_vertices:
            ids = ids[np.linspace(0, ids.size - 1, max_icp_vertices).round().astype(np.int64)]
        n_ext = model.num_verts_out + model.num_joints
        select = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n_ext))
        seam_rows, seam_rest = None, None
        if seam_map is not None and seam_map.shape[0]:
            seam_rows = sp.csr_array(seam_map[:, : model.num_verts])
            seam_rest = seam_rows @ model.verts_template  # (S, 3) offsets at mean identity
        return FitModel(model, tgt, np.asarray(target_group)[tgt].astype(np.int8), ids,
                        lbs.make_map_plan(model, select, "output"), seam_rows, seam_rest)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class FitResult:
    params: np.ndarray
    """(P,) float64."""
    verts: np.ndarray
    """(V_out, 3) posed vertices, metres."""
    keypoints: np.ndarray
    """(K_target, 3) model keypoints in the target layout (NaN where the model has none)."""
    costs: np.ndarray
    """(4,) final cost of each term in TERMS (sum of squared residuals in sigmas)."""
    iterations: int
    icp_matches: int


class FitError(ValueError):
    """The frame cannot be fitted (e.g. too few keypoints)."""


# ------------------------------------------------------------------------------------------------ terms
def _prior_layout(model: BodyModel, w: Weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices, 1/sigma and mean of every parameter with a prior (P_prior,)."""
    idx, inv, mean = [], [], []
    sigmas = {
        "body_identity": (w.sigma_identity, 0.0), "face_identity": (w.sigma_identity, 0.0),
        "face_expression": (w.sigma_expression, 0.0), "body_pose": (w.sigma_body_pose, 0.0),
        "hand_left_pose": (w.sigma_hand_pose, 0.0), "hand_right_pose": (w.sigma_hand_pose, 0.0),
        "hand_left_scale": (w.sigma_hand_scale, 1.0), "hand_right_scale": (w.sigma_hand_scale, 1.0),
    }  # fmt: skip
    for name, sl in model.param_slices.items():
        if name in sigmas and sl.stop > sl.start:
            s, m = sigmas[name]
            idx.append(np.arange(sl.start, sl.stop))
            inv.append(np.full(sl.stop - sl.start, 1.0 / s))
            mean.append(np.full(sl.stop - sl.start, m))
    if not idx:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return np.concatenate(idx), np.concatenate(inv), np.concatenate(mean)


@dataclasses.dataclass
class _Problem:
    fm: FitModel
    weights: Weights
    targets: np.ndarray  # (K_model, 3)
    keypoint_scale: np.ndarray  # (K_model,) sqrt(conf) * robust / sigma, 0 = unused
    icp_points: np.ndarray | None = None  # (M', 3) matched cloud points
    icp_normals: np.ndarray | None = None
    icp_rows: np.ndarray | None = None  # (M',) rows into fm.icp_vertices
    use_seam: bool = True
    use_prior: bool = True

    def __post_init__(self):
        self.prior_idx, self.prior_inv, self.prior_mean = _prior_layout(self.fm.model, self.weights)
        self.kp_rows = np.flatnonzero(self.keypoint_scale > 0)

    def residuals(self, x: np.ndarray, want_jac: bool, split: bool = False):
        model = self.fm.model
        out = lbs.forward(model, x)
        res, jacs, parts = [], [], {}
        # keypoints: (K', 3)
        rows = self.kp_rows
        kp_scale = self.keypoint_scale[rows, None]
        r = (out.keypoints[rows] - self.targets[rows]) * kp_scale
        res.append(r.ravel())
        parts["keypoints"] = r.ravel()
        if want_jac:
            jk = lbs.keypoint_jacobian(model, out)[rows] * kp_scale[:, :, None]  # (K', 3, P)
            jacs.append(jk.reshape(-1, model.num_params))
        # icp: (M',)
        if self.icp_rows is not None and self.icp_rows.size:
            v = out.verts[self.fm.icp_vertices[self.icp_rows]]
            r = np.einsum("ma,ma->m", self.icp_normals, v - self.icp_points) / self.weights.sigma_icp
            res.append(r)
            parts["icp"] = r
            if want_jac:
                jv = lbs.map_jacobian(model, out, self.fm.icp_plan, sparse=True)  # (3M, P) CSR
                m = self.icp_rows
                n = self.icp_normals / self.weights.sigma_icp
                proj = sp.csr_array((n.ravel(), (np.repeat(np.arange(m.size), 3), (3 * m[:, None] + np.arange(3)).ravel())),
                                    shape=(m.size, jv.shape[0]))  # fmt: skip
                jacs.append((proj @ jv).toarray())
        # seam at rest pose: linear in identity/expression
        if self.use_seam and self.fm.seam_rows is not None:
            r, jseam = self._seam(out, want_jac)
            res.append(r)
            parts["seam"] = r
            if want_jac:
                jacs.append(jseam)
        if self.use_prior and self.prior_idx.size:
            r = (x[self.prior_idx] - self.prior_mean) * self.prior_inv
            res.append(r)
            parts["prior"] = r
            if want_jac:
                jp = np.zeros((self.prior_idx.size, model.num_params))
                jp[np.arange(self.prior_idx.size), self.prior_idx] = self.prior_inv
                jacs.append(jp)
        r_all = np.concatenate(res)
        if split:
            return out, parts
        return r_all, (np.concatenate(jacs, axis=0) if want_jac else None)

    def _seam(self, out: lbs.LbsOutput, want_jac: bool):
        model = self.fm.model
        s = self.fm.seam_rows
        r = (s @ out.verts_rest - self.fm.seam_rest).ravel() / self.weights.sigma_seam  # (S*3,)
        if not want_jac:
            return r, None
        jac = np.zeros((r.size, model.num_params))
        ps = model.param_slices
        for block, basis, cols in (
            ("body_identity", model.shapedirs, slice(0, model.num_body_identity)),
            ("face_identity", model.shapedirs, slice(model.num_body_identity, model.num_identity)),
            ("face_expression", model.exprdirs, slice(0, model.num_expression)),
        ):
            sl = ps[block]
            if sl.stop == sl.start:
                continue
            b = basis[:, :, cols].reshape(model.num_verts, -1)  # (V, 3*k) with index 3*... per xyz
            k = cols.stop - cols.start
            d = (s @ b).reshape(-1, 3, k)  # (S, 3, k)
            jac[:, sl] = d.reshape(-1, k) / self.weights.sigma_seam
        return r, jac


# ------------------------------------------------------------------------------------------------ fitting
def _keypoint_scale(fm: FitModel, targets_xyz: np.ndarray, conf: np.ndarray, w: Weights,
                    only: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    sig = np.array([w.sigma_body, w.sigma_hand, w.sigma_face])[fm.keypoint_group]
    ok = np.isfinite(targets_xyz).all(axis=1) & (conf > 0)
    if only is not None:
        ok &= only
    scale = np.where(ok, np.sqrt(np.clip(conf, 0, 1)) / sig, 0.0)
    return np.where(np.isfinite(sig), scale, 0.0)


def torso_initialisation(fm: FitModel, targets: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """Closed-form global rotation and translation from the four torso keypoints (Kabsch on >= 3 points).

    Args:
        targets: (K_target, 4) target keypoints xyz (metres) + confidence in the layout `names`.
    Returns (P,) params: default pose/identity with the root aligned.
    """
    model = fm.model
    x = model.default_params()
    out = lbs.forward(model, x)
    model_names = [str(n) for n in model.keypoint_names]
    src, dst = [], []
    for n in TORSO_KEYPOINTS:
        if n in model_names and n in names:
            y = targets[names.index(n)]
            if np.isfinite(y[:3]).all() and y[3] > 0:
                src.append(out.keypoints[model_names.index(n)])
                dst.append(y[:3])
    if len(src) < 3:
        raise FitError(f"torso phase needs at least 3 of the 4 torso keypoints (shoulders, hips); found {len(src)}")
    src, dst = np.asarray(src), np.asarray(dst)
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((dst - cd).T @ (src - cs))
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, 1.0, d]) @ vt  # dst ≈ rot @ src + (cd - rot @ cs)
    j0 = out.joints[0]
    ps = model.param_slices
    x[ps["global_rotation"]] = rotmat_to_rotvec(rot)
    # root rotation acts about the root joint: x = rot (p - J0) + J0 + trans
    x[ps["translation"]] = cd - rot @ cs + rot @ j0 - j0
    return x


def fit_frame(fm: FitModel, targets: np.ndarray, target_names: tuple[str, ...], x0: np.ndarray | None,
              weights: Weights, settings: LMSettings, *, free_blocks: tuple[str, ...] | None = None,
              torso_only: bool = False, groups: tuple[int, ...] | None = None, irls_rounds: int = 2, cloud: tuple[np.ndarray, np.ndarray] | None = None,
              icp_max_distance: float = 0.05, icp_max_normal_angle_deg: float = 45.0,
              use_prior: bool = True) -> FitResult:  # fmt: skip
    """One fitting phase.

    Args:
        targets: (K_target, 4) keypoints xyz (metres, world) + confidence; NaN xyz = missing.
        x0: (P,) start, or None for the closed-form torso initialisation.
        free_blocks: parameter blocks that move (None = all).
        torso_only: use only the four torso keypoints.
        groups: keypoint groups used (0 body, 1 hands, 2 face); None = all.
        irls_rounds: solves; the first is plain least squares, later ones use Cauchy weights from the previous.
        cloud: (points (N, 3) metres, normals (N, 3)) for the ICP term, or None.
    """
    model = fm.model
    tgt = np.asarray(targets, dtype=np.float64)[fm.keypoint_target_index]  # (K_model, 4)
    if x0 is None:
        x0 = torso_initialisation(fm, np.asarray(targets, dtype=np.float64), target_names)
    only = None if groups is None else np.isin(fm.keypoint_group, groups)
    if torso_only:
        names = [str(n) for n in model.keypoint_names]
        only = np.asarray([n in TORSO_KEYPOINTS for n in names]) & (True if only is None else only)
    free = None
    if free_blocks is not None:
        free = np.zeros(model.num_params, bool)
        for b in free_blocks:
            free[model.param_slices[b]] = True
    base = _keypoint_scale(fm, tgt[:, :3], tgt[:, 3], weights, only)
    if not (base > 0).any():
        raise FitError("no keypoint target available for this phase")
    x = np.asarray(x0, dtype=np.float64).copy()
    iterations = 0
    matches = 0
    rounds = max(1, irls_rounds)
    for round_ in range(rounds):
        out = lbs.forward(model, x)
        d = np.linalg.norm(out.keypoints - tgt[:, :3], axis=1)
        robust = 1.0 / np.sqrt(1.0 + (np.nan_to_num(d, nan=0.0) / weights.robust_scale) ** 2)
        if round_ == 0 and rounds > 1:
            robust = np.ones_like(robust)  # far from the solution every residual looks like an outlier
        problem = _Problem(fm, weights, np.nan_to_num(tgt[:, :3]), base * robust, use_prior=use_prior)
        if cloud is not None:
            rows, pts, nrm = icp_correspondences(out.verts[fm.icp_vertices], vertex_normals(out.verts, model.faces)[fm.icp_vertices],
                                                 cloud[0], cloud[1], icp_max_distance, icp_max_normal_angle_deg)  # fmt: skip
            problem.icp_rows, problem.icp_points, problem.icp_normals = rows, pts, nrm
            matches = int(rows.size)
        res = levenberg_marquardt(problem.residuals, x, settings, free)
        x = res.x
        iterations += res.iterations
    out, parts = problem.residuals(x, False, split=True)
    costs = np.array([float(parts[t] @ parts[t]) if t in parts else 0.0 for t in TERMS])
    kp = np.full((len(target_names), 3), np.nan)
    kp[fm.keypoint_target_index] = out.keypoints
    return FitResult(x, out.verts, kp, costs, iterations, matches)


def icp_correspondences(verts: np.ndarray, vert_normals: np.ndarray, points: np.ndarray, normals: np.ndarray,
                        max_distance: float, max_normal_angle_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Closest cloud point of each model vertex, kept under the distance and normal-angle thresholds.

    Args:
        verts, vert_normals: (M, 3) model vertices (metres) and unit normals.
        points, normals: (N, 3) cloud points (metres) and unit normals.
    Returns (rows (M',) into verts, matched points (M', 3), their normals (M', 3)).
    """
    if points.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    dist, idx = cKDTree(points).query(verts, k=1, distance_upper_bound=max_distance)
    ok = np.isfinite(dist)
    idx_ok = np.where(ok, idx, 0)
    cos = np.einsum("ma,ma->m", vert_normals, normals[idx_ok])
    ok &= cos >= np.cos(np.deg2rad(max_normal_angle_deg))
    rows = np.flatnonzero(ok)
    return rows, points[idx_ok[rows]], normals[idx_ok[rows]]
