"""Per-frame fitting of a body model to 3D keypoints and a point cloud (paper §4).

``E = E_keypoints + E_icp + E_seam + E_prior``, every term a sum of squared residuals measured in standard
deviations (a residual of 1 is one sigma), minimised with `tasks.capture.solver.levenberg_marquardt` on the analytic
Jacobians of `tasks.models.lbs`:

- keypoints: ``sqrt(c_k) * w_k * (J_k V - y_k) / sigma_group`` for the detections present, with robust Cauchy
  weights ``w_k = 1 / sqrt(1 + (d_k / s)^2)`` (iteratively reweighted between solves, `robust_scale` s metres);
- icp: point-to-plane ``n_i^T (v_j - x_i) / sigma_icp`` for model vertex j and its closest cloud point i, found
  with a KD-tree once per solve, kept when within `max_distance` and when the normals agree within
  `max_normal_angle_deg`; hand and face vertices are masked out (paper footnote); a vertex inside the cloud
  (``n_i^T (v_j - x_i) < 0``, under clothing) counts `icp_inside_weight` times;
- keypoints2d (optional, `tasks.capture.reprojection`): ``sqrt(c) w (pi_c(J_k V) - uv) / sigma_px`` for 2D detections
  of keypoints that have no 3D target (a face one camera sees from the front), Cauchy-reweighted between solves in
  pixels; its cost is reported in the ``keypoints`` entry of the costs;
- silhouette (optional, `tasks.capture.silhouette`): the signed distance (image pixels) of each contour-generator
  vertex's projection to the person mask's contour in every view, ``w D_c(pi_c(v_j)) / sigma_px``, pairs and
  Cauchy weights fixed per solve; its cost is reported in the ``icp`` entry of the costs (the surface terms);
- vertices (optional): point-to-point ``sqrt(c) * w (v_j - p_j) / sigma_vertex`` to 3D targets for a subset of
  output vertices (e.g. vertices propagated by optical flow from the neighbouring frames, paper §5.4), each vertex
  with up to a few candidate positions, Cauchy-reweighted like the keypoints;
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
from totalcapture.schemas.config import FitIcpConfig, FitKeypointsConfig, FitTorsoConfig, FitWeightsConfig
from totalcapture.schemas.keypoints import FACE_CONTOUR_NAMES
from totalcapture.tasks.capture.limb_start import limb_start
from totalcapture.tasks.capture.reprojection import KeypointViews
from totalcapture.tasks.capture.silhouette import SilhouetteTargets
from totalcapture.tasks.capture.solver import LMSettings, NormalEquations, levenberg_marquardt
from totalcapture.tasks.geometry.mesh import match_to_cloud, vertex_normals
from totalcapture.tasks.geometry.rotations import (
    procrustes,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    rotvec_to_rotmat_derivative,
)
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import BodyModel

TERMS = ("keypoints", "icp", "seam", "prior", "vertices")
IDENTITY_BLOCKS = ("body_identity", "face_identity", "hand_left_scale", "hand_right_scale")
"""Parameter blocks that describe the person rather than the frame (shape, face identity, hand bone scales; the
part alignments Γ of the paper follow from them)."""
TORSO_KEYPOINTS = ("body25.RShoulder", "body25.LShoulder", "body25.RHip", "body25.LHip")


@dataclasses.dataclass(frozen=True)
class FitPhase:
    """What one fitting phase solves: term weights, solver settings and the phase's options (built from the fit
    stage's config by `torso`, `keypoints` or `icp`)."""

    weights: FitWeightsConfig = FitWeightsConfig()
    """Sigmas of the terms (metres / radians / unitless); a sigma of inf switches a term off."""
    settings: LMSettings = LMSettings()
    free_blocks: tuple[str, ...] | None = None
    """Parameter blocks that move (None = all)."""
    torso_only: bool = False
    """Use only the four torso keypoints."""
    groups: tuple[int, ...] | None = None
    """Keypoint groups used (0 body, 1 hands, 2 face); None = all."""
    irls_rounds: int = 2
    """Solves; the first is plain least squares, later ones use Cauchy weights from the previous."""
    icp_max_distance: float = 0.05
    """ICP correspondences farther than this (metres) are dropped."""
    icp_max_normal_angle_deg: float = 45.0
    """ICP correspondences whose normals differ by more than this are dropped."""
    use_prior: bool = True
    fixed_blocks: tuple[str, ...] = ()
    """Parameter blocks held at their start values (e.g. `IDENTITY_BLOCKS` under a sequence identity)."""
    limb_start: bool = False
    """Turn the limbs towards their keypoints in closed form before solving (`tasks.capture.limb_start`)."""

    def with_fixed(self, blocks: tuple[str, ...]) -> FitPhase:
        return dataclasses.replace(self, fixed_blocks=tuple(blocks))

    @staticmethod
    def _settings(config) -> LMSettings:
        return LMSettings(max_iterations=config.max_iterations, ftol=config.ftol, model_stop=True)

    @classmethod
    def torso(cls, config: FitTorsoConfig) -> FitPhase:
        """Phase 1: global rotation and translation to the shoulders and hips, one plain solve."""
        return cls(
            config.weights,
            cls._settings(config),
            free_blocks=("translation", "global_rotation"),
            torso_only=True,
            irls_rounds=1,
        )

    @classmethod
    def keypoints(cls, config: FitKeypointsConfig) -> FitPhase:
        """Phase 2: every keypoint, every parameter, `robust_rounds` solves, from the limbs turned towards their
        keypoints (`config.limb_start`)."""
        return cls(
            config.weights, cls._settings(config), irls_rounds=config.robust_rounds, limb_start=config.limb_start
        )

    @classmethod
    def icp(cls, config: FitIcpConfig) -> FitPhase:
        """Phase 3: keypoints + point-to-plane ICP, one solve with fresh correspondences."""
        return cls(
            config.weights,
            cls._settings(config),
            irls_rounds=1,
            icp_max_distance=config.max_distance,
            icp_max_normal_angle_deg=config.max_normal_angle_deg,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class FitModel:
    """A model prepared for fitting: which keypoint rows map to which targets, ICP vertices, seams."""

    model: BodyModel
    keypoint_target_index: np.ndarray
    """(K_model,) int64: row of the target keypoint array each model keypoint is compared with."""
    keypoint_group: np.ndarray
    """(K_model,) int8: 0 body, 1 hand, 2 face (sigma group of each model keypoint)."""
    keypoint_contour: np.ndarray
    """(K_model,) bool: the model keypoint is compared with a face jaw-line (contour) target (Jaw0..Jaw16)."""
    icp_vertices: np.ndarray
    """(M,) int64 output vertices used by the ICP term."""
    icp_plan: lbs.MapPlan
    seam_rows: sp.csr_array | None = None
    """(S, V) CSR on internal rest vertices: seam vertex minus its body correspondence; None without seams."""
    seam_rest: np.ndarray | None = None
    """(S, 3) the same differences at mean identity: the seam term keeps them (ring 1 lies off the body surface
    by construction, so driving them to zero would fight the shape)."""
    seam_cols: np.ndarray | None = None
    """(C,) parameter columns the seam depends on (identity and expression coefficients)."""
    seam_jac: np.ndarray | None = None
    """(3S, C) the seam differences minus `seam_rest` are linear in those coefficients, ``seam_jac @ x[seam_cols]``
    (metres; zero at mean identity), so the seam term needs no model evaluation."""
    seam_jtj: np.ndarray | None = None
    """(C, C) ``seam_jac^T seam_jac``, constant."""
    icp_cols: np.ndarray | None = None
    """(C',) parameter columns of the structural pattern of the ICP vertex Jacobian (the others are zero)."""
    rigid_root: bool = False
    """The root's local linear part is the plain Rodrigues rotation of `global_rotation`, so a phase that moves
    only translation and global rotation is a rigid motion of precomputed keypoints (see `fit_frame`)."""
    keypoint_row_sum: np.ndarray | None = None
    """(K_model,) row sums of the keypoint regressor (how much of a rigid translation a keypoint follows)."""
    keypoint_blocks: tuple = ()
    """((keypoint rows (n,), parameter columns (C,)), ...): keypoints grouped by the parameter blocks their
    Jacobian touches (body, each hand, face), with the union of their structural columns; J^T J is summed per
    group on those columns only."""
    keypoint_basis: np.ndarray | None = None
    """(U_v, 3, C_rest) identity + expression basis of the internal vertices the keypoint regressor uses
    (`lbs.keypoint_plan(model).vert_used`), on the columns `keypoint_basis_cols`: keypoints without the mesh."""
    keypoint_basis_cols: np.ndarray | None = None
    report_regressor: sp.csr_array | None = None
    """(K_model, V_out + J) the keypoints a fit reports (`FitResult.keypoints`) where they differ from the ones it
    matches to the detections (an Adam's detection targets for the built-in detector: `Adam.fitting_model`);
    None: the model's keypoint regressor."""

    def reported_keypoints(self, out: lbs.LbsOutput) -> np.ndarray:
        """(K_model, 3) the keypoints a fit reports at the posed model `out`."""
        if self.report_regressor is None:
            return out.keypoints
        return self.report_regressor @ np.concatenate([out.verts, out.joints], axis=0)

    @staticmethod
    def build(
        model: BodyModel,
        target_names: tuple[str, ...],
        target_group: np.ndarray,
        icp_mask: np.ndarray | None = None,
        seam_map: sp.csr_array | None = None,
        max_icp_vertices: int = 3000,
        report_regressor: sp.csr_array | None = None,
    ) -> FitModel:
        """Match the model's keypoints to target names; choose an evenly spread ICP vertex subset; `report_regressor`
        (same shape as the model's keypoint regressor) the keypoints the fits report, None: the model's own."""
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
        plan = vertex_map_plan(model, ids)
        seam = {}
        if seam_map is not None and seam_map.shape[0]:
            seam_rows = sp.csr_array(seam_map[:, : model.num_verts])
            seam_rest = seam_rows @ model.verts_template  # (S, 3) offsets at mean identity
            cols, jac = _seam_linear(model, seam_rows)
            seam = dict(seam_rows=seam_rows, seam_rest=seam_rest, seam_cols=cols, seam_jac=jac, seam_jtj=jac.T @ jac)
        x = model.default_params()
        out = lbs.forward(model, x)
        icp_cols = np.unique(lbs.map_jacobian(model, out, plan, sparse=True).indices).astype(np.int64)
        r_test = np.array([0.3, -1.2, 2.0])
        x[model.param_slices["global_rotation"]] = r_test
        rigid = bool(np.allclose(lbs.local_linear_parts(model, x)[0][0], rotvec_to_rotmat(r_test), atol=1e-12))
        row_sum = np.asarray(model.keypoint_regressor.sum(axis=1)).ravel()
        kplan = lbs.keypoint_plan(model)
        ps = model.param_slices
        basis_cols = np.concatenate(
            [np.arange(ps[b].start, ps[b].stop) for b in ("body_identity", "face_identity")]
            + [np.arange(ps["face_expression"].start, ps["face_expression"].stop)]
        )
        basis = np.concatenate([model.shapedirs[kplan.vert_used], model.exprdirs[kplan.vert_used]], axis=2)
        contour = np.asarray([n in FACE_CONTOUR_NAMES for n in names], dtype=bool)
        return FitModel(
            model,
            tgt,
            np.asarray(target_group)[tgt].astype(np.int8),
            contour,
            ids,
            plan,
            **seam,
            icp_cols=icp_cols,
            rigid_root=rigid,
            keypoint_row_sum=row_sum,
            keypoint_blocks=_keypoint_blocks(model, out, kplan),
            keypoint_basis=basis,
            keypoint_basis_cols=basis_cols,
            report_regressor=None if report_regressor is None else sp.csr_array(report_regressor),
        )


def _keypoint_blocks(model: BodyModel, out: lbs.LbsOutput, plan: lbs.MapPlan) -> tuple:
    """Keypoints grouped by the set of parameter blocks their (structural) Jacobian touches."""
    jac = lbs.map_jacobian(model, out, plan, sparse=True)  # (3K, P) CSR, structural pattern
    block_of = np.empty(model.num_params, np.int64)
    for i, sl in enumerate(model.param_slices.values()):
        block_of[sl] = i
    keys: dict[tuple, list[int]] = {}
    cols_of = []
    for k in range(model.num_keypoints):
        cols = np.unique(jac.indices[jac.indptr[3 * k] : jac.indptr[3 * k + 3]])
        cols_of.append(cols)
        keys.setdefault(tuple(np.unique(block_of[cols])), []).append(k)
    return tuple(
        (np.asarray(ks, np.int64), np.unique(np.concatenate([cols_of[k] for k in ks])).astype(np.int64))
        for ks in keys.values()
    )


def keypoint_state(fm: FitModel, x: np.ndarray) -> lbs.LbsOutput:
    """The model state at `x` restricted to what the keypoints and their Jacobian need: posing only the few internal
    vertices and joints the keypoint regressor uses (`lbs.keypoint_plan`), a fraction of a forward's cost.

    ``keypoints``, ``joints`` and the joint transforms equal ``lbs.forward(fm.model, x)``'s; ``verts`` is None and
    ``verts_rest`` is filled only on the regressor's support, so the state is good for `lbs.keypoint_jacobian`
    (which reads only the kinematic chain and the rest points of its plan) and nothing else.
    """
    model = fm.model
    plan = lbs.keypoint_plan(model)
    ps = model.param_slices
    params = np.array(x, dtype=np.float64)
    params.setflags(write=False)
    beta = params[ps["body_identity"].start : ps["face_identity"].stop]
    joints_rest = model.joints_template + model.joint_shapedirs @ beta  # (J, 3)
    support = model.verts_template[plan.vert_used] + fm.keypoint_basis @ params[fm.keypoint_basis_cols]  # (U_v, 3)
    a_loc, _ = lbs.local_linear_parts(model, params)
    ga, gt = lbs.kinematic_chain(model, a_loc, joints_rest)
    tj = np.empty((model.num_joints, 3, 4))
    tj[:, :, :3] = ga
    tj[:, :, 3] = gt - (ga @ joints_rest[:, :, None])[:, :, 0]
    blended = (plan.w_points @ tj.reshape(-1, 12)).reshape(-1, 3, 4)  # (U, 3, 4) sum_j w_uj T_j
    pts = np.concatenate([support, joints_rest[plan.joint_used]], axis=0)  # (U, 3)
    posed = np.einsum("uab,ub->ua", blended[:, :, :3], pts) + blended[:, :, 3]
    trans = params[ps["translation"]]
    posed += trans
    verts_rest = np.zeros((model.num_verts, 3))
    verts_rest[plan.vert_used] = support
    joints = gt + trans
    transforms = np.zeros((model.num_joints, 4, 4))
    transforms[:, :3, :3] = ga
    transforms[:, :3, 3] = joints
    transforms[:, 3, 3] = 1.0
    return lbs.LbsOutput(
        verts=None,
        joints=joints,
        joint_transforms=transforms,
        keypoints=plan.a_compact @ posed,
        params=params,
        verts_rest=verts_rest,
        joints_rest=joints_rest,
        local_linear=a_loc,
        world_linear=ga,
        world_origin=gt,
    )


def _seam_linear(model: BodyModel, seam_rows: sp.csr_array) -> tuple[np.ndarray, np.ndarray]:
    """Columns (C,) and constant Jacobian (3S, C) of the seam differences ``seam_rows @ verts_rest`` (row 3s + xyz)
    with respect to the identity and expression coefficients (rest vertices are linear in them)."""
    ps = model.param_slices
    cols, blocks = [], []
    for block, basis, bcols in (
        ("body_identity", model.shapedirs, slice(0, model.num_body_identity)),
        ("face_identity", model.shapedirs, slice(model.num_body_identity, model.num_identity)),
        ("face_expression", model.exprdirs, slice(0, model.num_expression)),
    ):
        sl = ps[block]
        if sl.stop == sl.start:
            continue
        k = bcols.stop - bcols.start
        b = np.ascontiguousarray(basis[:, :, bcols]).reshape(model.num_verts, -1)  # (V, 3k)
        blocks.append((seam_rows @ b).reshape(-1, k))  # (S, 3, k) -> (3S, k)
        cols.append(np.arange(sl.start, sl.stop))
    if not cols:
        return np.zeros(0, np.int64), np.zeros((3 * seam_rows.shape[0], 0))
    return np.concatenate(cols), np.concatenate(blocks, axis=1)


@dataclasses.dataclass(frozen=True)
class VertexTargets:
    """3D targets for a subset of output vertices, with up to C candidates per vertex."""

    plan: lbs.MapPlan
    """`lbs.make_map_plan` selecting the M vertices `vertex_ids` (output space)."""
    vertex_ids: np.ndarray
    """(M,) int64 output vertex indices."""
    targets: np.ndarray
    """(C, M, 3) metres; NaN = no candidate."""
    confidence: np.ndarray
    """(C, M) in [0, 1]; 0 = unused."""
    sigma: float = 0.01
    """Metres: a residual of sigma is one standard deviation."""
    robust_scale: float = 0.03
    """Cauchy scale (metres) of the reweighting between solves."""

    @staticmethod
    def plan_for(model: BodyModel, vertex_ids: np.ndarray) -> lbs.MapPlan:
        return vertex_map_plan(model, vertex_ids)


def vertex_map_plan(model: BodyModel, vertex_ids: np.ndarray) -> lbs.MapPlan:
    """`lbs.make_map_plan` selecting the output vertices `vertex_ids` (M,): their posed positions and Jacobian."""
    ids = np.asarray(vertex_ids, np.int64)
    n_ext = model.num_verts_out + model.num_joints
    select = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n_ext))
    return lbs.make_map_plan(model, select, "output")


