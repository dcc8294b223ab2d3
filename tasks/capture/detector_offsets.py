"""A detector's constant keypoint offsets in the hand's and the head's own frames: learned, and taken off.

A detector places a hand's knuckles and a face's landmarks by its own definition, which differs from the body
model's by a few millimetres to centimetres, the same way on every subject and in every pose once it is seen from
the part itself: MediaPipe's knuckle sits so far towards the back of the hand, its jaw point so far below the chin.
Each keypoint's offset is a constant in a frame that moves with the part:

- the **palm frame** of a hand, from its own HAND_21 keypoints (`PALM`: the wrist, index, middle and little finger
  knuckles): x from the wrist to the middle knuckle, z the normal of the palm's plane (wrist, index knuckle, little
  knuckle), y = z x x. A right hand's frame has z negated, a mirror of the left's, so the two hands share one
  table of offsets (the detector runs one hand model on both);
- the **head frame** of the face, from the body's BODY_25 nose and ears (`HEAD`): x from the right ear to the left,
  z the nose's direction from the ears' middle, orthogonal to x, y = z x x.

`learn_offsets` takes the mean, over a training set of triangulated detections and their truth, of the detection's
displacement from the truth in these frames (computed from the detections, as at run time); `remove_offsets` moves
triangulated detections back by it. Shapes are (sample, 137, 3) in the TOTAL_137 layout, metres, NaN where missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import FACE_DIRECTION

PALM = (0, 5, 9, 17)
"""HAND_21 indices of the palm frame: wrist, index, middle and little finger knuckles (MCP)."""
HEAD = FACE_DIRECTION
"""The body keypoints the head frame is built from (the triangulation's face direction: nose, left ear, right ear)."""
HANDS = ("hand_left", "hand_right")


@dataclass(frozen=True)
class DetectorOffsets:
    """A detector's mean keypoint offsets: where its keypoint lies from the model's, in the part's frame."""

    hand: np.ndarray
    """(21, 3) metres, HAND_21 order, in a left hand's palm frame (`palm_frames`)."""
    face: np.ndarray
    """(70, 3) metres, FACE_70 order, in the head frame (`head_frames`)."""
    hand_samples: np.ndarray
    """(21,) int: hands the offset was learned from (both sides pooled)."""
    face_samples: np.ndarray
    """(70,) int: faces the offset was learned from."""

    def __post_init__(self):
        for name, shape in (("hand", (21, 3)), ("face", (70, 3)), ("hand_samples", (21,)), ("face_samples", (70,))):
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"DetectorOffsets.{name}: shape {value.shape}, expected {shape}")
            if not np.isfinite(value).all():
                raise ValueError(f"DetectorOffsets.{name}: non-finite values")


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def palm_frames(hand: np.ndarray, right: bool) -> np.ndarray:
    """(n, 3, 3) rows x, y, z of each hand's palm frame (module docstring; a right hand's z negated), NaN where a
    palm keypoint is missing or degenerate. hand: (n, 21, 3) metres."""
    wrist, index, middle, little = (hand[:, i] for i in PALM)
    x = _unit(middle - wrist)
    z = _unit(np.cross(index - wrist, little - wrist))
    y = np.cross(z, x)
    return np.stack([x, y, -z if right else z], axis=1)


