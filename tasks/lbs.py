"""Linear blend skinning of a `tasks.body_model.BodyModel` and analytic Jacobians of sparse linear maps of it.

Small stateless functions taking the model (its arrays) explicitly, in the style of ``smplx/lbs.py``. The
conventions (joint transforms, rotation parameterisations, keypoint regressor layout) are stated once in the
`tasks.body_model` module docstring. Shapes: V internal vertices, V_out output vertices, J joints, Ks identity and
Ke expression components, K keypoints, M rows of a linear map, P packed parameters.

The *extended* point set of a model is ``[internal vertices (V); joint centres (J)]``: a joint centre is the point
``J_j`` rigidly skinned to joint ``j`` (its identity basis is ``joint_shapedirs[j]``), so keypoints that are joint
centres and keypoints on the surface go through the same Jacobian code.

Jacobian of a posed point ``x = t + sum_j w_j G_j [p - J_j; 1]`` (``G_j = [GA_j, Gt_j]``):

- translation: ``dx/dt = (sum_j w_j) I``;
- rotation / bone-scale parameter c of joint k (A_k its local linear part, p(k) its parent):
  ``dx/dq_kc = M_kc (sum_{j in desc(k)} w_j x_j - (sum_{j in desc(k)} w_j) Gt_k)`` with
  ``M_kc = GA_p(k) (dA_k/dq_c) GA_k^-1`` and ``x_j`` the point moved by joint j alone;
- identity / expression coefficient: ``dx/dbeta = (sum_j w_j GA_j) b + sum_j w_j H_j`` with ``b`` the point's
  basis column and ``H_j = dGt_j/dbeta - GA_j dJ_j/dbeta`` (rest joints move with identity).

For a sparse map ``A`` these sums are taken over the rows of A first, so the cost scales with the non-zeros of A
and of the skinning weights of the points A touches, times the depth of the tree.
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np
import scipy.sparse as sp

from tasks.body_model import BodyModel
from tasks.rotations import euler_xyz_to_rotmat_derivative, rotvec_to_rotmat_derivative

# ------------------------------------------------------------------------------------------ model structure


@dataclasses.dataclass(frozen=True, eq=False)
class _Structure:
    """Static, parameter-independent data derived from a model once (cached per model object)."""

    levels: tuple[np.ndarray, ...]  # joints of depth 1, 2, ... (tree order within a level)
    groups: tuple[tuple[str, np.ndarray, np.ndarray, np.ndarray], ...]
    # per basis group (name, vertex support (n,), compact basis (n*3, K) for the forward, param columns (K,))
    joint_identity_nonzero: np.ndarray  # (Ks,) bool: identity column moves some joint
    keypoint_plan: MapPlan | None


_STRUCTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _structure(model: BodyModel) -> _Structure:
    s = _STRUCTURES.get(model)
    if s is not None:
        return s
    depth = np.zeros(model.num_joints, dtype=np.int64)
    for j in range(1, model.num_joints):
        depth[j] = depth[model.parents[j]] + 1
    levels = tuple(np.nonzero(depth == d)[0] for d in range(1, int(depth.max()) + 1))
    groups = []
    nb = model.num_body_identity
    sl = model.param_slices
    for name, basis, cols, pcols in (
        ("body_identity", model.shapedirs, slice(0, nb), sl["body_identity"]),
        ("face_identity", model.shapedirs, slice(nb, model.num_identity), sl["face_identity"]),
        ("face_expression", model.exprdirs, slice(0, model.num_expression), sl["face_expression"]),
    ):
        b = basis[:, :, cols]
        if b.shape[2] == 0:
            continue
        support = np.nonzero(np.any(b != 0, axis=(1, 2)))[0]
        compact = np.ascontiguousarray(b[support]).reshape(support.size * 3, b.shape[2])
        groups.append((name, support, compact, np.arange(pcols.start, pcols.stop), cols))
    s = _Structure(
        levels=levels,
        groups=tuple(groups),
        joint_identity_nonzero=np.any(model.joint_shapedirs != 0, axis=(0, 1)),
        keypoint_plan=None,
    )
    _STRUCTURES[model] = s
    return s


# ------------------------------------------------------------------------------------------------- forward


@dataclasses.dataclass(frozen=True, eq=False)
class LbsOutput:
    """Result of `forward`. World frame, metres."""

    verts: np.ndarray
    """(V_out, 3) posed output vertices."""
    joints: np.ndarray
    """(J, 3) posed joint centres."""
    joint_transforms: np.ndarray
    """(J, 4, 4) world transform of each joint's rest-offset frame: a point p at rest goes to
    joint_transforms[j] @ [p - J_j; 1] when fully skinned to j."""
    keypoints: np.ndarray
    """(K, 3) keypoint_regressor @ [verts; joints]."""
    params: np.ndarray
    """(P,) the packed parameters used."""
    verts_rest: np.ndarray
    """(V, 3) internal vertices after identity and expression, rest pose."""
    joints_rest: np.ndarray
    """(J, 3) rest joint centres at this identity."""
    local_linear: np.ndarray
    """(J, 3, 3) local linear part A_j of each joint."""
    world_linear: np.ndarray
    """(J, 3, 3) GA_j, the accumulated linear part."""
    world_origin: np.ndarray
    """(J, 3) Gt_j, joint centres before translation."""


def rest_shape(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Internal vertices (V, 3) and joint centres (J, 3) at rest pose for the identity/expression in `params`."""
    blocks = model.unpack_params(params)
    beta = np.concatenate([blocks["body_identity"], blocks["face_identity"]])  # (Ks,)
    coeffs = {
        "body_identity": blocks["body_identity"],
        "face_identity": blocks["face_identity"],
        "face_expression": blocks["face_expression"],
    }
    verts = model.verts_template.copy()
    for name, support, compact, _, _ in _structure(model).groups:
        c = coeffs[name]
        if np.any(c != 0):
            verts[support] += (compact @ c).reshape(-1, 3)  # (n*3, K) @ (K,) -> (n, 3)
    joints = model.joints_template + model.joint_shapedirs @ beta  # (J, 3, Ks) @ (Ks,) -> (J, 3)
    return verts, joints


