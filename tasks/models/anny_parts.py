"""The pure half of the Anny export: PCA in coefficient space, keypoint construction and transfer, part assembly.

`pipeline.build.anny_export` reads Anny (torch), samples identities and writes the files; everything here is numpy
on arrays already in the *model frame* (``p_model = M_ANNY_TO_MODEL @ p_anny``: +X subject's left, +Y up,
+Z forward, metres). The module docstring of `pipeline.build.anny_export` states the construction rules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from totalcapture.schemas.keypoints import BODY_25, FACE_70, HAND_21
from totalcapture.tasks.geometry.mesh import cast_rays, closest_points_exact, raycasting_scene, shared_edge_vertices
from totalcapture.tasks.models.body_model import (
    BLOCK_BODY,
    BLOCK_GLOBAL,
    BLOCK_HAND_LEFT,
    BLOCK_HAND_RIGHT,
    ROT_AXIS_ANGLE,
    ROT_EULER_SCALE,
    BodyModel,
)

M_ANNY_TO_MODEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking Anny's world axes (Z up, -Y forward) to the model frame (Y up, Z forward)."""


def to_model(a: np.ndarray) -> np.ndarray:
    """(..., 3) Anny-frame vectors in the model frame."""
    return np.einsum("ij,...j->...i", M_ANNY_TO_MODEL, a)


