"""The Adam model (paper §5): one mesh, one skeleton, one shape space, assembled from a build over a population.

A build (`pipeline.stages.adam`) leaves, in the *base* model's output vertex space (the Frankenstein's output mesh
the fits were made with): the mean unposed surface and K shape components (`adam_shape`, §5.3) and the learned
detection targets (`adam_targets`, §5.1). `build_adam` turns them into an ordinary `BodyModel` (``blend`` None), so
`tasks.models.lbs` (forward, keypoints, analytic Jacobians) and the fitter run on it unchanged:

- **Mesh.** The base output mesh is the parts' triangles side by side, with a crack (or a small overlap) at each
  seam: each grafted part's seam loop (its longest boundary, as in `tasks.models.frankenstein`) is stitched to the
  nearest boundary loop of the body with a strip of triangles (`stitch_loops`: a zipper by angle around the seam's
  axis, each triangle oriented against the boundary edge it closes). Body islands a replaced region leaves behind
  (pieces with body vertices outside the main piece) are dropped, and so are the vertices no face uses; a part's
  own shells (eyes, mouth interior) stay, and what stays open is the parts' own holes (`Adam.open_loops`). ``source_vertex`` maps each Adam vertex to the base
  vertex it comes from.
- **Shape.** ``verts_template`` is the PCA mean, ``shapedirs`` the K components in standard-deviation units (all of
  them the `body_identity` block: one shape space for body, face and hands; no `face_identity`).
- **Skeleton.** The base skeleton (names, parents, rest frames, rotation kinds, hand bone scales). Rest joints are a
  sparse, sum-to-one regressor of the rest vertices of the main surface (as SMPL's ``J_regressor``), learned from
  the base model's rest surfaces at random identities, ridge-regularised (`learn_joint_regressor`): ``joints_template = R @ template``,
  ``joint_shapedirs = R @ shapedirs``.
- **Skinning and expressions.** The base's blended into output vertices: ``W = C W_internal``,
  ``exprdirs = C exprdirs_internal`` (the face expression basis is kept from the face part).
- **Keypoints.** The learned detection targets where learned, the base's keypoints elsewhere (columns remapped; a
  weight on a dropped vertex is removed and the row renormalised).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from totalcapture.tasks.models.body_model import PART_BODY, BodyModel

logger = logging.getLogger(__name__)

ADAM_FORMAT_VERSION = 1
"""Version of the Adam extras in a model file (`pipeline.io.model_files.save_adam`); bumped when they change."""


@dataclasses.dataclass(frozen=True, eq=False)
class Adam:
    """An Adam model and what it was built from. Sizes: V vertices (= V_out, no blend), K components."""

    model: BodyModel
    """The model (name "adam", ``blend`` None, K identity components, all body_identity)."""
    source_vertex: np.ndarray
    """(V,) int64: index of each vertex in the base model's output mesh (the build's meshes)."""
    shape_stddev: np.ndarray
    """(K,) float64 metres: standard deviation of the training meshes along each component."""
    explained_variance_ratio: np.ndarray
    """(K,) float64: share of the training meshes' variance along each component."""
    open_loops: int = 0
    """Boundary loops left open (the parts' own holes)."""
    detector_regressor: sp.csr_array | None = None
    """(K, V + J) detection targets for the built-in detector's keypoints (paper §5.1: where that detector puts
    each keypoint on this surface), in `model.keypoint_names` order, or None. The fits of detections from that
    detector match these and report `model.keypoint_regressor`'s keypoints (the model's own definitions); its
    source is the metadata's `detector_targets_source`."""

    def fitting_model(self, detector: bool) -> BodyModel:
        """The model whose keypoints the fits match to the detections: with `detector` (the built-in detector's
        detections) and detection targets in the file, `model` with `detector_regressor` as its keypoint
        regressor; otherwise `model`."""
        if not detector or self.detector_regressor is None:
            return self.model
        return dataclasses.replace(self.model, keypoint_regressor=self.detector_regressor)

    @property
    def icp_mask(self) -> np.ndarray:
        """(V,) bool: vertices used by ICP (the body; hands and face masked out, as for the Frankenstein)."""
        return self.model.vertex_part == PART_BODY


