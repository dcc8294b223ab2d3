"""Export of the free default body-model parts from the Anny body model (``anny==0.6.2``).

The only module of the project that imports ``torch`` / ``anny`` (inside functions: the runtime never needs
them). `build_assets` writes five `tasks.body_model.BodyModel` files (the project's .npz format, stored as float32,
compressed) plus ``anny_regions.npz``, ``NOTICE`` and ``assets_manifest.yaml`` into ``assets/``:

==========================  ==========================================================================================
file                        content
==========================  ==========================================================================================
``anny_groundtruth.npz``    the whole Anny mesh (13,718 vertices, 27,420 triangles incl. eyes, tongue, cavities), its
                            full 104-bone rig (fingers, toes, eyes), identity basis = PCA (48 components) over rest
                            meshes of sampled phenotypes and all local changes, the 52 facial actions as expression
                            basis. Finger bones are Euler-XYZ + bone-scale hand joints; the others axis-angle.
``anny_body.npz``           the body re-meshed (open3d quadric decimation of the mean rest mesh) to 6-8 k vertices,
                            10 identity components (PCA over phenotypes and body local changes), the 24-joint
                            SMPL-like skeleton below, skinning weights transferred from Anny (summed over merged
                            bones), no expression basis.
``anny_face.npz``           the Anny head part (Anny's ``topology="head"`` vertex set) at full resolution, 50 identity
                            components (PCA over phenotypes and head / face / neck local changes), the 52 facial
                            actions; joints neck, head, left_eye, right_eye.
``anny_hand_left.npz``      the Anny hand part (``topology="hand.L"`` / ``"hand.R"``) at full resolution, 16 joints
``anny_hand_right.npz``     (wrist + 3 per finger, metacarpals merged into the wrist), 10 identity components (PCA over
                            phenotypes and hand / wrist local changes).
``anny_regions.npz``        boolean masks of the regions the face and hand parts replace: on the body part
                            (``body_head``, ``body_hand_left``, ``body_hand_right``) and on the full mesh
                            (``full_*``), plus each part's vertex indices into the full mesh (``*_full_index``).
==========================  ==========================================================================================

Frames and units. Anny's world is Z up, -Y forward, +X the subject's left, metres. Every exported array is in the
*model frame* ``p_model = M @ p_anny`` with ``M = [[1,0,0],[0,0,1],[0,-1,0]]``: +X subject's left, +Y up, +Z
forward (SMPL's axes). Rest pose = Anny's rest mesh (the template pose of its blendshapes); Anny's own identity
pose ("reference pose") differs from it, the conversion is exact (see `anny_pose_from_model`).

Identity. Rest vertices and bone heads of Anny are linear in its 822 identity blendshape coefficients (310
compacted phenotype rows + 2 x 256 local-change rows); the phenotype-to-coefficient map is not linear. Each PCA
samples ``N`` identities (seeded): phenotypes uniform in [0, 1] except age uniform in [0.5, 1] (teen to old, no
babies), each local change active with probability 0.3 and then uniform in [-1, 1]. The PCA is computed exactly in
coefficient space (Gram matrix of the blendshapes, metric = Euclidean over the part's vertices), so every component
is a blendshape combination ``d_k`` and the rest joints follow exactly: ``joint_shapedirs = heads_blendshapes @ d_k``.
Components are scaled to unit variance of the samples (SMPL-like betas). ``metadata`` records the explained variance
ratios.

One reference identity for all models. Every exported model has its template and rest joints at the SAME identity:
the mean coefficients ``c_ref`` of the ground-truth sample set (``anny_coef_mean``, identical in every file). Each
part's components are the principal directions of its own sample set about that set's own mean (the part's own
variation, e.g. no head translation from body local changes in the face basis), but the basis is expressed around
``c_ref``: template = rest mesh at ``c_ref`` restricted to the part (vertex subset for face / hands, the decimation
interpolation for the body), ``identity = c_ref + sum_k beta_k d_k``. So at zero coefficients the face part equals
the ground truth's head, the hands its hands and the body part its (interpolated) body, vertex for vertex and joint
for joint; the Frankenstein at zero identity is the ground truth's mean identity. (Centring the part PCAs on their
own sample means would shift the parts apart by the mean effect of the local changes a part does not sample -- the
local-change blendshape coefficients are one-sided, with non-zero means: the part sample means lie RMS 11 mm (head),
6 mm (hands), 4 mm (body) from ``c_ref``, which put the Frankenstein's face keypoints up to 15 mm and its hand
keypoints 10 mm off the ground truth.) ``metadata["sample_mean_offset_mm"]`` records that RMS distance per part.

Rest frame of every axis-angle joint: identity (SMPL-like); of the Euler hand joints: Anny's bone frame
(``cached`` Procrustes orientation at the mean identity, Y along the bone).

Body-part skeleton (24 joints, SMPL order); each joint's centre is the head of its first Anny bone (or the mean
of the listed heads), its skinning weight the sum of the weights of all its Anny bones:

======  ===============  ===========================================================  ============================
joint   name             Anny bones merged                                            centre
======  ===============  ===========================================================  ============================
0       pelvis           root, pelvis.L, pelvis.R, spine05                            head of root
1 / 2   left/right_hip   upperleg01, upperleg02 (.L / .R)                             head of upperleg01
3       spine1           spine04                                                      head of spine04
4 / 5   left/right_knee  lowerleg01, lowerleg02                                       head of lowerleg01
6       spine2           spine03, spine02                                             head of spine03
7 / 8   left/right_ankle foot                                                         head of foot
9       spine3           spine01                                                      head of spine01
10 / 11 left/right_foot  toe1-1 ... toe5-3 (all toe bones)                            mean of the 5 toe?-1 heads
12      neck             neck01, neck02, neck03                                       head of neck01
13 / 14 left/right_coll. clavicle, shoulder01                                         head of clavicle
15      head             head, eye.L, eye.R                                           head of head
16 / 17 left/right_shou. upperarm01, upperarm02                                       head of upperarm01
18 / 19 left/right_elbow lowerarm01, lowerarm02                                       head of lowerarm01
20 / 21 left/right_wrist wrist, metacarpal1-4                                         head of wrist
22 / 23 left/right_hand  finger1-1 ... finger5-3 (all finger bones)                   mean of finger2..5-1 heads
======  ===============  ===========================================================  ============================

Hand parts (16 joints): wrist <- wrist, metacarpal1-4 and every bone outside the hand; thumb1..3 <- finger1-1..3;
index1..3 <- finger2-1..3; middle <- finger3; ring <- finger4; pinky <- finger5. Face part: neck <- neck01..03 and
every bone outside the head subtree; head; left_eye <- eye.L; right_eye <- eye.R.

Keypoints (`TOTAL_137` names: BODY_25, HAND_21 left, HAND_21 right, FACE_70), defined ONCE on the full Anny mesh at
the mean identity and transferred to each model. A *joint* keypoint is the centre of an Anny bone head (a joint
column of the regressor where the model has that joint; on the body part the finger joints, which it lacks, are the
least-squares convex combination of the 8 nearest surface points, transferred). A *surface* keypoint is a point
(triangle, barycentric) of the full mesh, transferred to another topology by the closest point on its rest surface
(exact, same vertices, for the face and hand parts). Left-side points are constructed, right-side points are their
mirror images (x -> -x) snapped to the closest surface point, so pairs mirror to well under 1 mm:

====================  ====================================================================================
keypoint              definition
====================  ====================================================================================
Neck                  joint neck01
R/LShoulder           joint upperarm01.R/L
R/LElbow, R/LWrist    joints lowerarm01, wrist
MidHip                0.5 * (upperleg01.L + upperleg01.R)
R/LHip, Knee, Ankle   joints upperleg01, lowerleg01, foot
Nose                  FACE_70 #30 (nose tip)
R/LEye                the pupils (FACE_70 #68 / #69)
R/LEar                head-skin vertex nearest the centroid of the lateral-most head-skin vertices
                      (|x| > 90 % of the head half-width, within 6 cm below / 2 cm above the eye corners)
L/RBigToe, SmallToe   vertex skinned > 0.5 to toe1-2 (toe5-3) that is the most forward (+Z)
L/RHeel               vertex skinned > 0.5 to foot that is extremal along (0, -1, -1) (back and down)
HAND Wrist            joint wrist
HAND Thumb1..3        joints finger1-1, finger1-2, finger1-3; Index/Middle/Ring/Little1..3: finger2..5-1..3
HAND *4 (tips)        vertex skinned > 0.5 to finger?-3 extremal along the bone direction (head ?-2 -> head ?-3)
FACE Jaw0..16         occluding contour of the face skin seen from the front: for 17 rays in the XY plane
                      from the eye-corner centre at angles 190 deg (subject's right) ... 270 deg (down, #8)
                      ... 350 deg, starting on the ellipse through the outer eye corner and the lower-lip
                      border, march outward in 1 mm steps casting rays along -Z; the contour is the last hit
                      before the skin depth drops by > 2.5 mm per mm (surface turning away) or the ray misses
FACE R/LBrow          5 points on the skin hit by rays along -Z at x from the inner eye corner to 15 % of the
                      eye width beyond the outer one, at height upper-lid top + 0.6 eye width + an arch of
                      0.08 eye width * sin(pi t); order outer->inner (right), inner->outer (left)
FACE NoseBridge27..30 midline (x = 0) skin points from the eye-corner height (#27) to the nose tip (#30, the
                      most forward midline point between eyes and mouth), evenly spaced in height
FACE Nostril31..35    #33 subnasale (most concave midline point between nose tip and mouth); #31/#35 at the
                      alar half-width (x in [0.35, 1] eye width of the steepest depth drop of the skin across
                      the nose at 30 % of the subnasale-tip height) and 15 % of that height; #32/#34 halfway in x, at 8 %
FACE R/LEye36..47     eyelid rim = the edges shared by head-skin and eye-cavity triangles; corners = its
                      extremal-|x| vertices; lid points at 1/3 and 2/3 of the corner-to-corner x span on the
                      upper and lower chains; order as iBUG (outer corner first for the right eye, inner
                      corner first for the left)
FACE InnerLip60..67   lip line = edges shared by head-skin and mouth-cavity triangles; corners #60/#64;
                      #61..63 upper chain at x = -w/4, 0, w/4; #65..67 lower chain at w/4, 0, -w/4
FACE OuterLip48..59   #48/#54 = the mouth corners; upper vermilion border at x = -w/3, -w/6, 0, w/6, w/3,
                      height = upper lip line + 0.4 * (subnasale - lip line) * sqrt(1 - (2x/w)^2); lower
                      border at w/3 .. -w/3, lip line - 1.25 * (upper height) * sqrt(...)
FACE R/LPupil 68/69   the most forward vertex of the eye_front (cornea) triangles of each eye
====================  ====================================================================================

The FACE_70 construction is deterministic code on the mesh (ray casts, extremal points, segmentation boundary
loops), reproducible by `build_assets`; nothing is hand-typed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

logger = logging.getLogger(__name__)

ANNY_VERSION = "0.6.2"
M_ANNY_TO_MODEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking Anny's world axes (Z up, -Y forward) to the model frame (Y up, Z forward)."""

