"""Procedural body, hand and face part models for tests and benchmarks (no licensed data).

The body is a union of open tubes around the bones of a 19-joint SMPL-like tree (T-pose, metres, +Y up); the
hand part is a palm tube plus five 3-joint fingers (16 joints, Euler XYZ + bone scale, joint frames not aligned
with the model axes); the face part is a tube over the body's head tube with identity and expression bases and
an axis-angle jaw. The parts are generated in the body rest frame and line up with the body's head and hand tubes,
so their boundary rings coincide with body rings (seam gap 0 at rest). `resolution` scales the vertex counts.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat
from totalcapture.tasks.models.body_model import (
    BLOCK_BODY,
    BLOCK_FIXED,
    BLOCK_GLOBAL,
    BLOCK_HAND_LEFT,
    BLOCK_HAND_RIGHT,
    PART_BODY,
    PART_FACE,
    PART_HAND_LEFT,
    PART_HAND_RIGHT,
    ROT_AXIS_ANGLE,
    ROT_EULER_SCALE,
    ROT_FIXED,
    BodyModel,
)

BODY_JOINTS = (
    # name, parent, rest position (m)
    ("pelvis", -1, (0.0, 0.95, 0.0)),
    ("left_hip", 0, (0.1, 0.9, 0.0)),
    ("right_hip", 0, (-0.1, 0.9, 0.0)),
    ("spine", 0, (0.0, 1.1, 0.0)),
    ("left_knee", 1, (0.1, 0.5, 0.0)),
    ("right_knee", 2, (-0.1, 0.5, 0.0)),
    ("chest", 3, (0.0, 1.3, 0.0)),
    ("left_ankle", 4, (0.1, 0.1, 0.0)),
    ("right_ankle", 5, (-0.1, 0.1, 0.0)),
    ("neck", 6, (0.0, 1.5, 0.0)),
    ("left_shoulder", 6, (0.2, 1.45, 0.0)),
    ("right_shoulder", 6, (-0.2, 1.45, 0.0)),
    ("head", 9, (0.0, 1.6, 0.0)),
    ("left_elbow", 10, (0.45, 1.45, 0.0)),
    ("right_elbow", 11, (-0.45, 1.45, 0.0)),
    ("left_wrist", 13, (0.7, 1.45, 0.0)),
    ("right_wrist", 14, (-0.7, 1.45, 0.0)),
    ("left_hand", 15, (0.8, 1.45, 0.0)),
    ("right_hand", 16, (-0.8, 1.45, 0.0)),
)
HEAD_TOP = (0.0, 1.85, 0.0)
HAND_END_X = 0.8
FINGER_NAMES = ("index", "middle", "pinky", "ring", "thumb")


def _tube(start, end, radius, n_around, n_along):
    """Open tube: vertices (n_along * n_around, 3), triangles, fraction along the axis per vertex."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    d = axis / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, ref)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    s = np.linspace(0.0, 1.0, n_along)
    ang = np.arange(n_around) * 2 * np.pi / n_around
    ring = radius * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)  # (n_around, 3)
    verts = (start + s[:, None, None] * axis + ring[None]).reshape(-1, 3)
    i, k = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    a = i * n_around + k
    b = i * n_around + (k + 1) % n_around
    c, e = a + n_around, b + n_around
    faces = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, c], -1).reshape(-1, 3)])
    return verts, faces, np.repeat(s, n_around)


class _MeshBuilder:
    def __init__(self, n_joints):
        self.verts, self.faces, self.rows, self.cols, self.vals, self.labels = [], [], [], [], [], []
        self.n = 0
        self.n_joints = n_joints

    def add_tube(self, start, end, radius, n_around, n_along, joint, child=-1, blend_from=0.5, label=0):
        verts, faces, s = _tube(start, end, radius, n_around, n_along)
        idx = self.n + np.arange(verts.shape[0])
        w_child = 0.5 * np.clip((s - blend_from) / (1.0 - blend_from), 0.0, 1.0) if child >= 0 else 0 * s
        self.rows += [idx, idx]
        self.cols += [np.full(idx.size, joint), np.full(idx.size, max(child, 0))]
        self.vals += [1.0 - w_child, w_child]
        self.verts.append(verts)
        self.faces.append(faces + self.n)
        self.labels.append(np.full(idx.size, label))
        self.n += verts.shape[0]
        return idx

    def finish(self):
        w = sp.csr_array(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=(self.n, self.n_joints),
        )
        w.eliminate_zeros()
        return np.concatenate(self.verts), np.concatenate(self.faces), w, np.concatenate(self.labels)


