"""The world frame of a calibration from people: the floor, the origin under the person, the scale.

- **Down**: the body's axis (neck -> mid hip -> ankles) averaged over the frames gives the rough vertical.
- **Floor**: per frame, the lowest foot keypoint (ankles, toes, heels) along that vertical is on the floor (while
  walking one foot always is); a plane is fitted to those points (trimmed least squares) when they spread over
  the floor, else the body axis is the normal; the floor lies `foot_keypoint_height_m` below that plane. The
  world's y axis is the floor normal pointing down (Panoptic).
- **Origin**: the person's mean mid-hip position dropped onto the floor; z along camera 0's viewing direction
  projected onto the floor, x = y x z.
- **Board**: `board_world_frame` puts the world on a board laid on the floor (`tasks.calib.board_extrinsics`
  without people); with people and a board, the floor and origin come from the people and the scale from the
  board (`metric=True`).
- **Scale**: with the person's height, their standing eye height (the median over the frames) is
  `eye_height_ratio` x height; without it, the population prior: the median over four limb segments (upper arm,
  forearm, thigh, shank) of the prior length (a fraction of `prior_stature_m`, Drillis & Contini 1966) over the
  reconstructed median length. The prior is good to the spread of adult statures (about 5 %).

BODY_25 indices throughout (`schemas.keypoints.BODY_25`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from totalcapture.schemas.calibration import WorldConfig
from totalcapture.tasks.calib.geometry import Similarity

NECK, MID_HIP, R_ANKLE, L_ANKLE, R_EYE, L_EYE = 1, 8, 11, 14, 15, 16
FOOT = (11, 14, 19, 20, 21, 22, 23, 24)
"""BODY_25 ankles, big toes, small toes, heels."""
SEGMENTS = {
    "upper_arm": ((2, 3), (5, 6)),
    "forearm": ((3, 4), (6, 7)),
    "thigh": ((9, 10), (12, 13)),
    "shank": ((10, 11), (13, 14)),
}
"""Limb segments (BODY_25 index pairs, right and left) of the bone-length prior."""
SEGMENT_FRACTION = {"upper_arm": 0.186, "forearm": 0.146, "thigh": 0.245, "shank": 0.246}
"""Segment length / stature (Drillis & Contini 1966, as tabulated by Winter, Biomechanics of Human Movement)."""


@dataclass(frozen=True)
class WorldFrame:
    similarity: Similarity
    """Reconstruction -> world (metres, y down, floor y = 0)."""
    scale_source: str
    """'person_height', 'bone_prior' or 'board' (metric already)."""
    stature_m: float
    """The person's stature as the calibration measures it (from the eye height), metres."""
    bones_m: dict
    """Median length of each prior segment in the world, metres."""
    floor_from: str
    """'foot_plane' (a plane through the lowest foot keypoints) or 'body_axis' (too little floor covered)."""
    floor_rms_m: float
    """RMS distance of the lowest foot keypoints from the floor plane fitted, metres."""
    tilt_deg: float
    """Angle between the floor normal and the body axis, degrees."""


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _nanmedian(a, axis=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(a, axis=axis)


def _bone_lengths(points: np.ndarray) -> dict:
    out = {}
    for name, pairs in SEGMENTS.items():
        lengths = np.concatenate([np.linalg.norm(points[:, a] - points[:, b], axis=-1) for a, b in pairs])
        out[name] = float(_nanmedian(lengths))
    return out


def world_frame(
    points: np.ndarray, R: np.ndarray, t: np.ndarray, config: WorldConfig | None = None, metric: bool = False
) -> WorldFrame:
    """The similarity that puts a reconstruction on the floor, in metres.

    Args:
        points: (frame, 25, 3) BODY_25 points of the reconstruction (NaN = missing).
        R, t: the cameras in the reconstruction (camera 0 sets the z direction).
        metric: the reconstruction is in metres already (a board set its scale): scale 1, source 'board'; the
            person's height, if given, is only measured.
    """
    config = config or WorldConfig()
    P = np.asarray(points, np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ankles = np.nanmean(P[:, [R_ANKLE, L_ANKLE]], axis=1)
        axis = np.concatenate([_unit(P[:, MID_HIP] - P[:, NECK]), _unit(ankles - P[:, MID_HIP])])
    axis = axis[np.all(np.isfinite(axis), axis=1)]
    if len(axis) == 0:
        raise ValueError("world frame: no frame shows the neck, the hips and an ankle")
    down = _unit(_nanmedian(axis, axis=0))
    # the lowest foot keypoint of each frame
    feet = P[:, list(FOOT)]
    depth = np.where(np.all(np.isfinite(feet), axis=-1), feet @ down, -np.inf)
    has = np.isfinite(depth).any(axis=1) & (depth.max(axis=1) > -np.inf)
    low = feet[np.flatnonzero(has), np.argmax(depth[has], axis=1)]  # (n, 3)
    body = _nanmedian(np.linalg.norm(P[:, NECK] - ankles, axis=-1))
    normal, floor_from = down, "body_axis"
    if len(low) >= 10:
        c = low.mean(0)
        sv, vec = np.linalg.svd(low - c, full_matrices=False)[1:]
        spread = sv / np.sqrt(len(low))
        if spread[1] > 0.2 * body:  # the feet cover a patch of floor: fit a plane (trimmed)
            keep = np.ones(len(low), bool)
            n = vec[2]
            for _ in range(3):
                c = low[keep].mean(0)
                n = np.linalg.svd(low[keep] - c, full_matrices=False)[2][2]
                d = np.abs((low - c) @ n)
                keep = d <= max(3.0 * np.median(d), 1e-9)
            n = n if n @ down > 0 else -n
            if np.degrees(np.arccos(np.clip(n @ down, -1, 1))) < 25.0:
                normal, floor_from = n, "foot_plane"
    h_feet = float(np.median(low @ normal)) if len(low) else float(_nanmedian(ankles @ normal))
    floor_rms = float(np.sqrt(np.mean((low @ normal - h_feet) ** 2))) if len(low) else float("nan")
    tilt = float(np.degrees(np.arccos(np.clip(normal @ down, -1, 1))))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        eyes = np.nanmean(P[:, [R_EYE, L_EYE]], axis=1)
        eye_h = h_feet - eyes @ normal  # above the foot-keypoint plane (y down: smaller is higher)
        eye_h = float(np.nanmedian(eye_h))
    bones = _bone_lengths(P)
    if metric:
        s, source = 1.0, "board"
    elif config.person_height_m is not None:
        if not eye_h > 0:
            raise ValueError("world frame: the eyes are never seen above the floor; the height cannot set the scale")
        s = (config.person_height_m * config.eye_height_ratio - config.foot_keypoint_height_m) / eye_h
        source = "person_height"
    else:
        ratios = [SEGMENT_FRACTION[k] * config.prior_stature_m / v for k, v in bones.items() if v > 0]
        if not ratios:
            raise ValueError("world frame: no limb segment was reconstructed; the scale cannot be set")
        s = float(np.median(ratios))
        source = "bone_prior"
    # axes: y = floor normal (down), z = camera 0's viewing direction on the floor, x = y x z
    y = normal
    view = R[0][2]
    z = view - (view @ y) * y
    if np.linalg.norm(z) < 1e-6:  # camera 0 looks straight down: use its image x instead
        z = R[0][0] - (R[0][0] @ y) * y
    z = _unit(z)
    x = np.cross(y, z)
    Q = np.stack([x, y, z])
    hip = _nanmedian(P[:, MID_HIP], axis=0)
    floor_level = h_feet + config.foot_keypoint_height_m / s
    origin = hip - (hip @ y - floor_level) * y
    sim = Similarity(scale=s, rotation=Q, translation=-s * Q @ origin)
    stature = (s * eye_h + config.foot_keypoint_height_m) / config.eye_height_ratio
    return WorldFrame(
        sim, source, float(stature), {k: v * s for k, v in bones.items()}, floor_from, floor_rms * s, tilt
    )


def board_world_frame(Q: np.ndarray, d: np.ndarray) -> Similarity:
    """The world of a board laid on the floor, face up: rig -> world (scale 1).

    The board's pose (board -> rig: ``X = Q P + d``, P in board metres, z = 0 on the board) sets the world:
    origin at the board's origin (a checkerboard's first inner corner, a ChArUco board's first outer corner), x
    along the board's x (its rows of corners), y along the board's normal away from the cameras that see its
    face (into the floor: y down, as Panoptic), z = x cross y (along the board's -y).
    """
    Q = np.asarray(Q, np.float64)
    x, y = Q[:, 0], Q[:, 2]
    W = np.stack([x, y, np.cross(x, y)])  # rows: the world axes in the rig
    return Similarity(1.0, W, -W @ np.asarray(d, np.float64))


__all__ = ["FOOT", "SEGMENTS", "SEGMENT_FRACTION", "WorldFrame", "board_world_frame", "world_frame"]
