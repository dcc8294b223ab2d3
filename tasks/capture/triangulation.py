"""Robust multiview triangulation of 2D keypoint detections into 3D keypoints, vectorized over frames x keypoints.

Per keypoint and frame (a "problem"), all at once for a block of problems:

1. undistort the detections (`tasks.geometry.camera.undistort_pixels`); drop missing ones (NaN / inf / confidence 0) and
   those below `min_confidence`;
2. RANSAC over view pairs: the `max_pairs` pairs with the highest confidence product each give a 2-view linear
   (DLT) hypothesis; its inliers are the views with positive depth whose undistorted reprojection error is below
   the gate of that camera and keypoint group; the hypothesis with the
   most inliers wins, ties broken by the lower summed squared inlier error; pairs are scored in rounds
   (8, 16, 32, ...) and a keypoint stops once `ransac_success_probability` is reached (adaptive RANSAC);
3. confidence-weighted homogeneous DLT on the inliers (smallest eigenvector of the 4x4 normal matrix), then
   `gauss_newton_iterations` confidence-weighted Gauss-Newton steps on the undistorted pixel reprojection error;
4. inliers recomputed with the refined point; keypoints with fewer inlier views than their group's minimum
   (body / hand / face) are unsupported: NaN position, confidence 0, no inlier views; so are 2-view points whose
   rays meet at less than `min_angle_deg`.

Gates (pixels) scale with each camera's image diagonal (`diagonal / reference_diagonal_px`), never its width
alone. With `adaptive_gate`, steps 1-4 run twice: first with the widest gate `max_gate_px`, then with a gate per
keypoint group and camera of `adaptive_gate_factor` x the median distance between that group's detections in that
camera and the first pass's points, clipped to [`inlier_threshold_px`, `max_gate_px`]: a camera whose detector is
off by 30 px keeps its detections, a camera that is good to 1 px keeps the tight default gate.

Camera conventions are those of `tasks.geometry.camera` (`x_cam = R X + t`, metres; OpenCV distortion).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND
from totalcapture.tasks.geometry.camera import (
    CameraArrays,
    project_points,
    projection_matrices,
    undistort_normalized_xy,
)

# Problems (frame x keypoint) per block, chosen so that the RANSAC scoring arrays
# (problem, hypothesis, view, 3) float64 stay around 16 MB.
_BLOCK_ELEMENTS = 2_000_000

# Of the 10 upper entries of a symmetric 4x4 (row-major: 00 01 02 03 11 12 13 22 23 33): the 3x3 block
# (00, 01, 02, 11, 12, 22), then column 3 (03, 13, 23).
_SYM3_AND_COL3_OF_10 = np.array([0, 1, 2, 4, 5, 7, 3, 6, 8])
# The 16 row-major entries of the full 4x4 from the 10 upper ones.
_SYM4_FULL = np.array([0, 1, 2, 3, 1, 4, 5, 6, 2, 5, 7, 8, 3, 6, 8, 9])

# RANSAC hypotheses scored in the first round; each further round scores twice as many.
_FIRST_ROUND_PAIRS = 8


@dataclass(frozen=True)
class Triangulation:
    """3D keypoints with their support, per frame."""

    xyz: np.ndarray
    """(frame, keypoint, 3) float64, metres, world frame; NaN where unsupported."""
    confidence: np.ndarray
    """(frame, keypoint) float32 in [0, 1]: mean confidence of the inlier detections; 0 where unsupported."""
    inlier_views: np.ndarray
    """(frame, keypoint) int16: number of inlier views; 0 where unsupported."""
    reprojection_error: np.ndarray
    """(frame, keypoint) float32, pixels: mean distance, in the (distorted) image, between the projected point and
    the inlier detections; NaN where unsupported."""
    inlier_mask: np.ndarray
    """(frame, view, keypoint) bool: detections used for the point; all False where unsupported."""


def triangulate(
    detections: np.ndarray,
    cameras: CameraArrays,
    keypoint_group: np.ndarray,
    config: TriangulateConfig,
) -> Triangulation:
    """Triangulate 2D detections from calibrated views into 3D keypoints, robustly (RANSAC + Gauss-Newton).

    Args:
        detections: (frame, view, keypoint, 3) pixel x, pixel y, confidence; NaN, inf or confidence 0 = missing.
        cameras: the views (with their image sizes: the diagonals scale the gates per camera).
        keypoint_group: (keypoint,) int8: GROUP_BODY (0), GROUP_HAND (1) or GROUP_FACE (2).
        config: thresholds and iteration counts.

    Returns:
        A `Triangulation` (see its fields for shapes, dtypes and units).
    """
    if not isinstance(cameras, CameraArrays):
        raise TypeError(f"cameras: expected CameraArrays, got {type(cameras).__name__}")
    K, dist, R, t = cameras.K, cameras.dist, cameras.R, cameras.t
    n_view = K.shape[0]
    detections = np.asarray(detections)
    if detections.ndim != 4 or detections.shape[1] != n_view or detections.shape[3] != 3:
        raise ValueError(
            f"detections: expected shape (frame, view, keypoint, 3) with view = {n_view}, got {detections.shape}"
        )
    n_frame, _, n_kp, _ = detections.shape
    keypoint_group = np.asarray(keypoint_group)
    if keypoint_group.shape != (n_kp,):
        raise ValueError(f"keypoint_group: expected shape (keypoint,) = ({n_kp},), got {keypoint_group.shape}")
    known = np.isin(keypoint_group, [GROUP_BODY, GROUP_HAND, GROUP_FACE])
    if not np.all(known):
        raise ValueError(
            f"keypoint_group: values must be {GROUP_BODY} (body), {GROUP_HAND} (hand) or {GROUP_FACE} (face), "
            f"got {np.unique(keypoint_group[~known]).tolist()}"
        )
    if not isinstance(config, TriangulateConfig):
        raise TypeError(f"config: expected TriangulateConfig, got {type(config).__name__}")

    min_views_of_group = np.zeros(3, dtype=np.int64)
    min_views_of_group[GROUP_BODY] = config.min_views_body
    min_views_of_group[GROUP_HAND] = config.min_views_hand
    min_views_of_group[GROUP_FACE] = config.min_views_face
    min_views = min_views_of_group[keypoint_group.astype(np.int64)]  # (keypoint,)

    P_pix = projection_matrices(K, R, t)  # (view, 3, 4), undistorted pixels
    P_norm = np.concatenate([R, t[:, :, None]], axis=2)  # (view, 3, 4), normalized coordinates
    dlt_map, gn_map = _camera_maps(P_pix, P_norm)
    pair_i, pair_j = np.triu_indices(n_view, 1)
    diag_scale = _diagonal_scale(cameras, config)  # (view,)
    cams = _Cameras(
        K=K,
        K_inv=np.linalg.inv(K),
        dist=dist,
        P_pix_cm=P_pix.transpose(1, 0, 2).reshape(3 * n_view, 4),
        P_norm_cm=P_norm.transpose(1, 0, 2).reshape(3 * n_view, 4),
        dlt_map=dlt_map,
        gn_map=gn_map,
        pair_i=pair_i,
        pair_j=pair_j,
    )
    group = keypoint_group.astype(np.int64)
    base_gate = config.inlier_threshold_px * diag_scale  # (view,)
    max_gate = np.maximum(config.max_gate_px * diag_scale, base_gate)
    if config.adaptive_gate and n_frame and n_kp and n_view >= 2:
        first = _triangulate_all(detections, cams, config, np.repeat(max_gate[:, None], n_kp, 1), min_views)
        gate = np.repeat(base_gate[:, None], n_kp, 1)  # (view, keypoint)
        res = first.residual  # (frame, view, keypoint) px, NaN where no detection or no point
        for g in np.unique(group):
            with warnings.catch_warnings():  # a camera with no detection of the group: no adaptation
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(np.moveaxis(res[:, :, group == g], 1, 0).reshape(n_view, -1), axis=1)  # (view,)
            adapted = np.clip(config.adaptive_gate_factor * np.nan_to_num(med, nan=0.0), base_gate, max_gate)
            gate[:, group == g] = adapted[:, None]
    else:
        gate = np.repeat(base_gate[:, None], n_kp, 1)
    out = _triangulate_all(detections, cams, config, gate, min_views)
    return _apply_min_angle(out.result, cameras, config.min_angle_deg)


def _diagonal_scale(cameras: CameraArrays, config: TriangulateConfig) -> np.ndarray:
    """(view,) each camera's image diagonal / `config.reference_diagonal_px`: the factor its pixel gates scale by."""
    return np.hypot(*cameras.image_sizes().T.astype(np.float64)) / config.reference_diagonal_px