def _check_scales(model: BodyModel, blocks: dict[str, np.ndarray]) -> None:
    for name in ("hand_left_scale", "hand_right_scale"):
        s = blocks[name]
        if s.size and s.min() <= 0:
            raise ValueError(f"params: block {name!r} has a bone scale {s.min():.3g}, expected scales > 0")


def local_linear_parts(model: BodyModel, params: np.ndarray, with_derivative: bool = False):
    """Local linear parts A_j (J, 3, 3) and, optionally, dA (J, 6, 3, 3): d A_j / d q_jc for the joint's three
    rotation parameters then three bone scales (zero where the joint has no such parameter)."""
    blocks = model.unpack_params(params)
    _check_scales(model, blocks)
    n_j = model.num_joints
    a_loc = np.broadcast_to(np.eye(3), (n_j, 3, 3)).copy()
    d_loc = np.zeros((n_j, 6, 3, 3)) if with_derivative else None
    f = model.joint_frames_rest
    # root: global rotation in model axes
    r0, dr0 = rotvec_to_rotmat_derivative(blocks["global_rotation"])
    a_loc[0] = r0
    if with_derivative:
        d_loc[0, :3] = dr0
    body = model.block_joints("body_pose")
    if body.size:
        r, dr = rotvec_to_rotmat_derivative(blocks["body_pose"])  # (n, 3, 3), (n, 3, 3, 3)
        fb = f[body]
        a_loc[body] = fb @ r @ np.swapaxes(fb, 1, 2)  # F R F^T
        if with_derivative:
            d_loc[body, :3] = fb[:, None] @ dr @ np.swapaxes(fb, 1, 2)[:, None]
    for pose_name, scale_name in (("hand_left_pose", "hand_left_scale"), ("hand_right_pose", "hand_right_scale")):
        hj = model.block_joints(pose_name)
        if not hj.size:
            continue
        r, dr = euler_xyz_to_rotmat_derivative(blocks[pose_name])  # (n, 3, 3), (n, 3, 3, 3)
        s = blocks[scale_name]  # (n, 3)
        fh, fht = f[hj], np.swapaxes(f[hj], 1, 2)
        a_loc[hj] = fh @ (r * s[:, None, :]) @ fht  # F R diag(s) F^T
        if with_derivative:
            d_loc[hj, :3] = fh[:, None] @ (dr * s[:, None, None, :]) @ fht[:, None]
            eye = np.eye(3)
            # d/ds_c: F R E_cc F^T ; (R E_cc)[a, b] = R[a, c] delta_bc
            d_loc[hj, 3:] = fh[:, None] @ (r[:, None, :, :] * eye[None, :, None, :]) @ fht[:, None]
    return a_loc, d_loc


