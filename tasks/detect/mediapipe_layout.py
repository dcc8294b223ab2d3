"""MediaPipe Holistic landmarks -> the OpenPose layouts (BODY_25, HAND_21, FACE_70 = TOTAL_137).

The layouts: docs/architecture.md#keypoint-layouts.

The tables below are the one documented mapping; `holistic_to_total137` applies them to one image's landmarks.

- **BODY_25 from the 33 BlazePose landmarks** (`BODY25_FROM_BLAZEPOSE`): each BODY_25 point copies one landmark,
  except Neck (1) = midpoint of the shoulders (11, 12) and MidHip (8) = midpoint of the hips (23, 24); the small
  toes (LSmallToe 20, RSmallToe 23) have no BlazePose landmark and stay missing; the big toes are the
  `foot_index` landmarks (31, 32). "Left" is the person's left in both layouts.
- **HAND_21**: MediaPipe's 21 hand landmarks are in OpenPose's order already (wrist, then thumb, index, middle,
  ring, little finger, base to tip): identity.
- **FACE_70 from the 468-point face mesh** (`FACE68_FROM_FACEMESH`): the 68 iBUG points, jaw from the person's
  right to left, brows, nose, eyes (outer corner first), lips; then the pupils: right = iris centre 468, left =
  iris centre 473 when the refined mesh (478 points) is there, otherwise the mean of that eye's six contour points.
- **Confidences**: body = the landmark's `visibility` (a probability; a midpoint takes the smaller of the two);
  hands and face = `part_confidence` (Holistic gives no per-point score) times the visibility of the wrist /
  nose landmark, so a part on an occluded limb counts less. Points outside the image are missing (confidence 0).
"""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137

N_BLAZEPOSE = 33
N_HAND = 21
N_FACEMESH = 468
N_FACEMESH_REFINED = 478

# BODY_25 index -> BlazePose landmark (-1: missing, -2: a midpoint, see `BODY25_MIDPOINTS`).
BODY25_FROM_BLAZEPOSE = np.array(
    [0, -2, 12, 14, 16, 11, 13, 15, -2, 24, 26, 28, 23, 25, 27, 5, 2, 8, 7, 31, -1, 29, 32, -1, 30], dtype=np.int64
)
BODY25_MIDPOINTS = {1: (11, 12), 8: (23, 24)}
"""Neck = mid-shoulders, MidHip = mid-hips (BlazePose indices)."""

FACE68_FROM_FACEMESH = np.array(
    [
        127,
        234,
        93,
        132,
        58,
        136,
        150,
        176,
        152,
        400,
        379,
        365,
        288,
        361,
        323,
        454,
        356,  # jaw 0-16
        70,
        63,
        105,
        66,
        107,  # right brow 17-21 (outer to inner)
        336,
        296,
        334,
        293,
        300,  # left brow 22-26 (inner to outer)
        168,
        197,
        5,
        4,  # nose bridge 27-30
        75,
        97,
        2,
        326,
        305,  # nostrils 31-35
        33,
        160,
        158,
        133,
        153,
        144,  # right eye 36-41 (outer corner first)
        362,
        385,
        387,
        263,
        373,
        380,  # left eye 42-47 (inner corner first)
        61,
        39,
        37,
        0,
        267,
        269,
        291,
        405,
        314,
        17,
        84,
        181,  # outer lips 48-59
        78,
        82,
        13,
        312,
        308,
        317,
        14,
        87,
    ],  # inner lips 60-67
    dtype=np.int64,
)
IRIS_CENTRE = {"right": 468, "left": 473}
"""Iris-centre landmarks of the refined (478-point) face mesh."""


