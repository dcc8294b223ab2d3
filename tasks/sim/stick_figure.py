"""A procedural moving figure in the TOTAL_137 keypoint layout (body, both hands, face), for the built-in sample.

World frame as in Panoptic data: metres, y pointing down, the floor at y = 0. Pure numpy; deterministic.
"""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137

# Rest pose in a y-up body frame (x = subject's left, z = forward), metres.
_BODY_REST = {
    "Nose": (0.0, 1.62, 0.10),
    "Neck": (0.0, 1.45, 0.0),
    "RShoulder": (-0.19, 1.43, 0.0),
    "RElbow": (-0.22, 1.16, 0.0),
    "RWrist": (-0.24, 0.90, 0.03),
    "LShoulder": (0.19, 1.43, 0.0),
    "LElbow": (0.22, 1.16, 0.0),
    "LWrist": (0.24, 0.90, 0.03),
    "MidHip": (0.0, 0.95, 0.0),
    "RHip": (-0.10, 0.93, 0.0),
    "RKnee": (-0.11, 0.50, 0.02),
    "RAnkle": (-0.12, 0.08, -0.02),
    "LHip": (0.10, 0.93, 0.0),
    "LKnee": (0.11, 0.50, 0.02),
    "LAnkle": (0.12, 0.08, -0.02),
    "REye": (-0.035, 1.66, 0.085),
    "LEye": (0.035, 1.66, 0.085),
    "REar": (-0.075, 1.63, 0.0),
    "LEar": (0.075, 1.63, 0.0),
    "LBigToe": (0.13, 0.02, 0.17),
    "LSmallToe": (0.17, 0.02, 0.15),
    "LHeel": (0.12, 0.02, -0.06),
    "RBigToe": (-0.13, 0.02, 0.17),
    "RSmallToe": (-0.17, 0.02, 0.15),
    "RHeel": (-0.12, 0.02, -0.06),
}


def _hand_rest(side: float) -> np.ndarray:
    """(21, 3) hand keypoints relative to the wrist, fingers pointing down (-y); side = +1 left, -1 right."""
    pts = [np.zeros(3)]
    spread = np.array([-0.03, -0.012, 0.0, 0.012, 0.024])
    lengths = np.array(
        [
            [0.03, 0.03, 0.025, 0.02],
            [0.08, 0.04, 0.025, 0.02],
            [0.08, 0.045, 0.028, 0.02],
            [0.075, 0.04, 0.025, 0.02],
            [0.07, 0.03, 0.02, 0.018],
        ]
    )
    for f in range(5):
        base = np.array([side * spread[f] * (1.6 if f == 0 else 1.0), 0.0, 0.025 if f == 0 else 0.0])
        cur = base.copy()
        for seg in range(4):
            cur = cur + np.array([side * (0.01 if f == 0 else 0.0), -lengths[f, seg], 0.006 * (f == 0)])
            pts.append(cur.copy())
    return np.asarray(pts)


def _face_rest() -> np.ndarray:
    """(70, 3) face landmarks in the body frame, on an ellipsoid in front of the head (iBUG-68 order + pupils)."""
    c = np.array([0.0, 1.62, 0.02])
    pts = []
    for a in np.linspace(-1.35, 1.35, 17):  # jaw: subject's right to left
        pts.append(c + [0.075 * np.sin(a), -0.07 * np.cos(a) * 0.9 - 0.01, 0.06 * np.cos(a)])
    for s in (-1, 1):  # brows: right then left, outer to inner for right, inner to outer for left
        xs = np.linspace(-0.065, -0.015, 5) if s < 0 else np.linspace(0.015, 0.065, 5)
        pts += [c + [x, 0.065 - 4 * (abs(x) - 0.04) ** 2, 0.085] for x in xs]
    pts += [c + [0.0, 0.045 - 0.018 * i, 0.09 + 0.008 * i] for i in range(4)]  # nose bridge
    pts += [c + [x, -0.015, 0.095 - 2 * abs(x)] for x in np.linspace(-0.02, 0.02, 5)]  # nostrils
    for cx in (-0.035, 0.035):  # eyes: 6 points around each
        ang = np.linspace(np.pi, -np.pi, 7)[:-1] if cx < 0 else np.linspace(np.pi, -np.pi, 7)[:-1]
        pts += [c + [cx + 0.015 * np.cos(a), 0.04 + 0.006 * np.sin(a), 0.08] for a in ang]
    ang = np.linspace(np.pi, -np.pi, 13)[:-1]
    pts += [c + [0.028 * np.cos(a), -0.045 + 0.012 * np.sin(a), 0.085] for a in ang]  # outer lip
    ang = np.linspace(np.pi, -np.pi, 9)[:-1]
    pts += [c + [0.018 * np.cos(a), -0.045 + 0.005 * np.sin(a), 0.087] for a in ang]  # inner lip
    pts += [c + [-0.035, 0.04, 0.082], c + [0.035, 0.04, 0.082]]  # pupils
    return np.asarray(pts)


