"""Linear blend skinning of a `tasks.models.body_model.BodyModel` and analytic Jacobians of sparse linear maps of it.

Small stateless functions taking the model (its arrays) explicitly, in the style of ``smplx/lbs.py``. The
conventions (joint transforms, rotation parameterisations, keypoint regressor layout) are stated once in the
`tasks.models.body_model` module docstring. Shapes: V internal vertices, V_out output vertices, J joints, Ks identity and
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
and of the skinning weights of the points A touches, times the depth of the tree. `make_map_plan` does all the
parameter-independent bookkeeping once: the (joint k, row m) pairs where some descendant of k touches row m, a
sparse matrix (pairs, skinning entries) that forms the subtree sums with one product, and, for ``sparse=True``,
the CSR layout of the result (row pointers, sorted column indices and the position of every computed value), so
`map_jacobian` only fills a preallocated data array.

Caching (all per model object, invisible in results): the rest shape keeps the last identity / expression
contribution of each basis group, so a call whose identity (or expression) coefficients equal the previous
call's skips that matrix product; the keypoint plan and the all-vertex plan are built once; the rotation
derivatives of a state are computed once per `LbsOutput` and shared by all Jacobians taken at it.
"""

from __future__ import annotations

import dataclasses
import threading
import weakref

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.geometry.rotations import rodrigues_flat
from totalcapture.tasks.models.body_model import ROT_AXIS_ANGLE, ROT_EULER_SCALE, BodyModel

# ------------------------------------------------------------------------------------------ model structure


@dataclasses.dataclass(frozen=True, eq=False)
class _Structure:
    """Static, parameter-independent data derived from a model once (cached per model object)."""

    levels: tuple[np.ndarray, ...]  # joints of depth 1, 2, ... (tree order within a level)
    groups: tuple[tuple, ...]
    # per basis group (name, vertex support (n,), compact basis (n*3, K) for the forward, param columns (K,),
    # basis columns (slice))
    joint_identity_nonzero: np.ndarray  # (Ks,) bool: identity column moves some joint
    aa_joints: np.ndarray  # (Na,) axis-angle joints (root first if it is one)
    aa_cols: np.ndarray  # (Na, 3) their parameter columns
    aa_frames: np.ndarray  # (Na, 3, 3) F_j (identity for the root)
    eu_joints: np.ndarray  # (Ne,) Euler + bone-scale joints
    eu_cols: np.ndarray  # (Ne, 6) their rotation then scale parameter columns
    eu_frames: np.ndarray  # (Ne, 3, 3) F_j
    anc_ptr: np.ndarray  # (J + 1,) CSR pointers of the ancestors-or-self lists
    anc_idx: np.ndarray  # (sum depth + J,) ancestors-or-self of each joint
    trip_rank: np.ndarray  # (J, 2) rank of the joint's rotation / scale column triplet in column order, -1 if none
    trip_col: np.ndarray  # (NT,) first parameter column of each triplet, by rank
    memo: dict  # keypoint / vertex plans and the rest-shape memo
    lock: threading.Lock


_STRUCTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _structure(model: BodyModel) -> _Structure:
    s = _STRUCTURES.get(model)
    if s is not None:
        return s
    n_j = model.num_joints
    depth = np.zeros(n_j, dtype=np.int64)
    for j in range(1, n_j):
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
    jcols = model.joint_param_columns  # (J, 6)
    aa = np.nonzero(model.rotation_kind == ROT_AXIS_ANGLE)[0]
    aa_frames = model.joint_frames_rest[aa].copy()
    aa_frames[aa == 0] = np.eye(3)  # the root rotates in model axes
    eu = np.nonzero(model.rotation_kind == ROT_EULER_SCALE)[0]
    anc_lists = []
    for j in range(n_j):
        chain = [j]
        while model.parents[chain[-1]] >= 0:
            chain.append(int(model.parents[chain[-1]]))
        anc_lists.append(chain)
    anc_ptr = np.concatenate([[0], np.cumsum([len(c) for c in anc_lists])]).astype(np.int64)
    anc_idx = np.concatenate([np.asarray(c, dtype=np.int64) for c in anc_lists])
    # column triplets (3 consecutive columns: a joint's rotation or its bone scales), ranked by column
    starts = jcols[:, [0, 3]]  # (J, 2)
    valid = starts >= 0
    trip_col = np.sort(starts[valid])
    trip_rank = -np.ones((n_j, 2), dtype=np.int64)
    trip_rank[valid] = np.searchsorted(trip_col, starts[valid])
    s = _Structure(
        levels=levels,
        groups=tuple(groups),
        joint_identity_nonzero=np.any(model.joint_shapedirs != 0, axis=(0, 1)),
        aa_joints=aa,
        aa_cols=jcols[aa, :3],
        aa_frames=aa_frames,
        eu_joints=eu,
        eu_cols=jcols[eu],
        eu_frames=model.joint_frames_rest[eu].copy(),
        anc_ptr=anc_ptr,
        anc_idx=anc_idx,
        trip_rank=trip_rank,
        trip_col=trip_col,
        memo={},
        lock=threading.Lock(),
    )
    _STRUCTURES[model] = s
    return s