# ----------------------------------------------------------------------------------------------- stitching


def _edges(faces: np.ndarray) -> np.ndarray:
    """(3T, 2) directed half-edges of the faces, (a, b) for each corner pair in face order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def boundary_cycle(faces: np.ndarray, loop: np.ndarray, num_verts: int) -> np.ndarray:
    """The vertices of one boundary loop in the order of its half-edges (a -> b as the faces use them).

    faces: (T, 3) triangles; loop: (n,) the vertex set of one loop (`tasks.models.frankenstein.boundary_loops`).
    Raises ValueError if the loop is not a simple cycle (a vertex with two boundary edges leaving it).
    """
    he = _edges(faces)
    und = np.sort(he, axis=1) @ np.array([num_verts, 1])  # undirected edge key
    uniq, counts = np.unique(und, return_counts=True)
    single = np.isin(und, uniq[counts == 1])  # half-edges of edges used by one face
    on = np.zeros(num_verts, dtype=bool)
    on[np.asarray(loop, dtype=np.int64)] = True
    b = he[single & on[he[:, 0]] & on[he[:, 1]]]
    nxt = -np.ones(num_verts, dtype=np.int64)
    out_deg = np.bincount(b[:, 0], minlength=num_verts)
    if np.any(out_deg[on] != 1):
        v = int(np.flatnonzero(on & (out_deg != 1))[0])
        raise ValueError(
            f"boundary loop of {on.sum()} vertices is not a simple cycle (vertex {v} has "
            f"{out_deg[v]} boundary edges leaving it)"
        )
    nxt[b[:, 0]] = b[:, 1]
    start = int(np.flatnonzero(on)[0])
    cycle = [start]
    while True:
        v = int(nxt[cycle[-1]])
        if v == start:
            break
        if v < 0 or len(cycle) > on.sum():
            raise ValueError(f"boundary loop of {on.sum()} vertices does not close into one cycle")
        cycle.append(v)
    if len(cycle) != on.sum():
        raise ValueError(f"boundary loop of {on.sum()} vertices splits into several cycles")
    return np.asarray(cycle, dtype=np.int64)


def _seam_angles(points: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> np.ndarray:
    d = points - centre
    return np.arctan2(d @ axes[1], d @ axes[0])


def _unwrapped(cycle: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cycle turned to increase in angle, started at its smallest angle in [0, 2 pi), with unwrapped angles
    (n + 1,) (the start repeated at the end, 2 pi further)."""
    u = np.unwrap(np.append(theta, theta[0]))
    turn = u[-1] - u[0]
    if abs(abs(turn) - 2 * np.pi) > 1e-6:
        raise ValueError(
            f"seam loop of {cycle.size} vertices does not wind once around the seam's axis (turns {turn:.2f} rad)"
        )
    if turn < 0:
        cycle, theta = cycle[::-1], theta[::-1]
    k = int(np.argmin(np.mod(theta, 2 * np.pi)))
    cycle, theta = np.roll(cycle, -k), np.roll(theta, -k)
    u = np.unwrap(np.append(theta, theta[0]))
    return cycle, u - u[0] + np.mod(theta[0], 2 * np.pi)


