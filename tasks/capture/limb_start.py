"""A closed-form start for the keypoint fit: each limb joint rotated so that its bones point at the triangulated
keypoints (a swing per joint, from the root down), before Levenberg-Marquardt.

From the torso's pose alone the fit creeps: a Gauss-Newton step along a chain of rotations overshoots (the
model is far from linear over tens of degrees), so most of `fit_keypoints`' iterations are spent turning the
limbs towards their keypoints. Here each joint with a keypoint of its own (the model's keypoint within
`JOINT_KEYPOINT_M` of the joint at rest) is turned, in its parent's frame, by the rotation that best aligns the
directions from it to its nearest descendants that have keypoints with the directions between the targets
(one descendant: the smallest such rotation, its twist kept; several, e.g. a wrist's five finger bases or a neck's
eyes: the rotation of best fit). Joints are taken a tree level at a time, the kinematic chain recomputed between
levels (joints only, no skinning). Only joints with axis-angle parameters move; a joint without usable targets
keeps its start.
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np
from totalcapture.tasks.geometry.rotations import rotmat_to_rotvec
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import BodyModel

JOINT_KEYPOINT_M = 0.01
"""A joint's own keypoint lies within this of it at rest (limb keypoints are the joints' centres)."""
MIN_BONE_M = 0.01
"""Descendants closer than this to the joint at rest (a part's root on its body joint) give no direction."""


@dataclasses.dataclass(frozen=True)
class _Joint:
    joint: int
    keypoint: int
    """The joint's own keypoint (row of the model's keypoints)."""
    aa_row: int
    """Row of the joint in the model's axis-angle parameter table (`lbs._structure`)."""
    anchors: np.ndarray
    """(n,) nearest descendant joints with keypoints of their own."""
    anchor_keypoints: np.ndarray
    """(n,) their keypoints."""


_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def limb_plan(model: BodyModel) -> tuple[tuple[_Joint, ...], ...]:
    """The joints `limb_start` turns, grouped by tree depth (root side first); cached per model."""
    hit = _PLANS.get(model)
    if hit is not None:
        return hit
    out = lbs.forward(model, model.default_params())
    gap = np.linalg.norm(out.keypoints[None] - out.joints[:, None], axis=2)  # (J, K)
    own = np.where(gap.min(axis=1) <= JOINT_KEYPOINT_M, gap.argmin(axis=1), -1)
    parents = np.asarray(model.parents)
    children: list[list[int]] = [[] for _ in parents]
    for j in range(1, len(parents)):
        children[parents[j]].append(j)
    depth = np.zeros(len(parents), np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    s = lbs._structure(model)
    aa_row = {int(j): i for i, j in enumerate(s.aa_joints)}
    levels: dict[int, list[_Joint]] = {}
    for j in range(1, len(parents)):
        if own[j] < 0 or j not in aa_row:
            continue
        anchors, stack = [], list(children[j])
        while stack:  # nearest descendants with a keypoint, at a bone's length from j
            c = stack.pop()
            if own[c] >= 0 and np.linalg.norm(out.joints[c] - out.joints[j]) > MIN_BONE_M:
                anchors.append(c)
            else:
                stack.extend(children[c])
        if anchors:
            anchors = np.array(sorted(anchors), np.int64)
            levels.setdefault(int(depth[j]), []).append(_Joint(j, int(own[j]), aa_row[j], anchors, own[anchors]))
    plan = tuple(tuple(levels[d]) for d in sorted(levels))
    _PLANS[model] = plan
    return plan


def _align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking the unit directions of `src` (n, 3) onto those of `dst`: the smallest one for one
    direction (or directions all but parallel), else the best fit (Kabsch without centring, never a reflection)."""
    a = src / np.linalg.norm(src, axis=1, keepdims=True)
    b = dst / np.linalg.norm(dst, axis=1, keepdims=True)
    if len(a) > 1:
        u, sing, vt = np.linalg.svd(b.T @ a)
        if sing[1] > 0.1 * sing[0]:
            d = np.sign(np.linalg.det(u @ vt))
            return (u * np.array([1.0, 1.0, d])) @ vt
        a, b = a.mean(axis=0, keepdims=True), b.mean(axis=0, keepdims=True)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    a, b = a[0], b[0]
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def limb_start(model: BodyModel, x: np.ndarray, targets: np.ndarray, free: np.ndarray | None = None) -> np.ndarray:
    """`x` (P,) with each planned joint's rotation turned towards the targets (see the module docstring).

    targets: (K_model, 4) the model keypoints' targets, xyz metres + confidence (NaN or confidence 0: unused).
    free: (P,) bool, the parameters that may move (None: all); a joint whose rotation is held keeps it.
    Returns a new (P,) array; joints without a usable target keep their rotation.
    """
    x = np.array(x, dtype=np.float64)
    tgt = np.asarray(targets, dtype=np.float64)
    usable = np.isfinite(tgt[:, :3]).all(axis=1) & (tgt[:, 3] > 0)
    s = lbs._structure(model)
    joints_rest = lbs.rest_joints(model, x)
    for level in limb_plan(model):
        a_loc, _ = lbs.local_linear_parts(model, x)
        ga, gt = lbs.kinematic_chain(model, a_loc, joints_rest)
        for jt in level:
            use = usable[jt.anchor_keypoints]
            if not usable[jt.keypoint] or not use.any():
                continue
            if free is not None and not free[s.aa_cols[jt.aa_row]].all():
                continue
            cur = gt[jt.anchors[use]] - gt[jt.joint]
            want = tgt[jt.anchor_keypoints[use], :3] - tgt[jt.keypoint, :3]
            if (np.linalg.norm(want, axis=1) < 1e-6).any():
                continue
            w_par = ga[model.parents[jt.joint]]
            turn = np.linalg.solve(w_par, _align(cur, want) @ w_par)  # the world turn in the parent's frame
            frame = s.aa_frames[jt.aa_row]
            local = frame.T @ turn @ a_loc[jt.joint] @ frame  # A = F R F^T
            x[s.aa_cols[jt.aa_row]] = rotmat_to_rotvec(local)
    return x