# ------------------------------------------------------------------------------------------------- forward


@dataclasses.dataclass(frozen=True, eq=False)
class LbsOutput:
    """Result of `forward`. World frame, metres. Arrays are read-only views shared with internal caches."""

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
    """(V, 3) internal vertices after identity and expression, rest pose (read-only)."""
    joints_rest: np.ndarray
    """(J, 3) rest joint centres at this identity."""
    local_linear: np.ndarray
    """(J, 3, 3) local linear part A_j of each joint."""
    world_linear: np.ndarray
    """(J, 3, 3) GA_j, the accumulated linear part."""
    world_origin: np.ndarray
    """(J, 3) Gt_j, joint centres before translation."""
    cache: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)
    """Derivative data shared by the Jacobians taken at this state (filled lazily; not part of the result)."""


def rest_joints(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """(J, 3) fresh joint centres at rest for the identity in `params` (P,): the template's plus its shape offsets."""
    sl = model.param_slices
    beta = params[sl["body_identity"].start : sl["face_identity"].stop]  # (Ks,)
    return model.joints_template + model.joint_shapedirs @ beta  # (J, 3, Ks) @ (Ks,) -> (J, 3)


def _rest_verts(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only rest vertices (V, 3) and their transpose (3, V), and fresh joints (J, 3).

    Memoised per model: the last result, and the last contribution of each basis group (so a call that changes
    only the expression reuses the identity products); see the module docstring."""
    s = _structure(model)
    sl = model.param_slices
    joints = rest_joints(model, params)
    coeffs = params[sl["body_identity"].start : sl["face_expression"].stop]
    key = coeffs.tobytes()
    hit = s.memo.get("rest")
    if hit is not None and hit[0] == key:
        return hit[1], hit[2], joints
    verts = model.verts_template.copy()
    for name, support, compact, _, _ in s.groups:
        c = params[sl[name]]
        if not np.any(c):
            continue
        gkey = c.tobytes()
        ghit = s.memo.get(("rest", name))
        if ghit is not None and ghit[0] == gkey:
            contrib = ghit[1]
        else:
            contrib = (compact @ c).reshape(-1, 3)  # (n*3, K) @ (K,) -> (n, 3)
            s.memo[("rest", name)] = (gkey, contrib)  # one tuple: atomic replacement
        if support.size == verts.shape[0]:
            verts += contrib
        else:
            verts[support] += contrib
    verts_t = np.ascontiguousarray(verts.T)
    verts.setflags(write=False)
    verts_t.setflags(write=False)
    s.memo["rest"] = (key, verts, verts_t)
    return verts, verts_t, joints


def rest_shape(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Internal vertices (V, 3) and joint centres (J, 3) at rest pose for the identity/expression in `params`.

    Repeated calls with unchanged identity (or expression) coefficients reuse the previous basis product.
    """
    params = np.asarray(params, dtype=np.float64)
    if params.shape != (model.num_params,):
        model.unpack_params(params)  # raises the shape error
    verts, _, joints = _rest_verts(model, params)
    return verts.copy(), joints


def _check_scales(model: BodyModel, blocks: dict[str, np.ndarray]) -> None:
    for name in ("hand_left_scale", "hand_right_scale"):
        s = blocks[name]
        if s.size and s.min() <= 0:
            raise ValueError(f"params: block {name!r} has a bone scale {s.min():.3g}, expected scales > 0")


def _axis_matrices(c: np.ndarray, s: np.ndarray, with_derivative: bool):
    """R_x, R_y, R_z (each (n, 3, 3)) of cosines / sines (n, 3) and optionally their angle derivatives."""
    n = c.shape[0]
    m = np.zeros((6 if with_derivative else 3, n, 9))
    cx, cy, cz, sx, sy, sz = c[:, 0], c[:, 1], c[:, 2], s[:, 0], s[:, 1], s[:, 2]
    m[0, :, 0] = 1.0
    m[0, :, 4], m[0, :, 5], m[0, :, 7], m[0, :, 8] = cx, -sx, sx, cx
    m[1, :, 4] = 1.0
    m[1, :, 0], m[1, :, 2], m[1, :, 6], m[1, :, 8] = cy, sy, -sy, cy
    m[2, :, 8] = 1.0
    m[2, :, 0], m[2, :, 1], m[2, :, 3], m[2, :, 4] = cz, -sz, sz, cz
    if with_derivative:
        m[3, :, 4], m[3, :, 5], m[3, :, 7], m[3, :, 8] = -sx, -cx, cx, -sx
        m[4, :, 0], m[4, :, 2], m[4, :, 6], m[4, :, 8] = -sy, cy, -cy, -sy
        m[5, :, 0], m[5, :, 1], m[5, :, 3], m[5, :, 4] = -sz, -cz, cz, -sz
    return m.reshape(-1, n, 3, 3)


def local_linear_parts(model: BodyModel, params: np.ndarray, with_derivative: bool = False):
    """Local linear parts A_j (J, 3, 3) and, optionally, dA (J, 6, 3, 3): d A_j / d q_jc for the joint's three
    rotation parameters then three bone scales (zero where the joint has no such parameter)."""
    params = np.asarray(params, dtype=np.float64)
    if params.shape != (model.num_params,):
        model.unpack_params(params)  # raises the shape error
    s = _structure(model)
    n_j = model.num_joints
    a_loc = np.empty((n_j, 3, 3))
    a_loc[:] = np.eye(3)
    d_loc = np.zeros((n_j, 6, 3, 3)) if with_derivative else None
    if s.aa_joints.size:
        r, dr = rodrigues_flat(params[s.aa_cols], with_derivative)  # (n, 3, 3), (n, 3, 3, 3)
        f = s.aa_frames
        ft = np.swapaxes(f, 1, 2)
        a_loc[s.aa_joints] = f @ r @ ft  # F R F^T
        if with_derivative:
            d_loc[s.aa_joints, :3] = f[:, None] @ dr @ ft[:, None]
    if s.eu_joints.size:
        scale = params[s.eu_cols[:, 3:]]  # (n, 3)
        if scale.min() <= 0:
            _check_scales(model, model.unpack_params(params))
        ang = params[s.eu_cols[:, :3]]
        m = _axis_matrices(np.cos(ang), np.sin(ang), with_derivative)  # (3 or 6, n, 3, 3)
        ryz = m[1] @ m[2]
        r = m[0] @ ryz  # R_x R_y R_z
        f = s.eu_frames
        ft = np.swapaxes(f, 1, 2)
        a_loc[s.eu_joints] = f @ (r * scale[:, None, :]) @ ft  # F R diag(s) F^T
        if with_derivative:
            rx = m[0]
            dr = np.stack([m[3] @ ryz, rx @ m[4] @ m[2], rx @ m[1] @ m[5]], axis=1)  # (n, 3, 3, 3)
            d_loc[s.eu_joints, :3] = f[:, None] @ (dr * scale[:, None, None, :]) @ ft[:, None]
            # d/ds_c: F R E_cc F^T ; (R E_cc)[a, b] = R[a, c] delta_bc
            d_loc[s.eu_joints, 3:] = f[:, None] @ (r[:, None, :, :] * np.eye(3)[None, :, None, :]) @ ft[:, None]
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
        gt[lev] = gt[p] + (ga[p] @ (joints_rest[lev] - joints_rest[p])[:, :, None])[:, :, 0]
    return ga, gt


def forward(model: BodyModel, params: np.ndarray) -> LbsOutput:
    """Posed vertices, joints and keypoints of `model` for packed `params` (P,)."""
    params = np.array(params, dtype=np.float64)  # a private copy: the output refers to it
    if params.shape != (model.num_params,):
        model.unpack_params(params)  # raises the shape error
    params.setflags(write=False)
    verts_rest, verts_rest_t, joints_rest = _rest_verts(model, params)
    a_loc, _ = local_linear_parts(model, params)
    ga, gt = kinematic_chain(model, a_loc, joints_rest)
    trans = params[model.param_slices["translation"]]
    # skinning transform T_j = [GA_j, Gt_j - GA_j J_j]; tj[j, 3b + a] = GA_j[a, b], tj[j, 9 + a] = offset
    tj = np.empty((model.num_joints, 12))
    tj[:, :9] = np.swapaxes(ga, 1, 2).reshape(-1, 9)
    tj[:, 9:] = gt - (ga @ joints_rest[:, :, None])[:, :, 0]
    # blended transforms, transposed so that each coefficient is a contiguous row: (12, V)
    bt = (model.skinning_weights @ tj).T.copy()  # ((V, J) @ (J, 12)).T
    # v[a] = sum_b T[a, b] p[b] + T[a, 3] + t[a], on (3, V) row blocks
    verts_t = bt[9:12]
    verts_t += trans[:, None]
    verts_t += bt[0:3] * verts_rest_t[0]
    verts_t += bt[3:6] * verts_rest_t[1]
    verts_t += bt[6:9] * verts_rest_t[2]
    if model.blend is not None:
        verts = model.blend @ verts_t.T  # (V_out, V) @ (V, 3)
    else:
        verts = np.ascontiguousarray(verts_t.T)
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
    w_points: sp.csr_array  # (U, J) skinning weights of the used points
    pair_joint: np.ndarray  # (Q,) joint k of each (joint, row) pair, sorted by joint then row
    pair_row: np.ndarray  # (Q,) row m
    pair_weight: np.ndarray  # (Q,) sum_{u, j in desc(k)} A_mu w_uj
    pair_map: sp.csr_array  # (Q, E) entry (q, e): A_mu w_e summed over e's joint in desc(k_q), u = point of e
    joint_chunks: tuple  # per joint with parameters: (k, pair start, pair stop, parameter columns (n,))
    groups: tuple  # (name, point idx (n,), A columns (R, n) CSR, rows (R,), basis (n, 3, K), pcols, basis slice,
    # joint term?, (A W) rows (R, J) CSR)
    cache: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)  # lazily: the CSR layout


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
    n_u = used.size
    pos = np.full(n_v + n_j, -1, dtype=np.int64)
    pos[used] = np.arange(n_u)
    a_c = sp.csr_array((a.data, pos[a.indices], a.indptr), shape=(m_rows, n_u))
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
    n_e = w_joint.size
    w_points = sp.csr_array((w_value, w_joint, w_ptr), shape=(n_u, n_j))
    # triples (m, u, e) for A_mu != 0 and e in the skinning row of u
    coo_rows = np.repeat(np.arange(m_rows), np.diff(a_c.indptr))
    u = a_c.indices
    cnt = w_ptr[u + 1] - w_ptr[u]
    t_entry = _expand_ragged(w_ptr[u], cnt)
    t_m = np.repeat(coo_rows, cnt)
    t_coef = np.repeat(a_c.data, cnt) * w_value[t_entry]
    t_joint = w_joint[t_entry]
    # links (triple, ancestor-or-self k of its joint) -> pairs (k, m), sorted by k then m
    s = _structure(model)
    n_anc = s.anc_ptr[t_joint + 1] - s.anc_ptr[t_joint]
    l_joint = s.anc_idx[_expand_ragged(s.anc_ptr[t_joint], n_anc)]
    l_triple = np.repeat(np.arange(t_m.size), n_anc)
    pair_key, l_pair = np.unique(l_joint * m_rows + t_m[l_triple], return_inverse=True)
    pair_joint, pair_row = pair_key // m_rows, pair_key % m_rows
    n_q = pair_key.size
    pair_map = sp.csr_array(
        sp.coo_array((t_coef[l_triple], (l_pair.ravel(), t_entry[l_triple])), shape=(n_q, n_e)).tocsr()
    )
    pair_weight = np.asarray(pair_map.sum(axis=1)).ravel()
    bounds = np.searchsorted(pair_joint, np.arange(n_j + 1))
    cols = model.joint_param_columns
    chunks = []
    for k in range(n_j):
        dofs = np.nonzero(cols[k] >= 0)[0]
        if dofs.size and bounds[k + 1] > bounds[k]:
            chunks.append((k, int(bounds[k]), int(bounds[k + 1]), cols[k, dofs]))
    # (A W)_mj, for the identity joint term
    aw = sp.csr_array(sp.coo_array((t_coef, (t_m, t_joint)), shape=(m_rows, n_j)).tocsr())
    # identity / expression groups restricted to points with a non-zero basis
    groups = []
    for name, support, _, pcols, bcols in s.groups:
        in_support = np.zeros(n_v, dtype=bool)
        in_support[support] = True
        is_identity = name != "face_expression"
        pts = np.nonzero(in_support[vert_used])[0]
        basis_v = model.shapedirs[vert_used[pts], :, bcols] if is_identity else model.exprdirs[vert_used[pts]]
        if is_identity and joint_used.size:
            jb = model.joint_shapedirs[joint_used][:, :, bcols]
            jpts = np.nonzero(np.any(jb != 0, axis=(1, 2)))[0]
            pts = np.concatenate([pts, vert_used.size + jpts])
            basis_v = np.concatenate([basis_v, jb[jpts]], axis=0)
        sub = a_c[:, pts] if pts.size else sp.csr_array((m_rows, 0))
        joint_term = is_identity and bool(np.any(s.joint_identity_nonzero[bcols]))
        touched = np.diff(sub.indptr) > 0
        if joint_term:
            # rows that reach a joint whose H = dGt/dbeta - GA dJ/dbeta can be non-zero for these columns
            h_joints = _identity_joint_support(model, bcols)
            touched |= np.diff(aw[:, h_joints].indptr) > 0
        rows = np.nonzero(touched)[0]
        if rows.size == 0:
            continue
        groups.append(
            (
                name,
                pts,
                sp.csr_array(sub[rows]),
                rows,
                np.ascontiguousarray(basis_v),
                pcols,
                slice(bcols.start, bcols.stop) if is_identity else None,
                joint_term,
                sp.csr_array(aw[rows]) if joint_term else None,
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
        w_points=w_points,
        pair_joint=pair_joint,
        pair_row=pair_row,
        pair_weight=pair_weight,
        pair_map=pair_map,
        joint_chunks=tuple(chunks),
        groups=tuple(groups),
    )


_VECTORISE_PAIRS = 4096  # dense Jacobians of maps with at most this many (joint, row) pairs gather all at once


def _dense_dofs(model: BodyModel, plan: MapPlan):
    """(pair index, dof index, parameter column) of every (pair, parameter) entry, each (N,), cached."""
    hit = plan.cache.get("dense_dofs")
    if hit is None:
        cols = model.joint_param_columns[plan.pair_joint]  # (Q, 6)
        q_idx, c_idx = np.nonzero(cols >= 0)
        hit = (q_idx, c_idx, cols[q_idx, c_idx])
        plan.cache["dense_dofs"] = hit
    return hit


def _identity_joint_support(model: BodyModel, cols: slice) -> np.ndarray:
    """(J,) bool: joints whose H_j (see `_identity_joint_terms`) can be non-zero for the identity columns `cols`:
    the joint or its parent moves with them, or its parent's origin does."""
    moves = np.any(model.joint_shapedirs[:, :, cols] != 0, axis=(1, 2))  # (J,)
    dgt = np.zeros_like(moves)
    dgt[0] = moves[0]
    for j in range(1, model.num_joints):
        p = model.parents[j]
        dgt[j] = dgt[p] or moves[j] or moves[p]
    return dgt | moves


def _sparse_layout(model: BodyModel, plan: MapPlan):
    """CSR layout of the (3M, P) Jacobian: (indptr, indices, translation positions (Mt, 3) and rows (Mt,),
    per joint chunk positions (q, n, 3), per group positions (R, 3, K)), cached in the plan.

    Row 3m + a holds, in column order: the translation column a (if row m sums to non-zero), the column triplets
    of the joints whose subtree touches row m (ranked by column), then the identity / expression columns.
    """
    hit = plan.cache.get("layout")
    if hit is not None:
        return hit
    s = _structure(model)
    m_rows = plan.num_rows
    n_t = s.trip_col.size
    with_dofs = np.zeros(model.num_joints, dtype=bool)
    for k, _, _, _ in plan.joint_chunks:
        with_dofs[k] = True
    # pattern (M, NT): triplet t present in row m
    pattern = np.zeros((m_rows, max(n_t, 1)), dtype=bool)
    qsel = with_dofs[plan.pair_joint]
    for side in (0, 1):
        rank = s.trip_rank[plan.pair_joint, side]
        ok = qsel & (rank >= 0)
        pattern[plan.pair_row[ok], rank[ok]] = True
    n_trip = pattern.sum(axis=1)  # (M,)
    within = np.cumsum(pattern, axis=1) - 1  # (M, NT) index of the triplet within its row
    tr = (plan.row_sum != 0).astype(np.int64)  # (M,)
    in_group = []
    g_total = np.zeros(m_rows, dtype=np.int64)
    for g in plan.groups:
        mask = np.zeros(m_rows, dtype=np.int64)
        mask[g[3]] = 1
        in_group.append(g_total.copy())  # offset of this group's columns within the row's group part
        g_total += mask * g[5].size
    length = tr + 3 * n_trip + g_total  # (M,) entries per row 3m + a
    first = 3 * np.concatenate([[0], np.cumsum(length)[:-1]])  # (M,) start of row 3m
    indptr = np.concatenate([[0], np.cumsum(np.repeat(length, 3))])
    nnz = int(indptr[-1])
    idx_dtype = np.int32 if nnz < 2**31 - 1 else np.int64
    indptr = indptr.astype(idx_dtype)
    indices = np.empty(nnz, dtype=idx_dtype)
    a3 = np.arange(3)
    # translation
    mt = np.nonzero(tr)[0]
    pos_tr = first[mt, None] + a3 * length[mt, None]  # (Mt, 3)
    indices[pos_tr] = model.param_slices["translation"].start + a3
    # joint chunks
    chunk_pos = []
    for k, q0, q1, pcols in plan.joint_chunks:
        ms = plan.pair_row[q0:q1]
        slot = np.empty((ms.size, pcols.size), dtype=np.int64)  # (q, n) offset within the row
        for side in range(pcols.size // 3):
            r = within[ms, s.trip_rank[k, side]]
            slot[:, 3 * side : 3 * side + 3] = 3 * r[:, None] + a3
        p = (first[ms] + tr[ms])[:, None, None] + slot[:, :, None] + a3 * length[ms][:, None, None]  # (q, n, 3)
        indices[p] = pcols[None, :, None]
        chunk_pos.append(p)
    # identity / expression groups
    group_pos = []
    for g, goff in zip(plan.groups, in_group):
        rows, pcols = g[3], g[5]
        base = first[rows] + tr[rows] + 3 * n_trip[rows] + goff[rows]  # (R,)
        p = base[:, None, None] + a3[None, :, None] * length[rows][:, None, None] + np.arange(pcols.size)
        indices[p] = pcols[None, None, :]
        group_pos.append(p)
    layout = (indptr, indices, pos_tr, mt, tuple(chunk_pos), tuple(group_pos))
    plan.cache["layout"] = layout
    return layout


@dataclasses.dataclass(frozen=True, eq=False)
class PointGroup:
    """Rows of a map whose sparse Jacobian (``map_jacobian(..., sparse=True)``) touches the same columns."""

    points: np.ndarray
    """(n,) int64 map rows m (Jacobian rows 3m, 3m + 1, 3m + 2)."""
    cols: np.ndarray
    """(c,) int64 sorted parameter columns: the union of the structural columns of those rows (kept ones only)."""
    pos: np.ndarray
    """(n, 3, c) int64 position of entry (3m + a, cols[k]) in the CSR data; the data's length (one past its end)
    where the entry is structurally zero (a translation column of another axis), for a gather from the data with a
    zero appended."""


def point_group(model: BodyModel, plan: MapPlan, points: np.ndarray, cols: np.ndarray) -> PointGroup:
    """The `PointGroup` of the map rows `points` (n,) on the columns `cols` (c,) sorted, whichever of them their
    Jacobian touches (e.g. a coarse group of many small patterns, one dense product instead of many small ones)."""
    indptr, indices = _sparse_layout(model, plan)[:2]
    n_p = model.num_params
    entry_key = np.repeat(np.arange(indptr.size - 1), np.diff(indptr)) * n_p + indices
    points, cols = np.asarray(points, np.int64), np.asarray(cols, np.int64)
    want = (3 * points[:, None, None] + np.arange(3)[:, None]) * n_p + cols  # (n, 3, c) entry keys
    pos = np.minimum(np.searchsorted(entry_key, want), indices.size - 1)
    return PointGroup(points, cols, np.where(entry_key[pos] == want, pos, indices.size).astype(np.int64))


def point_groups(model: BodyModel, plan: MapPlan, keep: np.ndarray | None = None) -> tuple[PointGroup, ...]:
    """The map's rows grouped by the structural columns of their Jacobian (restricted to the columns `keep` (P,)
    bool; None = all), cached in the plan per `keep`. With them ``J^T W J`` is a sum of small dense products, one
    per group on its own columns, instead of one (3M, P) product: a body vertex touches its kinematic chain's
    rotations, not the hands' or the face's parameters."""
    keep = np.ones(model.num_params, bool) if keep is None else np.asarray(keep, bool)
    slot = ("point_groups", keep.tobytes())
    hit = plan.cache.get(slot)
    if hit is not None:
        return hit
    indptr, indices = _sparse_layout(model, plan)[:2]
    n_rows, n_p = 3 * plan.num_rows, model.num_params
    row_of = np.repeat(np.arange(n_rows), np.diff(indptr))
    entry_key = row_of * n_p + indices  # ascending: rows in order, sorted columns within a row
    present = np.zeros((plan.num_rows, n_p), bool)
    present[row_of // 3, indices] = True
    present &= keep
    packed = np.packbits(present, axis=1)  # one byte string per pattern
    _, first, inverse = np.unique(
        packed.view(np.dtype((np.void, packed.shape[1]))).ravel(), return_index=True, return_inverse=True
    )
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(first.size + 1))
    groups = []
    for g in range(first.size):
        cols = np.flatnonzero(present[first[g]])
        if cols.size == 0:
            continue
        pts = order[bounds[g] : bounds[g + 1]]
        want = (3 * pts[:, None, None] + np.arange(3)[:, None]) * n_p + cols  # (n, 3, c) entry keys
        pos = np.minimum(np.searchsorted(entry_key, want), indices.size - 1)
        pos = np.where(entry_key[pos] == want, pos, indices.size)
        groups.append(PointGroup(pts.astype(np.int64), cols.astype(np.int64), pos.astype(np.int64)))
    out = tuple(groups)
    plan.cache[slot] = out
    return out


def keypoint_plan(model: BodyModel) -> MapPlan:
    """The (cached) plan of the model's keypoint regressor."""
    memo = _structure(model).memo
    if "keypoint_plan" not in memo:
        memo["keypoint_plan"] = make_map_plan(model, model.keypoint_regressor, "output")
    return memo["keypoint_plan"]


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


def _pose_derivatives(model: BodyModel, out: LbsOutput) -> np.ndarray:
    """M_kc = GA_p(k) (dA_kc) GA_k^-1, (J, 6, 3, 3), computed once per state."""
    m_kc = out.cache.get("m_kc")
    if m_kc is None:
        _, d_loc = local_linear_parts(model, out.params, with_derivative=True)
        ga = out.world_linear
        ga_par = np.concatenate([np.eye(3)[None], ga[model.parents[1:]]], axis=0)  # the root's parent part is I
        m_kc = ga_par[:, None] @ d_loc @ np.linalg.inv(ga)[:, None]
        out.cache["m_kc"] = m_kc
    return m_kc


def map_jacobian(
    model: BodyModel,
    out: LbsOutput,
    plan: MapPlan,
    sparse: bool = False,
    project: np.ndarray | None = None,
    columns: np.ndarray | None = None,
):
    """Jacobian of ``A @ points`` w.r.t. the packed parameters, at the state `out`.

    Returns (M, 3, P) float64 dense, or, with ``sparse=True``, a (3M, P) CSR array (row 3m + xyz) with sorted
    column indices; its pattern is structural (fixed by the plan), so it may hold explicit zeros.
    With `project` (M, 3) (e.g. point-to-plane normals), returns instead the dense (M, P) Jacobian of the scalars
    ``project[m] . (A @ points)[m]``, i.e. ``einsum("ma,map->mp", project, J)`` without forming J.
    With `columns` (P,) bool (sparse only): the columns the caller needs; an identity or expression block with
    none of them is not computed (its entries are zero), e.g. under a sequence identity held fixed.
    """
    n_j, m_rows, n_p = model.num_joints, plan.num_rows, model.num_params
    if sparse and project is not None:
        raise ValueError("map_jacobian: `sparse=True` and `project` are exclusive; the projection is dense (M, P)")
    if columns is not None and not sparse:
        raise ValueError("map_jacobian: `columns` needs `sparse=True`")
    if project is not None:
        project = np.asarray(project, dtype=np.float64)
        if project.shape != (m_rows, 3):
            raise ValueError(f"project: shape {project.shape}, expected ({m_rows}, 3), one row per map row")
    ga, gt, jr = out.world_linear, out.world_origin, out.joints_rest
    m_kc = _pose_derivatives(model, out)
    # points moved by each of their joints: x_e = GA_j (p_u - J_j) + Gt_j, (E, 3)
    pts = np.concatenate([out.verts_rest[plan.vert_used], jr[plan.joint_used]], axis=0)
    wj = plan.w_joint
    x_e = (ga[wj] @ (pts[plan.w_row] - jr[wj])[:, :, None])[:, :, 0] + gt[wj]
    # d_q = sum_{u, j in desc(k)} A_mu w_uj x_uj - (sum A_mu w_uj) Gt_k for pairs q = (k, m), (Q, 3)
    d = plan.pair_map @ x_e - plan.pair_weight[:, None] * gt[plan.pair_joint]
    tcols = model.param_slices["translation"].start + np.arange(3)
    if sparse:
        indptr, indices, pos_tr, mt, chunk_pos, group_pos = _sparse_layout(model, plan)
        padded = np.empty(indices.size + 1)  # a zero past the end: see `padded_data`
        padded[-1] = 0.0
        data = padded[:-1]
        data[pos_tr] = plan.row_sum[mt, None]
    elif project is None:
        jac = np.zeros((m_rows, 3, n_p))
        jac[:, np.arange(3), tcols] = plan.row_sum[:, None]
    else:
        jac = np.zeros((m_rows, n_p))
        jac[:, tcols] = plan.row_sum[:, None] * project
        d_proj = None
    # rotations and bone scales: v[q, c, a] = sum_b M_kc[a, b] d_q[b] for pairs q = (k, m)
    chunks = plan.joint_chunks
    if not sparse and d.shape[0] <= _VECTORISE_PAIRS:
        q_idx, c_idx, p_col = _dense_dofs(model, plan)
        v = np.einsum("nab,nb->na", m_kc[plan.pair_joint[q_idx], c_idx], d[q_idx])  # (N, 3)
        rows_q = plan.pair_row[q_idx]
        if project is None:
            jac[rows_q, :, p_col] = v
        else:
            jac[rows_q, p_col] = np.einsum("na,na->n", v, project[rows_q])
        chunks = ()
    for i, (k, q0, q1, pcols) in enumerate(chunks):
        n = pcols.size
        mk = m_kc[k, :n]  # (n, 3a, 3b)
        ms = plan.pair_row[q0:q1]
        if project is not None and d_proj is None:
            d_proj = project[plan.pair_row]  # (Q, 3) the projection of each pair's row
        v = (d[q0:q1] @ mk.reshape(3 * n, 3).T).reshape(q1 - q0, n, 3)
        if project is not None:
            jac[ms[:, None], pcols[None, :]] = np.einsum("qca,qa->qc", v, d_proj[q0:q1])
        elif sparse:
            data[chunk_pos[i]] = v
        else:
            jac[ms[:, None], :, pcols[None, :]] = v
    # identity and expression
    h = None
    if plan.groups:
        blended = (plan.w_points @ ga.reshape(n_j, 9)).reshape(-1, 3, 3)  # (U, 3, 3) sum_j w_uj GA_j
    for i, (_name, gpts, sub, rows, basis, pcols, idcols, joint_term, aw_rows) in enumerate(plan.groups):
        n_k = pcols.size
        if columns is not None and not columns[pcols].any():
            data[group_pos[i]] = 0.0
            continue
        moved = (blended[gpts] @ basis).reshape(gpts.size, 3 * n_k)  # (n, 3, 3) @ (n, 3, K) -> (n, 3K)
        block = sub @ moved  # (R, 3K)
        if joint_term:
            if h is None:
                h = _identity_joint_terms(model, out)  # (J, 3, Ks)
            block += aw_rows @ h[:, :, idcols].reshape(n_j, 3 * n_k)  # (R, J) @ (J, 3K)
        block = block.reshape(rows.size, 3, n_k)
        if sparse:
            data[group_pos[i]] = block
        elif project is None:
            jac[rows[:, None], :, pcols[None, :]] = np.swapaxes(block, 1, 2)
        else:
            jac[rows[:, None], pcols[None, :]] = np.einsum("rak,ra->rk", block, project[rows])
    if not sparse:
        return jac
    result = sp.csr_array((data, indices, indptr), shape=(3 * m_rows, n_p), copy=False)
    result.has_sorted_indices = True
    return result


def padded_data(jac: sp.csr_array) -> np.ndarray:
    """(nnz + 1,) the CSR data of a sparse `map_jacobian` with a zero appended, for gathers where a structurally
    empty entry points one past the data (`PointGroup.pos`): the buffer `map_jacobian` allocated, not a copy."""
    data = jac.data
    base = data.base
    if (
        isinstance(base, np.ndarray)
        and base.ndim == 1
        and base.size == data.size + 1
        and base.dtype == data.dtype
        and base.ctypes.data == data.ctypes.data
        and base[-1] == 0.0
    ):
        return base
    return np.append(data, 0.0)


def linear_map_jacobian(
    model: BodyModel, out: LbsOutput, a: sp.sparray | sp.spmatrix, space: str = "output", sparse: bool = False
):
    """Jacobian of ``a @ [verts; joints]`` (see `make_map_plan` for `a` and `space`): (M, 3, P) or CSR (3M, P)."""
    return map_jacobian(model, out, make_map_plan(model, a, space), sparse=sparse)


def keypoint_jacobian(model: BodyModel, out: LbsOutput) -> np.ndarray:
    """(K, 3, P) Jacobian of the model's keypoints."""
    return map_jacobian(model, out, keypoint_plan(model))


def vertex_jacobian(model: BodyModel, out: LbsOutput, vertex_ids: np.ndarray | None = None, sparse: bool = True):
    """Jacobian of the posed output vertices `vertex_ids` (default: all): CSR (3M, P) or dense (M, 3, P).

    The plan of the last `vertex_ids` (and of all vertices) is cached per model.
    """
    n_out = model.num_verts_out
    ids = np.arange(n_out) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_out):
        raise ValueError(f"vertex_ids: values in [{ids.min()}, {ids.max()}], expected in [0, {n_out})")
    memo = _structure(model).memo
    slot = "vertex_plan_all" if vertex_ids is None else "vertex_plan_ids"
    key = b"" if vertex_ids is None else ids.tobytes()
    hit = memo.get(slot)
    if hit is not None and hit[0] == key:
        plan = hit[1]
    else:
        a = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n_out))
        plan = make_map_plan(model, a, "output")
        memo[slot] = (key, plan)
    return map_jacobian(model, out, plan, sparse=sparse)


__all__ = [
    "LbsOutput",
    "MapPlan",
    "PointGroup",
    "forward",
    "keypoint_jacobian",
    "keypoint_plan",
    "kinematic_chain",
    "linear_map_jacobian",
    "local_linear_parts",
    "make_map_plan",
    "map_jacobian",
    "point_group",
    "point_groups",
    "rest_shape",
    "vertex_jacobian",
]