N_SAMPLES = 3000
N_ID_GROUNDTRUTH = 48
N_ID_BODY = 10
N_ID_FACE = 50
N_ID_HAND = 10
ASSET_FILES = (
    "anny_groundtruth.npz",
    "anny_body.npz",
    "anny_face.npz",
    "anny_hand_left.npz",
    "anny_hand_right.npz",
    "anny_regions.npz",
)
_HEAD_LC_PREFIXES = ("l-cheek", "r-cheek", "chin", "l-ear", "r-ear", "eyebrows", "l-eye", "r-eye", "forehead",
                     "head", "mouth", "nose", "neck", "measure-neck")  # fmt: skip
_HAND_LC_PREFIXES = ("l-hand", "r-hand", "measure-wrist")
_FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")

# body-part joints: (name, parent, anny bones merged (L side with {s}), centre = head of first or mean of heads)
_BODY_JOINTS = (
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
    ("left_foot", 7, [f"toe{t}-{k}.L" for t in range(1, 6) for k in range(1, 4) if not (t == 1 and k == 3)],
     [f"toe{t}-1.L" for t in range(1, 6)]),
    ("right_foot", 8, [f"toe{t}-{k}.R" for t in range(1, 6) for k in range(1, 4) if not (t == 1 and k == 3)],
     [f"toe{t}-1.R" for t in range(1, 6)]),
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
    ("left_hand", 20, [f"finger{f}-{k}.L" for f in range(1, 6) for k in range(1, 4)],
     [f"finger{f}-1.L" for f in range(2, 6)]),
    ("right_hand", 21, [f"finger{f}-{k}.R" for f in range(1, 6) for k in range(1, 4)],
     [f"finger{f}-1.R" for f in range(2, 6)]),
)  # fmt: skip