def _rot(axis: str, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation about a principal axis."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    m = {
        "x": [[o, z, z], [z, c, -s], [z, s, c]],
        "y": [[c, z, s], [z, o, z], [-s, z, c]],
        "z": [[c, -s, z], [s, c, z], [z, z, o]],
    }[axis]
    return np.moveaxis(np.asarray(m, dtype=np.float64), (0, 1), (-2, -1))


def animate_figure(n_frames: int, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """Keypoints of a gesturing figure over time.

    Returns (frame, 137, 3) float64 metres in the Panoptic-like world frame (y down, floor at y = 0).
    """
    rng = np.random.default_rng(seed)
    body_names = [n.split(".", 1)[1] for n in TOTAL_137.names[TOTAL_137.slices["body25"]]]
    body = np.asarray([_BODY_REST[n] for n in body_names])
    s = TOTAL_137.slices
    t = np.arange(n_frames) / fps
    phase = rng.uniform(0, 2 * np.pi, size=4)
    out = np.empty((n_frames, len(TOTAL_137), 3))
    idx = {n: i for i, n in enumerate(body_names)}
    hand_l, hand_r, face = _hand_rest(1.0), _hand_rest(-1.0), _face_rest()
    for f in range(n_frames):
        pts = np.empty((len(TOTAL_137), 3))
        b = body.copy()
        for side, (sh, el, wr), hand_slice, hand in (
            (1, ("LShoulder", "LElbow", "LWrist"), s["hand_left"], hand_l),
            (-1, ("RShoulder", "RElbow", "RWrist"), s["hand_right"], hand_r),
        ):
            raise_angle = 0.6 + 0.5 * np.sin(2 * np.pi * 0.4 * t[f] + phase[0 if side > 0 else 1])
            Rs = _rot("z", np.asarray(side * raise_angle)) @ _rot("x", np.asarray(-0.3 * np.sin(t[f] + phase[2])))
            bend = 0.4 + 0.3 * np.sin(2 * np.pi * 0.3 * t[f] + phase[3])
            Re = Rs @ _rot("x", np.asarray(-bend))
            shoulder = b[idx[sh]]
            elbow = shoulder + Rs @ (body[idx[el]] - body[idx[sh]])
            wrist = elbow + Re @ (body[idx[wr]] - body[idx[el]])
            b[idx[el]], b[idx[wr]] = elbow, wrist
            curl = 0.5 + 0.4 * np.sin(2 * np.pi * 0.7 * t[f] + side)
            hand_pts = hand.copy()
            hand_pts[1:, 2] += curl * 0.3 * (hand_pts[1:, 1] ** 2) * 10  # fingers curl forward
            pts[hand_slice] = wrist + hand_pts @ Re.T
        head_yaw = 0.35 * np.sin(2 * np.pi * 0.25 * t[f])
        Rh = _rot("y", np.asarray(head_yaw))
        neck = body[idx["Neck"]]
        head_ids = [idx[n] for n in ("Nose", "REye", "LEye", "REar", "LEar")]
        b[head_ids] = neck + (body[head_ids] - neck) @ Rh.T
        fc = face.copy()
        fc[s["face70"].start - s["face70"].start + 48 : 68, 1] -= 0.004 * (1 + np.sin(2 * np.pi * 2 * t[f]))  # talk
        pts[s["face70"]] = neck + (fc - neck) @ Rh.T
        pts[s["body25"]] = b
        yaw = 0.5 * np.sin(2 * np.pi * 0.05 * t[f]) + phase[0]
        Rw = _rot("y", np.asarray(yaw))
        root = np.array([0.2 * np.sin(2 * np.pi * 0.07 * t[f]), 0.0, 0.15 * np.cos(2 * np.pi * 0.05 * t[f])])
        world_up = pts @ Rw.T + root
        out[f] = world_up * np.array([1.0, -1.0, -1.0])  # y up -> y down (a rotation by pi about x)
    return out


def noisy_detections(
    uv: np.ndarray, width: int, height: int, rng: np.random.Generator, sigma_px: float, outlier_rate: float
) -> np.ndarray:
    """Turn projected keypoints into OpenPose-like detections.

    Args:
        uv: (view, keypoint, 2) pixels.
    Returns (view, keypoint, 3) pixel x, y, confidence; NaN, NaN, 0 outside the image.
    """
    v, k, _ = uv.shape
    noise = rng.normal(scale=sigma_px, size=uv.shape)
    det = np.concatenate([uv + noise, np.empty((v, k, 1))], axis=-1)
    det[..., 2] = np.clip(0.9 - 0.05 * np.linalg.norm(noise, axis=-1) + rng.normal(0, 0.03, (v, k)), 0.15, 1.0)
    outlier = rng.random((v, k)) < outlier_rate
    det[outlier, :2] += rng.normal(scale=0.08 * width, size=(int(outlier.sum()), 2))
    inside = (det[..., 0] >= 0) & (det[..., 0] < width) & (det[..., 1] >= 0) & (det[..., 1] < height)
    inside &= np.isfinite(uv[..., 0])
    det[~inside] = (np.nan, np.nan, 0.0)
    return det