def kinematic_chain(model: BodyModel, local_linear: np.ndarray, joints_rest: np.ndarray):
    """Accumulated linear parts GA (J, 3, 3) and origins Gt (J, 3) of the joint transforms (no translation)."""
    ga = np.empty_like(local_linear)
    gt = np.empty_like(joints_rest)
    ga[0] = local_linear[0]
    gt[0] = joints_rest[0]
    par = model.parents
    for lev in _structure(model).levels:
        p = par[lev]
        ga[lev] = ga[p] @ local_linear[lev]  # (n, 3, 3)
        gt[lev] = gt[p] + np.einsum("nab,nb->na", ga[p], joints_rest[lev] - joints_rest[p])
    return ga, gt


def forward(model: BodyModel, params: np.ndarray) -> LbsOutput:
    """Posed vertices, joints and keypoints of `model` for packed `params` (P,)."""
    params = np.asarray(params, dtype=np.float64)
    verts_rest, joints_rest = rest_shape(model, params)
    a_loc, _ = local_linear_parts(model, params)
    ga, gt = kinematic_chain(model, a_loc, joints_rest)
    trans = params[model.param_slices["translation"]]
    # skinning transform T_j = [GA_j, Gt_j - GA_j J_j], blended per vertex: (V, J) @ (J, 12) -> (V, 12)
    t_off = gt - np.einsum("jab,jb->ja", ga, joints_rest)
    blended = model.skinning_weights @ np.concatenate([ga.reshape(-1, 9), t_off], axis=1)
    verts = np.einsum("vab,vb->va", blended[:, :9].reshape(-1, 3, 3), verts_rest) + blended[:, 9:] + trans
    if model.blend is not None:
        verts = model.blend @ verts  # (V_out, V) @ (V, 3)
    joints = gt + trans
    transforms = np.zeros((model.num_joints, 4, 4))
    transforms[:, :3, :3] = ga
    transforms[:, :3, 3] = joints
    transforms[:, 3, 3] = 1.0
    keypoints = model.keypoint_regressor @ np.concatenate([verts, joints], axis=0)  # (K, V_out + J) @ (., 3)
    return LbsOutput(
        verts=verts,
        joints=joints,
        joint_transforms=transforms,
        keypoints=keypoints,
        params=params,
        verts_rest=verts_rest,
        joints_rest=joints_rest,
        local_linear=a_loc,
        world_linear=ga,
        world_origin=gt,
    )


# ------------------------------------------------------------------------------------------------ Jacobians


@dataclasses.dataclass(frozen=True, eq=False)
class MapPlan:
    """Parameter-independent bookkeeping for the Jacobian of one sparse map A (M, V + J) of extended points."""

    num_rows: int
    vert_used: np.ndarray  # (Uv,) internal vertex indices A touches
    joint_used: np.ndarray  # (Uj,) joint indices A touches (joint-centre columns)
    a_compact: sp.csr_array  # (M, U) A restricted to the used points, U = Uv + Uj
    row_sum: np.ndarray  # (M,)
    w_row: np.ndarray  # (E,) skinning entries of the used points: point index in [0, U)
    w_joint: np.ndarray  # (E,) joint of the entry
    w_value: np.ndarray  # (E,) weight
    t_entry: np.ndarray  # (T,) triples (row m, point u, entry e): entry index
    t_key: np.ndarray  # (T,) joint * M + m
    t_coef: np.ndarray  # (T,) a_mu * w_e
    groups: tuple  # (name, point idx (n,), A columns (M, n) CSR, rows touched (R,), basis (n, 3, K), pcols, is_id)


def _expand_ragged(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + c) for each (s, c), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offs = np.repeat(starts - np.cumsum(counts) + counts, counts)
    return offs + np.arange(total)