# ------------------------------------------------------------------------------------------------ Anny loading
@dataclass
class AnnySource:
    """Plain float64 numpy arrays of the full Anny model in the model frame (see module docstring)."""

    verts_template: np.ndarray  # (V, 3) Anny template (all coefficients 0)
    faces: np.ndarray  # (T, 3) int64
    id_dirs: np.ndarray  # (822, V, 3) identity blendshapes
    expr_dirs: np.ndarray  # (52, V, 3) facial action blendshapes
    heads_template: np.ndarray  # (B, 3) bone heads
    heads_id_dirs: np.ndarray  # (822, B, 3)
    weights: sp.csr_array  # (V, B)
    bone_labels: list[str]
    bone_parents: np.ndarray
    id_index: np.ndarray  # (822,) rows of Anny's blendshape vector that are identity
    expr_index: np.ndarray  # (52,)
    local_change_labels: list[str]
    facial_action_labels: list[str]
    face_labels: dict[str, np.ndarray]  # segmentation label -> (T,) bool
    head_index: np.ndarray  # vertex indices of Anny's head part
    hand_index: dict[str, np.ndarray]  # "L"/"R" -> vertex indices of Anny's hand part
    model: Any  # the torch Anny model (for phenotype -> coefficient maps)


def load_anny_model():
    """The full Anny model used for the export (all local changes, all facial actions, all phenotypes)."""
    import anny

    return anny.Anny(local_changes="all", facial_actions="all", phenotypes="all", skinning_method="lbs")


def load_anny_part(kind: str):
    """Anny's own part model: kind "head", "hand.L" or "hand.R"."""
    import anny

    rig = {"head": "anny-head"}.get(kind, f"anny-{kind}")
    kw = {"facial_actions": "all"} if kind == "head" else {}
    return anny.Anny(rig=rig, topology=kind, local_changes="all", phenotypes="all", skinning_method="lbs", **kw)


def _to_model(a: np.ndarray) -> np.ndarray:
    return np.einsum("ij,...j->...i", M_ANNY_TO_MODEL, a)


def load_source() -> AnnySource:
    """Extract the full Anny model into numpy arrays (model frame, float64)."""
    import torch
    from anny.face_segmentation import get_face_segmentation_mask

    m = load_anny_model()
    labels = list(m.blendshape_labels)
    expr_index = np.array([i for i, x in enumerate(labels) if x.startswith("facial_action:")])
    id_index = np.array([i for i, x in enumerate(labels) if not x.startswith("facial_action:")])
    bs = _to_model(m.blendshapes.detach().numpy().astype(np.float64))
    hb = _to_model(m.bone_heads_blendshapes.detach().numpy().astype(np.float64))
    n_v, n_b = m.template_vertices.shape[0], len(m.bone_labels)
    w = m.vertex_bone_weights.detach().numpy().astype(np.float64)
    wi = m.vertex_bone_indices.detach().numpy()
    weights = sp.csr_array((w.ravel(), (np.repeat(np.arange(n_v), w.shape[1]), wi.ravel())), shape=(n_v, n_b))
    weights.sum_duplicates()
    weights.eliminate_zeros()
    seg = {}
    for lab in ("head", "hand.L", "hand.R", "eye_cavity.L", "eye_cavity.R", "mouth_cavity", "eye_front.L",
                "eye_front.R", "eye_back.L", "eye_back.R", "tongue", "foot.L", "foot.R", "body"):  # fmt: skip
        with torch.no_grad():
            seg[lab] = get_face_segmentation_mask(m, [lab]).numpy().astype(bool)
    base = m.base_mesh_vertex_indices.numpy()
    pos = {int(v): i for i, v in enumerate(base)}

    def part_index(kind):
        p = load_anny_part(kind)
        return np.array([pos[int(v)] for v in p.base_mesh_vertex_indices.numpy()])

    return AnnySource(
        verts_template=_to_model(m.template_vertices.detach().numpy().astype(np.float64)),
        faces=m.faces.numpy().astype(np.int64),
        id_dirs=bs[id_index],
        expr_dirs=bs[expr_index],
        heads_template=_to_model(m.template_bone_heads.detach().numpy().astype(np.float64)),
        heads_id_dirs=hb[id_index],
        weights=weights,
        bone_labels=list(m.bone_labels),
        bone_parents=np.asarray(m.bone_parents, dtype=np.int64),
        id_index=id_index,
        expr_index=expr_index,
        local_change_labels=list(m.local_change_labels),
        facial_action_labels=list(m.facial_action_labels),
        face_labels=seg,
        head_index=part_index("head"),
        hand_index={"L": part_index("hand.L"), "R": part_index("hand.R")},
        model=m,
    )