def head_frames(keypoints: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rows x, y, z of the head frame (module docstring), NaN where the nose or an ear is missing.
    keypoints: (n, 137, 3) TOTAL_137, metres."""
    names = list(TOTAL_137.names)
    nose, left, right = (keypoints[:, names.index(n)] for n in HEAD)
    x = _unit(left - right)
    forward = nose - 0.5 * (left + right)
    z = _unit(forward - np.sum(forward * x, axis=-1, keepdims=True) * x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _part_frame(keypoints: np.ndarray, part: str) -> np.ndarray:
    """(n, 3, 3) frames of one part ("hand_left", "hand_right" or "face70") from `keypoints` (n, 137, 3) themselves."""
    if part == "face70":
        return head_frames(keypoints)
    return palm_frames(keypoints[:, TOTAL_137.slices[part]], part == "hand_right")


def learn_offsets(detected: np.ndarray, truth: np.ndarray) -> DetectorOffsets:
    """The mean offsets of triangulated detections from the truth, in the frames of the detections.

    Args:
        detected: (n, 137, 3) triangulated detections, metres, NaN = missing.
        truth: (n, 137, 3) the same samples' true keypoints (the body model's definition), metres.

    A keypoint no sample has gets offset 0 (and 0 samples).
    """
    detected = np.asarray(detected, np.float64)
    truth = np.asarray(truth, np.float64)
    if detected.ndim != 3 or detected.shape[1:] != (len(TOTAL_137), 3) or truth.shape != detected.shape:
        raise ValueError(
            f"detected, truth: shapes {detected.shape} and {truth.shape}, expected the same (sample, 137, 3)"
        )
    local = {
        part: np.einsum(
            "nij,nkj->nki",
            _part_frame(detected, part),
            detected[:, TOTAL_137.slices[part]] - truth[:, TOTAL_137.slices[part]],
        )
        for part in (*HANDS, "face70")
    }
    hand = np.concatenate([local[side] for side in HANDS])  # both sides pooled, (2n, 21, 3)

    def mean(x):
        ok = np.isfinite(x).all(axis=-1)  # (m, k)
        count = ok.sum(axis=0)
        total = np.where(ok[..., None], x, 0.0).sum(axis=0)
        return np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], 0.0), count

    hand_mean, hand_n = mean(hand)
    face_mean, face_n = mean(local["face70"])
    return DetectorOffsets(hand_mean, face_mean, hand_n, face_n)


def remove_offsets(
    keypoints: np.ndarray, offsets: DetectorOffsets, parts: tuple[str, ...] = ("hands", "face")
) -> np.ndarray:
    """`keypoints` (n, 137, 3) metres with each hand's ("hands" in `parts`) and the face's ("face") keypoints moved
    back by the offsets, in the frames built from `keypoints` themselves; a part whose frame cannot be built (a palm
    or head keypoint missing) is left as it is, as are the body keypoints and NaN points."""
    keypoints = np.asarray(keypoints, np.float64)
    out = keypoints.copy()
    tables = []
    if "hands" in parts:
        tables += [(HANDS[0], offsets.hand), (HANDS[1], offsets.hand)]
    if "face" in parts:
        tables.append(("face70", offsets.face))
    for part, table in tables:
        f = _part_frame(keypoints, part)  # (n, 3, 3)
        ok = np.isfinite(f).all(axis=(1, 2))
        sl = TOTAL_137.slices[part]
        out[ok, sl] = keypoints[ok, sl] - np.einsum("nji,kj->nki", f[ok], table)
    return out


def remove_face_offsets_2d(
    detections: np.ndarray, keypoints: np.ndarray, offsets: DetectorOffsets, cameras
) -> np.ndarray:
    """2D face detections with the face offsets taken off: each view's face keypoints moved by the projection of
    the keypoint's offset at the body's nose (`head_frames` from `keypoints`), for the faces the fits match in 2D.

    The offset of a face keypoint moves its point by millimetres to centimetres; at the camera's distance its image
    moves as the nose's would, to a fraction of a pixel over the face's depth.

    Args:
        detections: (person, view, 137, 3) pixels + confidence, NaN = missing (only the face keypoints change).
        keypoints: (person, 137, 3) the person's triangulated keypoints, metres (the nose and ears give the frame).
        cameras: the views' `CameraArrays`.

    Returns:
        (person, view, 137, 3): `detections` with the face's pixel positions corrected where the person's head frame
        is known; unchanged elsewhere.
    """
    from totalcapture.tasks.geometry.camera import project_points

    out = np.array(detections, dtype=np.float64, copy=True)
    frames = head_frames(np.asarray(keypoints, np.float64))  # (P, 3, 3)
    nose = np.asarray(keypoints, np.float64)[:, list(TOTAL_137.names).index(HEAD[0])]  # (P, 3)
    ok = np.isfinite(frames).all(axis=(1, 2)) & np.isfinite(nose).all(axis=1)
    if not ok.any():
        return out
    moved = nose[ok, None] + np.einsum("pji,kj->pki", frames[ok], offsets.face)  # (p, 70, 3)
    uv = project_points(
        np.concatenate([nose[ok, None], moved], axis=1), cameras.K, cameras.dist, cameras.R, cameras.t
    ).uv
    shift = (uv[:, :, 1:] - uv[:, :, :1]).transpose(1, 0, 2, 3)  # (p, view, 70, 2) pixels
    out[ok, :, TOTAL_137.slices["face70"], :2] -= shift
    return out


__all__ = ["DetectorOffsets", "head_frames", "learn_offsets", "palm_frames", "remove_face_offsets_2d", "remove_offsets"]