def make_map_plan(model: BodyModel, a: sp.sparray | sp.spmatrix, space: str = "output") -> MapPlan:
    """Plan for the Jacobian of a sparse linear map of the model's posed points.

    a: (M, V_out) or (M, V_out + J) if `space` is "output" (rows weight posed output vertices, then joint
       centres); (M, V) or (M, V + J) if `space` is "internal" (internal vertices, then joint centres).
    """
    if not sp.issparse(a):
        raise TypeError(f"a: expected a scipy.sparse matrix, got {type(a).__name__}")
    a = sp.csr_array(a, dtype=np.float64)
    n_v, n_j = model.num_verts, model.num_joints
    if space == "output":
        n_cols = model.num_verts_out
    elif space == "internal":
        n_cols = n_v
    else:
        raise ValueError(f"space: {space!r}, expected 'output' or 'internal'")
    if a.shape[1] not in (n_cols, n_cols + n_j):
        raise ValueError(f"a: shape {a.shape}, expected (M, {n_cols}) or (M, {n_cols + n_j}) in {space} space")
    if a.shape[1] == n_cols:
        a = sp.hstack([a, sp.csr_array((a.shape[0], n_j))], format="csr")
    if space == "output" and model.blend is not None:
        av, aj = a[:, :n_cols], a[:, n_cols:]
        a = sp.hstack([av @ model.blend, aj], format="csr")  # (M, V + J): A_v C | A_j
    a.sum_duplicates()
    a.eliminate_zeros()
    m_rows = a.shape[0]
    used = np.unique(a.indices)
    vert_used = used[used < n_v]
    joint_used = used[used >= n_v] - n_v
    pos = np.full(n_v + n_j, -1, dtype=np.int64)
    pos[used] = np.arange(used.size)
    a_c = sp.csr_array((a.data, pos[a.indices], a.indptr), shape=(m_rows, used.size))
    # skinning rows of the used points: internal vertices then joint centres (weight 1 on their joint)
    w = model.skinning_weights
    wv = w[vert_used] if vert_used.size else sp.csr_array((0, n_j))
    counts_v = np.diff(wv.indptr)
    w_row = np.concatenate(
        [np.repeat(np.arange(vert_used.size), counts_v), vert_used.size + np.arange(joint_used.size)]
    )
    w_joint = np.concatenate([wv.indices.astype(np.int64), joint_used])
    w_value = np.concatenate([wv.data, np.ones(joint_used.size)])
    w_ptr = np.concatenate([[0], np.cumsum(np.concatenate([counts_v, np.ones(joint_used.size, np.int64)]))])
    # triples (m, u, e) for A_mu != 0 and e in the skinning row of u
    coo_rows = np.repeat(np.arange(m_rows), np.diff(a_c.indptr))
    u = a_c.indices
    cnt = w_ptr[u + 1] - w_ptr[u]
    t_entry = _expand_ragged(w_ptr[u], cnt)
    t_m = np.repeat(coo_rows, cnt)
    t_coef = np.repeat(a_c.data, cnt) * w_value[t_entry]
    t_key = w_joint[t_entry] * m_rows + t_m
    # identity / expression groups restricted to points with a non-zero basis
    groups = []
    structure = _structure(model)
    for name, support, _, pcols, cols in structure.groups:
        in_support = np.zeros(n_v, dtype=bool)
        in_support[support] = True
        is_identity = name != "face_expression"
        pts = np.nonzero(in_support[vert_used])[0]
        basis_v = model.shapedirs[vert_used[pts], :, cols] if is_identity else model.exprdirs[vert_used[pts]]
        if is_identity and joint_used.size:
            jb = model.joint_shapedirs[joint_used][:, :, cols]
            jpts = np.nonzero(np.any(jb != 0, axis=(1, 2)))[0]
            pts = np.concatenate([pts, vert_used.size + jpts])
            basis_v = np.concatenate([basis_v, jb[jpts]], axis=0)
        sub = a_c[:, pts] if pts.size else sp.csr_array((m_rows, 0))
        joint_term = is_identity and bool(np.any(structure.joint_identity_nonzero[cols]))
        if joint_term:
            rows = np.arange(m_rows)
        else:
            rows = np.nonzero(np.diff(sub.indptr) > 0)[0]
        if rows.size == 0:
            continue
        groups.append(
            (
                name,
                pts,
                sub[rows],
                rows,
                np.ascontiguousarray(basis_v),
                pcols,
                slice(cols.start, cols.stop) if is_identity else None,
                joint_term,
            )
        )
    return MapPlan(
        num_rows=m_rows,
        vert_used=vert_used,
        joint_used=joint_used,
        a_compact=a_c,
        row_sum=np.asarray(a_c.sum(axis=1)).ravel(),
        w_row=w_row,
        w_joint=w_joint,
        w_value=w_value,
        t_entry=t_entry,
        t_key=t_key,
        t_coef=t_coef,
        groups=tuple(groups),
    )