@dataclass(frozen=True)
class _Pass:
    result: Triangulation
    residual: np.ndarray  # (frame, view, keypoint) image distance of every valid detection to the point, px


def _triangulate_all(
    detections: np.ndarray, cams: _Cameras, config: TriangulateConfig, gate_px: np.ndarray, min_views: np.ndarray
) -> _Pass:
    """One pass over all frames with gates `gate_px` (view, keypoint) pixels."""
    n_frame, n_view, n_kp, _ = detections.shape
    xyz = np.full((n_frame, n_kp, 3), np.nan)
    confidence = np.zeros((n_frame, n_kp), dtype=np.float32)
    inlier_views = np.zeros((n_frame, n_kp), dtype=np.int16)
    reprojection_error = np.full((n_frame, n_kp), np.nan, dtype=np.float32)
    inlier_mask = np.zeros((n_frame, n_view, n_kp), dtype=bool)
    residual = np.full((n_frame, n_view, n_kp), np.nan)
    if n_frame == 0 or n_kp == 0 or n_view < 2:
        return _Pass(Triangulation(xyz, confidence, inlier_views, reprojection_error, inlier_mask), residual)

    n_pairs = min(config.max_pairs, n_view * (n_view - 1) // 2)
    # The largest RANSAC round scores about n_pairs / 2 pairs per problem.
    block_frames = max(1, _BLOCK_ELEMENTS // (n_kp * max(1, n_pairs // 2) * n_view * 3))
    with np.errstate(all="ignore"):
        for f0 in range(0, n_frame, block_frames):
            f1 = min(n_frame, f0 + block_frames)
            n_b = f1 - f0
            # (frame, view, keypoint, 3) -> (3, view, problem = frame * keypoint)
            block = np.asarray(detections[f0:f1], dtype=np.float64).transpose(3, 1, 0, 2).reshape(3, n_view, -1)
            thr = np.tile(gate_px, (1, n_b))  # (view, problem)
            n_p = block.shape[2]
            if n_p == 1:  # matrix products with a single column take other code paths (other rounding)
                block = np.concatenate([block, block], axis=2)
                thr = np.concatenate([thr, thr], axis=1)
            x_b, conf_b, n_in_b, err_b, mask_b, res_b = _triangulate_problems(block, cams, config, n_pairs, thr)
            x_b, conf_b, n_in_b, err_b = x_b[:n_p], conf_b[:n_p], n_in_b[:n_p], err_b[:n_p]
            mask_b, res_b = mask_b[:, :n_p], res_b[:, :n_p]
            supported = (n_in_b >= np.tile(min_views, n_b)) & np.all(np.isfinite(x_b), axis=1)
            mask_b &= supported
            xyz[f0:f1] = np.where(supported[:, None], x_b, np.nan).reshape(n_b, n_kp, 3)
            confidence[f0:f1] = np.where(supported, np.clip(conf_b, 0.0, 1.0), 0.0).reshape(n_b, n_kp)
            inlier_views[f0:f1] = np.where(supported, n_in_b, 0).reshape(n_b, n_kp)
            reprojection_error[f0:f1] = np.where(supported, err_b, np.nan).reshape(n_b, n_kp)
            inlier_mask[f0:f1] = mask_b.reshape(n_view, n_b, n_kp).transpose(1, 0, 2)
            residual[f0:f1] = np.where(supported[None], res_b, np.nan).reshape(n_view, n_b, n_kp).transpose(1, 0, 2)
    return _Pass(Triangulation(xyz, confidence, inlier_views, reprojection_error, inlier_mask), residual)


PART_ANCHORS = {"face70": "body25.Nose", "hand_left": "body25.LWrist", "hand_right": "body25.RWrist"}
"""The body keypoint each detected part hangs from (`detached_parts`)."""


WRIST_ELBOWS = {"body25.LWrist": "body25.LElbow", "body25.RWrist": "body25.RElbow"}
FOREARM_MAX_M = 0.45
"""A body wrist farther than this from its elbow is a bad triangulation, not an arm (forearms are 0.2-0.3 m long):
`stray_wrists`."""


def stray_wrists(xyz: np.ndarray, names) -> np.ndarray:
    """(person, 2) bool, wrists in `WRIST_ELBOWS` order: the body's wrist lies more than `FOREARM_MAX_M` from its
    elbow (both triangulated). On a realistic 8-view simulation (seed 201) a wrist two views agreed on lay 0.49 m
    from its hand, and the hand, 25 mm from the truth, was dropped as detached from it."""
    names = list(names)
    wrist = xyz[:, [names.index(w) for w in WRIST_ELBOWS]]
    elbow = xyz[:, [names.index(e) for e in WRIST_ELBOWS.values()]]
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(wrist - elbow, axis=-1) > FOREARM_MAX_M


def detached_parts(xyz: np.ndarray, names, max_offset_m: dict[str, float]) -> np.ndarray:
    """Which parts lie too far from the body to be this person's: (person, part) bool, parts in `PART_ANCHORS` order.

    Args:
        xyz: (person, keypoint, 3) triangulated keypoints in metres, NaN where missing; `names` (keypoint,) their
            TOTAL_137 names.
        max_offset_m: part -> the largest distance from the centre of its keypoints to its anchor (the body's nose,
            its wrists) that is kept. A part without an anchor or without keypoints is kept.
    """
    names = list(names)
    out = np.zeros((xyz.shape[0], len(PART_ANCHORS)), bool)
    for j, (part, anchor) in enumerate(PART_ANCHORS.items()):
        rows = [i for i, n in enumerate(names) if n.startswith(part + ".")]
        pts = xyz[:, rows]
        seen = np.isfinite(pts).all(axis=-1)
        count = seen.sum(axis=1)
        centre = np.where(seen[..., None], pts, 0.0).sum(axis=1) / np.maximum(count, 1)[:, None]
        offset = np.linalg.norm(centre - xyz[:, names.index(anchor)], axis=1)
        with np.errstate(invalid="ignore"):  # a NaN anchor keeps its part
            out[:, j] = (count > 0) & (offset > max_offset_m[part])
    return out


FACE_HEAD_PAIRS = (
    ("face70.NoseBridge3", "body25.Nose"),
    ("face70.RPupil", "body25.REye"),
    ("face70.LPupil", "body25.LEye"),
)
"""The face keypoints that are the body's head keypoints under another detector's definition (`face_head_gap`)."""


def face_head_gap(xyz: np.ndarray, names) -> np.ndarray:
    """(person,) metres: the median distance between the face's nose tip and pupils and the body's nose and eyes
    (`FACE_HEAD_PAIRS`, the pairs both triangulated); NaN where no pair is.

    On the simulator's 1080p renders through the built-in detector a face triangulated from views that see it
    lies 15-45 mm from the body's head by this measure, a face two views wrongly agree on 87-107 mm.
    """
    names = list(names)
    a = xyz[:, [names.index(f) for f, _ in FACE_HEAD_PAIRS]]
    b = xyz[:, [names.index(h) for _, h in FACE_HEAD_PAIRS]]
    gap = np.linalg.norm(a - b, axis=-1)  # (person, pair), NaN where either is missing
    out = np.full(xyz.shape[0], np.nan)
    known = np.isfinite(gap).any(axis=1)
    out[known] = np.nanmedian(gap[known], axis=1)
    return out


FACE_RADIUS_M = 0.2
"""A face keypoint the front views put farther than this from the body's nose keeps every view's point
(`retriangulate_face_from_front`): no face70 landmark lies that far from the nose."""
FACE_DIRECTION = ("body25.Nose", "body25.LEar", "body25.REar")
"""The body keypoints the face's forward direction is read from: the nose minus the middle of the ears
(`face_view_angles`)."""


def face_view_angles(xyz: np.ndarray, names, centres: np.ndarray) -> np.ndarray:
    """How far off the face's front each camera looks at it: (person, view) degrees, NaN where unknown.

    The face's forward direction is the nose minus the middle of the two ears (`FACE_DIRECTION`), from the body's
    triangulated keypoints; the angle is between it and the direction from the nose to the camera's centre (0: the
    camera looks the face in the eye, 90: a profile, 180: the back of the head).

    Args:
        xyz: (person, keypoint, 3) triangulated keypoints, metres, NaN where missing; `names` (keypoint,) their
            TOTAL_137 names.
        centres: (view, 3) camera centres, metres, the same frame.
    """
    names = list(names)
    nose, left, right = (xyz[:, names.index(n)] for n in FACE_DIRECTION)  # (person, 3) each
    forward = nose - 0.5 * (left + right)
    to_camera = centres[None, :, :] - nose[:, None, :]  # (person, view, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("pi,pvi->pv", forward, to_camera) / (
            np.linalg.norm(forward, axis=-1)[:, None] * np.linalg.norm(to_camera, axis=-1)
        )
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


FRONT_SPAN_DEG = 30.0
"""The front views must see the face from directions at least this far apart (`front_span`) to triangulate it
without the others: two close cameras fix its depth worse than good profile views do (on a realistic 8-view
simulation at 960 x 540, dev seed 101, the face went from 8-19 mm a frame with every view to as much as 51 mm
from the front pair; its front pairs span under 20 degrees, those that mend the 1080p dev faces 40 or more)."""


def front_span(xyz: np.ndarray, names, centres: np.ndarray, views: np.ndarray) -> np.ndarray:
    """(person,) degrees: the largest angle at the body's nose between two of `views` ((person, view) bool); 0
    with fewer than two, or without a nose."""
    nose = xyz[:, list(names).index(FACE_DIRECTION[0])]  # (person, 3)
    rays = centres[None, :, :] - nose[:, None, :]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    pair = views[:, :, None] & views[:, None, :]
    cos = np.where(pair, np.einsum("pvi,pwi->pvw", rays, rays), 1.0)
    return np.nan_to_num(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max(axis=(1, 2)))


def retriangulate_face_from_front(
    detections: np.ndarray,
    res: Triangulation,
    cameras: CameraArrays,
    keypoint_group: np.ndarray,
    names,
    config: TriangulateConfig,
) -> tuple[Triangulation, np.ndarray]:
    """`res` with each person's face keypoints triangulated again from the views that see the face from the front,
    and from the other views only where they agree with those.

    A face detector still returns a face for a camera that sees a profile or the back of the head, and there its
    keypoints can lie tens of pixels off (on the simulator's 1080p renders through the built-in detector: a median
    of 3-4 px within 20 degrees of the face's front, 44-65 px beyond 50 degrees); two such views agree on a face
    centimetres off in depth. A view is off the front where its camera lies more than
    `config.max_face_view_angle_deg` from the face's forward direction (`face_view_angles`, from the body's
    keypoints in `res`). Each face keypoint that at least `config.min_views_face` front views detect is
    triangulated from them; a detection of the other views is then kept only if it lies within
    `config.inlier_threshold_px` (scaled by the image diagonal) of that point's projection, and the keypoint is
    triangulated again from the front views and the views kept. A keypoint too few front views detect (a sparse
    rig; a person whose forward direction is unknown) keeps `res`'s point, for `face_head_gap` to check.

    Args:
        detections: (frame, view, keypoint, 3) as `triangulate` (persons as frames).
        res: `triangulate`'s result on them.
        keypoint_group, names: (keypoint,) the keypoints' groups and TOTAL_137 names.

    Returns:
        The new triangulation (face keypoints replaced where the front views see them, the rest as in `res`) and
        the (frame, view) bool mask of views that lost a face detection.
    """
    group = np.asarray(keypoint_group)
    face = group == GROUP_FACE
    dropped = np.zeros(detections.shape[:2], bool)
    if config.max_face_view_angle_deg >= 180.0 or not face.any():
        return res, dropped
    angles = face_view_angles(res.xyz, names, cameras.centres_world)  # (frame, view), NaN: unknown
    with np.errstate(invalid="ignore"):
        front = angles <= config.max_face_view_angle_deg
        away = angles > config.max_face_view_angle_deg
    face_det = detections[:, :, face]  # (frame, view, face keypoint, 3)
    valid = np.isfinite(face_det).all(axis=-1) & (face_det[..., 2] > 0)
    fronted = (valid & front[..., None]).sum(axis=1) >= config.min_views_face  # (frame, face keypoint)
    fronted &= front_span(res.xyz, names, cameras.centres_world, front & valid.any(axis=2))[:, None] >= FRONT_SPAN_DEG
    contested = fronted & (valid & away[..., None]).any(axis=1)
    rows = np.nonzero(contested.any(axis=1))[0]
    if rows.size == 0:
        return res, dropped
    det, ok, fr = face_det[rows], valid[rows], front[rows]
    sub_group = group[face]
    from_front = triangulate(np.where(fr[:, :, None, None], det, np.nan), cameras, sub_group, config)
    uv = project_points(from_front.xyz, cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (view, row, kp, 2)
    miss = np.linalg.norm(det[..., :2] - uv.transpose(1, 0, 2, 3), axis=-1)  # (row, view, kp) px, NaN: no point
    gate = config.inlier_threshold_px * _diagonal_scale(cameras, config)  # (view,): `triangulate`'s smallest gate
    with np.errstate(invalid="ignore"):
        agree = miss <= gate[None, :, None]
    keep = ok & (fr[:, :, None] | agree)
    final = triangulate(np.where(keep[..., None], det, np.nan), cameras, sub_group, config)
    nose = res.xyz[rows, list(names).index(FACE_DIRECTION[0])]  # (row, 3)
    with np.errstate(invalid="ignore"):  # a front pair can meet far off (two near-parallel rays, one bad view)
        on_head = np.linalg.norm(final.xyz - nose[:, None, :], axis=-1) <= FACE_RADIUS_M
    use = fronted[rows] & on_head  # (row, kp): the front views decide these keypoints
    lost = ok & ~keep & use[:, None, :]
    dropped[rows] = lost.any(axis=2)
    r_idx, k_idx = np.nonzero(use)
    cols = np.nonzero(face)[0][k_idx]
    f_idx = rows[r_idx]
    xyz, conf, n_in = res.xyz.copy(), res.confidence.copy(), res.inlier_views.copy()
    err, mask = res.reprojection_error.copy(), res.inlier_mask.copy()
    xyz[f_idx, cols] = final.xyz[r_idx, k_idx]
    conf[f_idx, cols] = final.confidence[r_idx, k_idx]
    n_in[f_idx, cols] = final.inlier_views[r_idx, k_idx]
    err[f_idx, cols] = final.reprojection_error[r_idx, k_idx]
    mask[f_idx, :, cols] = final.inlier_mask[r_idx, :, k_idx]
    return Triangulation(xyz, conf, n_in, err, mask), dropped


def face_views(
    detections: np.ndarray, xyz: np.ndarray, cameras: CameraArrays, keypoint_group: np.ndarray, names, config
) -> np.ndarray:
    """The face detections the fits match in 2D (`tasks.capture.reprojection`): each face keypoint left without a 3D
    point, in the views that see the face's front.

    A rig of a few cameras shows a face to one or two of them from the front; the others see a profile or the back
    of the head, where a face detector's keypoints lie tens of pixels off (`retriangulate_face_from_front`). Such a
    face has no triangulated keypoints (or loses them to `face_head_gap`), yet its detection in a front view is good
    to a few pixels. A view counts as a front view within `config.max_face_view_angle_deg` of the face's forward
    direction (`face_view_angles`, from the body's keypoints `xyz`); its detections are kept at or above
    `config.min_confidence`, and only where the detected nose tip and pupils lie within `config.max_face_head_gap_m`
    (at the nose's depth, in pixels) of the body's nose and eyes projected into the view (`FACE_HEAD_PAIRS`; a view
    where neither is known is left out).

    Args:
        detections: (person, view, keypoint, 3) pixels + confidence, NaN = missing.
        xyz: (person, keypoint, 3) the triangulated keypoints after every check, metres, NaN = none.
        keypoint_group, names: (keypoint,) the keypoints' groups and TOTAL_137 names.

    Returns:
        (person, view, keypoint, 3) float64: `detections` where kept, NaN elsewhere (every non-face keypoint).
    """
    names = list(names)
    face = np.asarray(keypoint_group) == GROUP_FACE
    out = np.full(detections.shape, np.nan)
    if not face.any() or detections.shape[0] == 0:
        return out
    with np.errstate(invalid="ignore"):
        front = face_view_angles(xyz, names, cameras.centres_world) <= config.max_face_view_angle_deg  # (P, V)
    pairs_face = detections[:, :, [names.index(f) for f, _ in FACE_HEAD_PAIRS], :2]  # (P, V, 3, 2)
    proj = project_points(
        xyz[:, [names.index(h) for _, h in FACE_HEAD_PAIRS]], cameras.K, cameras.dist, cameras.R, cameras.t
    )
    gap = np.linalg.norm(pairs_face - proj.uv.transpose(1, 0, 2, 3), axis=-1)  # (P, V, 3) px, NaN: either missing
    known = np.isfinite(gap).any(axis=-1)
    gap_px = np.full(known.shape, np.inf)
    gap_px[known] = np.nanmedian(gap[known], axis=-1)
    nose_depth = proj.depth[:, :, 0].T  # (P, V) metres
    with np.errstate(invalid="ignore", divide="ignore"):
        limit_px = config.max_face_head_gap_m * cameras.K[None, :, 0, 0] / nose_depth
        on_head = front & (gap_px <= limit_px)
    det = detections[:, :, face]
    conf = det[..., 2]
    valid = np.isfinite(det).all(axis=-1) & (conf > 0) & (conf >= config.min_confidence)
    missing = ~np.isfinite(xyz[:, face]).all(axis=-1)  # (P, face keypoint)
    use = valid & on_head[..., None] & missing[:, None, :]
    out[:, :, face] = np.where(use[..., None], det, np.nan)
    return out


HAND_WRIST_GAP_M = 0.1
"""A hand's detection in a view is matched in 2D (`hand_views`) only where its wrist lies within this (at the body
wrist's depth, in pixels) of the body's wrist on its side projected into the view: another hand's detection, or the
other side's, lies farther."""
HAND_MIN_KEYPOINTS = 11
"""A view's hand detection with fewer keypoints at or above `min_confidence` is left out of `hand_views`."""


def hand_views(detections: np.ndarray, xyz: np.ndarray, cameras: CameraArrays, names, config) -> np.ndarray:
    """The hand detections the fits match in 2D (`tasks.capture.reprojection`): each hand keypoint left without a
    3D point, in the views whose detection of that hand hangs from the body's wrist.

    A rig of four cameras shows a hand to one camera in a third to three quarters of the frames (the body hides it
    from the others, or the detector misses it there), so it is not triangulated; its detection in that view still
    fixes two of each keypoint's coordinates against the wrist the body's keypoints place. A view's detection of a
    hand is kept where at least `HAND_MIN_KEYPOINTS` of its keypoints reach `config.min_confidence` and its wrist
    lies within `HAND_WRIST_GAP_M` (at the body wrist's depth, in pixels) of the body's wrist on its side
    (`PART_ANCHORS`) projected into the view; a view where the body's wrist is unknown is left out.

    Args:
        detections: (person, view, keypoint, 3) pixels + confidence, NaN = missing.
        xyz: (person, keypoint, 3) the triangulated keypoints after every check, metres, NaN = none.
        names: (keypoint,) TOTAL_137 names.

    Returns:
        (person, view, keypoint, 3) float64: `detections` where kept, NaN elsewhere (every non-hand keypoint).
    """
    names = list(names)
    out = np.full(detections.shape, np.nan)
    if detections.shape[0] == 0:
        return out
    for part in ("hand_left", "hand_right"):
        rows = np.array([i for i, n in enumerate(names) if n.startswith(part + ".")])
        wrist = names.index(PART_ANCHORS[part])
        det = detections[:, :, rows]  # (P, V, 21, 3)
        conf = det[..., 2]
        valid = np.isfinite(det).all(axis=-1) & (conf > 0) & (conf >= config.min_confidence)
        proj = project_points(xyz[:, [wrist]], cameras.K, cameras.dist, cameras.R, cameras.t)
        gap = np.linalg.norm(det[:, :, 0, :2] - proj.uv[:, :, 0].transpose(1, 0, 2), axis=-1)  # (P, V) px
        with np.errstate(invalid="ignore", divide="ignore"):
            limit_px = HAND_WRIST_GAP_M * cameras.K[None, :, 0, 0] / proj.depth[:, :, 0].T
            on_wrist = (gap <= limit_px) & valid[:, :, 0] & (valid.sum(axis=-1) >= HAND_MIN_KEYPOINTS)
        missing = ~np.isfinite(xyz[:, rows]).all(axis=-1)  # (P, 21)
        use = valid & on_wrist[..., None] & missing[:, None, :]
        out[:, :, rows] = np.where(use[..., None], det, np.nan)
    return out


def _apply_min_angle(res: Triangulation, cameras: CameraArrays, min_angle_deg: float) -> Triangulation:
    """Drop 2-view points whose two rays meet at less than `min_angle_deg` (a near-degenerate depth)."""
    two = res.inlier_views == 2  # (frame, keypoint)
    if min_angle_deg <= 0 or not two.any():
        return res
    f_idx, k_idx = np.nonzero(two)
    views = np.nonzero(res.inlier_mask[f_idx, :, k_idx])[1].reshape(-1, 2)  # (n, 2): the two inlier views
    centres = cameras.centres_world  # (view, 3)
    X = res.xyz[f_idx, k_idx]  # (n, 3)
    a = X - centres[views[:, 0]]
    b = X - centres[views[:, 1]]
    cos = np.einsum("ni,ni->n", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    narrow = ~(cos <= np.cos(np.deg2rad(min_angle_deg)))  # NaN-safe: unknown angle counts as narrow
    if not narrow.any():
        return res
    f_n, k_n = f_idx[narrow], k_idx[narrow]
    xyz, conf, n_in = res.xyz.copy(), res.confidence.copy(), res.inlier_views.copy()
    err, mask = res.reprojection_error.copy(), res.inlier_mask.copy()
    xyz[f_n, k_n] = np.nan
    conf[f_n, k_n] = 0.0
    n_in[f_n, k_n] = 0
    err[f_n, k_n] = np.nan
    mask[f_n, :, k_n] = False
    return Triangulation(xyz, conf, n_in, err, mask)


@dataclass(frozen=True)
class _Cameras:
    K: np.ndarray  # (view, 3, 3)
    K_inv: np.ndarray  # (view, 3, 3)
    dist: np.ndarray  # (view, 5)
    P_pix_cm: np.ndarray  # (3 * view, 4): rows of K [R | t], component-major (row c * view + v = P_v[c])
    P_norm_cm: np.ndarray  # (3 * view, 4): rows of [R | t], component-major
    dlt_map: np.ndarray  # (view, 10, 4): per-view DLT normal from features (x^2 + y^2, x, y, 1)
    gn_map: np.ndarray  # (view, 9, 7): per-view J^T W J (6) and J^T W r (3) from the weights of `_residuals`
    pair_i: np.ndarray  # (Q,) view pairs i < j
    pair_j: np.ndarray


def _triangulate_problems(
    block: np.ndarray, cams: _Cameras, config: TriangulateConfig, n_pairs: int, thr_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate a block of independent problems; returns xyz (P,3), conf (P,), n_in (P,), err (P,), mask (V,P)
    and the image distance of every valid detection to the point (V,P) (NaN where no detection or no point).

    `block`: (3, view, problem) pixel x, pixel y, confidence, float64 (components first, problems last, so that
    every per-view quantity below is a contiguous (view, problem) array and sums over views are row sums);
    `thr_px`: (view, problem) inlier gates, pixels.
    """
    _, n_view, n_prob = block.shape
    u_d, v_d, conf = block[0], block[1], block[2]  # (V, P)
    valid = np.isfinite(u_d) & np.isfinite(v_d) & np.isfinite(conf) & (conf > 0) & (conf >= config.min_confidence)

    # Undistort the valid detections; the others are put at the principal point (converges at once).
    Ki = cams.K_inv
    xd = np.where(valid, Ki[:, 0, 0, None] * u_d + Ki[:, 0, 1, None] * v_d + Ki[:, 0, 2, None], 0.0)
    yd = np.where(valid, Ki[:, 1, 1, None] * v_d + Ki[:, 1, 2, None], 0.0)
    x, y = undistort_normalized_xy(xd, yd, cams.dist[:, None, :], config.undistort_iterations)
    valid &= np.isfinite(x) & np.isfinite(y)
    x = np.where(valid, x, 0.0)
    y = np.where(valid, y, 0.0)
    conf = np.where(valid, conf, 0.0)
    Kv = cams.K
    u_obs = Kv[:, 0, 0, None] * x + Kv[:, 0, 1, None] * y + Kv[:, 0, 2, None]  # (V, P) undistorted pixels
    v_obs = Kv[:, 1, 1, None] * y + Kv[:, 1, 2, None]

    # Per-view DLT normal matrices in normalized coordinates, 10 upper entries, as a linear map of the features
    # (x^2 + y^2, x, y, 1): (V, 10, 4) @ (V, 4, P).
    feats = np.empty((n_view, 4, n_prob))
    np.multiply(x, x, out=feats[:, 0])
    feats[:, 0] += y * y
    feats[:, 1] = x
    feats[:, 2] = y
    feats[:, 3] = 1.0

    # --- RANSAC over the most confident view pairs, in rounds (adaptive stopping) ---------------------------
    conf_pv = np.ascontiguousarray(conf.T)  # (P, V)
    pair_i, pair_j = cams.pair_i, cams.pair_j  # (Q,)
    pair_score = conf_pv[:, pair_i] * conf_pv[:, pair_j]  # (P, Q)
    if n_pairs < pair_i.size:
        top = np.argpartition(-pair_score, n_pairs - 1, axis=1)[:, :n_pairs]  # (P, H), unordered
    else:
        top = np.broadcast_to(np.arange(pair_i.size), (n_prob, pair_i.size))
    top_score = np.take_along_axis(pair_score, top, axis=1)  # (P, H)
    order = np.argsort(-top_score, axis=1, kind="stable")
    top = np.take_along_axis(top, order, axis=1)  # (P, H), most confident first
    top_score = np.take_along_axis(top_score, order, axis=1)
    # Unweighted per-view normals, 9 entries (3x3 block, then column 3), flattened over (view, problem).
    compact = (cams.dlt_map[:, _SYM3_AND_COL3_OF_10] @ feats).transpose(1, 0, 2).reshape(9, n_view * n_prob)
    # Invalid views get a negative threshold so that they are never inliers.
    thr2_eff = np.where(valid, thr_px * thr_px, -1.0)  # (V, P)
    n_valid = valid.sum(axis=0)  # (P,)
    tie_scale = float(n_view) * float(thr_px.max() ** 2) + 1.0  # > any summed squared inlier error
    log_fail = np.log1p(-config.ransac_success_probability)

    best_key = np.full(n_prob, -np.inf)
    inliers = np.zeros((n_view, n_prob), dtype=bool)
    active = np.arange(n_prob)
    all_active = True
    start, size = 0, min(_FIRST_ROUND_PAIRS, n_pairs)
    while active.size and start < n_pairs:
        stop = min(n_pairs, start + size)
        n_act, n_h = active.size, stop - start
        pairs = top[active, start:stop].T  # (h, A)
        hyp_ok = top_score[active, start:stop].T > 0  # (h, A)
        col = active[None, :]
        m = np.take(compact, pair_i[pairs] * n_prob + col, axis=1)  # (9, h, A)
        m += np.take(compact, pair_j[pairs] * n_prob + col, axis=1)
        # Inhomogeneous 2-view DLT: minimize |A [X, 1]|^2 -> N33 X = -n3.
        X_hyp = solve_sym3(m[:6], -m[6:])  # (3, h, A)
        hyp_ok &= np.all(np.isfinite(X_hyp), axis=0)
        X_hyp = np.where(hyp_ok, X_hyp, 0.0)
        if all_active:
            u_a, v_a, thr_a = u_obs, v_obs, thr2_eff
        else:
            u_a, v_a, thr_a = u_obs[:, active], v_obs[:, active], thr2_eff[:, active]
        key, inl = _score_hypotheses(X_hyp, cams.P_pix_cm, u_a, v_a, thr_a, tie_scale)  # (h, A), (V, h, A)
        key = np.where(hyp_ok, key, -np.inf)
        b = np.argmax(key, axis=0)  # (A,)
        ar = np.arange(n_act)
        key_b = key[b, ar]
        improved = key_b > best_key[active]
        upd = active[improved]
        best_key[upd] = key_b[improved]
        inliers[:, upd] = inl[:, b[improved], ar[improved]]
        # Adaptive stop: enough pairs tried to have drawn an all-inlier pair with the wanted probability,
        # given the best inlier ratio so far: stop >= log(1 - p) / log(1 - ratio^2).
        in_a = inliers if all_active else inliers[:, active]
        ratio = in_a.sum(axis=0) / np.maximum(n_valid[active], 1)
        needed = log_fail / np.log1p(-(ratio * ratio))
        if stop >= n_pairs:
            break
        exhausted = ~(top_score[active, stop] > 0)  # no valid pair left
        keep = ~((stop >= needed) | exhausted)
        if not keep.all():
            active = active[keep]
            all_active = False
        start, size = stop, 2 * size
        del n_h

    # --- confidence-weighted DLT on the inliers --------------------------------------------------------------
    weight = np.where(inliers, conf, 0.0)  # (V, P)
    normal_w = (cams.dlt_map @ (feats * weight[:, None, :])).sum(axis=0)  # (10, P)
    normal_w = normal_w[_SYM4_FULL].T.reshape(n_prob, 4, 4)
    scale = np.trace(normal_w, axis1=1, axis2=2)
    scale = np.where(scale > 0, scale, 1.0)
    normal_w = normal_w / scale[:, None, None]
    enough = inliers.sum(axis=0) >= 2
    normal_w[~enough] = np.eye(4)
    _, vecs = np.linalg.eigh(normal_w)  # ascending eigenvalues
    Xh = vecs[:, :, 0]  # (P, 4)
    X = Xh[:, :3] / Xh[:, 3:4]
    X[~enough] = np.nan

    # --- Gauss-Newton on the weighted undistorted pixel reprojection error -----------------------------------
    ok = np.all(np.isfinite(X), axis=1)
    X = np.ascontiguousarray(np.where(ok[:, None], X, 0.0).T)  # (3, P)
    n_gn = config.gauss_newton_iterations
    cost, jtj, jtr = _residuals(X, cams, u_obs, v_obs, weight, n_gn > 0)
    for it in range(n_gn):
        step = solve_sym3(jtj, -jtr)  # (3, P)
        X_new = X + np.where(np.isfinite(step), step, 0.0)
        cost_new, jtj_new, jtr_new = _residuals(X_new, cams, u_obs, v_obs, weight, it + 1 < n_gn)
        better = cost_new < cost  # keep the previous point where the step did not reduce the cost
        X = np.where(better, X_new, X)
        if it + 1 < n_gn:
            cost = np.where(better, cost_new, cost)
            jtj = np.where(better, jtj_new, jtj)
            jtr = np.where(better, jtr_new, jtr)
    X[:, ~ok] = 0.0

    # --- final inliers, confidence and image-space reprojection error -----------------------------------------
    hom = (cams.P_pix_cm @ _with_ones(X)).reshape(3, n_view, n_prob)
    w = hom[2]
    ex = hom[0] - u_obs * w
    ey = hom[1] - v_obs * w
    inliers = (w > 0) & (ex * ex + ey * ey < thr2_eff * (w * w)) & ok  # (V, P)
    n_in = inliers.sum(axis=0)
    conf_mean = np.where(inliers, conf, 0.0).sum(axis=0) / np.maximum(n_in, 1)
    # Distorted projections (as `tasks.geometry.camera.project_points`) against the detections.
    cam = (cams.P_norm_cm @ _with_ones(X)).reshape(3, n_view, n_prob)
    xn = cam[0] / cam[2]
    yn = cam[1] / cam[2]
    d = cams.dist[:, :, None]
    k1, k2, p1, p2, k3 = d[:, 0], d[:, 1], d[:, 2], d[:, 3], d[:, 4]
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xdist = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    ydist = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    eu = Kv[:, 0, 0, None] * xdist + Kv[:, 0, 1, None] * ydist + Kv[:, 0, 2, None] - u_d
    ev = Kv[:, 1, 1, None] * ydist + Kv[:, 1, 2, None] - v_d
    err_img = np.sqrt(eu * eu + ev * ev)  # (V, P)
    err_mean = np.where(inliers, err_img, 0.0).sum(axis=0) / np.where(n_in > 0, n_in, np.nan)
    X = X.T.copy()
    X[~ok] = np.nan
    residual = np.where(valid & ok[None], err_img, np.nan)
    return X, conf_mean, n_in, err_mean, inliers, residual


def _with_ones(X: np.ndarray) -> np.ndarray:
    """(3, ...) points -> (4, N) homogeneous, flattened."""
    out = np.empty((4, X[0].size))
    out[:3] = X.reshape(3, -1)
    out[3] = 1.0
    return out


def _score_hypotheses(
    X_hyp: np.ndarray, P_cm: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, thr2: np.ndarray, tie_scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inliers and ranking key of point hypotheses.

    `X_hyp`: (3, h, A) points; `P_cm`: (3V, 4) pixel projection rows, component-major; `u_obs`, `v_obs`: (V, A)
    undistorted pixels; `thr2`: (V, A) squared thresholds, negative for missing views. Returns key (h, A) =
    inlier count * tie_scale - summed squared inlier error (higher is better) and the inlier mask (V, h, A).
    """
    _, n_h, n_a = X_hyp.shape
    n_view = u_obs.shape[0]
    hom = (P_cm @ _with_ones(X_hyp)).reshape(3, n_view, n_h, n_a)
    w = hom[2]
    inv_w = 1.0 / w
    du = hom[0] * inv_w
    du -= u_obs[:, None, :]
    dv = hom[1] * inv_w
    dv -= v_obs[:, None, :]
    du *= du
    dv *= dv
    du += dv  # (V, h, A) squared pixel error
    inl = du < thr2[:, None, :]
    inl &= w > 0
    key = inl.sum(axis=0) * tie_scale - np.where(inl, du, 0.0).sum(axis=0)
    return key, inl


def _residuals(
    X: np.ndarray, cams: _Cameras, u_obs: np.ndarray, v_obs: np.ndarray, weight: np.ndarray, jacobian: bool
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Weighted squared reprojection cost (P,) and the Gauss-Newton normal terms.

    `X`: (3, P); `u_obs`, `v_obs`, `weight`: (V, P). Views with non-positive depth get zero weight. Returns
    cost (P,), J^T W J as 6 symmetric entries (6, P) (00, 01, 02, 11, 12, 22) and J^T W r (3, P) (None, None
    unless `jacobian`). With du/dX = (P0 - u P2) / w and dv/dX = (P1 - v P2) / w (P = K [R | t], first 3
    columns), J^T W J and J^T W r are linear in per-view weights (wt/w^2 (1, -u, -v, u^2 + v^2), wt/w (ru, rv,
    -(u ru + v rv))) with constant per-view coefficients: a small matrix product per view, summed over views.
    """
    n_view, n_prob = u_obs.shape
    hom = (cams.P_pix_cm @ _with_ones(X)).reshape(3, n_view, n_prob)
    w = hom[2]
    in_front = w > 0
    wt = np.where(in_front, weight, 0.0)
    inv_w = np.where(in_front, 1.0 / w, 0.0)
    u = hom[0] * inv_w
    v = hom[1] * inv_w
    ru = u - u_obs  # (V, P); zero weight where not in front
    rv = v - v_obs
    cost = (wt * (ru * ru + rv * rv)).sum(axis=0)
    if not jacobian:
        return cost, None, None
    g = np.empty((n_view, 7, n_prob))
    a = wt * inv_w * inv_w
    b = wt * inv_w
    g[:, 0] = a
    np.multiply(a, u, out=g[:, 1])
    np.multiply(a, v, out=g[:, 2])
    np.multiply(a, u * u + v * v, out=g[:, 3])
    np.multiply(b, ru, out=g[:, 4])
    np.multiply(b, rv, out=g[:, 5])
    np.multiply(b, u * ru + v * rv, out=g[:, 6])
    terms = (cams.gn_map @ g).sum(axis=0)  # (V, 9, 7) @ (V, 7, P) -> (9, P)
    return cost, terms[:6], terms[6:]


def solve_sym3(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve symmetric 3x3 systems by the adjugate; NaN where (near-)singular. Components first.

    `m`: (6, ...) entries 00, 01, 02, 11, 12, 22; `b`: (3, ...). Returns (3, ...).
    """
    a00, a01, a02, a11, a12, a22 = m
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    size = np.abs(a00) + np.abs(a11) + np.abs(a22)
    singular = ~(np.abs(det) > 1e-14 * size**3)
    inv_det = np.where(singular, np.nan, 1.0 / np.where(singular, 1.0, det))
    b0, b1, b2 = b
    out = np.empty((3,) + np.shape(a00))
    out[0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv_det
    out[1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv_det
    out[2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv_det
    return out


def _camera_maps(P_pix: np.ndarray, P_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-view constant maps: DLT normal (V, 10, 4) of features (x^2+y^2, x, y, 1), and Gauss-Newton (V, 9, 7)."""
    a, b = np.triu_indices(4)  # 10 upper entries of a symmetric 4x4, row-major
    r0, r1, r2 = P_norm[:, 0], P_norm[:, 1], P_norm[:, 2]  # (V, 4)

    def sym(p, q):  # entries (a, b) of p q^T + q p^T
        return p[:, a] * q[:, b] + q[:, a] * p[:, b]

    dlt = np.stack([r2[:, a] * r2[:, b], -sym(r2, r0), -sym(r2, r1), r0[:, a] * r0[:, b] + r1[:, a] * r1[:, b]], -1)
    a3, b3 = np.triu_indices(3)
    q0, q1, q2 = P_pix[:, 0, :3], P_pix[:, 1, :3], P_pix[:, 2, :3]  # (V, 3)
    gn = np.zeros((P_pix.shape[0], 9, 7))
    gn[:, :6, 0] = q0[:, a3] * q0[:, b3] + q1[:, a3] * q1[:, b3]
    gn[:, :6, 1] = -(q0[:, a3] * q2[:, b3] + q2[:, a3] * q0[:, b3])
    gn[:, :6, 2] = -(q1[:, a3] * q2[:, b3] + q2[:, a3] * q1[:, b3])
    gn[:, :6, 3] = q2[:, a3] * q2[:, b3]
    gn[:, 6:, 4] = q0
    gn[:, 6:, 5] = q1
    gn[:, 6:, 6] = -q2
    return dlt, gn
