"""An animated, skinned glTF 2.0 binary (`.glb`) of a fitted motion: mesh, skeleton (body + both hands), skin,
face expression morph targets and one animation over the captured frames.

Conventions:
- Units metres; axes y-up: every world position is ``WORLD_TO_YUP @ x_world`` (capture world, Panoptic y-down,
  turned 180 degrees about x). The conversion is baked into the root joint's animation, so the file has no extra
  transform node.
- Bind space is the model's rest frame (identity baked into the vertices and joint offsets, neutral expression).
  Joint node j has the model's rest joint frame ``F_j`` as its orientation, so its local TRS per frame is exact:
  translation ``F_p^T (J_j - J_p)``, and ``F_p^T A_j F_j = R S`` (rotation times a diagonal scale: hand bone
  scales are animated node scales; body joints have S = I). The root gets ``C A_0 F_0`` and ``C (J_0 + t)``.
- Skin: the model's skinning weights mapped to the output vertices (Frankenstein's blend matrix C applied to the
  weights and rest positions), cut to the 4 largest influences and renormalized. That is exact except for seam
  vertices (C mixes part vertices with different weights) and vertices with more than 4 influences; for those,
  `refit_skin` fits weights and bind positions to the motion's own frames.
- Face: the expression basis (blend @ exprdirs) as morph targets with per-frame weights = expression coefficients.
- Identity: the mean over the frames is baked into the mesh and the joint offsets. When per-frame fits vary it,
  the deviation is animated exactly by the identity basis as further morph targets (a fixed basis of Ks targets,
  not one target per frame) and by animated joint translations.
The model is plain LBS (no pose-dependent correctives), so nothing else needs baking.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError, Motion, check_writable
from totalcapture.tasks.geometry.rotations import rotmat_to_quat
from totalcapture.tasks.models.body_model import ROT_EULER_SCALE

log = logging.getLogger(__name__)

MAX_INFLUENCES = 4


@dataclasses.dataclass(frozen=True)
class SkinData:
    """The static part of the file: output-vertex rest positions, 4 influences, morph targets, joint rest data.

    verts_bind: (V_out, 3) float64 metres, model rest frame at the mean identity; joints4 (V_out, 4) uint16;
    weights4 (V_out, 4) float32 (rows sum to 1); morphs (M, V_out, 3) float64 metres per unit weight: the Ke
    expression components, then (when the identity varies over the frames) the Ks identity components;
    morph_weights (F, M) per frame: expression coefficients, then identity minus its mean; morph_names (M,);
    joints_bind (J, 3) rest joints at the mean identity; frames_rest (J, 3, 3) the joint frames F_j.
    """

    verts_bind: np.ndarray
    joints4: np.ndarray
    weights4: np.ndarray
    morphs: np.ndarray
    morph_weights: np.ndarray
    morph_names: tuple[str, ...]
    joints_bind: np.ndarray
    frames_rest: np.ndarray


@dataclasses.dataclass(frozen=True)
class JointTracks:
    """Per-frame local TRS of every joint node: translation (F, J, 3), rotation (F, J, 4) quaternions xyzw,
    scale (F, J, 3)."""

    translation: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray


@dataclasses.dataclass(frozen=True)
class GlbStats:
    path: Path
    bytes: int
    vertices: int
    joints: int
    morph_targets: int
    frames: int


def skin_data(motion: Motion) -> SkinData:
    """Rest geometry at the motion's mean identity, 4-influence skin and morph targets on the output vertices."""
    from totalcapture.tasks.models.lbs import rest_shape

    model = motion.model
    verts_rest, joints_bind = rest_shape(model, motion.identity_params())
    blend = model.blend if model.blend is not None else sp.identity(model.num_verts, format="csr")
    verts_bind = blend @ verts_rest  # (V_out, V) @ (V, 3)
    w = sp.csr_array(blend @ model.skinning_weights)  # (V_out, J)
    joints4, weights4 = top_influences(w, MAX_INFLUENCES)

    def basis(dirs: np.ndarray) -> np.ndarray:  # (V, 3, K) -> (K, V_out, 3)
        k = dirs.shape[2]
        flat = dirs.reshape(model.num_verts, 3 * k)  # column a * K + k
        return np.moveaxis((blend @ flat).reshape(-1, 3, k), 2, 0)

    morphs, weights, names = [], [], []
    if model.num_expression:
        morphs.append(basis(model.exprdirs))
        weights.append(motion.block("face_expression"))
        names += [f"expression_{k:03d}" for k in range(model.num_expression)]
    spread = motion.identity_spread()
    if spread > 1e-6:
        log.info(
            "identity varies over the frames (up to %.3g from its mean): animated as identity morph targets "
            "and joint offsets; export a stage after a shared identity for a rig with one body",
            spread,
        )
        cols = np.r_[model.param_slices["body_identity"], model.param_slices["face_identity"]]
        ident = motion.params[:, cols]
        morphs.append(basis(model.shapedirs))
        weights.append(ident - ident.mean(axis=0))
        names += [f"identity_{k:03d}" for k in range(model.num_identity)]
    n_v = verts_bind.shape[0]
    return SkinData(
        verts_bind,
        joints4,
        weights4,
        np.concatenate(morphs) if morphs else np.zeros((0, n_v, 3)),
        np.concatenate(weights, axis=1) if weights else np.zeros((motion.num_frames, 0)),
        tuple(names),
        joints_bind,
        model.joint_frames_rest,
    )