def keypoint_plan(model: BodyModel) -> MapPlan:
    """The (cached) plan of the model's keypoint regressor."""
    s = _structure(model)
    if s.keypoint_plan is None:
        object.__setattr__(s, "keypoint_plan", make_map_plan(model, model.keypoint_regressor, "output"))
    return s.keypoint_plan


def _identity_joint_terms(model: BodyModel, out: LbsOutput) -> np.ndarray:
    """H (J, 3, Ks) = dGt/dbeta - GA dJ/dbeta."""
    ga, jsd = out.world_linear, model.joint_shapedirs  # (J, 3, 3), (J, 3, Ks)
    dgt = np.empty_like(jsd)
    dgt[0] = jsd[0]
    par = model.parents
    for lev in _structure(model).levels:
        p = par[lev]
        # dGt_j = dGt_p + GA_p (dJ_j - dJ_p)
        dgt[lev] = dgt[p] + ga[p] @ (jsd[lev] - jsd[p])
    return dgt - ga @ jsd


def map_jacobian(model: BodyModel, out: LbsOutput, plan: MapPlan, sparse: bool = False):
    """Jacobian of ``A @ points`` w.r.t. the packed parameters, at the state `out`.

    Returns (M, 3, P) float64 dense, or, with ``sparse=True``, a (3M, P) CSR array (row 3m + xyz).
    """
    n_j, m_rows, n_p = model.num_joints, plan.num_rows, model.num_params
    ga, gt, jr = out.world_linear, out.world_origin, out.joints_rest
    _, d_loc = local_linear_parts(model, out.params, with_derivative=True)
    # M_kc = GA_p (dA_kc) GA_k^-1, (J, 6, 3, 3); the root's parent part is the identity
    ga_par = np.concatenate([np.eye(3)[None], ga[model.parents[1:]]], axis=0)
    m_kc = ga_par[:, None] @ d_loc @ np.linalg.inv(ga)[:, None]
    # points moved by each of their joints: x_e = GA_j (p_u - J_j) + Gt_j, (E, 3)
    pts = np.concatenate([out.verts_rest[plan.vert_used], jr[plan.joint_used]], axis=0)
    x_e = np.einsum("eab,eb->ea", ga[plan.w_joint], pts[plan.w_row] - jr[plan.w_joint]) + gt[plan.w_joint]
    # Y[c, j, m] = sum_u A_mu w_uj x_uj[c] (c = 0..2), Y[3] = sum_u A_mu w_uj, Y[4] = sum |A_mu| w_uj
    size = n_j * m_rows
    xt = x_e[plan.t_entry]
    y = np.stack(
        [np.bincount(plan.t_key, plan.t_coef * xt[:, c], minlength=size) for c in range(3)]
        + [
            np.bincount(plan.t_key, plan.t_coef, minlength=size),
            np.bincount(plan.t_key, np.abs(plan.t_coef), minlength=size),
        ]
    ).reshape(5, n_j, m_rows)
    y_direct = y[3].copy()  # (J, M) (A W)_mj, for the identity joint term
    for j in range(n_j - 1, 0, -1):  # subtree sums: R_k = sum_{j in desc(k)} Y_j
        y[:, model.parents[j]] += y[:, j]
    # d[k, m] = R_mk - Q_mk Gt_k, (J, M, 3)
    d = np.moveaxis(y[:3], 0, -1) - y[3][:, :, None] * gt[:, None, :]
    cols = model.joint_param_columns  # (J, 6)
    rows_out, cols_out, vals_out = [], [], []
    if sparse:
        jac = None
    else:
        jac = np.zeros((m_rows, 3, n_p))
    # translation
    tsl = model.param_slices["translation"]
    if sparse:
        nzr = np.nonzero(plan.row_sum)[0]
        rows_out.append((3 * nzr[:, None] + np.arange(3)).ravel())
        cols_out.append(np.tile(np.arange(tsl.start, tsl.stop), nzr.size))
        vals_out.append(np.repeat(plan.row_sum[nzr], 3))
    else:
        jac[:, np.arange(3), tsl.start + np.arange(3)] = plan.row_sum[:, None]
    # rotations and bone scales, joint by joint
    for k in range(n_j):
        dofs = np.nonzero(cols[k] >= 0)[0]
        if not dofs.size:
            continue
        mk = m_kc[k, dofs]  # (n, 3, 3)
        if sparse:
            ms = np.nonzero(y[4, k] > 0)[0]
            if not ms.size:
                continue
            v = np.einsum("nab,mb->man", mk, d[k, ms])  # (m, 3, n)
            rows_out.append(np.repeat(3 * ms[:, None] + np.arange(3), dofs.size, axis=1).ravel())
            cols_out.append(np.tile(cols[k, dofs], 3 * ms.size))
            vals_out.append(v.ravel())
        else:
            jac[:, :, cols[k, dofs]] = np.einsum("nab,mb->man", mk, d[k])
    # identity and expression
    h = None
    blended = None
    if plan.groups:
        wu = sp.csr_array(
            (
                plan.w_value,
                plan.w_joint,
                np.concatenate([[0], np.cumsum(np.bincount(plan.w_row, minlength=pts.shape[0]))]),
            ),
            shape=(pts.shape[0], n_j),
        )
        blended = (wu @ ga.reshape(n_j, 9)).reshape(-1, 3, 3)  # (U, 3, 3) sum_j w_uj GA_j
    for _name, gpts, sub, rows, basis, pcols, idcols, joint_term in plan.groups:
        n_k = pcols.size
        moved = np.einsum("nab,nbk->nak", blended[gpts], basis).reshape(gpts.size, 3 * n_k)  # (n, 3K)
        block = sub @ moved  # (R, 3K)
        if joint_term:
            if h is None:
                h = _identity_joint_terms(model, out)  # (J, 3, Ks)
            block = block + y_direct[:, rows].T @ h[:, :, idcols].reshape(n_j, 3 * n_k)
        if sparse:
            rows_out.append(np.repeat(3 * rows[:, None] + np.arange(3), n_k, axis=1).ravel())
            cols_out.append(np.tile(pcols, 3 * rows.size))
            vals_out.append(block.ravel())
        else:
            jac[rows[:, None], :, pcols[None, :]] = np.swapaxes(block.reshape(rows.size, 3, n_k), 1, 2)
    if not sparse:
        return jac
    r = np.concatenate(rows_out) if rows_out else np.zeros(0, np.int64)
    c = np.concatenate(cols_out) if cols_out else np.zeros(0, np.int64)
    v = np.concatenate(vals_out) if vals_out else np.zeros(0)
    return sp.csr_array((v, (r, c)), shape=(3 * m_rows, n_p))