def stitch_loops(verts: np.ndarray, faces: np.ndarray, loop_a: np.ndarray, loop_b: np.ndarray) -> np.ndarray:
    """Triangles (n_a + n_b, 3) closing the gap between two boundary loops that face each other across a seam.

    verts: (V, 3) metres; faces: (T, 3) the mesh both loops bound; loop_a, loop_b: (n,) vertex sets of one loop
    each. Both cycles are ordered by angle around the seam's axis (the normal of the best plane through both) and
    zipped: the next triangle advances along the loop whose next vertex has the smaller angle. Each new triangle
    holds one boundary edge and runs it against the face that uses it, so the stitched surface keeps the mesh's
    orientation and every stitched edge is shared by exactly two faces.
    """
    verts = np.asarray(verts, dtype=np.float64)
    n_v = verts.shape[0]
    ca = boundary_cycle(faces, loop_a, n_v)
    cb = boundary_cycle(faces, loop_b, n_v)
    pts = np.concatenate([verts[ca], verts[cb]])
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)  # rows: principal directions
    axes = vt[:2]
    ca, ua = _unwrapped(ca, _seam_angles(verts[ca], centre, axes))
    cb, ub = _unwrapped(cb, _seam_angles(verts[cb], centre, axes))
    if ub[0] - ua[0] > np.pi:  # start both near the same angle
        ub = ub - 2 * np.pi
    na, nb = ca.size, cb.size
    ca, cb = np.append(ca, ca[0]), np.append(cb, cb[0])
    he = _edges(faces)
    present = set((he[:, 0] * n_v + he[:, 1]).tolist())
    tris = []
    i = j = 0
    while i < na or j < nb:
        if j == nb or (i < na and ua[i + 1] <= ub[j + 1]):
            a0, a1, apex = ca[i], ca[i + 1], cb[j]
            i += 1
        else:
            a0, a1, apex = cb[j], cb[j + 1], ca[i]
            j += 1
        # the face bounding the loop uses a0 -> a1 or a1 -> a0; the new triangle runs the edge the other way
        tris.append((a1, a0, apex) if int(a0) * n_v + int(a1) in present else (a0, a1, apex))
    return np.asarray(tris, dtype=np.int64)


def stitched_faces(
    base_faces: np.ndarray, verts: np.ndarray, vertex_part: np.ndarray, seam_loops: dict[int, np.ndarray]
) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """The base output faces with every part's seam loop stitched to the nearest body boundary loop.

    base_faces: (T, 3); verts: (V, 3) metres (the geometry the loops are matched and ordered on); vertex_part: (V,)
    PART_* labels; seam_loops: part label -> (n,) the output vertices of that part's seam loop (its ring 0).
    Returns the faces (T + S, 3) and, per stitched seam, (part label, part loop size, body loop size).
    """
    from totalcapture.tasks.models.frankenstein import boundary_loops

    n_v = verts.shape[0]
    loops = boundary_loops(base_faces, n_v)
    body_loops = [lp for lp in loops if np.all(vertex_part[lp] == PART_BODY)]
    used: set[int] = set()
    new, report = [base_faces.astype(np.int64)], []
    for label, seam in sorted(seam_loops.items()):
        seam = np.asarray(seam, dtype=np.int64)
        part_loop = next((lp for lp in loops if np.intersect1d(lp, seam).size * 2 > seam.size), None)
        if part_loop is None:
            raise ValueError(f"part {label}: its seam ring 0 ({seam.size} vertices) is not a boundary loop of the mesh")
        centre = verts[part_loop].mean(axis=0)
        free = [k for k in range(len(body_loops)) if k not in used]
        if not free:
            raise ValueError(f"part {label}: no body boundary loop left to stitch its seam to")
        k = min(free, key=lambda q: np.linalg.norm(verts[body_loops[q]].mean(axis=0) - centre))
        used.add(k)
        new.append(stitch_loops(verts, base_faces, part_loop, body_loops[k]))
        report.append((int(label), int(part_loop.size), int(body_loops[k].size)))
    return np.concatenate(new), report


def surface_pieces(faces: np.ndarray, vertex_part: np.ndarray) -> np.ndarray:
    """(T,) bool: the faces to keep, the connected piece (faces sharing vertices) with the most faces and every
    piece without a body vertex (a part's own shells: eyes, mouth interior); what is dropped are the body islands
    a replaced region leaves behind.

    faces: (T, 3); vertex_part: (V,) PART_* labels.
    """
    f = np.asarray(faces, dtype=np.int64)
    n_t, n_v = f.shape[0], vertex_part.shape[0]
    rows = np.repeat(np.arange(n_t), 3)
    inc = sp.csr_array((np.ones(3 * n_t), (rows, f.ravel())), shape=(n_t, n_v))  # face-vertex incidence
    _, label = connected_components(inc @ inc.T, directed=False)
    has_body = np.zeros(label.max() + 1, dtype=bool)
    has_body[label[(vertex_part[f] == PART_BODY).any(axis=1)]] = True
    return (label == np.argmax(np.bincount(label))) | ~has_body[label]