def identity_rest(
    verts_template: np.ndarray,
    id_dirs: np.ndarray,
    heads_template: np.ndarray,
    heads_id_dirs: np.ndarray,
    coef_mean: np.ndarray,
    coef_dirs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rest vertices (V, 3) and bone heads (B, 3) at `coef_mean` (C,), and the shape bases (V, 3, K), (B, 3, K) of the
    components `coef_dirs` (K, C), from Anny's template (V, 3) / (B, 3) and identity blendshapes (C, V, 3) /
    (C, B, 3)."""
    verts = verts_template + np.einsum("c,cvx->vx", coef_mean, id_dirs)
    heads = heads_template + np.einsum("c,cbx->bx", coef_mean, heads_id_dirs)
    shape = np.einsum("kc,cvx->vxk", coef_dirs, id_dirs)
    jshape = np.einsum("kc,cbx->bxk", coef_dirs, heads_id_dirs)
    return verts, heads, shape, jshape


def sub_faces(faces: np.ndarray, index: np.ndarray, n_verts: int) -> np.ndarray:
    """Triangles (T', 3) of `faces` whose three vertices are in `index`, renumbered to positions in `index`."""
    inv = -np.ones(n_verts, dtype=np.int64)
    inv[index] = np.arange(len(index))
    f = inv[faces]
    return f[(f >= 0).all(axis=1)]


FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")

# body-part joints: (name, parent, anny bones merged (L side with {s}), centre = head of first or mean of heads)
BODY_JOINTS = (
    ("pelvis", -1, ["root", "pelvis.L", "pelvis.R", "spine05"], None),
    ("left_hip", 0, ["upperleg01.L", "upperleg02.L"], None),
    ("right_hip", 0, ["upperleg01.R", "upperleg02.R"], None),
    ("spine1", 0, ["spine04"], None),
    ("left_knee", 1, ["lowerleg01.L", "lowerleg02.L"], None),
    ("right_knee", 2, ["lowerleg01.R", "lowerleg02.R"], None),
    ("spine2", 3, ["spine03", "spine02"], None),
    ("left_ankle", 4, ["foot.L"], None),
    ("right_ankle", 5, ["foot.R"], None),
    ("spine3", 6, ["spine01"], None),
    (
        "left_foot",
        7,
        [f"toe{t}-{k}.L" for t in range(1, 6) for k in range(1, 4) if not (t == 1 and k == 3)],
        [f"toe{t}-1.L" for t in range(1, 6)],
    ),
    (
        "right_foot",
        8,
        [f"toe{t}-{k}.R" for t in range(1, 6) for k in range(1, 4) if not (t == 1 and k == 3)],
        [f"toe{t}-1.R" for t in range(1, 6)],
    ),
    ("neck", 9, ["neck01", "neck02", "neck03"], None),
    ("left_collar", 9, ["clavicle.L", "shoulder01.L"], None),
    ("right_collar", 9, ["clavicle.R", "shoulder01.R"], None),
    ("head", 12, ["head", "eye.L", "eye.R"], None),
    ("left_shoulder", 13, ["upperarm01.L", "upperarm02.L"], None),
    ("right_shoulder", 14, ["upperarm01.R", "upperarm02.R"], None),
    ("left_elbow", 16, ["lowerarm01.L", "lowerarm02.L"], None),
    ("right_elbow", 17, ["lowerarm01.R", "lowerarm02.R"], None),
    ("left_wrist", 18, ["wrist.L"] + [f"metacarpal{k}.L" for k in range(1, 5)], None),
    ("right_wrist", 19, ["wrist.R"] + [f"metacarpal{k}.R" for k in range(1, 5)], None),
    (
        "left_hand",
        20,
        [f"finger{f}-{k}.L" for f in range(1, 6) for k in range(1, 4)],
        [f"finger{f}-1.L" for f in range(2, 6)],
    ),
    (
        "right_hand",
        21,
        [f"finger{f}-{k}.R" for f in range(1, 6) for k in range(1, 4)],
        [f"finger{f}-1.R" for f in range(2, 6)],
    ),
)


# ----------------------------------------------------------------------------------------------------- PCA
@dataclass
class Pca:
    """PCA of rest meshes in Anny's identity-coefficient space (see module docstring)."""

    coef_mean: np.ndarray  # (822,) reference identity the basis is expressed around (default: the samples' mean)
    coef_dirs: np.ndarray  # (K, 822) coefficient direction of each unit-variance component
    explained: np.ndarray  # (K,) explained variance ratio of each component
    total_std_mm: float  # RMS per-vertex deviation of the samples from their mean, mm
    mean_offset_mm: float = 0.0  # RMS per-vertex distance of the samples' mean from coef_mean, mm


def pca_in_coeff_space(dirs_flat: np.ndarray, coeffs: np.ndarray, k: int, reference: np.ndarray | None = None) -> Pca:
    """PCA of the meshes ``coeffs @ dirs_flat`` (Euclidean metric over the flattened vertex coordinates).

    dirs_flat: (C, D) blendshapes, D = 3 * vertices. coeffs: (N, C) samples. k: components kept.
    reference: (C,) identity the basis is expressed around (``coef_mean``); default the samples' mean. The
    components are always the principal directions of the samples about their own mean.
    """
    mean = coeffs.mean(axis=0)
    cc = coeffs - mean  # (N, C)
    gram = dirs_flat @ dirs_flat.T  # (C, C) = B^T B
    evals, evecs = np.linalg.eigh(gram)
    evals = np.clip(evals, 0.0, None)
    sqrt_gram = (evecs * np.sqrt(evals)) @ evecs.T  # G^(1/2), symmetric
    u, s, _ = np.linalg.svd(cc @ sqrt_gram, full_matrices=False)  # X X^T = C G C^T
    # fix the sign of each component for determinism: largest-magnitude coefficient of u positive
    signs = np.sign(u[np.argmax(np.abs(u), axis=0), np.arange(u.shape[1])])
    u = u * signs
    n = coeffs.shape[0]
    std = s[:k] / np.sqrt(n - 1)
    unit_dirs = (cc.T @ u[:, :k]) / s[:k]  # (C, K): vertex component = B @ w_k, unit norm
    coef_dirs = (unit_dirs * std).T  # (K, C): unit-variance components
    var = s**2
    n_v = dirs_flat.shape[1] / 3
    total = float(np.sqrt(var.sum() / (n - 1) / n_v)) * 1e3
    ref = mean if reference is None else np.asarray(reference, dtype=np.float64)
    offset = float(np.linalg.norm((mean - ref) @ dirs_flat) / np.sqrt(n_v)) * 1e3
    return Pca(
        coef_mean=ref, coef_dirs=coef_dirs, explained=var[:k] / var.sum(), total_std_mm=total, mean_offset_mm=offset
    )


# ------------------------------------------------------------------------------------------- mesh helpers
def _cast(verts, faces, origins, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays (R, 3) on a mesh: hit mask (R,), triangle (R,) (-1 = miss), hit points (R, 3) float64."""
    hits = cast_rays(raycasting_scene(verts, faces), origins, dirs)
    t = hits.t_hit.astype(np.float64)
    hit = np.isfinite(t)
    tri = np.where(hit, hits.triangle, -1)
    pts = origins + np.where(hit, t, 0.0)[:, None] * dirs
    return hit, tri, pts


# ---------------------------------------------------------------------------------------------- keypoints
@dataclass
class SurfacePoint:
    tri: int
    bary: np.ndarray  # (3,)


@dataclass
class KeypointDef:
    """A keypoint on the full Anny mesh: joint combination {bone label: weight} or a surface point."""

    name: str
    joints: dict[str, float] | None = None
    surface: SurfacePoint | None = None


class _Surface:
    """Closest-point / ray queries on the full Anny rest mesh at the mean identity (model frame)."""

    def __init__(self, verts, faces, face_mask=None):
        self.verts, self.faces = verts, faces
        self.sub = np.nonzero(face_mask)[0] if face_mask is not None else np.arange(len(faces))

    def closest(self, p: np.ndarray) -> SurfacePoint:
        tri, bary = closest_points_exact(self.verts, self.faces[self.sub], p[None])
        return SurfacePoint(int(self.sub[tri[0]]), bary[0])

    def ray_front(self, x: float, y: float) -> np.ndarray:
        """Skin point hit by the ray along -Z through (x, y)."""
        hit, tri, pts = _cast(self.verts, self.faces[self.sub], np.array([[x, y, 2.0]]), np.array([[0, 0, -1.0]]))
        if not hit[0]:
            raise RuntimeError(f"keypoint construction: no skin hit at x={x:.4f}, y={y:.4f}")
        return pts[0]

    def point(self, sp_: SurfacePoint) -> np.ndarray:
        return sp_.bary @ self.verts[self.faces[sp_.tri]]


def _chain_at(points: np.ndarray, x: float) -> np.ndarray:
    """Linear interpolation of a chain of 3D points (sorted by x inside) at abscissa x."""
    order = np.argsort(points[:, 0])
    p = points[order]
    return np.array([np.interp(x, p[:, 0], p[:, k]) for k in range(3)])


def build_keypoint_defs(
    faces: np.ndarray,
    segmentation: dict[str, np.ndarray],
    bone_labels: list[str],
    weights: sp.csr_array,
    verts_mean: np.ndarray,
    heads_mean: np.ndarray,
) -> list[KeypointDef]:
    """The 137 keypoints (`TOTAL_137` order) on the full Anny mesh at the mean identity (construction rules: the
    docstring of `pipeline.build.anny_export`).

    Args:
        faces: (T, 3) the full mesh. segmentation: Anny's face segmentation, label -> (T,) bool.
        bone_labels: (B,) Anny bones; weights: (V, B) skinning weights.
        verts_mean, heads_mean: (V, 3), (B, 3) rest vertices and bone heads at the mean identity, model frame.
    """
    seg = segmentation
    skin = _Surface(verts_mean, faces, seg["head"])
    allsurf = _Surface(verts_mean, faces)
    bone = {lab: i for i, lab in enumerate(bone_labels)}
    w = weights.toarray()

    def mirror(sp_: SurfacePoint, surf: _Surface) -> SurfacePoint:
        p = surf.point(sp_) * np.array([-1.0, 1.0, 1.0])
        return surf.closest(p)

    def vertex_point(v: int) -> SurfacePoint:
        t = int(np.nonzero((faces == v).any(axis=1))[0][0])
        b = (faces[t] == v).astype(np.float64)
        return SurfacePoint(t, b)

    # ---- eyes: eyelid rim loops (left eye, +x)
    rim = shared_edge_vertices(faces, seg["head"], seg["eye_cavity.L"])
    if rim.size < 6:
        raise RuntimeError("keypoint construction: left eyelid rim (head / eye_cavity.L boundary) not found")
    rp = verts_mean[rim]
    inner, outer = rp[np.argmin(rp[:, 0])], rp[np.argmax(rp[:, 0])]
    eye_w = outer[0] - inner[0]
    # line between the corners splits upper / lower lids
    t_line = (rp[:, 0] - inner[0]) / eye_w
    y_line = inner[1] + t_line * (outer[1] - inner[1])
    upper, lower = rp[rp[:, 1] >= y_line], rp[rp[:, 1] < y_line]
    upper = np.vstack([inner, upper, outer])
    lower = np.vstack([inner, lower, outer])
    leye = {
        42: skin.closest(inner),
        43: skin.closest(_chain_at(upper, inner[0] + eye_w / 3)),
        44: skin.closest(_chain_at(upper, inner[0] + 2 * eye_w / 3)),
        45: skin.closest(outer),
        46: skin.closest(_chain_at(lower, inner[0] + 2 * eye_w / 3)),
        47: skin.closest(_chain_at(lower, inner[0] + eye_w / 3)),
    }
    y_eye = 0.5 * (inner[1] + outer[1])
    lid_top = upper[:, 1].max()
    # ---- pupils
    ef = np.unique(faces[seg["eye_front.L"]])
    lpupil = vertex_point(int(ef[np.argmax(verts_mean[ef, 2])]))

    # ---- midline profile (x = 0) of the skin
    ys = np.linspace(y_eye - 0.16, y_eye + 0.02, 721)
    hit, _, pts = _cast(
        verts_mean,
        faces[skin.sub],
        np.stack([np.zeros_like(ys), ys, np.full_like(ys, 2.0)], 1),
        np.tile([0.0, 0.0, -1.0], (len(ys), 1)),
    )
    zs = np.where(hit, pts[:, 2], -np.inf)
    # lip line: the mouth cavity loop
    lip = shared_edge_vertices(faces, seg["head"], seg["mouth_cavity"])
    if lip.size < 6:
        raise RuntimeError("keypoint construction: lip line (head / mouth_cavity boundary) not found")
    lp = verts_mean[lip]
    lp = lp[lp[:, 2] > lp[:, 2].max() - 0.03]  # the front (lips), not the inner cavity rim
    y_lip = lp[np.argmin(np.abs(lp[:, 0])), 1]
    sel = (ys > y_lip + 0.01) & (ys < y_eye - 0.01)
    i_tip = np.nonzero(sel)[0][np.argmax(zs[sel])]
    y_tip = ys[i_tip]
    sel = (ys > y_lip + 0.003) & (ys < y_tip)
    y_sn = ys[np.nonzero(sel)[0][np.argmin(zs[sel])]]

    kp_face: dict[int, SurfacePoint] = {}
    # ---- nose bridge and tip
    for k, t in zip(range(27, 31), np.linspace(0.0, 1.0, 4)):
        y = y_eye + t * (y_tip - y_eye)
        kp_face[k] = skin.closest(skin.ray_front(0.0, y))
    # ---- nostrils
    kp_face[33] = skin.closest(skin.ray_front(0.0, y_sn))
    y_al = y_sn + 0.3 * (y_tip - y_sn)
    xs = np.linspace(0.35 * eye_w, 1.0 * eye_w, 131)
    hit, _, pts = _cast(
        verts_mean,
        faces[skin.sub],
        np.stack([xs, np.full_like(xs, y_al), np.full_like(xs, 2.0)], 1),
        np.tile([0.0, 0.0, -1.0], (len(xs), 1)),
    )
    dz = np.diff(np.where(hit, pts[:, 2], np.nan))
    x_al = xs[int(np.nanargmin(dz)) + 1]
    kp_face[35] = skin.closest(skin.ray_front(x_al, y_sn + 0.15 * (y_tip - y_sn)))
    kp_face[34] = skin.closest(skin.ray_front(0.5 * x_al, y_sn + 0.08 * (y_tip - y_sn)))
    # ---- brows (left: 22 inner .. 26 outer)
    for k, t in zip(range(22, 27), np.linspace(0.0, 1.0, 5)):
        x = inner[0] + t * 1.15 * eye_w
        y = lid_top + 0.6 * eye_w + 0.08 * eye_w * np.sin(np.pi * t)
        kp_face[k] = skin.closest(skin.ray_front(x, y))
    kp_face.update(leye)
    # ---- lips
    corner = lp[np.argmax(lp[:, 0])]
    mouth_w = 2 * corner[0]
    y_mid = lp[np.argmin(np.abs(lp[:, 0])), 1]
    lp_line = corner[1] + (y_mid - corner[1]) * 0  # corners' height splits the chains
    up_chain = np.vstack([corner * [-1, 1, 1], lp[lp[:, 1] >= lp_line], corner])
    lo_chain = np.vstack([corner * [-1, 1, 1], lp[lp[:, 1] < lp_line], corner])
    kp_face[64] = skin.closest(corner)
    kp_face[54] = kp_face[64]
    kp_face[62] = skin.closest(_chain_at(up_chain, 0.0))
    kp_face[63] = skin.closest(_chain_at(up_chain, mouth_w / 4))
    kp_face[66] = skin.closest(_chain_at(lo_chain, 0.0))
    kp_face[65] = skin.closest(_chain_at(lo_chain, mouth_w / 4))
    y_up0 = _chain_at(up_chain, 0.0)[1]
    h_up = 0.4 * (y_sn - y_up0)
    h_lo = 1.25 * h_up
    for k_up, k_lo, x in ((51, 57, 0.0), (52, 56, mouth_w / 6), (53, 55, mouth_w / 3)):
        f = np.sqrt(max(0.0, 1 - (2 * x / mouth_w) ** 2))
        kp_face[k_up] = skin.closest(skin.ray_front(x, _chain_at(up_chain, x)[1] + h_up * f))
        kp_face[k_lo] = skin.closest(skin.ray_front(x, _chain_at(lo_chain, x)[1] - h_lo * f))
    # ---- jaw: frontal silhouette of the face skin in front of the ears, below the brows
    hv = np.unique(faces[seg["head"]])
    hp = verts_mean[hv]
    band = hp[(hp[:, 1] > y_eye - 0.06) & (hp[:, 1] < y_eye + 0.02) & (hp[:, 0] > 0)]
    ear_cands = band[band[:, 0] > 0.9 * band[:, 0].max()]
    ear_v = hv[np.argmin(np.linalg.norm(hp - ear_cands.mean(axis=0), axis=1))]
    y_lobot = y_lip - 1.25 * 0.4 * (y_sn - y_lip)
    a_ell, b_ell = outer[0], y_eye - y_lobot
    steps = np.arange(0.0, 0.12, 0.001)
    for k in range(8, 17):
        phi = np.deg2rad(190.0 + 10.0 * k)
        d = np.array([np.cos(phi), np.sin(phi)])
        r0 = 1.0 / np.sqrt((d[0] / a_ell) ** 2 + (d[1] / b_ell) ** 2)
        xy = np.array([0.0, y_eye]) + (r0 + steps)[:, None] * d
        hit, _, pts = _cast(
            verts_mean,
            faces[skin.sub],
            np.column_stack([xy, np.full(len(xy), 2.0)]),
            np.tile([0.0, 0.0, -1.0], (len(xy), 1)),
        )
        z = np.where(hit, pts[:, 2], -np.inf)
        # occluding contour: last point before the skin turns away (slope > 2.5) or the depth jumps (> 10 mm)
        with np.errstate(invalid="ignore"):  # -inf - -inf where both rays miss: NaN, a stop like a miss
            dz = z[:-1] - z[1:]
        stop = np.nonzero((dz > 0.0025) | ~np.isfinite(dz))[0]
        i = int(stop[0]) if stop.size else len(z) - 1
        kp_face[k] = skin.closest(pts[i])
    if True:  # the chin on the exact midline
        p8 = allsurf.point(kp_face[8])
        kp_face[8] = skin.closest(np.array([0.0, p8[1], p8[2]]))
    # ---- mirror the left side into the right side (FACE_70.mirror)
    mir = FACE_70.mirror
    for k in range(70):
        if k not in kp_face and mir[k] in kp_face and k < 68:
            kp_face[k] = mirror(kp_face[mir[k]], skin)
    # midline points snapped to x = 0 exactly where constructed by rays already; pupils:
    eye_surf = _Surface(verts_mean, faces, seg["eye_front.L"] | seg["eye_front.R"])
    kp_face[69] = lpupil
    kp_face[68] = mirror(lpupil, eye_surf)
    missing = [k for k in range(70) if k not in kp_face]
    if missing:
        raise RuntimeError(f"keypoint construction: FACE_70 points {missing} not constructed")

    # ---- body surface points (left, then mirrored)
    def extremal(bone_label: str, direction: np.ndarray) -> SurfacePoint:
        vs = np.nonzero(w[:, bone[bone_label]] > 0.5)[0]
        return vertex_point(int(vs[np.argmax(verts_mean[vs] @ direction)]))

    body_surf = {
        "LBigToe": extremal("toe1-2.L", np.array([0.0, 0.0, 1.0])),
        "LSmallToe": extremal("toe5-3.L", np.array([0.0, 0.0, 1.0])),
        "LHeel": extremal("foot.L", np.array([0.0, -1.0, -1.0]) / np.sqrt(2)),
        "LEar": vertex_point(int(ear_v)),
    }
    for name in ("BigToe", "SmallToe", "Heel", "Ear"):
        body_surf["R" + name] = mirror(body_surf["L" + name], allsurf)
    body_surf["Nose"] = kp_face[30]
    body_surf["LEye"], body_surf["REye"] = kp_face[69], kp_face[68]
    body_joints = {
        "Neck": {"neck01": 1.0},
        "MidHip": {"upperleg01.L": 0.5, "upperleg01.R": 0.5},
    }
    for side, s in (("R", "R"), ("L", "L")):
        for name, b in (
            ("Shoulder", "upperarm01"),
            ("Elbow", "lowerarm01"),
            ("Wrist", "wrist"),
            ("Hip", "upperleg01"),
            ("Knee", "lowerleg01"),
            ("Ankle", "foot"),
        ):
            body_joints[side + name] = {f"{b}.{s}": 1.0}

    defs: list[KeypointDef] = []
    for name in BODY_25.names:
        if name in body_joints:
            defs.append(KeypointDef(f"body25.{name}", joints=body_joints[name]))
        else:
            defs.append(KeypointDef(f"body25.{name}", surface=body_surf[name]))
    tips_left = {}
    for f in range(1, 6):
        d = heads_mean[bone[f"finger{f}-3.L"]] - heads_mean[bone[f"finger{f}-2.L"]]
        tips_left[f] = extremal(f"finger{f}-3.L", d / np.linalg.norm(d))
    for hand, s in (("hand_left", "L"), ("hand_right", "R")):
        for i, name in enumerate(HAND_21.names):
            if i == 0:
                defs.append(KeypointDef(f"{hand}.{name}", joints={f"wrist.{s}": 1.0}))
                continue
            f, k = 1 + (i - 1) // 4, 1 + (i - 1) % 4
            if k < 4:
                defs.append(KeypointDef(f"{hand}.{name}", joints={f"finger{f}-{k}.{s}": 1.0}))
            else:
                tip = tips_left[f] if s == "L" else mirror(tips_left[f], allsurf)
                defs.append(KeypointDef(f"{hand}.{name}", surface=tip))
    for i, name in enumerate(FACE_70.names):
        defs.append(KeypointDef(f"face70.{name}", surface=kp_face[i]))
    return defs


def keypoint_regressor(
    defs: list[KeypointDef],
    full_verts: np.ndarray,
    full_faces: np.ndarray,
    full_heads: dict[str, np.ndarray],
    model_joint_of_bone: dict[str, int],
    n_joints: int,
    interp: sp.csr_array | None,
    part_verts: np.ndarray,
    part_faces: np.ndarray,
    part_index: np.ndarray | None = None,
) -> sp.csr_array:
    """(K, V_out + J) regressor of the keypoint definitions on a model.

    full_verts / full_faces: the full Anny mean rest mesh; full_heads: bone label -> mean rest head.
    model_joint_of_bone: Anny bone label -> model joint whose centre is exactly that head.
    part_verts / part_faces: the model's mean rest mesh. part_index: (V_out,) full-mesh vertex of each model vertex
    when the model is a vertex subset of the full mesh (exact transfer), else None (closest point).
    """
    n_out = part_verts.shape[0]
    rows, cols, vals = [], [], []
    full_to_part = None
    if part_index is not None:
        full_to_part = -np.ones(full_verts.shape[0], dtype=np.int64)
        full_to_part[part_index] = np.arange(len(part_index))

    def surface_weights(p: np.ndarray, tri: int | None, bary: np.ndarray | None) -> list[tuple[int, float]]:
        if full_to_part is not None and tri is not None:
            idx = full_to_part[full_faces[tri]]
            if np.all(idx >= 0):
                return [(int(i), float(b)) for i, b in zip(idx, bary) if b != 0.0]
        t, b = closest_points_exact(part_verts, part_faces, p[None])
        return [(int(i), float(x)) for i, x in zip(part_faces[t[0]], b[0]) if x != 0.0]

    for r, d in enumerate(defs):
        entries: list[tuple[int, float]] = []
        if d.joints is not None:
            if all(b in model_joint_of_bone for b in d.joints):
                entries = [(n_out + model_joint_of_bone[b], wt) for b, wt in d.joints.items()]
            else:  # joint centre absent from the model: convex combination of nearby surface points
                target = sum(wt * full_heads[b] for b, wt in d.joints.items())
                dist = np.linalg.norm(full_verts - target, axis=1)
                near = np.argsort(dist)[:8]
                a = _convex_weights(full_verts[near], target)
                for v, av in zip(near, a):
                    t = int(np.nonzero((full_faces == v).any(axis=1))[0][0])
                    bary = (full_faces[t] == v).astype(np.float64)
                    entries += [(i, av * x) for i, x in surface_weights(full_verts[v], t, bary)]
        else:
            sp_ = d.surface
            p = sp_.bary @ full_verts[full_faces[sp_.tri]]
            entries = surface_weights(p, sp_.tri, sp_.bary)
        for c, v in entries:
            rows.append(r)
            cols.append(c)
            vals.append(v)
    m = sp.csr_array((vals, (rows, cols)), shape=(len(defs), n_out + n_joints))
    m.sum_duplicates()
    return m


def _convex_weights(points: np.ndarray, target: np.ndarray, iters: int = 2000) -> np.ndarray:
    """Non-negative weights summing to 1 whose combination of `points` (n, 3) is closest to `target` (3,)."""
    n = len(points)
    a = np.full(n, 1.0 / n)
    g = points @ points.T
    step = 1.0 / (np.linalg.eigvalsh(g).max() + 1e-12)
    for _ in range(iters):  # projected gradient on the simplex
        a = _project_simplex(a - step * (g @ a - points @ target))
    return a


def _project_simplex(v: np.ndarray) -> np.ndarray:
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    k = np.nonzero(u - css / np.arange(1, len(v) + 1) > 0)[0][-1]
    return np.maximum(v - css[k] / (k + 1), 0.0)


def merge_matrix(bone_labels: list[str], groups: list[list[str]], default: int) -> sp.csr_array:
    """(B, J) 0/1 map of each Anny bone to the model joint it is merged into (unlisted bones -> default)."""
    col = np.full(len(bone_labels), default)
    for j, g in enumerate(groups):
        for b in g:
            col[bone_labels.index(b)] = j
    return sp.csr_array(
        (np.ones(len(bone_labels)), (np.arange(len(bone_labels)), col)), shape=(len(bone_labels), len(groups))
    )


def centre_matrix(bone_labels: list[str], centres: list[list[str]]) -> np.ndarray:
    """(J, B) averaging matrix: joint centre = mean of the listed bone heads."""
    a = np.zeros((len(centres), len(bone_labels)))
    for j, c in enumerate(centres):
        for b in c:
            a[j, bone_labels.index(b)] = 1.0 / len(c)
    return a


def make_model(
    name: str,
    verts_mean: np.ndarray,
    faces: np.ndarray,
    shapedirs: np.ndarray,
    exprdirs: np.ndarray,
    parents: list[int],
    joint_names: list[str],
    joints_mean: np.ndarray,
    joint_shapedirs: np.ndarray,
    weights: sp.csr_array,
    frames: np.ndarray,
    hand_side: list[str | None],
    kp_names: list[str],
    kp_reg: sp.csr_array,
    part: int,
    metadata: dict,
):
    n_j = len(parents)
    kind = np.full(n_j, ROT_AXIS_ANGLE, dtype=np.int8)
    block = np.full(n_j, BLOCK_BODY, dtype=np.int8)
    fr = np.tile(np.eye(3), (n_j, 1, 1))
    for j, s in enumerate(hand_side):
        if s is not None and j > 0:
            kind[j] = ROT_EULER_SCALE
            block[j] = BLOCK_HAND_LEFT if s == "L" else BLOCK_HAND_RIGHT
            fr[j] = frames[j]
    block[0] = BLOCK_GLOBAL
    w = sp.csr_array(weights)
    w.eliminate_zeros()
    w = sp.csr_array(sp.diags_array(1.0 / np.asarray(w.sum(axis=1)).ravel()) @ w)
    return BodyModel(
        name=name,
        verts_template=verts_mean,
        faces=faces,
        shapedirs=shapedirs,
        num_body_identity=shapedirs.shape[2] if part in (0, 2, 3) else 0,
        exprdirs=exprdirs,
        parents=np.asarray(parents),
        joint_names=np.asarray(joint_names),
        joints_template=joints_mean,
        joint_shapedirs=joint_shapedirs,
        skinning_weights=w,
        joint_frames_rest=fr,
        rotation_kind=kind,
        pose_block=block,
        keypoint_names=np.asarray(kp_names),
        keypoint_regressor=kp_reg,
        vertex_part=np.full(verts_mean.shape[0], part, dtype=np.int8),
        metadata=metadata,
    )


def orthonormalize(frames: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(frames)
    r = u @ vt
    return r


# ------------------------------------------------------------------------------- Anny-side pose conversion
def anny_world_poses(rest_bone_poses: np.ndarray, rot_world: np.ndarray, joints_posed: np.ndarray) -> np.ndarray:
    """Anny 'world' bone poses (B, 4, 4) (Anny frame) giving the same skinning transforms as the model's LBS.

    rest_bone_poses: (B, 4, 4) Anny rest bone poses (Anny frame). rot_world: (B, 3, 3) world rotation G_b of each
    bone (model frame); joints_posed: (B, 3) posed bone heads (model frame).
    """
    m = M_ANNY_TO_MODEL
    g = np.einsum("ji,bjk,kl->bil", m, rot_world, m)  # M^T G M
    out = np.tile(np.eye(4), (len(g), 1, 1))
    out[:, :3, :3] = g @ rest_bone_poses[:, :3, :3]
    out[:, :3, 3] = joints_posed @ m  # M^T p
    return out