def linear_map_jacobian(
    model: BodyModel, out: LbsOutput, a: sp.sparray | sp.spmatrix, space: str = "output", sparse: bool = False
):
    """Jacobian of ``a @ [verts; joints]`` (see `make_map_plan` for `a` and `space`): (M, 3, P) or CSR (3M, P)."""
    return map_jacobian(model, out, make_map_plan(model, a, space), sparse=sparse)


def keypoint_jacobian(model: BodyModel, out: LbsOutput) -> np.ndarray:
    """(K, 3, P) Jacobian of the model's keypoints."""
    return map_jacobian(model, out, keypoint_plan(model))


def vertex_jacobian(model: BodyModel, out: LbsOutput, vertex_ids: np.ndarray | None = None, sparse: bool = True):
    """Jacobian of the posed output vertices `vertex_ids` (default: all): CSR (3M, P) or dense (M, 3, P)."""
    n_out = model.num_verts_out
    ids = np.arange(n_out) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_out):
        raise ValueError(f"vertex_ids: values in [{ids.min()}, {ids.max()}], expected in [0, {n_out})")
    a = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n_out))
    return linear_map_jacobian(model, out, a, "output", sparse=sparse)


__all__ = [
    "LbsOutput",
    "MapPlan",
    "forward",
    "keypoint_jacobian",
    "keypoint_plan",
    "kinematic_chain",
    "linear_map_jacobian",
    "local_linear_parts",
    "make_map_plan",
    "map_jacobian",
    "rest_shape",
    "vertex_jacobian",
]