# ------------------------------------------------------------------------------------------ joint regressor


def learn_joint_regressor(
    base: BodyModel,
    keep: np.ndarray,
    num_samples: int = 64,
    seed: int = 0,
    num_candidates: int = 400,
    identity_scale: float = 0.5,
    ridge: float = 0.1,
    candidates: np.ndarray | None = None,
) -> sp.csr_array:
    """(J, V_keep) sparse, sum-to-one regressor of rest joints from rest output vertices.

    Learned on the base model's rest surfaces and rest joints at `num_samples` random identities (normal
    coefficients of standard deviation `identity_scale`, seeded; the first sample is the mean), restricted to the
    output vertices `keep` (V_out,) bool: each joint is a weighting of its `num_candidates` nearest vertices (on
    the mean; among `candidates` (V_keep,) bool when given, e.g. the main surface without separate shells) that
    sums to one and reproduces the joint over the samples, with a ridge pull of relative weight `ridge` towards
    uniform weights. Weights may be negative: a convex combination of the surface cannot follow the base's joints
    (its knees move 2-8 cm off any convex weighting of the knee surface as the legs lengthen). The ridge keeps the
    weights small: the exact minimum-norm solution reproduces the base's joints to 1e-6 m but sums weights of
    |w|_1 ~ 1e5 for the head, which put Adam's head joint 0.96 m off its head on a population mean (the meshes of a
    build are not in the base's span); with ridge 0.1 and 400 candidates, on the 12 x 3 population of
    `benchmarks/bench_table1.py` unposed at their fits, the joints are within 46 mm (95 % within 15 mm: clothing).
    """
    from totalcapture.tasks.models.lbs import forward

    rng = np.random.default_rng(seed)
    ps = base.param_slices
    cols = np.r_[ps["body_identity"], ps["face_identity"]]
    keep = np.asarray(keep, dtype=bool)
    verts, joints = [], []
    for s in range(num_samples):
        p = base.default_params()
        if s:
            p[cols] = rng.standard_normal(cols.size) * identity_scale
        out = forward(base, p)
        verts.append(out.verts[keep])
        joints.append(out.joints)
    verts, joints = np.stack(verts), np.stack(joints)  # (S, V, 3), (S, J, 3)
    n_v, n_j = verts.shape[1], joints.shape[1]
    allowed = np.ones(n_v, dtype=bool) if candidates is None else np.asarray(candidates, dtype=bool)
    pool = np.flatnonzero(allowed)
    n_c = min(num_candidates, pool.size)
    rows, cols_out, vals = [], [], []
    for j in range(n_j):
        cand = pool[np.argsort(np.linalg.norm(verts[0, pool] - joints[0, j], axis=1), kind="stable")[:n_c]]
        v = verts[:, cand]  # (S, c, 3)
        ref = v.mean(axis=1, keepdims=True)  # per-sample centre: with sum(w) = 1 it changes nothing
        a = np.transpose(v - ref, (0, 2, 1)).reshape(-1, n_c)  # (S*3, c), row 3s + xyz
        b = (joints[:, j] - ref[:, 0]).reshape(-1)
        scale = max(float(np.linalg.norm(a, 2)), 1e-12)
        rho = 1e3 * scale  # the sum-to-one row
        lhs = np.vstack([a, ridge * scale * np.eye(n_c), np.full((1, n_c), rho)])
        rhs = np.concatenate([b, np.full(n_c, ridge * scale / n_c), [rho]])
        w = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        w = w / w.sum()
        rows.append(np.full(n_c, j)), cols_out.append(cand), vals.append(w)
    return sp.csr_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols_out))), shape=(n_j, n_v))


def main_piece(faces: np.ndarray, num_verts: int) -> np.ndarray:
    """(V,) bool: vertices of the connected piece with the most vertices."""
    f = np.asarray(faces, dtype=np.int64)
    adj = sp.coo_array((np.ones(f.size), (np.repeat(f[:, 0], 3), f.ravel())), shape=(num_verts, num_verts))
    _, label = connected_components(adj, directed=False)
    return label == np.argmax(np.bincount(label))


