"""Export of the free default body-model parts from the Anny body model (``anny==0.6.2``).

The only module of the project that imports ``torch`` / ``anny`` (inside functions: the runtime never needs
them). `build_assets` writes five `tasks.models.body_model.BodyModel` files (the project's .npz format, stored as float32,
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
from totalcapture.tasks.geometry.mesh import barycentric_matrix, closest_points_exact, decimate
from totalcapture.tasks.models.anny_parts import (
    BODY_JOINTS,
    FINGER_NAMES,
    M_ANNY_TO_MODEL,
    build_keypoint_defs,
    centre_matrix,
    identity_rest,
    keypoint_regressor,
    make_model,
    merge_matrix,
    orthonormalize,
    pca_in_coeff_space,
    sub_faces,
    to_model,
)

logger = logging.getLogger(__name__)

ANNY_VERSION = "0.6.2"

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
_HEAD_LC_PREFIXES = (
    "l-cheek",
    "r-cheek",
    "chin",
    "l-ear",
    "r-ear",
    "eyebrows",
    "l-eye",
    "r-eye",
    "forehead",
    "head",
    "mouth",
    "nose",
    "neck",
    "measure-neck",
)
_HAND_LC_PREFIXES = ("l-hand", "r-hand", "measure-wrist")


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


def load_source() -> AnnySource:
    """Extract the full Anny model into numpy arrays (model frame, float64)."""
    import torch
    from anny.face_segmentation import get_face_segmentation_mask

    m = load_anny_model()
    labels = list(m.blendshape_labels)
    expr_index = np.array([i for i, x in enumerate(labels) if x.startswith("facial_action:")])
    id_index = np.array([i for i, x in enumerate(labels) if not x.startswith("facial_action:")])
    bs = to_model(m.blendshapes.detach().numpy().astype(np.float64))
    hb = to_model(m.bone_heads_blendshapes.detach().numpy().astype(np.float64))
    n_v, n_b = m.template_vertices.shape[0], len(m.bone_labels)
    w = m.vertex_bone_weights.detach().numpy().astype(np.float64)
    wi = m.vertex_bone_indices.detach().numpy()
    weights = sp.csr_array((w.ravel(), (np.repeat(np.arange(n_v), w.shape[1]), wi.ravel())), shape=(n_v, n_b))
    weights.sum_duplicates()
    weights.eliminate_zeros()
    seg = {}
    for lab in (
        "head",
        "hand.L",
        "hand.R",
        "eye_cavity.L",
        "eye_cavity.R",
        "mouth_cavity",
        "eye_front.L",
        "eye_front.R",
        "eye_back.L",
        "eye_back.R",
        "tongue",
        "foot.L",
        "foot.R",
        "body",
    ):
        with torch.no_grad():
            seg[lab] = get_face_segmentation_mask(m, [lab]).numpy().astype(bool)
    base = m.base_mesh_vertex_indices.numpy()
    pos = {int(v): i for i, v in enumerate(base)}

    def part_index(kind):
        p = load_anny_part(kind)
        return np.array([pos[int(v)] for v in p.base_mesh_vertex_indices.numpy()])

    return AnnySource(
        verts_template=to_model(m.template_vertices.detach().numpy().astype(np.float64)),
        faces=m.faces.numpy().astype(np.int64),
        id_dirs=bs[id_index],
        expr_dirs=bs[expr_index],
        heads_template=to_model(m.template_bone_heads.detach().numpy().astype(np.float64)),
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
        return identity_rest(src.verts_template, src.id_dirs, src.heads_template, src.heads_id_dirs, coef_mean, dirs)

    labels = src.bone_labels
    meta_base = {
        "source": f"anny=={ANNY_VERSION}",
        "license": "Apache-2.0 (code) / CC0 (MakeHuman assets)",
        "frame": "x subject's left, y up, z forward, metres",
        "seed": seed,
        "n_samples": N_SAMPLES,
        "sampling": "phenotypes U(0,1), age U(0.5,1); each local change active w.p. 0.3, U(-1,1)",
        "reference_identity": "anny_coef_mean = mean of the ground-truth samples, shared by every model",
    }
    models, extras = {}, {}

    # ---- ground truth: full mesh, full rig
    c_all = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "all"))
    pca_gt = pca_in_coeff_space(dirs_flat, c_all, N_ID_GROUNDTRUTH)
    c_ref = pca_gt.coef_mean  # the one reference identity of every exported model (module docstring)
    verts_gt, heads_gt, shape_gt, jshape_gt = rest_of(c_ref, pca_gt.coef_dirs)
    frames_all = orthonormalize(_joint_frames(src, pca_gt.coef_mean))
    defs = build_keypoint_defs(src.faces, src.face_labels, labels, src.weights, verts_gt, heads_gt)
    kp_names = [d.name for d in defs]
    if kp_names != list(TOTAL_137.names):
        raise RuntimeError("keypoint definitions are not in TOTAL_137 order")
    heads_by_label = {lab: heads_gt[i] for i, lab in enumerate(labels)}
    hand_side = [lab[-1] if lab.startswith(("finger", "metacarpal")) else None for lab in labels]
    reg = keypoint_regressor(
        defs,
        verts_gt,
        src.faces,
        heads_by_label,
        {b: i for i, b in enumerate(labels)},
        len(labels),
        None,
        verts_gt,
        src.faces,
        np.arange(n_v),
    )
    models["anny_groundtruth"] = make_model(
        "anny_groundtruth",
        verts_gt,
        src.faces,
        shape_gt,
        expr,
        list(src.bone_parents),
        labels,
        heads_gt,
        jshape_gt,
        src.weights,
        frames_all,
        hand_side,
        kp_names,
        reg,
        0,
        {
            **meta_base,
            "description": "full Anny mesh and rig (ground truth for the simulator)",
            "explained_variance": pca_gt.explained.tolist(),
            "facial_actions": src.facial_action_labels,
            "sample_rms_mm": pca_gt.total_std_mm,
            "sample_mean_offset_mm": pca_gt.mean_offset_mm,
        },
    )
    extras["anny_groundtruth"] = {
        "anny_coef_mean": pca_gt.coef_mean,
        "anny_coef_dirs": pca_gt.coef_dirs,
        "explained_variance": pca_gt.explained,
    }

    # ---- body part: decimated topology
    verts_b, faces_b = decimate(verts_gt, src.faces, 7000)
    tri, bary = closest_points_exact(verts_gt, src.faces, verts_b)
    interp = barycentric_matrix(src.faces, tri, bary, n_v)  # (Vb, V)
    verts_b = interp @ verts_gt  # exactly on the full surface
    dirs_b = (interp @ src.id_dirs.transpose(1, 0, 2).reshape(n_v, -1)).reshape(len(verts_b), -1, 3)
    dirs_b_flat = dirs_b.transpose(1, 0, 2).reshape(dirs_b.shape[1], -1)
    c_body = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "body"))
    pca_b = pca_in_coeff_space(dirs_b_flat, c_body, N_ID_BODY, c_ref)
    vb_mean, hb_mean, _, jshape_b_all = rest_of(pca_b.coef_mean, pca_b.coef_dirs)
    verts_b = interp @ vb_mean
    shape_b = np.einsum("kc,vcx->vxk", pca_b.coef_dirs, dirs_b)
    groups = [g for _, _, g, _ in BODY_JOINTS]
    centres = [c if c is not None else g[:1] for _, _, g, c in BODY_JOINTS]
    cm = centre_matrix(labels, centres)
    w_b = interp @ (src.weights @ merge_matrix(labels, groups, 0))
    joint_of_bone = {c[0]: j for j, c in enumerate(centres) if len(c) == 1}
    reg_b = keypoint_regressor(
        defs, verts_gt, src.faces, heads_by_label, joint_of_bone, len(groups), interp, verts_b, faces_b, None
    )
    models["anny_body"] = make_model(
        "anny_body",
        verts_b,
        faces_b,
        shape_b,
        np.zeros((len(verts_b), 3, 0)),
        [p for _, p, _, _ in BODY_JOINTS],
        [n for n, _, _, _ in BODY_JOINTS],
        cm @ hb_mean,
        np.einsum("jb,bxk->jxk", cm, jshape_b_all),
        w_b,
        np.tile(np.eye(3), (len(groups), 1, 1)),
        [None] * len(groups),
        kp_names,
        reg_b,
        0,
        {
            **meta_base,
            "description": "Anny body re-meshed (quadric decimation), SMPL-like 24 joints",
            "explained_variance": pca_b.explained.tolist(),
            "joint_bones": {n: g for n, _, g, _ in BODY_JOINTS},
            "sample_rms_mm": pca_b.total_std_mm,
            "sample_mean_offset_mm": pca_b.mean_offset_mm,
        },
    )
    extras["anny_body"] = {
        "anny_coef_mean": pca_b.coef_mean,
        "anny_coef_dirs": pca_b.coef_dirs,
        "explained_variance": pca_b.explained,
        "interp_indptr": interp.indptr,
        "interp_indices": interp.indices,
        "interp_data": interp.data,
        "interp_shape": np.asarray(interp.shape),
    }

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

    def part_faces(index):
        return sub_faces(src.faces, index, n_v)

    # ---- face part
    hi = src.head_index
    dirs_h = src.id_dirs[:, hi]
    c_head = sample_identity_coeffs(src, rng, N_SAMPLES, local_changes_for(src, "head"))
    pca_h = pca_in_coeff_space(dirs_h.reshape(dirs_h.shape[0], -1), c_head, N_ID_FACE, c_ref)
    vh, hh, sh, jsh = rest_of(pca_h.coef_mean, pca_h.coef_dirs)
    head_groups = [["neck01", "neck02", "neck03"], ["head"], ["eye.L"], ["eye.R"]]
    faces_h = part_faces(hi)
    cm_h = centre_matrix(labels, [g[:1] for g in head_groups])
    face_defs = [d for d in defs if d.name.startswith("face70.")]
    reg_h = keypoint_regressor(
        face_defs,
        verts_gt,
        src.faces,
        heads_by_label,
        {g[0]: j for j, g in enumerate(head_groups)},
        4,
        None,
        vh[hi],
        faces_h,
        hi,
    )
    models["anny_face"] = make_model(
        "anny_face",
        vh[hi],
        faces_h,
        sh[hi],
        expr[hi],
        [-1, 0, 1, 1],
        ["neck", "head", "left_eye", "right_eye"],
        cm_h @ hh,
        np.einsum("jb,bxk->jxk", cm_h, jsh),
        src.weights[hi] @ merge_matrix(labels, head_groups, 0),
        np.tile(np.eye(3), (4, 1, 1)),
        [None] * 4,
        [d.name for d in face_defs],
        reg_h,
        1,
        {
            **meta_base,
            "description": "Anny head part, full resolution, 52 facial actions",
            "explained_variance": pca_h.explained.tolist(),
            "facial_actions": src.facial_action_labels,
            "sample_rms_mm": pca_h.total_std_mm,
            "sample_mean_offset_mm": pca_h.mean_offset_mm,
        },
    )
    extras["anny_face"] = {
        "anny_coef_mean": pca_h.coef_mean,
        "anny_coef_dirs": pca_h.coef_dirs,
        "explained_variance": pca_h.explained,
        "full_index": hi,
    }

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
                names_k.append(f"{hand[5:]}_{FINGER_NAMES[f - 1]}{k}")
        parents_k = [-1] + [0 if (j - 1) % 3 == 0 else j - 1 for j in range(1, 16)]
        cm_k = centre_matrix(labels, [g[:1] for g in groups_k])
        frames_k = np.stack([frames_all[labels.index(g[0])] for g in groups_k])
        faces_k = part_faces(ix)
        hand_defs = [d for d in defs if d.name.startswith(hand + ".")]
        reg_k = keypoint_regressor(
            hand_defs,
            verts_gt,
            src.faces,
            heads_by_label,
            {g[0]: j for j, g in enumerate(groups_k)},
            16,
            None,
            vk[ix],
            faces_k,
            ix,
        )
        models[f"anny_{hand}"] = make_model(
            f"anny_{hand}",
            vk[ix],
            faces_k,
            sk[ix],
            np.zeros((len(ix), 3, 0)),
            parents_k,
            names_k,
            cm_k @ hk,
            np.einsum("jb,bxk->jxk", cm_k, jsk),
            src.weights[ix] @ merge_matrix(labels, groups_k, 0),
            frames_k,
            [side] * 16,
            [d.name for d in hand_defs],
            reg_k,
            2 if side == "L" else 3,
            {
                **meta_base,
                "description": f"Anny {hand.replace('_', ' ')} part, full resolution, 16 joints",
                "explained_variance": pca_k.explained.tolist(),
                "sample_rms_mm": pca_k.total_std_mm,
                "sample_mean_offset_mm": pca_k.mean_offset_mm,
            },
        )
        extras[f"anny_{hand}"] = {
            "anny_coef_mean": pca_k.coef_mean,
            "anny_coef_dirs": pca_k.coef_dirs,
            "explained_variance": pca_k.explained,
            "full_index": ix,
        }
    logger.info("models built in %.1f s", time.time() - t0)
    return models, extras, regions


# ---------------------------------------------------------------------------------------------- writing
def _float32(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in arrays.items()}


def write_model(path: Path, model, extra: dict[str, np.ndarray]) -> Path:
    """`pipeline.io.model_files` format with float32 storage (read back as float64 by `load_model`)."""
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
    lines = [
        "# Bundled assets derived from anny==0.6.2 (see NOTICE); generated by `totalcapture models build`.",
        "assets:",
    ]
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
            line += (
                f"  {d['verts']} verts, {d['joints']} joints, {d['identity']} identity "
                f"({100 * d['explained']:.1f} % var), {d['expression']} expression"
            )
        print(line)
    print(f"total {total / 1e6:.2f} MB, built in {time.time() - t0:.0f} s into {out_dir}")
    return 0