def _fields(points, n, rng, amplitude):
    """n smooth displacement fields evaluated at points: (N, 3, n)."""
    out = np.empty((points.shape[0], 3, n))
    freq = rng.normal(size=(n, 3)) * 4.0
    phase = rng.uniform(0, 2 * np.pi, size=(n, 3))
    for k in range(n):
        out[:, :, k] = amplitude * np.sin(points @ freq[k][:, None] + phase[k])
    return out


def _keypoints(n_out, n_joints, joint_ids, vertex_rows, names):
    rows, cols, vals = [], [], []
    for r, j in enumerate(joint_ids):
        rows.append(r), cols.append(n_out + j), vals.append(1.0)
    for r, (ids, w) in enumerate(vertex_rows, start=len(joint_ids)):
        for i, x in zip(ids, w):
            rows.append(r), cols.append(i), vals.append(x)
    return sp.csr_array((vals, (rows, cols)), shape=(len(names), n_out + n_joints))


def _body_mesh(resolution):
    names = [n for n, _, _ in BODY_JOINTS]
    J = np.array([x for _, _, x in BODY_JOINTS], dtype=float)
    jid = {n: i for i, n in enumerate(names)}
    na, nl = 8 * resolution, 4 * resolution
    b = _MeshBuilder(len(names))
    b.add_tube(J[0], J[3], 0.12, na, nl, 0, 3)
    b.add_tube(J[3], J[6], 0.13, na, nl, 3, 6)
    b.add_tube(J[6], J[9], 0.12, na, nl, 6, 9)
    b.add_tube(J[9], J[12], 0.05, na, nl, 9, 12)
    b.add_tube(J[12], HEAD_TOP, 0.05, na, nl, 12, label=1)  # head region (replaced by the face)
    for side, sx in (("left", 1.0), ("right", -1.0)):
        hip, knee, ankle = jid[f"{side}_hip"], jid[f"{side}_knee"], jid[f"{side}_ankle"]
        b.add_tube(J[hip], J[knee], 0.07, na, nl, hip, knee)
        b.add_tube(J[knee], J[ankle], 0.05, na, nl, knee, ankle)
        b.add_tube(J[ankle], (0.1 * sx, 0.02, 0.12), 0.04, na, nl, ankle)
        sh, el, wr, ha = (jid[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist", "hand"))
        b.add_tube(J[sh], J[el], 0.045, na, nl, sh, el)
        b.add_tube(J[el], J[wr], 0.04, na, nl, el, wr)
        b.add_tube(J[wr], (HAND_END_X * sx, 1.45, 0.0), 0.04, na, nl, wr, ha, label=2 if side == "left" else 3)
    return b.finish()


def make_body(resolution: int = 1, num_identity: int = 4, seed: int = 0) -> BodyModel:
    """Cylinder-limb body: 19 axis-angle joints; ~450 vertices at resolution 1 (grows as resolution^2)."""
    rng = np.random.default_rng(seed)
    names = [n for n, _, _ in BODY_JOINTS]
    parents = np.array([p for _, p, _ in BODY_JOINTS], dtype=np.int32)
    joints = np.array([x for _, _, x in BODY_JOINTS], dtype=float)
    verts, faces, w, _ = _body_mesh(resolution)

    # identity: height, width, and smooth random fields; joints move with the same fields
    def basis(p):
        out = np.zeros((p.shape[0], 3, num_identity))
        out[:, 1, 0] = 0.1 * (p[:, 1] - 0.95)
        if num_identity > 1:
            out[:, 0, 1], out[:, 2, 1] = 0.1 * p[:, 0], 0.1 * p[:, 2]
        if num_identity > 2:
            out[:, :, 2:] = _fields(p, num_identity - 2, np.random.default_rng(seed + 1), 0.01)
        return out

    kind = np.full(len(names), ROT_AXIS_ANGLE, dtype=np.int8)
    block = np.full(len(names), BLOCK_BODY, dtype=np.int8)
    block[0] = BLOCK_GLOBAL
    kp_joints = list(range(len(names)))
    vrows = [(rng.choice(verts.shape[0], 3, replace=False), [0.2, 0.3, 0.5]) for _ in range(3)]
    kp_names = [f"body/{n}" for n in names] + [f"body/surface_{i}" for i in range(3)]
    model = BodyModel(
        name="synthetic_body",
        verts_template=verts,
        faces=faces,
        shapedirs=basis(verts),
        num_body_identity=num_identity,
        exprdirs=np.zeros((verts.shape[0], 3, 0)),
        parents=parents,
        joint_names=np.array(names),
        joints_template=joints,
        joint_shapedirs=basis(joints),
        skinning_weights=w,
        joint_frames_rest=np.broadcast_to(np.eye(3), (len(names), 3, 3)),
        rotation_kind=kind,
        pose_block=block,
        keypoint_names=np.array(kp_names),
        keypoint_regressor=_keypoints(verts.shape[0], len(names), kp_joints, vrows, kp_names),
        vertex_part=np.full(verts.shape[0], PART_BODY),
        metadata={"source": "totalcapture.tasks.models.synthetic.make_body", "resolution": resolution},
    )
    return model


def body_region_masks(resolution: int = 1) -> dict[str, np.ndarray]:
    """(V,) bool masks of the synthetic body's head tube and hand tubes, keyed face / hand_left / hand_right."""
    region = _body_mesh(resolution)[3]
    return {"face": region == 1, "hand_left": region == 2, "hand_right": region == 3}


def make_hand(side: str = "left", resolution: int = 1, seed: int = 0) -> BodyModel:
    """Hand part: 16 joints (wrist root, 3 Euler joints per finger with tilted frames), in the body rest frame."""
    if side not in ("left", "right"):
        raise ValueError(f"side: {side!r}, expected 'left' or 'right'")
    rng = np.random.default_rng(seed + (0 if side == "left" else 7))
    sx = 1.0 if side == "left" else -1.0
    wrist = np.array([0.7 * sx, 1.45, 0.0])
    palm_end = np.array([HAND_END_X * sx, 1.45, 0.0])
    names, parents, pos = ["wrist"], [-1], [wrist]
    for f, name in enumerate(FINGER_NAMES):
        if name == "thumb":
            base, step = wrist + np.array([0.03 * sx, 0.0, 0.035]), np.array([0.015 * sx, 0.0, 0.015])
        else:
            base, step = palm_end + np.array([0.0, 0.0, 0.024 - 0.016 * f]), np.array([0.025 * sx, 0.0, 0.0])
        for k in range(3):
            names.append(f"{name}{k + 1}")
            parents.append(0 if k == 0 else len(names) - 2)
            pos.append(base + k * step)
    pos = np.array(pos)
    n_j = len(names)
    na = 8 * resolution
    b = _MeshBuilder(n_j)
    b.add_tube(wrist, palm_end, 0.04, na, 3 * resolution, 0, -1)
    tips = []
    for f in range(5):
        j1 = 1 + 3 * f
        step = pos[j1 + 1] - pos[j1]
        for k in range(3):
            j = j1 + k
            end = pos[j] + step
            idx = b.add_tube(pos[j], end, 0.008, 6 * resolution, 3 * resolution, j, j + 1 if k < 2 else -1)
        tips.append(int(idx[-1]))
    verts, faces, w, _ = b.finish()
    frames = rotvec_to_rotmat(rng.normal(size=(n_j, 3)) * 0.4)
    frames[0] = np.eye(3)
    kind = np.full(n_j, ROT_EULER_SCALE, dtype=np.int8)
    kind[0] = ROT_AXIS_ANGLE
    block = np.full(n_j, BLOCK_HAND_LEFT if side == "left" else BLOCK_HAND_RIGHT, dtype=np.int8)
    block[0] = BLOCK_GLOBAL
    kp_names = [f"hand_{side}/{n}" for n in names] + [f"hand_{side}/{n}_tip" for n in FINGER_NAMES]
    return BodyModel(
        name=f"synthetic_hand_{side}",
        verts_template=verts,
        faces=faces,
        shapedirs=np.zeros((verts.shape[0], 3, 0)),
        num_body_identity=0,
        exprdirs=np.zeros((verts.shape[0], 3, 0)),
        parents=np.array(parents),
        joint_names=np.array(names),
        joints_template=pos,
        joint_shapedirs=np.zeros((n_j, 3, 0)),
        skinning_weights=w,
        joint_frames_rest=frames,
        rotation_kind=kind,
        pose_block=block,
        keypoint_names=np.array(kp_names),
        keypoint_regressor=_keypoints(verts.shape[0], n_j, range(n_j), [([t], [1.0]) for t in tips], kp_names),
        vertex_part=np.full(verts.shape[0], PART_HAND_LEFT if side == "left" else PART_HAND_RIGHT),
        metadata={"source": "totalcapture.tasks.models.synthetic.make_hand", "side": side},
    )


def make_face(resolution: int = 1, num_identity: int = 5, num_expression: int = 4, seed: int = 0) -> BodyModel:
    """Face part over the body's head tube: root "head" + axis-angle "jaw"; identity and expression bases that
    vanish at the neck ring (so the seam stays closed)."""
    rng = np.random.default_rng(seed + 3)
    head = np.array(BODY_JOINTS[12][2])
    b = _MeshBuilder(2)
    b.add_tube(head, HEAD_TOP, 0.05, 8 * resolution, 8 * resolution, 0, 1, blend_from=0.0)
    verts, faces, w, _ = b.finish()
    joints = np.array([head, head + np.array([0.0, 0.05, 0.03])])
    fade = np.clip((verts[:, 1] - head[1]) / 0.1, 0.0, 1.0)[:, None, None]
    ident = _fields(verts, num_identity, rng, 0.005) * fade
    expr = _fields(verts, num_expression, rng, 0.005) * fade
    jfade = np.clip((joints[:, 1] - head[1]) / 0.1, 0.0, 1.0)[:, None, None]
    j_ident = _fields(joints, num_identity, np.random.default_rng(seed + 3), 0.005) * jfade
    kp_names = ["face/head", "face/jaw", "face/tip", "face/side"]
    top = int(np.argmax(verts[:, 1]))
    side = int(np.argmax(verts[:, 0] - np.abs(verts[:, 1] - 1.75)))
    return BodyModel(
        name="synthetic_face",
        verts_template=verts,
        faces=faces,
        shapedirs=ident,
        num_body_identity=0,
        exprdirs=expr,
        parents=np.array([-1, 0]),
        joint_names=np.array(["head", "jaw"]),
        joints_template=joints,
        joint_shapedirs=j_ident,
        skinning_weights=w,
        joint_frames_rest=np.broadcast_to(np.eye(3), (2, 3, 3)),
        rotation_kind=np.array([ROT_AXIS_ANGLE, ROT_AXIS_ANGLE]),
        pose_block=np.array([BLOCK_GLOBAL, BLOCK_BODY]),
        keypoint_names=np.array(kp_names),
        keypoint_regressor=_keypoints(verts.shape[0], 2, [0, 1], [([top], [1.0]), ([side], [1.0])], kp_names),
        vertex_part=np.full(verts.shape[0], PART_FACE),
        metadata={"source": "totalcapture.tasks.models.synthetic.make_face"},
    )


__all__ = ["make_body", "make_face", "make_hand", "body_region_masks", "ROT_FIXED", "BLOCK_FIXED"]