def body25_from_blazepose(pose_px: np.ndarray) -> np.ndarray:
    """BODY_25 from BlazePose.

    Args:
        pose_px: (33, 3) pixel x, pixel y, visibility in [0, 1].
    Returns:
        (25, 3) pixel x, y, confidence; missing = NaN, NaN, 0.
    """
    pose_px = np.asarray(pose_px, np.float64)
    if pose_px.shape != (N_BLAZEPOSE, 3):
        raise ValueError(f"pose_px: expected shape ({N_BLAZEPOSE}, 3), got {pose_px.shape}")
    idx = np.clip(BODY25_FROM_BLAZEPOSE, 0, None)
    out = pose_px[idx].copy()  # (25, 3)
    for j, (a, b) in BODY25_MIDPOINTS.items():
        out[j, :2] = 0.5 * (pose_px[a, :2] + pose_px[b, :2])
        out[j, 2] = min(pose_px[a, 2], pose_px[b, 2])
    out[BODY25_FROM_BLAZEPOSE == -1] = (np.nan, np.nan, 0.0)
    return out


def face70_from_facemesh(face_px: np.ndarray) -> np.ndarray:
    """FACE_70 from the face mesh.

    Args:
        face_px: (468, 2) or (478, 2) pixel x, y (478: with the iris points of the refined mesh).
    Returns:
        (70, 2) pixel x, y: the 68 iBUG points, then the right and left pupils.
    """
    face_px = np.asarray(face_px, np.float64)
    if face_px.ndim != 2 or face_px.shape[0] not in (N_FACEMESH, N_FACEMESH_REFINED) or face_px.shape[1] != 2:
        raise ValueError(f"face_px: expected shape (468, 2) or (478, 2), got {face_px.shape}")
    out = np.empty((70, 2))
    out[:68] = face_px[FACE68_FROM_FACEMESH]
    if face_px.shape[0] == N_FACEMESH_REFINED:
        out[68] = face_px[IRIS_CENTRE["right"]]
        out[69] = face_px[IRIS_CENTRE["left"]]
    else:
        out[68] = face_px[FACE68_FROM_FACEMESH[36:42]].mean(axis=0)
        out[69] = face_px[FACE68_FROM_FACEMESH[42:48]].mean(axis=0)
    return out


def holistic_to_total137(
    pose_px: np.ndarray | None,
    hand_left_px: np.ndarray | None,
    hand_right_px: np.ndarray | None,
    face_px: np.ndarray | None,
    image_size: tuple[int, int],
    part_confidence: float = 0.8,
) -> np.ndarray:
    """One person's Holistic landmarks -> TOTAL_137 (BODY_25, left HAND_21, right HAND_21, FACE_70).

    Args:
        pose_px: (33, 3) pixel x, y, visibility, or None (no person).
        hand_left_px, hand_right_px: (21, 2) pixel x, y of the person's left / right hand, or None.
        face_px: (468 or 478, 2) pixel x, y, or None.
        image_size: (width, height) pixels; points outside the image are missing.
        part_confidence: confidence of hand and face points (scaled by the wrist / nose visibility).
    Returns:
        (137, 3) float32 pixel x, y, confidence; missing = NaN, NaN, 0.
    """
    out = np.full((len(TOTAL_137), 3), np.nan)
    out[:, 2] = 0.0
    s = TOTAL_137.slices
    vis = {"hand_left": 1.0, "hand_right": 1.0, "face70": 1.0}
    if pose_px is not None:
        pose_px = np.asarray(pose_px, np.float64)
        out[s["body25"]] = body25_from_blazepose(pose_px)
        vis = {"hand_left": pose_px[15, 2], "hand_right": pose_px[16, 2], "face70": pose_px[0, 2]}
    for part, pts in (("hand_left", hand_left_px), ("hand_right", hand_right_px)):
        if pts is None:
            continue
        pts = np.asarray(pts, np.float64)
        if pts.shape != (N_HAND, 2):
            raise ValueError(f"{part}: expected shape ({N_HAND}, 2), got {pts.shape}")
        out[s[part], :2] = pts
        out[s[part], 2] = part_confidence * max(float(vis[part]), 0.1)
    if face_px is not None:
        out[s["face70"], :2] = face70_from_facemesh(face_px)
        out[s["face70"], 2] = part_confidence * max(float(vis["face70"]), 0.1)
    w, h = image_size
    x, y = out[:, 0], out[:, 1]
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out[~inside] = (np.nan, np.nan, 0.0)
    out[:, 2] = np.clip(out[:, 2], 0.0, 1.0)
    out[inside & (out[:, 2] <= 0)] = (np.nan, np.nan, 0.0)
    return out.astype(np.float32)
