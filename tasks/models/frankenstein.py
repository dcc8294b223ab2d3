"""The Frankenstein builder (paper §3.1): body, face and hand part models of any topology under one skeleton.

The stitched model is an ordinary `BodyModel` whose *internal* vertices are the stacked, aligned part vertices
``[body; face; hand_left; hand_right]`` and whose output mesh is ``C @ internal`` (``BodyModel.blend``), so
`tasks.models.lbs.forward` and the Jacobians work unchanged. Construction:

- **Skeleton.** The body joints that descend from a part's attach joint (e.g. SMPL's hand joints below the wrist,
  a jaw below the head) are removed and the part's joints are grafted in their place: the part root becomes a
  *fixed* child of the attach joint (so the part is driven by the body's head / wrist transform), face joints keep
  their axis-angle rotations (they join ``body_pose``), hand joints become Euler XYZ + bone-scale joints of the
  ``hand_left_*`` / ``hand_right_*`` blocks. Part joint names are prefixed ``"<part>/"``.
- **Alignment Γ.** Each part is first mapped into the body rest frame by its fixed similarity ``alignment``
  (identity for parts cut from the body's own mesh; `fit_similarity` from landmark correspondences for foreign
  parts). Then ``Γ_p(φ_B) = translate(J_attach(φ_B) - J_attach(0)) @ alignment_p``: as the body identity changes,
  the part follows its attach joint. This translation is linear in ``φ_B``, so it is stored as the body-identity
  columns of the part's ``shapedirs`` / ``joint_shapedirs`` (see `frankenstein_gamma`).
- **Blend matrix C.** Body vertices outside every replaced region and all part vertices are output vertices.
  Every row copies one internal vertex, except the part's seam rings: ring r of the seam (r = 0 the boundary loop,
  1 its neighbours) is ``(1 - β_r) part_vertex + β_r body_surface_point`` with ``β = seam_body_weights``
  (default (1, 0.5): the boundary sits on the body surface, the next ring halfway), the body point being the
  barycentric closest point on the body rest surface (ring 0: on the kept body triangles; ring 1: on any).
- **Seam.** Of each part's boundary loops, the longest (the opening the part is attached by; small holes such as
  tear ducts are not seams) is the seam; the seam constraint data (both rings, barycentric correspondences) is kept for the fitter's E_seam.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from totalcapture.tasks.geometry.mesh import closest_points_barycentric, vertex_adjacency
from totalcapture.tasks.geometry.rotations import procrustes
from totalcapture.tasks.models.body_model import (
    BLOCK_BODY,
    BLOCK_FIXED,
    BLOCK_HAND_LEFT,
    BLOCK_HAND_RIGHT,
    PART_BODY,
    PART_FACE,
    PART_HAND_LEFT,
    PART_HAND_RIGHT,
    PART_NAMES,
    ROT_AXIS_ANGLE,
    ROT_EULER_SCALE,
    ROT_FIXED,
    BodyModel,
)

logger = logging.getLogger(__name__)

_PART_LABEL = {"face": PART_FACE, "hand_left": PART_HAND_LEFT, "hand_right": PART_HAND_RIGHT}


# ---------------------------------------------------------------------------------------------- similarity


def fit_similarity(src_pts: np.ndarray, dst_pts: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Least-squares similarity (Umeyama 1991) mapping `src_pts` onto `dst_pts`.

    src_pts, dst_pts: (N, 3) corresponding points (N >= 3, not collinear), metres.
    Returns (4, 4): ``dst ≈ s R src + t`` as ``[[s R, t], [0, 1]]``.
    """
    src = np.asarray(src_pts, dtype=np.float64)
    dst = np.asarray(dst_pts, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape or src.shape[0] < 3:
        raise ValueError(f"src_pts / dst_pts: shapes {src.shape} / {dst.shape}, expected equal (N, 3), N >= 3")
    scale, rot, t, sing = procrustes(src, dst, with_scale=with_scale)
    if sing[1] < 1e-12 * max(sing[0], 1e-300):
        raise ValueError("src_pts: points are collinear or coincident, a similarity is not determined")
    out = np.eye(4)
    out[:3, :3] = float(scale) * rot
    out[:3, 3] = t
    return out


def _split_similarity(sim: np.ndarray, name: str) -> tuple[float, np.ndarray, np.ndarray]:
    sim = np.asarray(sim, dtype=np.float64)
    if sim.shape != (4, 4) or not np.allclose(sim[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected a (4, 4) similarity [[sR, t], [0, 1]], got shape {sim.shape}")
    lin = sim[:3, :3]
    scale = np.cbrt(np.linalg.det(lin))
    rot = lin / scale if scale > 0 else lin
    if scale <= 0 or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6:
        raise ValueError(f"{name}: the linear part is not a positive scale times a rotation")
    return float(scale), rot, sim[:3, 3]


def align_model(model: BodyModel, similarity: np.ndarray) -> BodyModel:
    """The model mapped by a similarity ``x -> s R x + t`` (vertices, joints, bases, joint frames)."""
    s, rot, t = _split_similarity(similarity, "similarity")
    lin = s * rot
    return model.with_changes(
        verts_template=model.verts_template @ lin.T + t,
        joints_template=model.joints_template @ lin.T + t,
        shapedirs=np.einsum("ab,vbk->vak", lin, model.shapedirs),
        exprdirs=np.einsum("ab,vbk->vak", lin, model.exprdirs),
        joint_shapedirs=np.einsum("ab,jbk->jak", lin, model.joint_shapedirs),
        joint_frames_rest=rot @ model.joint_frames_rest,
    )


# -------------------------------------------------------------------------------------------- mesh helpers


def boundary_loops(faces: np.ndarray, num_verts: int) -> list[np.ndarray]:
    """Vertex sets of the boundary loops (connected components of edges used by one triangle)."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = edges[:, 0] * num_verts + edges[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    b = uniq[counts == 1]
    if b.size == 0:
        return []
    e0, e1 = b // num_verts, b % num_verts
    g = sp.coo_array((np.ones(b.size), (e0, e1)), shape=(num_verts, num_verts))
    _, label = connected_components(g, directed=False)
    on = np.zeros(num_verts, dtype=bool)
    on[e0] = on[e1] = True
    return [np.nonzero(on & (label == lab))[0] for lab in np.unique(label[on])]


def _loop_length(verts: np.ndarray, faces: np.ndarray, loop: np.ndarray) -> float:
    """Total length (metres) of the boundary edges (edges used by one triangle) between vertices of `loop`."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[count == 1]
    on = np.zeros(verts.shape[0], dtype=bool)
    on[loop] = True
    b = boundary[on[boundary[:, 0]] & on[boundary[:, 1]]]
    return float(np.linalg.norm(verts[b[:, 0]] - verts[b[:, 1]], axis=1).sum())


# ------------------------------------------------------------------------------------------------- builder


@dataclasses.dataclass(frozen=True)
class PartSpec:
    """One part to graft onto the body."""

    model: BodyModel
    """The part model (ordinary, no blend), in its own frame."""
    replaces: np.ndarray
    """(V_body,) bool: body vertices the part replaces (removed from the output mesh)."""
    attach_joint: str
    """Body joint the part hangs from, e.g. "head", "left_wrist"."""
    alignment: np.ndarray | None = None
    """(4, 4) similarity from the part frame to the body rest frame; None = identity."""


@dataclasses.dataclass(frozen=True, eq=False)
class Frankenstein:
    """A stitched model plus the Frankenstein extras. Sizes: n parts (body first), S seam vertices."""

    model: BodyModel
    """The stitched model: internal vertices are the stacked aligned parts, output = blend @ internal."""
    part_names: tuple[str, ...]
    """("body", then the grafted parts among "face", "hand_left", "hand_right")."""
    part_vertex_start: np.ndarray
    """(n + 1,) int64: internal vertices of part i are [start[i], start[i + 1])."""
    part_joint_start: np.ndarray
    """(n + 1,) int64: merged joints of part i are [start[i], start[i + 1]) (body: its kept joints)."""
    body_joint_map: np.ndarray
    """(J_body,) int64: merged index of each body-part joint, -1 where removed by a graft."""
    attach_joint: np.ndarray
    """(n,) int64: merged index of each part's attach joint (-1 for the body)."""
    alignment: np.ndarray
    """(n, 4, 4): fixed similarity of each part into the body rest frame (identity for the body)."""
    seam_vertex: np.ndarray
    """(S,) int64: internal index of each seam vertex (a part vertex)."""
    seam_ring: np.ndarray
    """(S,) int8: 0 = boundary loop, 1 = the next ring."""
    seam_part: np.ndarray
    """(S,) int8: PART_* label of the seam vertex's part."""
    seam_body_verts: np.ndarray
    """(S, 3) int64: internal indices of the body triangle holding the correspondence."""
    seam_body_bary: np.ndarray
    """(S, 3) float64: barycentric coordinates of the correspondence on that triangle (rest surface)."""
    internal_to_output: np.ndarray
    """(V,) int64: output row that carries each internal vertex (-1 for replaced body vertices)."""

    @property
    def icp_mask(self) -> np.ndarray:
        """(V_out,) bool: output vertices used by ICP (the body part; hands and face masked out)."""
        return self.model.vertex_part == PART_BODY

    @property
    def hand_mask(self) -> np.ndarray:
        """(V_out,) bool: output vertices of either hand."""
        return np.isin(self.model.vertex_part, (PART_HAND_LEFT, PART_HAND_RIGHT))

    @property
    def face_mask(self) -> np.ndarray:
        """(V_out,) bool: output vertices of the face part."""
        return self.model.vertex_part == PART_FACE

    def seam_map(self, ring: int | None = None) -> sp.csr_array:
        """(S', V + J) CSR in the model's *internal* space: row = part vertex - body correspondence, for
        `tasks.models.lbs.linear_map_jacobian(..., space="internal")` (E_seam). `ring` selects one ring."""
        sel = np.arange(self.seam_vertex.size) if ring is None else np.nonzero(self.seam_ring == ring)[0]
        n = sel.size
        rows = np.concatenate([np.arange(n), np.repeat(np.arange(n), 3)])
        cols = np.concatenate([self.seam_vertex[sel], self.seam_body_verts[sel].ravel()])
        vals = np.concatenate([np.ones(n), -self.seam_body_bary[sel].ravel()])
        shape = (n, self.model.num_verts + self.model.num_joints)
        return sp.csr_array((vals, (rows, cols)), shape=shape)


def _nearest_kept_ancestor(parents: np.ndarray, kept: np.ndarray) -> np.ndarray:
    out = np.arange(parents.size)
    for j in range(parents.size):
        if not kept[j]:
            out[j] = out[parents[j]]
    return out


def _descendants(parents: np.ndarray, root: int) -> np.ndarray:
    """(J,) bool: strict descendants of `root`."""
    inside = np.zeros(parents.size, dtype=bool)
    inside[root] = True
    for j in range(root + 1, parents.size):
        inside[j] = inside[parents[j]]
    inside[root] = False
    return inside


def build_frankenstein(
    body: BodyModel,
    face: PartSpec | None = None,
    hand_left: PartSpec | None = None,
    hand_right: PartSpec | None = None,
    *,
    seam_body_weights: Sequence[float] = (1.0, 0.5),
    keypoint_names: np.ndarray | None = None,
    keypoint_regressor: sp.sparray | None = None,
    name: str = "frankenstein",
) -> Frankenstein:
    """Stitch part models into one Frankenstein model (see the module docstring).

    body: the body part (its identity is the body_identity block). face / hand_left / hand_right: the parts to
    graft (any may be None). seam_body_weights: (β_0, β_1) weight of the body surface in seam rings 0 and 1.
    keypoint_names / keypoint_regressor: (K,) and (K, V_out + J) to use instead of the default (the union of
    the parts' keypoints, part keypoints replacing body keypoints of the same name, body keypoints that touch
    replaced vertices or removed joints dropped).
    """
    if body.blend is not None:
        raise ValueError(f"body: model {body.name!r} is already stitched (has a blend matrix), expected a part")
    beta_w = np.asarray(seam_body_weights, dtype=np.float64)
    if beta_w.shape != (2,) or beta_w.min() < 0 or beta_w.max() > 1:
        raise ValueError(f"seam_body_weights: {seam_body_weights!r}, expected two values in [0, 1]")
    specs = [(n, s) for n, s in (("face", face), ("hand_left", hand_left), ("hand_right", hand_right)) if s]
    n_vb = body.num_verts
    replaced = np.zeros(n_vb, dtype=bool)
    removed_j = np.zeros(body.num_joints, dtype=bool)
    aligned: list[tuple[str, BodyModel, int, np.ndarray]] = []
    for pname, spec in specs:
        m = spec.model
        if m.blend is not None:
            raise ValueError(f"{pname}: model {m.name!r} has a blend matrix, expected a plain part model")
        mask = np.asarray(spec.replaces, dtype=bool)
        if mask.shape != (n_vb,):
            raise ValueError(f"{pname}.replaces: shape {mask.shape}, expected ({n_vb},) (one flag per body vertex)")
        attach = body.joint_index(spec.attach_joint)
        sim = np.eye(4) if spec.alignment is None else np.asarray(spec.alignment, dtype=np.float64)
        _split_similarity(sim, f"{pname}.alignment")
        replaced |= mask
        removed_j |= _descendants(body.parents, attach)
        aligned.append((pname, m if spec.alignment is None else align_model(m, sim), attach, sim))
    for pname, _, attach, _ in aligned:
        if removed_j[attach]:
            raise ValueError(f"{pname}.attach_joint: {body.joint_names[attach]!r} lies inside another graft")

    # ---- skeleton
    kept_j = ~removed_j
    body_map = -np.ones(body.num_joints, dtype=np.int64)
    body_map[kept_j] = np.arange(int(kept_j.sum()))
    remap_weights = body_map[_nearest_kept_ancestor(body.parents, kept_j)]
    ks_b = body.num_identity
    ks_f = 0
    ke = 0
    face_model = next((m for n, m, _, _ in aligned if n == "face"), None)
    if face_model is not None:
        ks_f, ke = face_model.num_identity, face_model.num_expression
    par = [np.where(body.parents[kept_j] >= 0, body_map[np.maximum(body.parents[kept_j], 0)], -1)]
    names = [body.joint_names[kept_j]]
    kind = [body.rotation_kind[kept_j]]
    block = [body.pose_block[kept_j]]
    jt = [body.joints_template[kept_j]]
    frames = [body.joint_frames_rest[kept_j]]
    jsd = [np.concatenate([body.joint_shapedirs[kept_j], np.zeros((int(kept_j.sum()), 3, ks_f))], axis=2)]
    joint_start = [0, int(kept_j.sum())]
    # ---- vertices
    verts = [body.verts_template]
    sd = [np.concatenate([body.shapedirs, np.zeros((n_vb, 3, ks_f))], axis=2)]
    ed = [np.zeros((n_vb, 3, ke))]
    w_rows, w_cols, w_vals = [], [], []
    wb = body.skinning_weights.tocoo()
    w_rows.append(wb.row), w_cols.append(remap_weights[wb.col]), w_vals.append(wb.data)
    vert_start = [0, n_vb]
    attach_merged = [-1]
    for pname, m, attach, _ in aligned:
        off_j = joint_start[-1]
        off_v = vert_start[-1]
        nj = m.num_joints
        p = m.parents.astype(np.int64) + off_j
        p[0] = body_map[attach]
        par.append(p)
        names.append(np.array([f"{pname}/{n}" for n in m.joint_names]))
        k = m.rotation_kind.copy()
        b = m.pose_block.copy()
        k[0], b[0] = ROT_FIXED, BLOCK_FIXED
        if pname == "face":
            rest = slice(1, None)
            if np.any(k[rest] == ROT_EULER_SCALE):
                raise ValueError(f"face: model {m.name!r} has Euler joints; face joints must be axis-angle or fixed")
            b[rest] = np.where(k[rest] == ROT_AXIS_ANGLE, BLOCK_BODY, BLOCK_FIXED)
        else:
            side = BLOCK_HAND_LEFT if pname == "hand_left" else BLOCK_HAND_RIGHT
            movable = k[1:] != ROT_FIXED
            k[1:] = np.where(movable, ROT_EULER_SCALE, ROT_FIXED)
            b[1:] = np.where(movable, side, BLOCK_FIXED)
            if m.num_identity or m.num_expression:
                logger.info("%s: dropping the identity/expression bases of %r (hands have bone scales)", pname, m.name)
        kind.append(k), block.append(b)
        jt.append(m.joints_template)
        frames.append(m.joint_frames_rest)
        gamma_j = np.broadcast_to(body.joint_shapedirs[attach], (nj, 3, ks_b))  # Γ follows the attach joint
        gamma_v = np.broadcast_to(body.joint_shapedirs[attach], (m.num_verts, 3, ks_b))
        if pname == "face":
            jsd.append(np.concatenate([gamma_j, m.joint_shapedirs], axis=2))
            sd.append(np.concatenate([gamma_v, m.shapedirs], axis=2))
            ed.append(m.exprdirs)
        else:
            jsd.append(np.concatenate([gamma_j, np.zeros((nj, 3, ks_f))], axis=2))
            sd.append(np.concatenate([gamma_v, np.zeros((m.num_verts, 3, ks_f))], axis=2))
            ed.append(np.zeros((m.num_verts, 3, ke)))
        verts.append(m.verts_template)
        wp = m.skinning_weights.tocoo()
        w_rows.append(wp.row + off_v), w_cols.append(wp.col + off_j), w_vals.append(wp.data)
        attach_merged.append(int(body_map[attach]))
        joint_start.append(off_j + nj)
        vert_start.append(off_v + m.num_verts)
    n_v, n_j = vert_start[-1], joint_start[-1]
    verts_all = np.concatenate(verts)
    weights = sp.csr_array((np.concatenate(w_vals), (np.concatenate(w_rows), np.concatenate(w_cols))), shape=(n_v, n_j))

    # ---- output vertices, blend matrix, seams
    kept_v = ~replaced
    body_faces = body.faces.astype(np.int64)
    kept_faces = body_faces[kept_v[body_faces].all(1)]
    out_index = -np.ones(n_v, dtype=np.int64)  # internal -> output (copied vertices)
    out_index[np.nonzero(kept_v)[0]] = np.arange(int(kept_v.sum()))
    n_out = int(kept_v.sum())
    labels = [np.full(n_out, PART_BODY, dtype=np.int8)]
    faces_out = [out_index[kept_faces]]
    kept_tree = cKDTree(body.verts_template[kept_v]) if kept_v.any() else None
    seam = {k: [] for k in ("vertex", "ring", "part", "tri", "bary")}
    for (pname, m, _, _), off_v in zip(aligned, vert_start[1:-1]):
        idx = off_v + np.arange(m.num_verts)
        out_index[idx] = n_out + np.arange(m.num_verts)
        n_out += m.num_verts
        labels.append(np.full(m.num_verts, _PART_LABEL[pname], dtype=np.int8))
        faces_out.append(out_index[off_v + m.faces.astype(np.int64)])
        loops = boundary_loops(m.faces, m.num_verts)
        if not loops or kept_tree is None:
            logger.warning("%s: part %r has no boundary loop facing the body; no seam", pname, m.name)
            continue
        # the opening a part is attached by is its longest boundary; small holes (tear ducts, nostrils) are not
        ring0 = loops[int(np.argmax([_loop_length(m.verts_template, m.faces, lp) for lp in loops]))]
        on0 = np.zeros(m.num_verts, dtype=bool)
        on0[ring0] = True
        adj = vertex_adjacency(m.faces, m.num_verts)
        ring1 = np.nonzero((adj @ on0.astype(float) > 0) & ~on0)[0]
        for r, ring, tri_faces in ((0, ring0, kept_faces if kept_faces.size else body_faces), (1, ring1, body_faces)):
            if not ring.size:
                continue
            tri, bary, _ = closest_points_barycentric(body.verts_template, tri_faces, m.verts_template[ring])
            seam["vertex"].append(off_v + ring)
            seam["ring"].append(np.full(ring.size, r, dtype=np.int8))
            seam["part"].append(np.full(ring.size, _PART_LABEL[pname], dtype=np.int8))
            seam["tri"].append(tri_faces[tri])
            seam["bary"].append(bary)
    seam_arr = {
        k: (np.concatenate(v) if v else np.zeros((0, 3) if k in ("tri", "bary") else 0)) for k, v in seam.items()
    }
    seam_arr["vertex"] = seam_arr["vertex"].astype(np.int64)
    seam_arr["tri"] = seam_arr["tri"].astype(np.int64).reshape(-1, 3)
    seam_arr["bary"] = seam_arr["bary"].reshape(-1, 3)
    # C: copy rows, then seam rows blended with the body correspondence
    copied = np.nonzero(out_index >= 0)[0]
    rows = [out_index[copied]]
    cols = [copied]
    vals = [np.ones(copied.size)]
    bw = beta_w[seam_arr["ring"].astype(np.int64)] if seam_arr["ring"].size else np.zeros(0)
    vals[0][np.searchsorted(copied, seam_arr["vertex"])] = 1.0 - bw
    srow = out_index[seam_arr["vertex"]]
    rows.append(np.repeat(srow, 3)), cols.append(seam_arr["tri"].ravel())
    vals.append((bw[:, None] * seam_arr["bary"]).ravel())
    blend = sp.csr_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_out, n_v))
    blend.eliminate_zeros()

    # ---- keypoints
    if keypoint_regressor is None:
        keypoint_names, keypoint_regressor = _default_keypoints(
            body, aligned, vert_start, joint_start, out_index, body_map, n_out, n_j, replaced
        )
    merged = BodyModel(
        name=name,
        verts_template=verts_all,
        faces=np.concatenate(faces_out),
        shapedirs=np.concatenate(sd),
        num_body_identity=ks_b,
        exprdirs=np.concatenate(ed),
        parents=np.concatenate(par),
        joint_names=np.concatenate(names),
        joints_template=np.concatenate(jt),
        joint_shapedirs=np.concatenate(jsd),
        skinning_weights=weights,
        joint_frames_rest=np.concatenate(frames),
        rotation_kind=np.concatenate(kind),
        pose_block=np.concatenate(block),
        keypoint_names=np.asarray(keypoint_names),
        keypoint_regressor=keypoint_regressor,
        vertex_part=np.concatenate(labels),
        blend=blend,
        metadata={
            "kind": "frankenstein",
            "parts": {"body": body.name, **{n: m.name for n, m, _, _ in aligned}},
            "seam_body_weights": beta_w.tolist(),
        },
    )
    return Frankenstein(
        model=merged,
        part_names=("body", *[n for n, _, _, _ in aligned]),
        part_vertex_start=np.asarray(vert_start, dtype=np.int64),
        part_joint_start=np.asarray(joint_start, dtype=np.int64),
        body_joint_map=body_map,
        attach_joint=np.asarray(attach_merged, dtype=np.int64),
        alignment=np.stack([np.eye(4)] + [s for _, _, _, s in aligned]),
        seam_vertex=seam_arr["vertex"],
        seam_ring=seam_arr["ring"].astype(np.int8),
        seam_part=seam_arr["part"].astype(np.int8),
        seam_body_verts=seam_arr["tri"],
        seam_body_bary=seam_arr["bary"].astype(np.float64),
        internal_to_output=out_index,
    )


def _default_keypoints(body, aligned, vert_start, joint_start, out_index, body_map, n_out, n_j, replaced):
    rows_names: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    # body keypoints whose columns survive
    reg = body.keypoint_regressor
    nvb = body.num_verts
    for r, kname in enumerate(body.keypoint_names):
        c = reg.indices[reg.indptr[r] : reg.indptr[r + 1]]
        v = reg.data[reg.indptr[r] : reg.indptr[r + 1]]
        is_v = c < nvb
        if np.any(replaced[c[is_v]]) or np.any(body_map[c[~is_v] - nvb] < 0):  # replaced / removed
            continue
        rows_names[str(kname)] = (
            np.where(is_v, out_index[np.minimum(c, nvb - 1)], n_out + body_map[np.maximum(c - nvb, 0)]),
            v,
        )
    for (_, m, _, _), off_v, off_j in zip(aligned, vert_start[1:-1], joint_start[1:-1]):
        reg = m.keypoint_regressor
        for r, kname in enumerate(m.keypoint_names):
            c = reg.indices[reg.indptr[r] : reg.indptr[r + 1]]
            v = reg.data[reg.indptr[r] : reg.indptr[r + 1]]
            is_v = c < m.num_verts
            rows_names[str(kname)] = (
                np.where(
                    is_v,
                    out_index[off_v + np.minimum(c, m.num_verts - 1)],
                    n_out + off_j + np.maximum(c - m.num_verts, 0),
                ),
                v,
            )
    names = list(rows_names)
    rows = np.concatenate([np.full(rows_names[n][0].size, i) for i, n in enumerate(names)]) if names else []
    cols = np.concatenate([rows_names[n][0] for n in names]) if names else []
    vals = np.concatenate([rows_names[n][1] for n in names]) if names else []
    return np.array(names, dtype=str), sp.csr_array((vals, (rows, cols)), shape=(len(names), n_out + n_j))


def frankenstein_gamma(fm: Frankenstein, body_identity: np.ndarray) -> np.ndarray:
    """(n, 4, 4) alignment transforms Γ_p(φ_B) of the parts (identity for the body), in the body rest frame."""
    phi = np.asarray(body_identity, dtype=np.float64).ravel()
    nb = fm.model.num_body_identity
    if phi.shape != (nb,):
        raise ValueError(f"body_identity: shape {phi.shape}, expected ({nb},)")
    out = fm.alignment.copy()
    for i in range(1, len(fm.part_names)):
        j = fm.attach_joint[i]
        out[i, :3, 3] += fm.model.joint_shapedirs[j, :, :nb] @ phi
    return out


def seam_gap(fm: Frankenstein, verts_out: np.ndarray) -> np.ndarray:
    """(S0,) distance (metres) from each ring-0 seam vertex of `verts_out` (V_out, 3) to the kept body surface."""
    model = fm.model
    faces = model.faces
    body_faces = faces[(model.vertex_part[faces] == PART_BODY).all(1)]
    ring0 = fm.seam_vertex[fm.seam_ring == 0]
    if ring0.size == 0 or body_faces.size == 0:
        return np.zeros(0)
    out_rows = fm.internal_to_output[ring0]
    _, _, pts = closest_points_barycentric(verts_out, body_faces, verts_out[out_rows])
    return np.linalg.norm(pts - verts_out[out_rows], axis=1)


def body_only_baseline(body: BodyModel, rigid_below: Sequence[str] = ("left_wrist", "right_wrist")) -> BodyModel:
    """The body part alone (paper Table 1 "SMPL" column): joints below `rigid_below` (those present) become
    fixed (rigid hands), the expression basis is dropped, and all identity columns are body identity."""
    fixed = np.zeros(body.num_joints, dtype=bool)
    for n in rigid_below:
        if n in set(body.joint_names.tolist()):
            fixed |= _descendants(body.parents, body.joint_index(n))
    kind = np.where(fixed, ROT_FIXED, body.rotation_kind)
    block = np.where(fixed, BLOCK_FIXED, body.pose_block)
    return body.with_changes(
        name=f"{body.name}_body_only",
        rotation_kind=kind,
        pose_block=block,
        exprdirs=np.zeros((body.num_verts, 3, 0)),
        num_body_identity=body.num_identity,
        vertex_part=np.full(body.num_verts_out, PART_BODY, dtype=np.int8) if body.blend is None else body.vertex_part,
        metadata={**body.metadata, "baseline": "body_only"},
    )


__all__ = [
    "Frankenstein",
    "PART_NAMES",
    "PartSpec",
    "align_model",
    "body_only_baseline",
    "boundary_loops",
    "build_frankenstein",
    "fit_similarity",
    "frankenstein_gamma",
    "seam_gap",
]
