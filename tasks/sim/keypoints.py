"""The simulator's own keypoint definition (TOTAL_137 layout), independent of the fitter's regressors.

The ground-truth model's keypoint regressor is the fitter's definition (both are built by
`tasks.models.anny_parts.build_keypoint_defs`); a detector knows nothing of it. Here every keypoint is defined
on the subject's own rest body, then carried by the skinning:

- *joint keypoints* (body joints, finger joints) are the full-resolution skeleton's joint centres plus an
  anatomical offset (`BODY_OFFSETS_M`: OpenPose/COCO-style hips sit higher and more lateral than the femoral
  heads, shoulders on the acromion above the gleno-humeral centre, knees in front of the joint centre, ...; the
  finger joints get a fixed annotation-convention offset of `HAND_CONVENTION_M`), rigidly attached to the joint;
- *surface landmarks* (nose, eyes, ears, toes, heels, fingertips, face) are the closest surface point to the
  regressor's rest point moved by a fixed tangent-ish offset (`FACE_CONVENTION_M`, `HAND_CONVENTION_M`,
  `HEAD_CONVENTION_M`), attached barycentrically to the posed surface (so they follow expressions);
- every subject adds its own anatomical variation (`SUBJECT_SIGMA_M` per group);
- the jaw line (face70 Jaw0..Jaw16) seen by a camera is a *contour* point: among the surface points near the
  nominal jaw landmark, the one whose normal is most perpendicular to the viewing ray (`jaw_contour`).

The fixed convention offsets come from a fixed generator (`CONVENTION_SEED`), the subject's variation from the
simulation seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.schemas.keypoints import BODY_25, GROUP_BODY, GROUP_FACE, GROUP_HAND, TOTAL_137
from totalcapture.tasks.geometry.mesh import closest_triangles
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.lbs import LbsOutput

BODY_OFFSETS_M: dict[str, tuple[float, float, float]] = {
    "Neck": (0.0, -0.015, 0.02),
    "Shoulder": (0.01, 0.025, -0.005),
    "Elbow": (0.0, 0.0, -0.012),
    "Wrist": (0.0, 0.0, 0.008),
    "Hip": (0.025, 0.03, 0.005),
    "Knee": (0.0, 0.0, 0.018),
    "Ankle": (0.008, 0.0, 0.0),
}
"""Anatomical offsets of the body's joint keypoints from the skeleton's joint centres, metres, model frame at
rest (x towards the subject's left for L keypoints -- mirrored for R --, y up, z forward)."""
HEAD_CONVENTION_M = 0.008
"""Offset magnitude of the body's surface landmarks (nose, eyes, ears, toes, heels), metres."""
HAND_CONVENTION_M = 0.004
"""Offset magnitude of the hand keypoints (finger joints and tips), metres."""
FACE_CONVENTION_M = 0.003
"""Offset magnitude of the face landmarks, metres."""
SUBJECT_SIGMA_M = np.array([0.006, 0.0015, 0.001])
"""Per-subject anatomical variation (per axis sigma) of body / hand / face keypoints, metres (GROUP_* order)."""
CONVENTION_SEED = 20181
JAW = np.arange(len(TOTAL_137))[TOTAL_137.slices["face70"]][:17]
"""TOTAL_137 indices of the jaw line (face70 Jaw0..Jaw16), view-dependent contour points."""
JAW_RADIUS_M = 0.025
"""Candidate contour points of a jaw landmark lie within this distance of it at rest, metres."""


@dataclasses.dataclass(frozen=True)
class SimKeypoints:
    """The simulator's keypoints on one subject (K = 137)."""

    joint: np.ndarray
    """(K,) joint a keypoint is rigidly attached to, -1 for surface landmarks."""
    rest_point: np.ndarray
    """(K, 3) rest position of the joint keypoints (model frame at the subject's identity), metres."""
    triangle: np.ndarray
    """(K,) output-mesh triangle of the surface landmarks, -1 for joint keypoints."""
    bary: np.ndarray
    """(K, 3) barycentric coordinates of the surface landmarks."""
    jaw_candidates: np.ndarray
    """(17, C) output-vertex indices of the contour candidates of each jaw landmark (padded by repeating)."""
    jaw_candidate_dist: np.ndarray
    """(17, C) their rest distance to the nominal jaw landmark, metres."""


def _tangent_offsets(rng: np.random.Generator, n: int, magnitude: float) -> np.ndarray:
    d = rng.standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * magnitude


def define_keypoints(model: BodyModel, rest: LbsOutput, rng: np.random.Generator) -> SimKeypoints:
    """The simulator's keypoints of one subject (module docstring).

    Args:
        model: the ground-truth model (TOTAL_137 keypoints). rest: `forward` at the subject's identity in the rest
        pose (model frame). rng: the subject's generator (anatomical variation).
    """
    n_k = len(TOTAL_137)
    if model.num_keypoints != n_k:
        raise ValueError(f"model: expected {n_k} keypoints (TOTAL_137), got {model.num_keypoints}")
    nv = model.num_verts_out
    reg = model.keypoint_regressor.tocsr()
    nominal = np.asarray(rest.keypoints, dtype=np.float64)  # the fitter's definition at rest
    conv = np.random.default_rng(CONVENTION_SEED)
    offsets_head = _tangent_offsets(conv, n_k, HEAD_CONVENTION_M)
    offsets_hand = _tangent_offsets(conv, n_k, HAND_CONVENTION_M)
    offsets_face = _tangent_offsets(conv, n_k, FACE_CONVENTION_M)
    variation = rng.standard_normal((n_k, 3)) * SUBJECT_SIGMA_M[TOTAL_137.group][:, None]
    group = TOTAL_137.group
    joint = np.full(n_k, -1, dtype=np.int64)
    rest_point = np.full((n_k, 3), np.nan)
    surf_target = np.full((n_k, 3), np.nan)
    body_names = set(BODY_25.names)
    for k in range(n_k):
        row = reg[[k]]
        cols, w = row.indices, row.data
        is_joint = cols >= nv
        name = str(TOTAL_137.names[k]).split(".", 1)[-1]
        if is_joint.any() and group[k] != GROUP_FACE:
            j = int(cols[is_joint][np.argmax(w[is_joint])]) - nv
            joint[k] = j
            if group[k] == GROUP_BODY and name in body_names and name != "MidHip":
                side = -1.0 if name.startswith("R") else 1.0
                key = name[1:] if name[0] in "RL" and name[1:] in BODY_OFFSETS_M else name
                off = np.array(BODY_OFFSETS_M.get(key, (0.0, 0.0, 0.0))) * np.array([side, 1.0, 1.0])
            else:
                off = offsets_hand[k]
            rest_point[k] = rest.joints_rest[j] + off + variation[k]
        else:
            mag = (
                offsets_face[k]
                if group[k] == GROUP_FACE
                else offsets_hand[k]
                if group[k] == GROUP_HAND
                else offsets_head[k]
            )
            surf_target[k] = nominal[k] + mag + variation[k]
    surf = np.flatnonzero(joint < 0)
    faces = np.asarray(model.faces)
    tri = np.full(n_k, -1, dtype=np.int64)
    bary = np.zeros((n_k, 3))
    tri[surf], bary[surf] = closest_triangles(rest.verts, faces, surf_target[surf])
    # MidHip: the mean of the two own hips, attached to the pelvis joint of the regressor's first joint
    mid, rh, lh = (BODY_25.index(n) for n in ("MidHip", "RHip", "LHip"))
    rest_point[mid] = 0.5 * (rest_point[rh] + rest_point[lh]) + variation[mid]
    # jaw contour candidates: rest vertices near each nominal jaw landmark
    jaw_nominal = np.einsum("kc,kcd->kd", bary[JAW], rest.verts[faces[tri[JAW]]])
    d = np.linalg.norm(rest.verts[None, :, :] - jaw_nominal[:, None, :], axis=-1)  # (17, V)
    cand = [np.flatnonzero(row <= JAW_RADIUS_M) for row in d]
    c_max = max(max(len(c) for c in cand), 1)
    cand_idx = np.stack([np.resize(c if len(c) else np.argsort(row)[:1], c_max) for c, row in zip(cand, d)])
    cand_dist = np.take_along_axis(d, cand_idx, axis=1)
    return SimKeypoints(joint, rest_point, tri, bary, cand_idx, cand_dist)


def posed_keypoints(defs: SimKeypoints, model: BodyModel, out: LbsOutput) -> np.ndarray:
    """(137, 3) the simulator's keypoints of a posed body (the nominal jaw landmarks), metres, `out`'s frame.

    Args:
        out: `forward(model, params)` of the frame (unclothed body).
    """
    kp = np.empty((len(TOTAL_137), 3))
    j = np.flatnonzero(defs.joint >= 0)
    T = out.joint_transforms[defs.joint[j]]  # (n, 4, 4)
    local = defs.rest_point[j] - out.joints_rest[defs.joint[j]]
    kp[j] = np.einsum("nab,nb->na", T[:, :3, :3], local) + T[:, :3, 3]
    s = np.flatnonzero(defs.joint < 0)
    faces = np.asarray(model.faces)
    kp[s] = np.einsum("nc,ncd->nd", defs.bary[s], out.verts[faces[defs.triangle[s]]])
    return kp


def jaw_contour(defs: SimKeypoints, verts: np.ndarray, normals: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(view, 17, 3) the jaw-line points each camera sees: per landmark, the candidate surface point minimising
    |cos(normal, ray)| + 4 * (rest distance to the nominal landmark, metres) -- the occluding contour near it.

    Args:
        verts, normals: (V, 3) posed unclothed vertices and unit normals, world. centres: (view, 3) camera
        centres, world, metres.
    """
    p = verts[defs.jaw_candidates]  # (17, C, 3)
    n = normals[defs.jaw_candidates]
    ray = p[None] - centres[:, None, None, :]  # (view, 17, C, 3)
    ray /= np.maximum(np.linalg.norm(ray, axis=-1, keepdims=True), 1e-12)
    cost = np.abs(np.einsum("vkcd,kcd->vkc", ray, n)) + 4.0 * defs.jaw_candidate_dist[None]
    best = np.argmin(cost, axis=-1)  # (view, 17)
    return np.take_along_axis(p[None], best[..., None, None], axis=2)[:, :, 0]


__all__ = ["JAW", "SimKeypoints", "define_keypoints", "jaw_contour", "posed_keypoints"]