@dataclasses.dataclass(frozen=True)
class FitResult:
    params: np.ndarray
    """(P,) float64."""
    verts: np.ndarray
    """(V_out, 3) posed vertices, metres."""
    keypoints: np.ndarray
    """(K_target, 3) model keypoints in the target layout (NaN where the model has none)."""
    costs: np.ndarray
    """(5,) final cost of each term in TERMS (sum of squared residuals in sigmas; the silhouette term's cost is
    counted in ``icp``, the surface terms)."""
    iterations: int
    icp_matches: int


class FitError(ValueError):
    """The frame cannot be fitted (e.g. too few keypoints)."""


# ------------------------------------------------------------------------------------------------ terms
def _prior_layout(model: BodyModel, w: FitWeightsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices, 1/sigma and mean of every parameter with a prior (P_prior,)."""
    idx, inv, mean = [], [], []
    sigmas = {
        "body_identity": (w.sigma_identity, 0.0),
        "face_identity": (w.sigma_identity, 0.0),
        "face_expression": (w.sigma_expression, 0.0),
        "body_pose": (w.sigma_body_pose, 0.0),
        "hand_left_pose": (w.sigma_hand_pose, 0.0),
        "hand_right_pose": (w.sigma_hand_pose, 0.0),
        "hand_left_scale": (w.sigma_hand_scale, 1.0),
        "hand_right_scale": (w.sigma_hand_scale, 1.0),
    }
    for name, sl in model.param_slices.items():
        if name in sigmas and sl.stop > sl.start:
            s, m = sigmas[name]
            idx.append(np.arange(sl.start, sl.stop))
            inv.append(np.full(sl.stop - sl.start, 1.0 / s))
            mean.append(np.full(sl.stop - sl.start, m))
    if not idx:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return np.concatenate(idx), np.concatenate(inv), np.concatenate(mean)


class _ForwardCache:
    """`lbs.forward` at the last point whose Jacobian was taken and at the last point evaluated: LM evaluates a
    trial step without the Jacobian and, on acceptance, asks for it at the same point."""

    def __init__(self, model: BodyModel, evaluate=None):
        self.model = model
        self.evaluate = evaluate or (lambda x: lbs.forward(model, x))
        self.pinned: tuple[bytes, lbs.LbsOutput] | None = None
        self.last: tuple[bytes, lbs.LbsOutput] | None = None

    def __call__(self, x: np.ndarray, pin: bool = False) -> lbs.LbsOutput:
        key = x.tobytes()
        for hit in (self.last, self.pinned):
            if hit is not None and hit[0] == key:
                out = hit[1]
                break
        else:
            out = self.evaluate(x)
        if pin:
            self.pinned = (key, out)
        self.last = (key, out)
        return out


@dataclasses.dataclass
class _Rigid:
    """Keypoints of a phase where only translation t and global rotation r move: with everything else fixed,
    ``k(x) = A(r) (k0 - s c) + s (c + t)`` for the keypoints k0 at r = 0, t = 0, the root joint c and the
    regressor row sums s (the root transform acts on every posed point about the root joint)."""

    k0: np.ndarray  # (K, 3)
    centre: np.ndarray  # (3,)
    row_sum: np.ndarray  # (K,)
    rot_cols: np.ndarray  # (3,)
    trans_cols: np.ndarray  # (3,)

    @staticmethod
    def at(fm: FitModel, x: np.ndarray) -> _Rigid:
        ps = fm.model.param_slices
        x0 = x.copy()
        x0[ps["global_rotation"]] = 0.0
        x0[ps["translation"]] = 0.0
        out = lbs.forward(fm.model, x0)
        rot = np.arange(ps["global_rotation"].start, ps["global_rotation"].stop)
        trans = np.arange(ps["translation"].start, ps["translation"].stop)
        return _Rigid(out.keypoints.copy(), out.joints[0].copy(), fm.keypoint_row_sum, rot, trans)

    def keypoints(self, x: np.ndarray, want_jac: bool = False):
        """(K, 3) keypoints and, optionally, their Jacobian (K, 3, 6) over [translation, global rotation]."""
        a, da = rotvec_to_rotmat_derivative(x[self.rot_cols])  # (3, 3), (3c, 3, 3)
        rel = self.k0 - self.row_sum[:, None] * self.centre  # (K, 3)
        kp = rel @ a.T + self.row_sum[:, None] * (self.centre + x[self.trans_cols])
        if not want_jac:
            return kp, None
        jac = np.empty((kp.shape[0], 3, 6))
        jac[:, :, :3] = self.row_sum[:, None, None] * np.eye(3)
        jac[:, :, 3:] = np.einsum("cab,kb->kac", da, rel)
        return kp, jac


@dataclasses.dataclass
class _Problem:
    fm: FitModel
    weights: FitWeightsConfig
    targets: np.ndarray  # (K_model, 3)
    keypoint_scale: np.ndarray  # (K_model,) sqrt(conf) * robust / sigma, 0 = unused
    icp_points: np.ndarray | None = None  # (M', 3) matched cloud points
    icp_normals: np.ndarray | None = None
    icp_rows: np.ndarray | None = None  # (M',) rows into fm.icp_vertices
    use_seam: bool = True
    use_prior: bool = True
    rigid: _Rigid | None = None
    """Set: only translation and global rotation move (no ICP); keypoints come from `_Rigid`."""
    forward: _ForwardCache | None = None
    fast_keypoints: bool = True
    """Without ICP, evaluate the keypoints and their Jacobian on `keypoint_state` instead of a full forward."""
    vertex_ids: np.ndarray | None = None  # (M,) output vertices of the vertex term
    vertex_plan: lbs.MapPlan | None = None
    vertex_targets: np.ndarray | None = None  # (C, M, 3) NaN-free (0 where unused)
    vertex_scale: np.ndarray | None = None  # (C, M) sqrt(conf) * robust / sigma, 0 = unused
    structured: bool = False
    """`normal_equations` assembles J^T J per group of rows sharing their columns (`lbs.point_groups`: a body
    vertex touches its kinematic chain, not the hands or the face), on the columns `keep` only: the same normal
    equations up to round-off for a fraction of the operations. `fit_frame` sets it."""
    keep: np.ndarray | None = None
    """(P,) bool: the columns the solver moves (None = all); with `structured`, J^T J and J^T r hold zeros
    elsewhere (the solver reads only its free block)."""
    silhouettes: SilhouetteTargets | None = None
    """The views' distance fields of the silhouette term (`attach_silhouettes` sets the rest)."""
    sil_view: np.ndarray | None = None  # (n,) view of each pair
    sil_rows: np.ndarray | None = None  # (n,) rows of `sil_plan` (into `sil_ids`)
    sil_ids: np.ndarray | None = None  # (m,) output vertices of the pairs
    sil_plan: lbs.MapPlan | None = None
    sil_scale: np.ndarray | None = None  # (n,) robust weight * term weight / sigma_px
    views2d: KeypointViews | None = None
    """2D detections of the reprojection term (keypoints without a 3D target), or None."""
    views2d_scale: np.ndarray | None = None  # (n,) weight * robust weight of each detection

    def __post_init__(self):
        self._keypoint_states = _ForwardCache(self.fm.model, lambda x: keypoint_state(self.fm, x))
        self._groups_of: dict[str, list] = {}
        self.prior_idx, self.prior_inv, self.prior_mean = _prior_layout(self.fm.model, self.weights)
        self.kp_rows = np.flatnonzero(self.keypoint_scale > 0)
        if self.forward is None:
            self.forward = _ForwardCache(self.fm.model)
        if self.rigid is not None and self.icp_rows is not None and self.icp_rows.size:
            raise ValueError("_Problem: the rigid keypoint path has no ICP term")

    def _terms(self, x: np.ndarray, want_jac: bool):
        """Per term: (name, residuals (n,), Jacobian block (n, C) or None, its columns (C,) or None = all P);
        the prior's block is the diagonal (n,) of its (n, n) block on columns `prior_idx`."""
        model = self.fm.model
        terms = []
        rows = self.kp_rows
        kp_scale = self.keypoint_scale[rows, None]
        with_icp = self.icp_rows is not None and self.icp_rows.size > 0
        with_vertices = self.vertex_plan is not None and bool((self.vertex_scale > 0).any())
        with_sil = self.sil_rows is not None and self.sil_rows.size > 0
        if self.rigid is not None:
            out = None
            kp, jk = self.rigid.keypoints(x, want_jac)
            kcols = np.concatenate([self.rigid.trans_cols, self.rigid.rot_cols])
        elif not with_icp and not with_vertices and not with_sil and self.fast_keypoints:
            state = self._keypoint_states(x, pin=want_jac)
            out, kp, kcols = None, state.keypoints, None
            jk = lbs.keypoint_jacobian(model, state) if want_jac else None
        else:
            out = self.forward(x, pin=want_jac)
            kp, kcols = out.keypoints, None
            jk = lbs.keypoint_jacobian(model, out) if want_jac else None
        r = ((kp[rows] - self.targets[rows]) * kp_scale).ravel()
        jb = (jk[rows] * kp_scale[:, :, None]).reshape(r.size, jk.shape[-1]) if want_jac else None
        terms.append(("keypoints", r, jb, kcols))
        if self.views2d is not None:
            r, g = self.views2d.residuals(kp, self.views2d_scale, want_jac)
            jb = np.einsum("na,nap->np", g, jk[self.views2d.residual_rows]) if want_jac else None
            terms.append(("keypoints2d", r, jb, kcols))
        if with_icp:
            v = out.verts[self.fm.icp_vertices[self.icp_rows]]
            r = np.einsum("ma,ma->m", self.icp_normals, v - self.icp_points) / self.weights.sigma_icp
            jb = self._icp_jacobian(out) if want_jac else None
            inside = self.weights.icp_inside_weight
            if inside != 1.0:  # asymmetric: piecewise linear in r, continuous at 0
                s = np.where(r < 0, inside, 1.0)
                r = r * s
                jb = jb * s[:, None] if jb is not None else None
            terms.append(("icp", r, jb, self.fm.icp_cols))
        if with_sil:
            r, g = self._silhouette(out.verts, want_jac)
            terms.append(
                (
                    "silhouette",
                    r,
                    self._projected_rows(out, self.sil_plan, self.sil_rows, g) if want_jac else None,
                    None,
                )
            )
        if with_vertices:
            terms.append(("vertices", *self._vertex_term(out, want_jac)))
        if self.use_seam and self.fm.seam_rows is not None:
            inv = 1.0 / self.weights.sigma_seam
            r = (self.fm.seam_jac @ x[self.fm.seam_cols]) * inv
            terms.append(("seam", r, self.fm.seam_jac * inv if want_jac else None, self.fm.seam_cols))
        if self.use_prior and self.prior_idx.size:
            r = (x[self.prior_idx] - self.prior_mean) * self.prior_inv
            terms.append(("prior", r, self.prior_inv if want_jac else None, self.prior_idx))
        return out, terms

    def _keypoint_blocks(self):
        """`fm.keypoint_blocks` restricted to the keypoints in use, as rows of the keypoint residual vector."""
        hit = getattr(self, "_kp_blocks", None)
        if hit is None:
            pos = np.full(self.fm.model.num_keypoints, -1, np.int64)
            pos[self.kp_rows] = np.arange(self.kp_rows.size)
            hit = []
            for ks, bcols in self.fm.keypoint_blocks:
                p = pos[ks]
                p = p[p >= 0]
                if p.size:
                    hit.append(((3 * p[:, None] + np.arange(3)).ravel(), bcols))
            self._kp_blocks = hit
        return hit

    def _vertex_term(self, out: lbs.LbsOutput, want_jac: bool):
        """Residuals (C * M * 3,) of the vertex targets and, with `want_jac`, the compact pieces of their normal
        equations: (Jv (3M, C') on columns `cols`, row weights sum_c s_c^2 (3M,), sum_c s_c^2 (v - p_c) (3M,)) —
        the C candidates of a vertex share its Jacobian, so J^T J = Jv^T diag(w) Jv without stacking C copies."""
        diff = out.verts[self.vertex_ids][None] - self.vertex_targets  # (C, M, 3)
        r = (diff * self.vertex_scale[:, :, None]).ravel()
        if not want_jac:
            return r, None, None
        jv = lbs.map_jacobian(self.fm.model, out, self.vertex_plan, sparse=True)  # (3M, P) CSR
        cols = getattr(self, "_vertex_cols", None)
        if cols is None:
            cols = self._vertex_cols = np.unique(jv.indices).astype(np.int64)
        pos = np.full(self.fm.model.num_params, -1, np.int64)
        pos[cols] = np.arange(cols.size)
        dense = np.zeros((jv.shape[0], cols.size))
        dense[np.repeat(np.arange(jv.shape[0]), np.diff(jv.indptr)), pos[jv.indices]] = jv.data
        s2 = self.vertex_scale**2  # (C, M)
        w = np.repeat(s2.sum(axis=0), 3)  # (3M,)
        wr = (s2[:, :, None] * diff).sum(axis=0).ravel()  # (3M,)
        return r, (dense, w, wr), cols

    def _silhouette(self, verts: np.ndarray, want_jac: bool):
        """Silhouette residuals (n,) in sigmas at the posed vertices `verts` (V_out, 3) and, with `want_jac`, their
        gradients (n, 3) with respect to the pairs' vertices."""
        r, g = self.silhouettes.residuals(verts[self.sil_ids[self.sil_rows]], self.sil_view, want_jac)
        return r * self.sil_scale, (g * self.sil_scale[:, None] if g is not None else None)

    def _projected_rows(self, out: lbs.LbsOutput, plan: lbs.MapPlan, rows: np.ndarray, proj: np.ndarray) -> np.ndarray:
        """(n, P) dense rows ``proj_i^T J_v(rows_i)`` from the sparse Jacobian of the vertices of `plan`."""
        jv = lbs.map_jacobian(self.fm.model, out, plan, sparse=True)  # (3M, P) CSR
        n = rows.size
        sel = sp.csr_array(
            (proj.ravel(), (np.repeat(np.arange(n), 3), (3 * rows[:, None] + np.arange(3)).ravel())),
            shape=(n, jv.shape[0]),
        )
        return (sel @ jv).toarray()

    def _icp_jacobian(self, out: lbs.LbsOutput) -> np.ndarray:
        """(M', C') point-to-plane rows on the structural columns `fm.icp_cols`, from the sparse vertex Jacobian."""
        jv = lbs.map_jacobian(self.fm.model, out, self.fm.icp_plan, sparse=True)  # (3M, P) CSR
        m = self.icp_rows
        n = self.icp_normals / self.weights.sigma_icp
        proj = sp.csr_array(
            (n.ravel(), (np.repeat(np.arange(m.size), 3), (3 * m[:, None] + np.arange(3)).ravel())),
            shape=(m.size, jv.shape[0]),
        )
        j = proj @ jv  # (M', P) CSR
        pos = np.full(self.fm.model.num_params, -1, np.int64)
        pos[self.fm.icp_cols] = np.arange(self.fm.icp_cols.size)
        dense = np.zeros((m.size, self.fm.icp_cols.size))
        dense[np.repeat(np.arange(m.size), np.diff(j.indptr)), pos[j.indices]] = j.data
        return dense

    def residuals(self, x: np.ndarray, want_jac: bool, split: bool = False):
        """Stacked residuals and, with `want_jac`, the dense (M, P) Jacobian (for tests and reference solvers)."""
        out, terms = self._terms(x, want_jac)
        if split:
            if out is None:
                out = self.forward(x)
            return out, {name: r for name, r, _, _ in terms}
        r_all = np.concatenate([t[1] for t in terms])
        if not want_jac:
            return r_all, None
        n_p = self.fm.model.num_params
        blocks = []
        for name, r, jb, cols in terms:
            full = np.zeros((r.size, n_p))
            if name == "vertices":  # stack the shared vertex Jacobian once per candidate, scaled
                dense = jb[0]
                n_c = self.vertex_scale.shape[0]
                scale = np.repeat(self.vertex_scale, 3, axis=1)  # (C, 3M)
                full[:, cols] = (scale[:, :, None] * dense[None]).reshape(n_c * dense.shape[0], -1)
            elif name == "prior":
                full[np.arange(r.size), cols] = jb
            elif cols is None:
                full[:] = jb
            else:
                full[:, cols] = jb
            blocks.append(full)
        return r_all, np.concatenate(blocks, axis=0)

    def normal_equations(self, x: np.ndarray, want_jac: bool):
        """Residuals and, with `want_jac`, `NormalEquations` assembled term by term (the seam's J^T J is constant,
        the prior's diagonal, the ICP block compact): the solver's fast path."""
        if want_jac and self.structured and self.rigid is None:
            return self._structured_normal_equations(x)
        _, terms = self._terms(x, want_jac)
        r_all = np.concatenate([t[1] for t in terms])
        if not want_jac:
            return r_all, None
        n_p = self.fm.model.num_params
        jtj = np.zeros((n_p, n_p))
        jtr = np.zeros(n_p)
        for name, r, jb, cols in terms:
            if name == "keypoints" and cols is None:
                for rows, bcols in self._keypoint_blocks():
                    b = jb[np.ix_(rows, bcols)]
                    jtj[np.ix_(bcols, bcols)] += b.T @ b
                jtr += jb.T @ r
            elif name == "prior":
                jtj[cols, cols] += jb * jb
                jtr[cols] += jb * r
            elif name == "vertices":
                dense, w, wr = jb
                jtj[np.ix_(cols, cols)] += dense.T @ (w[:, None] * dense)
                jtr[cols] += dense.T @ wr
            elif name == "seam":
                inv = 1.0 / self.weights.sigma_seam
                jtj[np.ix_(cols, cols)] += self.fm.seam_jtj * (inv * inv)
                jtr[cols] += jb.T @ r
            elif cols is None:
                jtj += jb.T @ jb
                jtr += jb.T @ r
            else:
                jtj[np.ix_(cols, cols)] += jb.T @ jb
                jtr[cols] += jb.T @ r
        return r_all, NormalEquations(jtj, jtr)

    def _structured_normal_equations(self, x: np.ndarray):
        """`normal_equations` with the Jacobian, from the sparse Jacobians of keypoints, ICP and vertex targets
        summed per `lbs.point_groups` group on the kept columns (see `structured`)."""
        _, terms = self._terms(x, False)
        r_all = np.concatenate([t[1] for t in terms])
        model = self.fm.model
        n_p = model.num_params
        jtj = np.zeros((n_p, n_p))
        jtr = np.zeros(n_p)
        names = {t[0] for t in terms}
        if not names & {"icp", "vertices", "silhouette"} and self.fast_keypoints:
            state = self._keypoint_states(x, pin=True)  # the state `_terms` just evaluated
        else:
            state = self.forward(x, pin=True)
        kplan = lbs.keypoint_plan(model)
        kp_data = None  # the keypoint Jacobian's padded CSR data, shared by the 3D and 2D keypoint terms
        if names & {"keypoints", "keypoints2d"}:
            kp_data = lbs.padded_data(lbs.map_jacobian(model, state, kplan, sparse=True, columns=self.keep))
        for name, r, _, cols in terms:
            if name == "keypoints":  # few rows on many small chains: by the coarse keypoint blocks
                s = self.keypoint_scale[self.kp_rows]
                _weighted_gram(jtj, jtr, kp_data, self._keypoint_groups(), s * s, r.reshape(-1, 3) * s[:, None])
            elif name == "icp":
                plan = self.fm.icp_plan
                jac = lbs.map_jacobian(model, state, plan, sparse=True, columns=self.keep)
                side = np.where(r < 0, self.weights.icp_inside_weight, 1.0)  # r < 0 exactly where inside
                proj = self.icp_normals * (side / self.weights.sigma_icp)[:, None]
                _projected_gram(jtj, jtr, lbs.padded_data(jac), self._groups("icp", plan, self.icp_rows), proj, r)
            elif name == "keypoints2d":
                _, g = self.views2d.residuals(state.keypoints, self.views2d_scale, True)
                groups = self._groups("keypoints2d", kplan, self.views2d.residual_rows)
                _projected_gram(jtj, jtr, kp_data, groups, g, r)
            elif name == "silhouette":
                jac = lbs.map_jacobian(model, state, self.sil_plan, sparse=True, columns=self.keep)
                _, g = self._silhouette(state.verts, True)
                _projected_gram(
                    jtj, jtr, lbs.padded_data(jac), self._groups("silhouette", self.sil_plan, self.sil_rows), g, r
                )
            elif name == "vertices":
                s2 = self.vertex_scale**2  # (C, M)
                w = s2.sum(axis=0)
                used = self._groups_of.get("vertex_points")
                if used is None:
                    used = self._groups_of["vertex_points"] = np.flatnonzero(w > 0)
                diff = state.verts[self.vertex_ids[used]][None] - self.vertex_targets[:, used]  # (C, m, 3)
                wr = (s2[:, used, None] * diff).sum(axis=0)  # (m, 3)
                jac = lbs.map_jacobian(model, state, self.vertex_plan, sparse=True, columns=self.keep)
                _weighted_gram(
                    jtj, jtr, lbs.padded_data(jac), self._groups("vertices", self.vertex_plan, used), w[used], wr
                )
            elif name == "seam":
                inv = 1.0 / self.weights.sigma_seam
                jtj[np.ix_(cols, cols)] += self.fm.seam_jtj * (inv * inv)
                jtr[cols] += self.fm.seam_jac.T @ r * inv
            elif name == "prior":
                jtj[cols, cols] += self.prior_inv * self.prior_inv
                jtr[cols] += self.prior_inv * r
        return r_all, NormalEquations(jtj, jtr)

    def _keypoint_groups(self) -> list:
        """`fm.keypoint_blocks` (keypoints grouped by the parameter blocks they touch) for the keypoints in use, as
        `_groups` entries on their kept columns: a few dense products instead of one per chain."""
        hit = self._groups_of.get("keypoint_blocks")
        if hit is None:
            model, n_p = self.fm.model, self.fm.model.num_params
            pos = np.full(model.num_keypoints, -1, np.int64)
            pos[self.kp_rows] = np.arange(self.kp_rows.size)
            hit = []
            for ks, bcols in self.fm.keypoint_blocks:
                idx = pos[ks]
                idx = idx[idx >= 0]
                cols = bcols if self.keep is None else bcols[self.keep[bcols]]
                if idx.size and cols.size:
                    grp = lbs.point_group(model, lbs.keypoint_plan(model), self.kp_rows[idx], cols)
                    hit.append((idx, cols, grp.pos, (cols[:, None] * n_p + cols).ravel()))
            self._groups_of["keypoint_blocks"] = hit
        return hit

    def _groups(self, name: str, plan: lbs.MapPlan, points: np.ndarray) -> list:
        """`lbs.point_groups` of `plan` on the kept columns restricted to the map rows `points` (the term's rows, in
        its order): [(indices into `points` (n,), columns (c,), CSR data positions (n, 3, c), positions of the
        (c, c) block in the flattened (P, P) J^T J), ...], per problem."""
        hit = self._groups_of.get(name)
        if hit is None:
            groups = lbs.point_groups(self.fm.model, plan, self.keep)
            member = np.full(plan.num_rows, -1, np.int64)
            slot = np.zeros(plan.num_rows, np.int64)
            for g, grp in enumerate(groups):
                member[grp.points] = g
                slot[grp.points] = np.arange(grp.points.size)
            of = member[points]
            n_p = self.fm.model.num_params
            hit = []
            for g, grp in enumerate(groups):
                idx = np.flatnonzero(of == g)
                if idx.size:
                    block = (grp.cols[:, None] * n_p + grp.cols).ravel()
                    hit.append((idx, grp.cols, grp.pos[slot[points[idx]]], block))
            self._groups_of[name] = hit
        return hit


def _weighted_gram(
    jtj: np.ndarray, jtr: np.ndarray, data: np.ndarray, groups: list, w: np.ndarray, wr: np.ndarray
) -> None:
    """Add ``sum_m w_m J_m^T J_m`` and ``sum_m J_m^T wr_m`` over the map rows m of `groups` (`_Problem._groups`),
    J_m (3, P) the rows 3m..3m+2 of a sparse Jacobian whose CSR data, a zero appended, is `data`
    (`lbs.padded_data`); w (n,) >= 0, wr (n, 3)."""
    d = data
    root = np.sqrt(w)
    flat = jtj.reshape(-1)
    for idx, cols, pos, block in groups:
        b = d[pos]  # (n, 3, c)
        bs = (b * root[idx, None, None]).reshape(-1, cols.size)
        flat[block] += (bs.T @ bs).ravel()
        jtr[cols] += b.reshape(-1, cols.size).T @ wr[idx].ravel()


def _projected_gram(
    jtj: np.ndarray, jtr: np.ndarray, data: np.ndarray, groups: list, proj: np.ndarray, r: np.ndarray
) -> None:
    """Add ``sum_i g_i g_i^T`` and ``sum_i g_i r_i`` for the scalar rows ``g_i = proj_i^T J_m(i)`` (proj (n, 3),
    e.g. point-to-plane normals over sigma), m(i) the map row of `groups`' entry i; `data` as in `_weighted_gram`."""
    d = data
    flat = jtj.reshape(-1)
    for idx, cols, pos, block in groups:
        b = d[pos]  # (n, 3, c)
        p = proj[idx]
        g = b[:, 0] * p[:, 0, None] + b[:, 1] * p[:, 1, None] + b[:, 2] * p[:, 2, None]  # (n, c)
        flat[block] += (g.T @ g).ravel()
        jtr[cols] += g.T @ r[idx]


# ------------------------------------------------------------------------------------------------ fitting
def _keypoint_scale(
    fm: FitModel, targets_xyz: np.ndarray, conf: np.ndarray, w: FitWeightsConfig, only: np.ndarray | None = None
) -> np.ndarray:
    sig = np.array([w.sigma_body, w.sigma_hand, w.sigma_face])[fm.keypoint_group]
    sig = np.where(fm.keypoint_contour, w.sigma_face_contour, sig)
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
    rot = procrustes(src, dst)[1]  # dst ≈ rot @ src + (cd - rot @ cs)
    j0 = out.joints[0]
    ps = model.param_slices
    x[ps["global_rotation"]] = rotmat_to_rotvec(rot)
    # root rotation acts about the root joint: x = rot (p - J0) + J0 + trans
    x[ps["translation"]] = cd - rot @ cs + rot @ j0 - j0
    return x


def fit_frame(
    fm: FitModel,
    targets: np.ndarray,
    target_names: tuple[str, ...],
    x0: np.ndarray | None,
    phase: FitPhase,
    *,
    cloud: tuple[np.ndarray, np.ndarray] | None = None,
    fast: bool = True,
    solve=None,
    vertex_targets: VertexTargets | None = None,
    silhouettes: SilhouetteTargets | None = None,
    views2d: KeypointViews | None = None,
) -> FitResult:
    """One fitting phase.

    Args:
        targets: (K_target, 4) keypoints xyz (metres, world) + confidence; NaN xyz = missing.
        x0: (P,) start, or None for the closed-form torso initialisation.
        phase: what to solve (`FitPhase`: weights, solver settings, free blocks, keypoints used, ICP thresholds).
        cloud: (points (N, 3) metres, normals (N, 3)) for the ICP term, or None.
        fast: assemble the normal equations term by term (and, when only translation and global rotation move
            without ICP, fit the rigid motion of precomputed keypoints); False stacks the dense Jacobian of the
            whole model at every step (the reference path: same problem, same iterates up to round-off).
        solve: replaces `levenberg_marquardt` (same signature and result fields `x`, `iterations`), e.g. a
            reference solver for benchmarks; it receives the dense-Jacobian residual function when `fast` is
            False.
        vertex_targets: 3D targets for a subset of vertices (`VertexTargets`), or None.
        silhouettes: the views' person masks as distance fields (`SilhouetteTargets`) for the silhouette term, or
            None; its pairs (contour vertices per view) are chosen once per solve, like ICP's correspondences.
        views2d: 2D detections of keypoints without a 3D target for the reprojection term (`KeypointViews`), or
            None; their Cauchy weights are recomputed per solve, like the keypoints'.
    """
    if not isinstance(phase, FitPhase):
        raise TypeError(f"phase: expected FitPhase, got {type(phase).__name__}")
    weights, settings, free_blocks = phase.weights, phase.settings, phase.free_blocks
    model = fm.model
    tgt = np.asarray(targets, dtype=np.float64)[fm.keypoint_target_index]  # (K_model, 4)
    if x0 is None:
        x0 = torso_initialisation(fm, np.asarray(targets, dtype=np.float64), target_names)
    only = None if phase.groups is None else np.isin(fm.keypoint_group, phase.groups)
    if phase.torso_only:
        names = [str(n) for n in model.keypoint_names]
        only = np.asarray([n in TORSO_KEYPOINTS for n in names]) & (True if only is None else only)
    free = None
    if free_blocks is not None:
        free = np.zeros(model.num_params, bool)
        for b in free_blocks:
            free[model.param_slices[b]] = True
    if phase.fixed_blocks:
        free = np.ones(model.num_params, bool) if free is None else free
        for b in phase.fixed_blocks:
            if b in model.param_slices:
                free[model.param_slices[b]] = False
    base = _keypoint_scale(fm, tgt[:, :3], tgt[:, 3], weights, only)
    vt = vertex_targets
    if vt is not None:
        v_ok = np.isfinite(vt.targets).all(axis=2) & (vt.confidence > 0)  # (C, M)
        v_base = np.where(v_ok, np.sqrt(np.clip(vt.confidence, 0, 1)) / vt.sigma, 0.0)
        v_tgt = np.where(v_ok[:, :, None], vt.targets, 0.0)
        if not (v_base > 0).any():
            vt = None
    if views2d is not None:
        views2d = _without_3d_targets(views2d, base > 0, only)
    if not (base > 0).any() and vt is None:
        raise FitError("no keypoint target available for this phase")
    x = np.asarray(x0, dtype=np.float64).copy()
    if phase.limb_start:
        x = limb_start(model, x, np.where(base[:, None] > 0, tgt, np.nan), free)
    rigid = None
    if fast and cloud is None and vt is None and silhouettes is None and free is not None and fm.rigid_root:
        moving = np.zeros(model.num_params, bool)
        moving[model.param_slices["translation"]] = moving[model.param_slices["global_rotation"]] = True
        if not (free & ~moving).any():
            rigid = _Rigid.at(fm, x)
    forward = _ForwardCache(model)
    iterations = 0
    matches = 0
    rounds = max(1, phase.irls_rounds, silhouettes.rounds if silhouettes is not None else 1)
    for round_ in range(rounds):
        out = forward(x) if cloud is not None or vt is not None or silhouettes is not None or not fast else None
        if rigid is not None:
            kp_now = rigid.keypoints(x)[0]
        else:
            kp_now = out.keypoints if out is not None else keypoint_state(fm, x).keypoints
        d = np.linalg.norm(kp_now - tgt[:, :3], axis=1)
        robust = 1.0 / np.sqrt(1.0 + (np.nan_to_num(d, nan=0.0) / weights.robust_scale) ** 2)
        if round_ == 0 and rounds > 1:
            robust = np.ones_like(robust)  # far from the solution every residual looks like an outlier
        problem = _Problem(
            fm,
            weights,
            np.nan_to_num(tgt[:, :3]),
            base * robust,
            use_prior=phase.use_prior,
            rigid=rigid,
            forward=forward,
            fast_keypoints=fast,
        )
        if views2d is not None:
            problem.views2d = views2d
            problem.views2d_scale = views2d.weight * (
                views2d.robust_weights(kp_now) if round_ > 0 or rounds == 1 else 1.0
            )
        if vt is not None:
            dv = np.linalg.norm(out.verts[vt.vertex_ids][None] - v_tgt, axis=2)  # (C, M)
            v_robust = 1.0 / np.sqrt(1.0 + (dv / vt.robust_scale) ** 2)
            if round_ == 0 and rounds > 1:
                v_robust = np.ones_like(v_robust)
            problem.vertex_ids, problem.vertex_plan = vt.vertex_ids, vt.plan
            problem.vertex_targets, problem.vertex_scale = v_tgt, v_base * v_robust
        if cloud is not None:
            rows, pts, nrm = icp_correspondences(
                out.verts[fm.icp_vertices],
                vertex_normals(out.verts, model.faces)[fm.icp_vertices],
                cloud[0],
                cloud[1],
                phase.icp_max_distance,
                phase.icp_max_normal_angle_deg,
            )
            problem.icp_rows, problem.icp_points, problem.icp_normals = rows, pts, nrm
            matches = int(rows.size)
        if silhouettes is not None:
            attach_silhouettes(problem, out.verts, silhouettes)
        problem.structured, problem.keep = fast, free
        fn = problem.normal_equations if fast else problem.residuals
        if silhouettes is not None:
            settings = silhouettes.solver_settings(phase.settings)
        res = (solve or levenberg_marquardt)(fn, x, settings, free)
        x = res.x
        iterations += res.iterations
    problem.rigid = None  # the final state: full model (vertices and all keypoints)
    out, parts = problem.residuals(x, False, split=True)
    costs = np.array([float(parts[t] @ parts[t]) if t in parts else 0.0 for t in TERMS])
    if "silhouette" in parts:
        costs[TERMS.index("icp")] += float(parts["silhouette"] @ parts["silhouette"])
    if "keypoints2d" in parts:
        costs[TERMS.index("keypoints")] += float(parts["keypoints2d"] @ parts["keypoints2d"])
    kp = np.full((len(target_names), 3), np.nan)
    kp[fm.keypoint_target_index] = fm.reported_keypoints(out)
    return FitResult(x, out.verts, kp, costs, iterations, matches)


def _without_3d_targets(views: KeypointViews, has_3d: np.ndarray, only: np.ndarray | None) -> KeypointViews | None:
    """`views` less the detections of keypoints that have a 3D target in this phase (`has_3d` (K_model,) bool: a
    triangulated keypoint is fitted in 3D only) and of keypoints the phase leaves out (`only` (K_model,) bool or
    None). None when nothing is left."""
    keep = ~has_3d[views.rows] & (True if only is None else only[views.rows])
    if keep.all():
        return views
    if not keep.any():
        return None
    return KeypointViews(**{f.name: getattr(views, f.name)[keep] for f in dataclasses.fields(views)})


def attach_silhouettes(problem: _Problem, verts: np.ndarray, targets: SilhouetteTargets) -> int:
    """Give `problem` the silhouette pairs of one solve, chosen at the mesh `verts` (V_out, 3) metres
    (`SilhouetteTargets.select`: contour vertices per view, gated, with Cauchy weights); returns their number."""
    view, vert, weight = targets.select(verts)
    ids, rows = np.unique(vert, return_inverse=True)
    problem.silhouettes = targets
    problem.sil_view, problem.sil_rows, problem.sil_ids = view, rows.astype(np.int64).ravel(), ids
    problem.sil_plan = vertex_map_plan(problem.fm.model, ids) if ids.size else None
    problem.sil_scale = weight / targets.sigma_px
    problem._groups_of.pop("silhouette", None)
    return int(view.size)


def icp_correspondences(
    verts: np.ndarray,
    vert_normals: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    max_distance: float,
    max_normal_angle_deg: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest cloud point of each model vertex, kept under the distance and normal-angle thresholds.

    Args:
        verts, vert_normals: (M, 3) model vertices (metres) and unit normals.
        points, normals: (N, 3) cloud points (metres) and unit normals.
    Returns (rows (M',) into verts, matched points (M', 3), their normals (M', 3)).
    """
    if points.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    ok, idx = match_to_cloud(verts, vert_normals, points, normals, max_distance, max_normal_angle_deg)
    rows = np.flatnonzero(ok)
    return rows, points[idx[rows]], normals[idx[rows]]