# -------------------------------------------------------------------------------------------------- build


def _remap_columns(reg: sp.csr_array, vertex_map: np.ndarray, n_new: int, n_joints: int) -> sp.csr_array:
    """Rows of a (K, V_old + J) regressor on the kept vertices (K, V_new + J): `vertex_map` (V_old,) new index or
    -1; weights on dropped vertices are removed and each touched row is rescaled to its old sum."""
    coo = sp.coo_array(reg)
    n_old = vertex_map.size
    is_v = coo.col < n_old
    new_col = np.where(is_v, vertex_map[np.minimum(coo.col, n_old - 1)], n_new + coo.col - n_old)
    ok = new_col >= 0
    old_sum = np.bincount(coo.row, weights=coo.data, minlength=reg.shape[0])
    out = sp.csr_array((coo.data[ok], (coo.row[ok], new_col[ok])), shape=(reg.shape[0], n_new + n_joints))
    new_sum = np.asarray(out.sum(axis=1)).ravel()
    scale = np.divide(old_sum, new_sum, out=np.ones_like(old_sum), where=np.abs(new_sum) > 1e-12)
    return sp.csr_array(sp.diags_array(scale) @ out)


def build_adam(
    base: BodyModel,
    seam_loops: dict[int, np.ndarray],
    mean: np.ndarray,
    components: np.ndarray,
    stddev: np.ndarray,
    explained_variance_ratio: np.ndarray | None = None,
    targets: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    *,
    joint_samples: int = 64,
    seed: int = 0,
    name: str = "adam",
    metadata: dict | None = None,
) -> Adam:
    """Assemble the Adam model from a build over a population (see the module docstring).

    Args:
        base: the model the population was fitted with (its output vertices index everything below).
        seam_loops: part label -> (n,) output vertices of that part's seam loop (`seam_loops_of`).
        mean: (V_out, 3) metres, the mean unposed surface (rest pose, model frame).
        components: (K, V_out, 3) orthonormal shape components.
        stddev: (K,) metres, the training meshes' standard deviation along each component.
        explained_variance_ratio: (K,) (stored as information; None = unknown, NaN).
        targets: (vertex_index (keypoint, support) int, -1 unused; weight (keypoint, support); learned (keypoint,)
            bool), the learned detection targets in the base's keypoint order; None keeps the base's keypoints.
        joint_samples, seed: random identities the joint regressor is learned from (`learn_joint_regressor`).
    """
    n_out = base.num_verts_out
    mean = np.asarray(mean, dtype=np.float64)
    components = np.asarray(components, dtype=np.float64)
    stddev = np.asarray(stddev, dtype=np.float64).ravel()
    if mean.shape != (n_out, 3):
        raise ValueError(f"mean: shape {mean.shape}, expected ({n_out}, 3) (the output vertices of {base.name!r})")
    n_k = stddev.size
    if components.shape != (n_k, n_out, 3):
        raise ValueError(f"components: shape {components.shape}, expected ({n_k}, {n_out}, 3) to match stddev")
    if not (np.isfinite(mean).all() and np.isfinite(components).all() and np.all(stddev > 0)):
        raise ValueError("mean / components / stddev: expected finite values and stddev > 0")
    evr = np.full(n_k, np.nan) if explained_variance_ratio is None else np.asarray(explained_variance_ratio, float)
    # ---- mesh
    faces, report = stitched_faces(base.faces, mean, base.vertex_part, seam_loops)
    piece = surface_pieces(faces, base.vertex_part)
    if not piece.all():
        logger.info("adam: %d face(s) of body islands dropped", int((~piece).sum()))
    faces = faces[piece]
    keep = np.zeros(n_out, dtype=bool)
    keep[faces.ravel()] = True
    source = np.flatnonzero(keep)
    vmap = -np.ones(n_out, dtype=np.int64)
    vmap[source] = np.arange(source.size)
    faces = vmap[faces]
    n_v = source.size
    # ---- shape, skinning, expressions
    template = mean[source]
    shapedirs = np.moveaxis(components[:, source] * stddev[:, None, None], 0, 2)  # (V, 3, K)
    c = base.blend
    w = base.skinning_weights if c is None else sp.csr_array(c @ base.skinning_weights)  # (V_out, J)
    w = sp.csr_array(w[source])
    w.data[w.data < 1e-10] = 0.0
    w.eliminate_zeros()
    w = sp.csr_array(sp.diags_array(1.0 / np.asarray(w.sum(axis=1)).ravel()) @ w)
    ke = base.num_expression
    ed = base.exprdirs.reshape(base.num_verts, 3 * ke)
    exprdirs = (ed if c is None else c @ ed)[source].reshape(n_v, 3, ke)
    # ---- skeleton
    jreg = learn_joint_regressor(base, keep, joint_samples, seed, candidates=main_piece(faces, n_v))  # (J, V)
    joints_template = jreg @ template
    joint_shapedirs = (jreg @ shapedirs.reshape(n_v, 3 * n_k)).reshape(-1, 3, n_k)
    # ---- keypoints
    kreg = _remap_columns(base.keypoint_regressor, vmap, n_v, base.num_joints)
    n_learned = 0
    if targets is not None:
        index, weight, learned = (np.asarray(t) for t in targets)
        if index.shape != weight.shape or index.shape[0] != base.num_keypoints or learned.shape != (index.shape[0],):
            raise ValueError(
                f"targets: vertex_index {index.shape}, weight {weight.shape}, learned {learned.shape}; "
                f"expected ({base.num_keypoints}, support) twice and ({base.num_keypoints},)"
            )
        learned = learned.astype(bool)
        k, s = np.nonzero((index >= 0) & learned[:, None])
        rows = sp.csr_array((weight[k, s], (k, index[k, s])), shape=(base.num_keypoints, n_out + base.num_joints))
        rows = _remap_columns(rows, vmap, n_v, base.num_joints)
        kreg = sp.csr_array(sp.diags_array((~learned).astype(float)) @ kreg + rows)
        n_learned = int(learned.sum())
    model = BodyModel(
        name=name,
        verts_template=template,
        faces=faces,
        shapedirs=shapedirs,
        num_body_identity=n_k,
        exprdirs=exprdirs,
        parents=base.parents,
        joint_names=base.joint_names,
        joints_template=joints_template,
        joint_shapedirs=joint_shapedirs,
        skinning_weights=w,
        joint_frames_rest=base.joint_frames_rest,
        rotation_kind=base.rotation_kind,
        pose_block=base.pose_block,
        keypoint_names=base.keypoint_names,
        keypoint_regressor=kreg,
        vertex_part=base.vertex_part[source],
        metadata={
            "kind": "adam",
            "base_model": base.name,
            "components": n_k,
            "keypoints_learned": n_learned,
            "seams": [list(r) for r in report],
            "vertices_dropped": int(n_out - n_v),
            **(metadata or {}),
        },
    )
    from totalcapture.tasks.models.frankenstein import boundary_loops

    return Adam(
        model=model,
        source_vertex=source.astype(np.int64),
        shape_stddev=stddev,
        explained_variance_ratio=evr,
        open_loops=len(boundary_loops(faces, n_v)),
    )


def seam_loops_of(fm) -> dict[int, np.ndarray]:
    """Part label -> output vertices of its seam ring 0, for a `tasks.models.frankenstein.Frankenstein`."""
    ring0 = fm.seam_ring == 0
    return {
        int(label): fm.internal_to_output[fm.seam_vertex[ring0 & (fm.seam_part == label)]]
        for label in np.unique(fm.seam_part[ring0])
    }


__all__ = [
    "ADAM_FORMAT_VERSION",
    "Adam",
    "boundary_cycle",
    "build_adam",
    "learn_joint_regressor",
    "main_piece",
    "seam_loops_of",
    "stitch_loops",
    "stitched_faces",
    "surface_pieces",
]