def sample_identity_coeffs(src: AnnySource, rng: np.random.Generator, n: int, local_changes: list[str]) -> np.ndarray:
    """(n, 822) identity blendshape coefficients of sampled Anny identities (distribution: module docstring).

    local_changes: labels of the local changes that may be active (the others stay 0).
    """
    m = src.model
    n_ph = len(m.phenotype_labels)
    phen = rng.uniform(0.0, 1.0, size=(n, n_ph))
    phen[:, m.phenotype_labels.index("age")] = rng.uniform(0.5, 1.0, size=n)
    lc = np.zeros((n, len(src.local_change_labels)))
    cols = [src.local_change_labels.index(x) for x in local_changes]
    if cols:
        active = rng.uniform(size=(n, len(cols))) < 0.3
        lc[:, cols] = np.where(active, rng.uniform(-1.0, 1.0, size=(n, len(cols))), 0.0)
    return identity_coeffs(src, phen, lc)


def identity_coeffs(src: AnnySource, phenotypes: np.ndarray, local_changes: np.ndarray) -> np.ndarray:
    """(n, 822) identity coefficients for phenotype values (n, 11) and local change values (n, 256)."""
    import torch

    m = src.model
    with torch.no_grad():
        c = m._get_phenotype_blendshape_coefficients(
            torch.as_tensor(phenotypes, dtype=torch.float64),
            torch.as_tensor(local_changes, dtype=torch.float64),
            torch.zeros((phenotypes.shape[0], len(src.facial_action_labels)), dtype=torch.float64),
        ).numpy()
    return c[:, src.id_index]


def local_changes_for(src: AnnySource, part: str) -> list[str]:
    """Labels of the local changes sampled for a part: "all", "body", "head" or "hand"."""
    lcs = src.local_change_labels
    if part == "all":
        return list(lcs)
    head = [x for x in lcs if x.startswith(_HEAD_LC_PREFIXES)]
    if part == "head":
        return head
    if part == "hand":
        return [x for x in lcs if x.startswith(_HAND_LC_PREFIXES)]
    return [x for x in lcs if x not in head and "nipple" not in x]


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
    return Pca(coef_mean=ref, coef_dirs=coef_dirs, explained=var[:k] / var.sum(), total_std_mm=total,
               mean_offset_mm=offset)  # fmt: skip