def top_influences(weights: sp.csr_array, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The `k` largest weights of each row of `weights` (V, J), renormalized to sum to 1 in float32.

    Returns joints (V, k) uint16 and weights (V, k) float32 (unused slots: joint 0, weight 0)."""
    dense_rows = weights.shape[0]
    counts = np.diff(weights.indptr)
    if (counts == 0).any():
        raise ExportError(f"skinning weights: vertex {int(np.argmax(counts == 0))} has no influence")
    width = int(counts.max())
    vals = np.zeros((dense_rows, width))
    cols = np.zeros((dense_rows, width), dtype=np.int64)
    pos = np.arange(weights.nnz) - np.repeat(weights.indptr[:-1], counts)  # slot of each entry within its row
    rows = np.repeat(np.arange(dense_rows), counts)
    vals[rows, pos] = weights.data
    cols[rows, pos] = weights.indices
    order = np.argsort(-vals, axis=1, kind="stable")[:, :k]
    top_w = np.take_along_axis(vals, order, axis=1)
    top_j = np.take_along_axis(cols, order, axis=1)
    if top_w.shape[1] < k:
        pad = k - top_w.shape[1]
        top_w = np.pad(top_w, ((0, 0), (0, pad)))
        top_j = np.pad(top_j, ((0, 0), (0, pad)))
    top_j[top_w <= 0] = 0
    top_w = np.maximum(top_w, 0)
    w32 = (top_w / top_w.sum(axis=1, keepdims=True)).astype(np.float32)
    w32[:, 0] += np.float32(1) - w32.sum(axis=1, dtype=np.float32)  # exact float32 sums for the validator
    return top_j.astype(np.uint16), w32


def skinning_matrices(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame model skinning transforms S (F, J, 3, 4) (a rest point p goes to S_j [p; 1], capture world) and
    the model's posed output vertices (F, V_out, 3)."""
    from totalcapture.tasks.models.lbs import forward

    n_f, n_j = motion.num_frames, motion.model.num_joints
    s = np.empty((n_f, n_j, 3, 4))
    verts = np.empty((n_f, motion.model.num_verts_out, 3))
    for f, p in enumerate(motion.params):
        out = forward(motion.model, p)
        s[f, :, :, :3] = out.world_linear
        s[f, :, :, 3] = out.joints - np.einsum("jab,jb->ja", out.world_linear, out.joints_rest)
        verts[f] = out.verts
    return s, verts


def refit_skin(
    skin: SkinData, motion: Motion, vertex_ids: np.ndarray, weight_prior: float = 0.01, rounds: int = 10
) -> SkinData:
    """`skin` with the 4 weights and bind positions of `vertex_ids` refitted to the motion's own frames.

    The seam vertices of a Frankenstein model (rows of the blend matrix that mix part vertices with different
    weights) and vertices with more than 4 influences are not exactly 4-influence LBS. For each such vertex and
    each candidate set of 4 joints (the 4 largest weights, or every 4 of the 5 largest), alternate (a) least
    squares on the weights over every frame (sum to 1, non-negative by an active set, a prior `weight_prior`
    metres towards the renormalized cut weights) and (b) least squares on the bind position, `rounds` times; keep
    the set with the smallest worst-frame error. Batched over vertices and sets. Other vertices are unchanged."""
    if vertex_ids.size == 0:
        return skin
    s, target = skinning_matrices(motion)  # (F, J, 3, 4), (F, V_out, 3)
    model = motion.model
    w_all = sp.csr_array(
        (model.blend if model.blend is not None else sp.identity(model.num_verts)) @ model.skinning_weights
    )
    # candidate sets: (B,) items of (vertex, 4 joints, mask, prior weights)
    item_v, item_j, item_m, item_w = [], [], [], []
    for v in vertex_ids:
        row = slice(w_all.indptr[v], w_all.indptr[v + 1])
        order = np.argsort(-w_all.data[row], kind="stable")[:5]
        cj, cw = w_all.indices[row][order], w_all.data[row][order]
        subsets = [np.arange(cj.size)] if cj.size <= 4 else [np.array(c) for c in itertools.combinations(range(5), 4)]
        for sub in subsets:
            js, m, w0 = np.zeros(4, np.int64), np.zeros(4, bool), np.zeros(4)
            js[: sub.size], m[: sub.size], w0[: sub.size] = cj[sub], True, cw[sub] / cw[sub].sum()
            item_v.append(v)
            item_j.append(js)
            item_m.append(m)
            item_w.append(w0)
    iv, ij, im, w0 = np.array(item_v), np.array(item_j), np.array(item_m), np.array(item_w)
    n_b, n_f = iv.size, motion.num_frames
    sv = np.moveaxis(s[:, ij], 0, 1)  # (B, F, 4, 3, 4)
    morph = np.einsum("fm,mbc->bfc", skin.morph_weights, skin.morphs[:, iv])  # (B, F, 3)
    tgt = np.moveaxis(target[:, iv], 0, 1)  # (B, F, 3)
    p = skin.verts_bind[iv].copy()  # (B, 3)
    w = w0.copy()
    lam2 = weight_prior**2
    for _ in range(rounds):
        rest = np.concatenate([p[:, None] + morph, np.ones((n_b, n_f, 1))], axis=2)  # (B, F, 4)
        cols = np.einsum("bfkac,bfc->bfak", sv, rest).reshape(n_b, 3 * n_f, 4)  # (B, 3F, 4)
        rhs_t = tgt.reshape(n_b, 3 * n_f)
        active = im.copy()
        for _ in range(4):  # active set: drop joints whose weight goes negative
            g = np.einsum("bik,bil->bkl", cols, cols) + lam2 * np.eye(4)
            r = np.einsum("bik,bi->bk", cols, rhs_t) + lam2 * w0
            kkt = np.zeros((n_b, 5, 5))
            kkt[:, :4, :4] = np.where(active[:, :, None] & active[:, None, :], g, 0) + np.eye(4) * ~active[:, :, None]
            kkt[:, :4, 4] = kkt[:, 4, :4] = active
            rr = np.concatenate([np.where(active, r, 0), np.ones((n_b, 1))], axis=1)
            sol = np.linalg.solve(kkt, rr[:, :, None])[:, :4, 0]
            neg = active & (sol < 0)
            if not neg.any():
                break
            active &= ~neg
        w = np.where(active, sol, 0.0)
        # bind position: target - sum_k w_k (A_k morph + t_k) = (sum_k w_k A_k) p
        lin = np.einsum("bk,bfkac->bfac", w, sv[..., :3])  # (B, F, 3, 3)
        off = np.einsum("bk,bfka->bfa", w, sv[..., 3]) + np.einsum("bfac,bfc->bfa", lin, morph)
        lin2 = lin.reshape(n_b, 3 * n_f, 3)
        normal = np.einsum("bia,bic->bac", lin2, lin2)  # (B, 3, 3)
        p = np.linalg.solve(normal, np.einsum("bia,bi->ba", lin2, (tgt - off).reshape(n_b, 3 * n_f))[:, :, None])[
            ..., 0
        ]
    rest = np.concatenate([p[:, None] + morph, np.ones((n_b, n_f, 1))], axis=2)
    pred = np.einsum("bk,bfkac,bfc->bfa", w, sv, rest)
    err = np.linalg.norm(pred - tgt, axis=2).max(axis=1)  # (B,) worst frame
    joints4 = skin.joints4.astype(np.int64).copy()
    weights = skin.weights4.astype(np.float64).copy()
    bind = skin.verts_bind.copy()
    best: dict[int, int] = {}
    for b_i, v in enumerate(iv):
        if v not in best or err[b_i] < err[best[v]]:
            best[v] = b_i
    for v, b_i in best.items():
        order = np.argsort(-w[b_i], kind="stable")
        joints4[v], weights[v], bind[v] = np.where(w[b_i][order] > 0, ij[b_i][order], 0), w[b_i][order], p[b_i]
    w32 = weights.astype(np.float32)
    w32[:, 0] += np.float32(1) - w32.sum(axis=1, dtype=np.float32)
    return dataclasses.replace(skin, verts_bind=bind, weights4=w32, joints4=joints4.astype(np.uint16))


def inexact_vertices(motion: Motion) -> np.ndarray:
    """Output vertices that 4-influence LBS on blended rest positions does not reproduce exactly: seam rows of the
    blend matrix whose part vertices differ in weights, and vertices with more than 4 influences."""
    model = motion.model
    w = sp.csr_array(
        (model.blend if model.blend is not None else sp.identity(model.num_verts)) @ model.skinning_weights
    )
    bad = np.diff(w.indptr) > MAX_INFLUENCES
    if model.blend is not None:
        seam = np.flatnonzero(np.diff(model.blend.indptr) > 1)
        for i in seam:
            srcs = model.blend.indices[model.blend.indptr[i] : model.blend.indptr[i + 1]]
            rows = model.skinning_weights[srcs].toarray()
            bad[i] |= bool(np.abs(rows - rows[0]).max() > 1e-9)
    return np.flatnonzero(bad)


def joint_tracks(motion: Motion, skin: SkinData) -> JointTracks:
    """Local TRS of each joint node at each frame (see the module docstring for the formulas).

    With J_f the rest joints of frame f's identity and J the bind joints (mean identity), node j's local
    translation is ``F_p^T (A_j (J_j - J_fj) + J_fj - J_p)`` (``F_p^T (J_j - J_p)`` when the identity is constant)
    and the root's ``C (A_0 (J_0 - J_f0) + J_f0 + t)``: then node_j @ inverse_bind_j equals the model's skinning
    transform of frame f."""
    from totalcapture.tasks.models.lbs import local_linear_parts, rest_shape

    model = motion.model
    n_f, n_j = motion.num_frames, model.num_joints
    par = model.parents
    fr, jb = skin.frames_rest, skin.joints_bind
    a_loc = np.stack([local_linear_parts(model, p)[0] for p in motion.params])  # (F, J, 3, 3)
    jf = np.stack([rest_shape(model, p)[1] for p in motion.params])  # (F, J, 3) rest joints per frame
    frames_par = np.concatenate([np.eye(3)[None], fr[par[1:]]], axis=0)  # (J, 3, 3) F_p (root: I)
    # M_j = F_p^T A_j F_j (non-root); M_0 = C A_0 F_0
    m = np.einsum("jba,fjbc,jcd->fjad", frames_par, a_loc, fr)  # (F, J, 3, 3)
    m[:, 0] = WORLD_TO_YUP @ a_loc[:, 0] @ fr[0]
    scale = np.linalg.norm(m, axis=2)  # (F, J, 3) column norms
    rot = m / scale[:, :, None, :]
    quat = rotmat_to_quat(rot)  # (F, J, 4) xyzw
    # consecutive quaternions in the same hemisphere (glTF interpolates linearly between keys)
    flip = np.einsum("fjq,fjq->fj", quat[1:], quat[:-1]) < 0
    sign = np.concatenate([np.ones((1, n_j)), np.cumprod(np.where(flip, -1.0, 1.0), axis=0)], axis=0)
    quat *= sign[:, :, None]
    shift = np.einsum("fjab,fjb->fja", a_loc, jb[None] - jf) + jf  # (F, J, 3) A_j (J_j - J_fj) + J_fj
    trans = np.empty((n_f, n_j, 3))
    trans[:, 1:] = np.einsum("jba,fjb->fja", frames_par[1:], shift[:, 1:] - jb[par[1:]][None])
    trans[:, 0] = (WORLD_TO_YUP @ (shift[:, 0] + motion.block("translation")).T).T
    return JointTracks(trans, quat, scale)


def keypoint_std_extras(std: np.ndarray, n_frames: int) -> dict:
    """The glTF scene extras `keypointStd`: {"markers": the 137 marker names (as in the TRC), "unit": "m", "axes":
    "y-up", "values": (frame, marker, 3) nested lists of per-axis standard deviations along the glTF's x, y, z
    (rounded to 0.01 mm; null = unknown)}, one row per animation frame (the scene's `frames`)."""
    from totalcapture.pipeline.io.export_mocap import marker_names, std_yup

    std = np.asarray(std, np.float64)
    if std.shape != (n_frames, len(marker_names()), 3):
        raise ExportError(f"keypoint_std: shape {std.shape}, expected ({n_frames}, {len(marker_names())}, 3)")
    values = np.round(std_yup(std), 5).tolist()
    values = [[[v if np.isfinite(v) else None for v in m] for m in f] for f in values]
    return {
        "markers": marker_names(),
        "unit": "m",
        "axes": "y-up (the scene's)",
        "values": values,
        "what": "per-axis standard deviation of each keypoint's error (joint_uncertainty stage)",
    }


def write_glb(
    path: str | Path, motion: Motion, force: bool = False, refit: bool = True, keypoint_std: np.ndarray | None = None
) -> GlbStats:
    """Write `motion` as an animated, skinned `.glb` (see the module docstring). With `refit` (default), the
    vertices that plain 4-influence LBS cannot reproduce get weights and bind positions fitted to the motion
    (`refit_skin`). With `keypoint_std` (frame, 137, 3) metres (the `joint_uncertainty` stage's per-axis std along
    the capture world's axes, one row per motion frame), the scene's extras get `keypointStd` (`keypoint_std_extras`).
    Errors name the problem."""
    import pygltflib as g

    path = check_writable(path, force)
    model = motion.model
    if model.num_expression == 0:
        log.warning(
            "model %r has no expression blendshapes: the .glb has no face morph targets (the face is rigid)",
            model.name,
        )
    skin = skin_data(motion)
    if refit:
        skin = refit_skin(skin, motion, inexact_vertices(motion))
    tracks = joint_tracks(motion, skin)
    n_f, n_j, ke = motion.num_frames, model.num_joints, skin.morphs.shape[0]
    blob = bytearray()
    views: list = []
    accessors: list = []

    def view(data: np.ndarray, target: int | None = None) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw), target=target))
        blob.extend(raw)
        return len(views) - 1

    def add(data: np.ndarray, ctype: int, atype: str, target: int | None = None, minmax: bool = False) -> int:
        flat = data.reshape(data.shape[0], -1)
        acc = g.Accessor(bufferView=view(data, target), componentType=ctype, count=int(data.shape[0]), type=atype)
        if minmax:
            acc.min = [float(v) for v in flat.min(axis=0)]
            acc.max = [float(v) for v in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    def add_morph(delta: np.ndarray) -> int:
        """A morph target's POSITION offsets (V, 3): sparse (only the moved vertices) when that is smaller."""
        d32 = delta.astype(f32)
        rows = np.flatnonzero(np.any(d32 != 0, axis=1)).astype(np.uint32)
        if rows.size * 16 >= d32.shape[0] * 12 or rows.size == 0:
            return add(d32, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
        sparse = g.Sparse(
            count=int(rows.size),
            indices=g.AccessorSparseIndices(bufferView=view(rows), componentType=g.UNSIGNED_INT),
            values=g.AccessorSparseValues(bufferView=view(d32[rows])),
        )
        accessors.append(
            g.Accessor(
                componentType=g.FLOAT,
                count=int(d32.shape[0]),
                type=g.VEC3,
                sparse=sparse,
                byteOffset=None,
                min=[float(v) for v in np.minimum(d32.min(axis=0), 0)],
                max=[float(v) for v in np.maximum(d32.max(axis=0), 0)],
            )
        )
        return len(accessors) - 1

    f32 = np.float32
    pos = add(skin.verts_bind.astype(f32), g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    jnt = add(skin.joints4, g.UNSIGNED_SHORT, g.VEC4, g.ARRAY_BUFFER)
    wgt = add(skin.weights4, g.FLOAT, g.VEC4, g.ARRAY_BUFFER)
    idx = add(model.faces.astype(np.uint32).reshape(-1), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER)
    targets = [{"POSITION": add_morph(d)} for d in skin.morphs]
    # inverse bind matrices: inverse of [[F_j, J_j], [0, 1]], column-major for glTF
    ibm = np.zeros((n_j, 4, 4))
    ibm[:, :3, :3] = np.swapaxes(skin.frames_rest, 1, 2)
    ibm[:, :3, 3] = -np.einsum("jba,jb->ja", skin.frames_rest, skin.joints_bind)
    ibm[:, 3, 3] = 1.0
    ibm_acc = add(np.swapaxes(ibm, 1, 2).reshape(n_j, 16).astype(f32), g.FLOAT, g.MAT4)

    names = [str(n) for n in model.joint_names]
    children: list[list[int]] = [[] for _ in range(n_j)]
    for j in range(1, n_j):
        children[int(model.parents[j])].append(j + 1)  # node index = joint index + 1 (node 0 is the mesh)
    scaled = model.rotation_kind == ROT_EULER_SCALE
    nodes = [g.Node(name=f"{model.name}_mesh", mesh=0, skin=0)]
    for j in range(n_j):
        node = g.Node(
            name=names[j],
            children=children[j] or [],
            translation=[float(v) for v in tracks.translation[0, j]],
            rotation=[float(v) for v in tracks.rotation[0, j]],
        )
        if scaled[j]:
            node.scale = [float(v) for v in tracks.scale[0, j]]
        nodes.append(node)

    times = (np.arange(n_f) / motion.fps).astype(f32)
    t_acc = add(times, g.FLOAT, g.SCALAR, minmax=True)
    samplers, channels = [], []

    def animate(node: int, path_name: str, values: np.ndarray, atype: str) -> None:
        samplers.append(
            g.AnimationSampler(input=t_acc, output=add(values.astype(f32), g.FLOAT, atype), interpolation="LINEAR")
        )
        channels.append(
            g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=node, path=path_name))
        )

    moving = np.abs(tracks.translation - tracks.translation[:1]).max(axis=(0, 2)) > 0  # (J,) offsets that vary
    moving[0] = True
    for j in range(n_j):
        if moving[j]:
            animate(j + 1, "translation", tracks.translation[:, j], g.VEC3)
        if model.rotation_kind[j] != 2 or j == 0:  # fixed joints keep their static rotation
            animate(j + 1, "rotation", tracks.rotation[:, j], g.VEC4)
        if scaled[j]:
            animate(j + 1, "scale", tracks.scale[:, j], g.VEC3)
    if ke:
        animate(0, "weights", skin.morph_weights.reshape(-1), g.SCALAR)

    prim = g.Primitive(
        attributes=g.Attributes(POSITION=pos, JOINTS_0=jnt, WEIGHTS_0=wgt),
        indices=idx,
        material=0,
        targets=targets or None,
    )
    mesh = g.Mesh(
        name=model.name,
        primitives=[prim],
        weights=[0.0] * ke if ke else None,
        extras={"targetNames": list(skin.morph_names)} if ke else {},
    )
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="totalcapture export (pygltflib)"),
        scene=0,
        scenes=[g.Scene(name="capture", nodes=[0, 1])],
        nodes=nodes,
        meshes=[mesh],
        materials=[
            g.Material(
                name="skin",
                doubleSided=True,
                pbrMetallicRoughness=g.PbrMetallicRoughness(
                    baseColorFactor=[0.8, 0.62, 0.52, 1.0], metallicFactor=0.0, roughnessFactor=0.8
                ),
            )
        ],
        skins=[g.Skin(name="skeleton", joints=list(range(1, n_j + 1)), skeleton=1, inverseBindMatrices=ibm_acc)],
        animations=[g.Animation(name="capture", samplers=samplers, channels=channels)],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
        extras={
            "frames": [int(f) for f in motion.frames],
            "fps": motion.fps,
            "axes": "y-up: (x, -y, -z) of the capture world (Panoptic, y-down); metres",
            **({} if keypoint_std is None else {"keypointStd": keypoint_std_extras(keypoint_std, n_f)}),
        },
    )
    gltf.set_binary_blob(bytes(blob))
    gltf.save_binary(str(path))
    return GlbStats(path, path.stat().st_size, skin.verts_bind.shape[0], n_j, ke, n_f)