# ------------------------------------------------------------------------------------------- mesh helpers
def closest_points(verts: np.ndarray, faces: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points: triangle index (Q,) and barycentric weights (Q, 3) of each query point."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(query.astype(np.float32)))
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    return tri, _exact_barycentric(verts, faces, tri, query)


def _exact_barycentric(verts, faces, tri, query) -> np.ndarray:
    """Barycentric weights (float64) of the closest point of each triangle ``tri`` to ``query``."""
    a, b, c = (verts[faces[tri, i]] for i in range(3))
    out = np.empty((len(tri), 3))
    for i in range(len(tri)):
        out[i] = _closest_on_triangle(query[i], a[i], b[i], c[i])
    return out


def _closest_on_triangle(p, a, b, c) -> np.ndarray:
    """Barycentric weights of the closest point to p on triangle abc (Ericson, Real-Time Collision Detection)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return np.array([1.0, 0.0, 0.0])
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return np.array([0.0, 1.0, 0.0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        v = d1 / (d1 - d3)
        return np.array([1 - v, v, 0.0])
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return np.array([0.0, 0.0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        w = d2 / (d2 - d6)
        return np.array([1 - w, 0.0, w])
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return np.array([0.0, 1 - w, w])
    denom = 1.0 / (va + vb + vc)
    v, w = vb * denom, vc * denom
    return np.array([1 - v - w, v, w])


def barycentric_matrix(faces: np.ndarray, tri: np.ndarray, bary: np.ndarray, n_verts: int) -> sp.csr_array:
    """(Q, n_verts) sparse interpolation matrix of surface points (triangle, barycentric)."""
    rows = np.repeat(np.arange(len(tri)), 3)
    m = sp.csr_array((bary.ravel(), (rows, faces[tri].ravel())), shape=(len(tri), n_verts))
    m.sum_duplicates()
    m.eliminate_zeros()
    return m


def cast_rays(verts, faces, origins, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays: hit mask (R,), triangle (R,), hit points (R, 3)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    tri = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
    pts = origins + np.where(hit, t, 0.0)[:, None] * dirs
    return hit, tri, pts


def decimate(verts: np.ndarray, faces: np.ndarray, target_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (open3d) to about `target_verts` vertices; returns (verts, faces)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(verts, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.array(faces, dtype=np.int32)),
    )
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=int(2 * target_verts))
    out.remove_unreferenced_vertices()
    out.remove_degenerate_triangles()
    out.remove_unreferenced_vertices()
    return np.asarray(out.vertices, dtype=np.float64), np.asarray(out.triangles, dtype=np.int64)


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
        tri, bary = closest_points(self.verts, self.faces[self.sub], p[None])
        return SurfacePoint(int(self.sub[tri[0]]), bary[0])

    def ray_front(self, x: float, y: float) -> np.ndarray:
        """Skin point hit by the ray along -Z through (x, y)."""
        hit, tri, pts = cast_rays(self.verts, self.faces[self.sub], np.array([[x, y, 2.0]]), np.array([[0, 0, -1.0]]))
        if not hit[0]:
            raise RuntimeError(f"keypoint construction: no skin hit at x={x:.4f}, y={y:.4f}")
        return pts[0]

    def point(self, sp_: SurfacePoint) -> np.ndarray:
        return sp_.bary @ self.verts[self.faces[sp_.tri]]


def _boundary_loop(faces: np.ndarray, mask_a: np.ndarray, mask_b: np.ndarray) -> np.ndarray:
    """Vertex indices on the edges shared by a triangle of mask_a and a triangle of mask_b."""

    def edges(mask):
        f = faces[mask]
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        return {tuple(sorted(x)) for x in e.tolist()}

    shared = edges(mask_a) & edges(mask_b)
    return np.unique(np.array(sorted(shared), dtype=np.int64).ravel())


def _chain_at(points: np.ndarray, x: float) -> np.ndarray:
    """Linear interpolation of a chain of 3D points (sorted by x inside) at abscissa x."""
    order = np.argsort(points[:, 0])
    p = points[order]
    return np.array([np.interp(x, p[:, 0], p[:, k]) for k in range(3)])


def build_keypoint_defs(src: AnnySource, verts_mean: np.ndarray, heads_mean: np.ndarray) -> list[KeypointDef]:
    """The 137 keypoints (`TOTAL_137` order) on the full Anny mesh at the mean identity (module docstring)."""
    from totalcapture.schemas.keypoints import BODY_25, FACE_70, HAND_21

    faces, seg = src.faces, src.face_labels
    skin = _Surface(verts_mean, faces, seg["head"])
    allsurf = _Surface(verts_mean, faces)
    bone = {lab: i for i, lab in enumerate(src.bone_labels)}
    w = src.weights.toarray()

    def mirror(sp_: SurfacePoint, surf: _Surface) -> SurfacePoint:
        p = surf.point(sp_) * np.array([-1.0, 1.0, 1.0])
        return surf.closest(p)

    def vertex_point(v: int) -> SurfacePoint:
        t = int(np.nonzero((faces == v).any(axis=1))[0][0])
        b = (faces[t] == v).astype(np.float64)
        return SurfacePoint(t, b)

    # ---- eyes: eyelid rim loops (left eye, +x)
    rim = _boundary_loop(faces, seg["head"], seg["eye_cavity.L"])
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
    hit, _, pts = cast_rays(
        verts_mean, faces[skin.sub], np.stack([np.zeros_like(ys), ys, np.full_like(ys, 2.0)], 1),
        np.tile([0.0, 0.0, -1.0], (len(ys), 1)),
    )  # fmt: skip
    zs = np.where(hit, pts[:, 2], -np.inf)
    # lip line: the mouth cavity loop
    lip = _boundary_loop(faces, seg["head"], seg["mouth_cavity"])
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
    hit, _, pts = cast_rays(
        verts_mean, faces[skin.sub], np.stack([xs, np.full_like(xs, y_al), np.full_like(xs, 2.0)], 1),
        np.tile([0.0, 0.0, -1.0], (len(xs), 1)),
    )  # fmt: skip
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
        hit, _, pts = cast_rays(
            verts_mean, faces[skin.sub], np.column_stack([xy, np.full(len(xy), 2.0)]),
            np.tile([0.0, 0.0, -1.0], (len(xy), 1)),
        )  # fmt: skip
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
        for name, b in (("Shoulder", "upperarm01"), ("Elbow", "lowerarm01"), ("Wrist", "wrist"),
                        ("Hip", "upperleg01"), ("Knee", "lowerleg01"), ("Ankle", "foot")):  # fmt: skip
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
        t, b = closest_points(part_verts, part_faces, p[None])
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


# ------------------------------------------------------------------------------------------ model assembly
def _joint_frames(src: AnnySource, coef_mean: np.ndarray) -> np.ndarray:
    """(B, 3, 3) Anny's rest bone frames at the mean identity, in the model frame."""
    import torch

    m = src.model
    c = np.zeros(m.blendshapes.shape[0])
    c[src.id_index] = coef_mean
    with torch.no_grad():
        rest = m.get_rest_model(torch.as_tensor(c[None], dtype=torch.float64))
    r = rest["rest_bone_poses"][0, :, :3, :3].numpy()
    return np.einsum("ij,bjk->bik", M_ANNY_TO_MODEL, r)


def _merge_matrix(bone_labels: list[str], groups: list[list[str]], default: int) -> sp.csr_array:
    """(B, J) 0/1 map of each Anny bone to the model joint it is merged into (unlisted bones -> default)."""
    col = np.full(len(bone_labels), default)
    for j, g in enumerate(groups):
        for b in g:
            col[bone_labels.index(b)] = j
    return sp.csr_array((np.ones(len(bone_labels)), (np.arange(len(bone_labels)), col)),
                        shape=(len(bone_labels), len(groups)))  # fmt: skip


def _centre_matrix(bone_labels: list[str], centres: list[list[str]]) -> np.ndarray:
    """(J, B) averaging matrix: joint centre = mean of the listed bone heads."""
    a = np.zeros((len(centres), len(bone_labels)))
    for j, c in enumerate(centres):
        for b in c:
            a[j, bone_labels.index(b)] = 1.0 / len(c)
    return a


def _make_model(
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
    from totalcapture.tasks.models.body_model import (
        BLOCK_BODY,
        BLOCK_GLOBAL,
        BLOCK_HAND_LEFT,
        BLOCK_HAND_RIGHT,
        ROT_AXIS_ANGLE,
        ROT_EULER_SCALE,
        BodyModel,
    )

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


def _orthonormalize(frames: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(frames)
    r = u @ vt
    return r


def build_models(seed: int = 0) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """All exported models, their extra arrays, and the region masks (nothing written)."""
    from totalcapture.schemas.keypoints import TOTAL_137

    t0 = time.time()
    src = load_source()
    logger.info("anny loaded in %.1f s", time.time() - t0)
    rng = np.random.default_rng(seed)
    n_v = src.verts_template.shape[0]
    dirs_flat = src.id_dirs.reshape(src.id_dirs.shape[0], -1)  # (C, 3V)
    expr = np.moveaxis(src.expr_dirs, 0, -1)  # (V, 3, 52)

    def rest_of(coef_mean, dirs):
        verts = src.verts_template + np.einsum("c,cvx->vx", coef_mean, src.id_dirs)
        heads = src.heads_template + np.einsum("c,cbx->bx", coef_mean, src.heads_id_dirs)
        shape = np.einsum("kc,cvx->vxk", dirs, src.id_dirs)
        jshape = np.einsum("kc,cbx->bxk", dirs, src.heads_id_dirs)
        return verts, heads, shape, jshape

    labels = src.bone_labels
    meta_base = {"source": f"anny=={ANNY_VERSION}", "license": "Apache-2.0 (code) / CC0 (MakeHuman assets)",
                 "frame": "x subject's left, y up, z forward, metres", "seed": seed, "n_samples": N_SAMPLES,
                 "sampling": "phenotypes U(0,1), age U(0.5,1); each local change active w.p. 0.3, U(-1,1)",
                 "reference_identity": "anny_coef_mean = mean of the ground-truth samples, "
                                       "shared by every model"}  # fmt: skip
    models, extras = {}, {}

    # ---- ground truth: full mesh, full rig
    c_all = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "all"))
    pca_gt = pca_in_coeff_space(dirs_flat, c_all, N_ID_GROUNDTRUTH)
    c_ref = pca_gt.coef_mean  # the one reference identity of every exported model (module docstring)
    verts_gt, heads_gt, shape_gt, jshape_gt = rest_of(c_ref, pca_gt.coef_dirs)
    frames_all = _orthonormalize(_joint_frames(src, pca_gt.coef_mean))
    defs = build_keypoint_defs(src, verts_gt, heads_gt)
    kp_names = [d.name for d in defs]
    if kp_names != list(TOTAL_137.names):
        raise RuntimeError("keypoint definitions are not in TOTAL_137 order")
    heads_by_label = {lab: heads_gt[i] for i, lab in enumerate(labels)}
    hand_side = [lab[-1] if lab.startswith(("finger", "metacarpal")) else None for lab in labels]
    reg = keypoint_regressor(defs, verts_gt, src.faces, heads_by_label, {b: i for i, b in enumerate(labels)},
                             len(labels), None, verts_gt, src.faces, np.arange(n_v))  # fmt: skip
    models["anny_groundtruth"] = _make_model(
        "anny_groundtruth", verts_gt, src.faces, shape_gt, expr, list(src.bone_parents), labels, heads_gt,
        jshape_gt, src.weights, frames_all, hand_side, kp_names, reg, 0,
        {**meta_base, "description": "full Anny mesh and rig (ground truth for the simulator)",
         "explained_variance": pca_gt.explained.tolist(), "facial_actions": src.facial_action_labels,
         "sample_rms_mm": pca_gt.total_std_mm, "sample_mean_offset_mm": pca_gt.mean_offset_mm},
    )  # fmt: skip
    extras["anny_groundtruth"] = {"anny_coef_mean": pca_gt.coef_mean, "anny_coef_dirs": pca_gt.coef_dirs,
                                  "explained_variance": pca_gt.explained}  # fmt: skip

    # ---- body part: decimated topology
    verts_b, faces_b = decimate(verts_gt, src.faces, 7000)
    tri, bary = closest_points(verts_gt, src.faces, verts_b)
    interp = barycentric_matrix(src.faces, tri, bary, n_v)  # (Vb, V)
    verts_b = interp @ verts_gt  # exactly on the full surface
    dirs_b = (interp @ src.id_dirs.transpose(1, 0, 2).reshape(n_v, -1)).reshape(len(verts_b), -1, 3)
    dirs_b_flat = dirs_b.transpose(1, 0, 2).reshape(dirs_b.shape[1], -1)
    c_body = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "body"))
    pca_b = pca_in_coeff_space(dirs_b_flat, c_body, N_ID_BODY, c_ref)
    vb_mean, hb_mean, _, jshape_b_all = rest_of(pca_b.coef_mean, pca_b.coef_dirs)
    verts_b = interp @ vb_mean
    shape_b = np.einsum("kc,vcx->vxk", pca_b.coef_dirs, dirs_b)
    groups = [g for _, _, g, _ in _BODY_JOINTS]
    centres = [c if c is not None else g[:1] for _, _, g, c in _BODY_JOINTS]
    cm = _centre_matrix(labels, centres)
    w_b = interp @ (src.weights @ _merge_matrix(labels, groups, 0))
    joint_of_bone = {c[0]: j for j, c in enumerate(centres) if len(c) == 1}
    reg_b = keypoint_regressor(defs, verts_gt, src.faces, heads_by_label, joint_of_bone, len(groups), interp,
                               verts_b, faces_b, None)  # fmt: skip
    models["anny_body"] = _make_model(
        "anny_body", verts_b, faces_b, shape_b, np.zeros((len(verts_b), 3, 0)), [p for _, p, _, _ in _BODY_JOINTS],
        [n for n, _, _, _ in _BODY_JOINTS], cm @ hb_mean, np.einsum("jb,bxk->jxk", cm, jshape_b_all), w_b,
        np.tile(np.eye(3), (len(groups), 1, 1)), [None] * len(groups), kp_names, reg_b, 0,
        {**meta_base, "description": "Anny body re-meshed (quadric decimation), SMPL-like 24 joints",
         "explained_variance": pca_b.explained.tolist(), "joint_bones": {n: g for n, _, g, _ in _BODY_JOINTS},
         "sample_rms_mm": pca_b.total_std_mm, "sample_mean_offset_mm": pca_b.mean_offset_mm},
    )  # fmt: skip
    extras["anny_body"] = {"anny_coef_mean": pca_b.coef_mean, "anny_coef_dirs": pca_b.coef_dirs,
                           "explained_variance": pca_b.explained, "interp_indptr": interp.indptr,
                           "interp_indices": interp.indices, "interp_data": interp.data,
                           "interp_shape": np.asarray(interp.shape)}  # fmt: skip

    # ---- regions
    regions = {}
    full_masks = {"head": np.zeros(n_v, bool), "hand_left": np.zeros(n_v, bool), "hand_right": np.zeros(n_v, bool)}
    full_masks["head"][src.head_index] = True
    full_masks["hand_left"][src.hand_index["L"]] = True
    full_masks["hand_right"][src.hand_index["R"]] = True
    for k, msk in full_masks.items():
        regions[f"full_{k}"] = msk
        regions[f"body_{k}"] = (interp @ msk.astype(np.float64)) > 0.5
    regions["head_full_index"] = src.head_index
    regions["hand_left_full_index"] = src.hand_index["L"]
    regions["hand_right_full_index"] = src.hand_index["R"]

    def sub_faces(index):
        inv = -np.ones(n_v, dtype=np.int64)
        inv[index] = np.arange(len(index))
        f = inv[src.faces]
        return f[(f >= 0).all(axis=1)]

    # ---- face part
    hi = src.head_index
    dirs_h = src.id_dirs[:, hi]
    c_head = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "head"))
    pca_h = pca_in_coeff_space(dirs_h.reshape(dirs_h.shape[0], -1), c_head, N_ID_FACE, c_ref)
    vh, hh, sh, jsh = rest_of(pca_h.coef_mean, pca_h.coef_dirs)
    head_groups = [["neck01", "neck02", "neck03"], ["head"], ["eye.L"], ["eye.R"]]
    faces_h = sub_faces(hi)
    cm_h = _centre_matrix(labels, [g[:1] for g in head_groups])
    face_defs = [d for d in defs if d.name.startswith("face70.")]
    reg_h = keypoint_regressor(face_defs, verts_gt, src.faces, heads_by_label,
                               {g[0]: j for j, g in enumerate(head_groups)}, 4, None, vh[hi], faces_h, hi)  # fmt: skip
    models["anny_face"] = _make_model(
        "anny_face", vh[hi], faces_h, sh[hi], expr[hi], [-1, 0, 1, 1], ["neck", "head", "left_eye", "right_eye"],
        cm_h @ hh, np.einsum("jb,bxk->jxk", cm_h, jsh), src.weights[hi] @ _merge_matrix(labels, head_groups, 0),
        np.tile(np.eye(3), (4, 1, 1)), [None] * 4, [d.name for d in face_defs], reg_h, 1,
        {**meta_base, "description": "Anny head part, full resolution, 52 facial actions",
         "explained_variance": pca_h.explained.tolist(), "facial_actions": src.facial_action_labels,
         "sample_rms_mm": pca_h.total_std_mm, "sample_mean_offset_mm": pca_h.mean_offset_mm},
    )  # fmt: skip
    extras["anny_face"] = {"anny_coef_mean": pca_h.coef_mean, "anny_coef_dirs": pca_h.coef_dirs,
                           "explained_variance": pca_h.explained, "full_index": hi}  # fmt: skip

    # ---- hand parts
    c_hand = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "hand"))
    for side, hand in (("L", "hand_left"), ("R", "hand_right")):
        ix = src.hand_index[side]
        dirs_k = src.id_dirs[:, ix]
        pca_k = pca_in_coeff_space(dirs_k.reshape(dirs_k.shape[0], -1), c_hand, N_ID_HAND, c_ref)
        vk, hk, sk, jsk = rest_of(pca_k.coef_mean, pca_k.coef_dirs)
        groups_k = [[f"wrist.{side}"] + [f"metacarpal{k}.{side}" for k in range(1, 5)]]
        names_k = [f"{hand[5:]}_wrist"]
        for f in range(1, 6):
            for k in range(1, 4):
                groups_k.append([f"finger{f}-{k}.{side}"])
                names_k.append(f"{hand[5:]}_{_FINGER_NAMES[f - 1]}{k}")
        parents_k = [-1] + [0 if (j - 1) % 3 == 0 else j - 1 for j in range(1, 16)]
        cm_k = _centre_matrix(labels, [g[:1] for g in groups_k])
        frames_k = np.stack([frames_all[labels.index(g[0])] for g in groups_k])
        faces_k = sub_faces(ix)
        hand_defs = [d for d in defs if d.name.startswith(hand + ".")]
        reg_k = keypoint_regressor(hand_defs, verts_gt, src.faces, heads_by_label,
                                   {g[0]: j for j, g in enumerate(groups_k)}, 16, None, vk[ix], faces_k, ix)  # fmt: skip
        models[f"anny_{hand}"] = _make_model(
            f"anny_{hand}", vk[ix], faces_k, sk[ix], np.zeros((len(ix), 3, 0)), parents_k, names_k, cm_k @ hk,
            np.einsum("jb,bxk->jxk", cm_k, jsk), src.weights[ix] @ _merge_matrix(labels, groups_k, 0), frames_k,
            [side] * 16, [d.name for d in hand_defs], reg_k, 2 if side == "L" else 3,
            {**meta_base, "description": f"Anny {hand.replace('_', ' ')} part, full resolution, 16 joints",
             "explained_variance": pca_k.explained.tolist(), "sample_rms_mm": pca_k.total_std_mm,
             "sample_mean_offset_mm": pca_k.mean_offset_mm},
        )  # fmt: skip
        extras[f"anny_{hand}"] = {"anny_coef_mean": pca_k.coef_mean, "anny_coef_dirs": pca_k.coef_dirs,
                                  "explained_variance": pca_k.explained, "full_index": ix}  # fmt: skip
    logger.info("models built in %.1f s", time.time() - t0)
    return models, extras, regions


# ---------------------------------------------------------------------------------------------- writing
def _float32(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in arrays.items()}


def write_model(path: Path, model, extra: dict[str, np.ndarray]) -> Path:
    """`pipeline.model_io` format with float32 storage (read back as float64 by `load_model`)."""
    from totalcapture.pipeline.io.model_files import model_to_arrays

    arrays = model_to_arrays(model)
    for k, v in extra.items():
        if k in arrays:
            raise ValueError(f"extra: key {k!r} clashes with a model field")
        arrays[k] = np.asarray(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        np.savez_compressed(fh, **_float32(arrays))
    return path


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


NOTICE_TEXT = """\
Bundled body-model assets (anny_*.npz) of totalcapture
======================================================

These files are derived, by `totalcapture models build` (pipeline/anny_export.py), from the Anny body model,
package anny==0.6.2 (https://github.com/naver/anny):

- Anny code: Copyright (C) 2025 NAVER Corp. (NAVER LABS Europe), Apache License, Version 2.0
  (https://www.apache.org/licenses/LICENSE-2.0).
- Anny model data: derived from the MakeHuman / MPFB2 assets (base mesh, targets, rig, skinning weights), released
  under CC0 1.0 Universal (public domain dedication) by the MakeHuman team.

Changes: re-expressed in another frame, identity blendshapes replaced by PCA bases over sampled identities, the
body re-meshed by quadric decimation with transferred weights, bones merged into smaller skeletons, keypoint
regressors added, stored as float32.
"""


def write_manifest(out_dir: Path, info: dict[str, dict[str, Any]]) -> Path:
    """``assets_manifest.yaml`` listing every asset file (path, source, license, sha256, size, description)."""
    lines = ["# Bundled assets derived from anny==0.6.2 (see NOTICE); generated by `totalcapture models build`.",
             "assets:"]  # fmt: skip
    for name, d in info.items():
        lines += [
            f"  - path: assets/{name}",
            f"    source: anny=={ANNY_VERSION}",
            "    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)",
            f"    sha256: {d['sha256']}",
            f"    size: {d['size']}",
            f"    description: {json.dumps(d['description'])}",
        ]
    path = out_dir / "assets_manifest.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def build_assets(out_dir: str | Path, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Build every Anny asset into `out_dir` (deterministic given `seed`); returns per-file summary info."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    models, extras, regions = build_models(seed)
    info: dict[str, dict[str, Any]] = {}
    for name, model in models.items():
        path = write_model(out_dir / f"{name}.npz", model, extras[name])
        info[path.name] = {
            "description": model.metadata["description"],
            "verts": model.num_verts,
            "faces": int(model.faces.shape[0]),
            "joints": model.num_joints,
            "identity": model.num_identity,
            "expression": model.num_expression,
            "explained": float(np.sum(model.metadata["explained_variance"])),
        }
    path = out_dir / "anny_regions.npz"
    with path.open("wb") as fh:
        np.savez_compressed(fh, **regions)
    info[path.name] = {"description": "region masks the face and hand parts replace (body part and full mesh)"}
    for name, d in info.items():
        p = out_dir / name
        d["sha256"] = sha256_of(p)
        d["size"] = p.stat().st_size
    (out_dir / "NOTICE").write_text(NOTICE_TEXT)
    write_manifest(out_dir, info)
    return info


def models_build_main(out_dir: str) -> int:
    """CLI hook of ``totalcapture models build``: build the assets and print a summary; returns the exit code."""
    try:
        import anny  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        logger.error("models build needs the optional extra: pip install 'totalcapture[anny]'")
        return 2
    t0 = time.time()
    info = build_assets(out_dir)
    total = 0
    for name, d in info.items():
        total += d["size"]
        line = f"{name:24s} {d['size'] / 1e6:6.2f} MB  sha256 {d['sha256'][:16]}"
        if "verts" in d:
            line += (f"  {d['verts']} verts, {d['joints']} joints, {d['identity']} identity "
                     f"({100 * d['explained']:.1f} % var), {d['expression']} expression")  # fmt: skip
        print(line)
    print(f"total {total / 1e6:.2f} MB, built in {time.time() - t0:.0f} s into {out_dir}")
    return 0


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
