"""Cross-view association: group the 2D people detected in every view into 3D persons, per frame; triangulate them.

The method follows the multi-view multi-person literature: geometric affinities between the detections of every
two views, then a grouping that is cycle-consistent (Dong et al., "Fast and Robust Multi-Person 3D Pose Estimation
from Multiple Views", CVPR 2019, use epipolar affinities and a cycle-consistent matching), done here as the greedy
constrained clustering of Tanke & Gall ("Iterative Greedy Matching for 3D Human Pose Tracking from Multiple Views",
GCPR 2019), which is cheaper and handles people missing in some views without knowing how many people there are:

1. **Affinities** (all pairs of detections of different views at once): for every body keypoint confident in
   both, the distance d between the two camera rays through it (their closest approach, in front of both
   cameras), metres; the pair's affinity is the mean over those keypoints of max(0, 1 - d / `ray_distance_m`),
   unknown (not zero) with fewer than `min_common_keypoints` of them. Metres, unlike epipolar pixel distances,
   do not depend on the camera distance.
2. **Clustering**: agglomerative average linkage, largest mean affinity first, stopping below `min_affinity`,
   never merging two clusters that hold detections of the same view. A cluster is a set of detections with at
   most one per view, so the grouping is cycle-consistent by construction (A~B and B~C put A, B, C together).
3. **Verification**: every cluster's body is triangulated (`tasks.capture.triangulation.triangulate`, robust);
   a view whose confident body keypoints are less than `min_inlier_fraction` inliers leaves its cluster. A
   cluster is rejected with fewer than `min_views` views or `min_body_keypoints_3d` body keypoints, a mean
   pairwise affinity below `min_cluster_affinity`, or bones not of human size (median ratio to typical adult
   bone lengths outside `bone_scale_range`): chance agreements of false detections end here. Two verified
   persons of a frame whose bodies lie within `duplicate_distance_m` are one person split in two clusters:
   merged.
4. **Claims**: per frame, persons in order of decreasing views each take, in every view they lack, the detection
   (left over, or held by a weaker person that it fits better or that is a fragment of it, most of whose
   detections fit it) whose body keypoints lie closest to their
   reprojected body (median below `attach_gate_px`). Two views of two different people can agree by chance (both
   people near the line between two cameras, a "phantom" person); the stronger persons take such detections
   back, and a person left with fewer than `min_views` views is dropped. So is a person detected in fewer than `min_view_fraction`
   of the views that should see it, those its body projects into without being hidden behind a nearer person
   (negative evidence: two false detections that agree by chance are not seen by the other cameras). The claims
   and checks run twice, so that the detections of the persons dropped in the first round can be claimed.
5. **Hands and face** go with their body detection; a view's hand whose wrist ray passes farther than
   `hand_wrist_gate_m` from the person's triangulated body wrist is dropped for that view (a hand detector
   attaching the hand of a nearby person).

`triangulate_persons` then triangulates every person's 137 keypoints with the robust triangulation, all persons
of all frames in one call. Camera conventions are those of `tasks.geometry.camera`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, GROUP_BODY, TOTAL_137
from totalcapture.schemas.multiperson import AssociationConfig
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.geometry.camera import project_points, undistort_normalized_xy

_N_KP = len(TOTAL_137)
_BODY = np.flatnonzero(TOTAL_137.group == GROUP_BODY)
_HANDS = ("hand_left", "hand_right")
_BODY_WRIST = np.array([BODY_25.index("LWrist"), BODY_25.index("RWrist")])  # of hand_left, hand_right
_HAND_WRIST = np.array([TOTAL_137.slices[h].start for h in _HANDS])
_BONES = np.array(
    [
        [BODY_25.index(a), BODY_25.index(b)]
        for a, b in (
            ("Neck", "MidHip"),
            ("RShoulder", "LShoulder"),
            ("RHip", "LHip"),
            ("RShoulder", "RElbow"),
            ("LShoulder", "LElbow"),
            ("RElbow", "RWrist"),
            ("LElbow", "LWrist"),
            ("RHip", "RKnee"),
            ("LHip", "LKnee"),
            ("RKnee", "RAnkle"),
            ("LKnee", "LAnkle"),
        )
    ]
)
_BONE_LENGTH_M = np.array([0.5, 0.36, 0.2, 0.28, 0.28, 0.26, 0.26, 0.42, 0.42, 0.41, 0.41])
"""Typical adult lengths of `_BONES` (between OpenPose keypoints), metres."""


@dataclasses.dataclass(frozen=True)
class Association:
    """3D persons of every frame as the detections they are made of (F frames, P = most persons in a frame)."""

    detection: np.ndarray
    """(frame, person, view) int64: index of the person's detection in that view, -1 where none (and for padding
    persons); persons are sorted by number of views, most first."""
    hand_kept: np.ndarray
    """(frame, person, view, 2) bool: the left / right hand of that detection belongs to the person."""
    n_views: np.ndarray
    """(frame, person) int64: number of views of the person; 0 for padding."""
    affinity: np.ndarray
    """(frame, person) float64: mean pairwise affinity inside the person's cluster; NaN for padding."""
    body_world: np.ndarray
    """(frame, person, 25, 3) float64 body keypoints of the verification triangulation, metres; NaN if none."""
    n_persons: np.ndarray
    """(frame,) int64: persons found."""
    n_ignored: np.ndarray
    """(frame,) int64: detections with keypoints but fewer than `min_body_keypoints` confident body keypoints."""
    n_unassigned: np.ndarray
    """(frame,) int64: usable detections that belong to no person (false detections, unverifiable views)."""
    n_hands_dropped: np.ndarray
    """(frame,) int64: hands dropped because their wrist disagrees with the body's."""


@dataclasses.dataclass(frozen=True)
class PersonKeypoints:
    """Triangulated 3D keypoints of every person (TOTAL_137 layout)."""

    xyz: np.ndarray
    """(frame, person, keypoint, 3) float64, metres, world; NaN where unsupported."""
    confidence: np.ndarray
    """(frame, person, keypoint) float32 in [0, 1]; 0 where unsupported."""
    inlier_views: np.ndarray
    """(frame, person, keypoint) int16; 0 where unsupported."""
    reprojection_error: np.ndarray
    """(frame, person, keypoint) float32, pixels; NaN where unsupported."""


def associate(detections: np.ndarray, cameras: CameraArrays, config: AssociationConfig) -> Association:
    """Group the detections of all views into 3D persons, frame by frame (module docstring).

    Args:
        detections: (frame, view, detection, 137, 3) pixel x, y, confidence in any person order per view;
            NaN / confidence 0 = missing (and padding).
        cameras: the views (with image sizes).
        config: affinity, clustering, verification and hand thresholds.
    """
    det = _check(detections, cameras, config)
    n_f, n_v, n_d = det.shape[:3]
    body = det[..., _BODY, :]  # (frame, view, detection, 25, 3)
    ok = np.isfinite(body[..., 0]) & np.isfinite(body[..., 1]) & (body[..., 2] > 0)
    ok &= body[..., 2] >= config.min_confidence
    has_any = np.any(np.nan_to_num(det[..., 2], nan=0.0) > 0, axis=-1)  # (frame, view, detection)
    usable = ok.sum(axis=-1) >= config.min_body_keypoints
    n_ignored = np.sum(has_any & ~usable, axis=(1, 2))
    origin = cameras.centres_world  # (view, 3)
    dirs = _rays(body[..., :2], ok, cameras)  # (frame, view, detection, 25, 3) unit, world

    # --- steps 1-2 per frame: clusters as (frame, view -> detection) candidates
    cand_frame, cand_map, cand_aff = [], [], []
    for f in range(n_f):
        v_i, d_i = np.nonzero(usable[f])
        if v_i.size < 2:
            continue
        labels, aff = _cluster(origin[v_i], dirs[f, v_i, d_i], ok[f, v_i, d_i], v_i, config)
        for c in np.unique(labels):
            members = labels == c
            if members.sum() < config.min_views:
                continue
            m = np.full(n_v, -1, dtype=np.int64)
            m[v_i[members]] = d_i[members]
            cand_frame.append(f)
            cand_map.append(m)
            cand_aff.append(aff[c])
    cand_frame = np.asarray(cand_frame, dtype=np.int64)
    cand_map = np.asarray(cand_map, dtype=np.int64).reshape(-1, n_v)
    cand_aff = np.asarray(cand_aff, dtype=np.float64)

    # --- step 3: verification by robust triangulation of the candidates' bodies
    body_c = _gather(det[..., _BODY, :], cand_frame, cand_map)  # (cand, view, 25, 3)
    ok_c = _gather_mask(ok, cand_frame, cand_map)  # (cand, view, 25)
    tri = triangulate(body_c, cameras, np.full(_BODY.size, GROUP_BODY, np.int8), config.triangulate)
    n_ok = ok_c.sum(axis=-1)
    inlier_frac = (tri.inlier_mask & ok_c).sum(axis=-1) / np.maximum(n_ok, 1)  # (cand, view)
    cand_map = np.where(inlier_frac >= config.min_inlier_fraction, cand_map, -1)
    n_views_c = (cand_map >= 0).sum(axis=1)
    n_kp3d = np.isfinite(tri.xyz[..., 0]).sum(axis=1)
    keep = (n_views_c >= config.min_views) & (n_kp3d >= config.min_body_keypoints_3d)
    keep &= _human_sized(tri.xyz, config.bone_scale_range) & (cand_aff >= config.min_cluster_affinity)
    cand_frame, cand_map, cand_aff = cand_frame[keep], cand_map[keep], cand_aff[keep]
    body_xyz = tri.xyz[keep]  # (person, 25, 3)

    # --- step 3b: one person split in two clusters (their bodies coincide) becomes one
    cand_map, gone = _merge_duplicates(cand_frame, cand_map, body_xyz, config.duplicate_distance_m)
    cand_frame, cand_map, cand_aff, body_xyz = cand_frame[~gone], cand_map[~gone], cand_aff[~gone], body_xyz[~gone]

    # --- step 4: stronger persons claim the detections that fit their reprojected body in views they lack
    # (twice: the detections of persons rejected after the first round are free for the second)
    for _ in range(2):
        cand_map = _claim(body, ok, usable, cand_frame, cand_map, cand_aff, body_xyz, cameras, config)
        n_views_c = (cand_map >= 0).sum(axis=1)
        expected = _expected_views(body_xyz, cand_frame, cand_map, body, ok, usable, cameras, config.min_body_keypoints)
        keep = (n_views_c >= config.min_views) & (n_views_c >= config.min_view_fraction * expected)
        cand_frame, cand_map, cand_aff, body_xyz = cand_frame[keep], cand_map[keep], cand_aff[keep], body_xyz[keep]

    # --- step 5: hands whose wrist disagrees with the body's
    hand_kept = _check_hands(det, cand_frame, cand_map, body_xyz, cameras, config)  # (person, view, 2)

    # --- to (frame, person, ...) arrays, persons sorted by views then affinity
    n_views_c = (cand_map >= 0).sum(axis=1)
    order = np.lexsort((-cand_aff, -n_views_c, cand_frame))
    cand_frame, cand_map, cand_aff = cand_frame[order], cand_map[order], cand_aff[order]
    hand_kept, body_xyz, n_views_c = hand_kept[order], body_xyz[order], n_views_c[order]
    n_persons = np.bincount(cand_frame, minlength=n_f).astype(np.int64)
    n_p = int(n_persons.max()) if n_f else 0
    start = np.concatenate([[0], np.cumsum(n_persons)[:-1]])
    slot = np.arange(cand_frame.size) - start[cand_frame]
    detection = np.full((n_f, n_p, n_v), -1, dtype=np.int64)
    detection[cand_frame, slot] = cand_map
    kept = np.zeros((n_f, n_p, n_v, 2), dtype=bool)
    kept[cand_frame, slot] = hand_kept & (cand_map >= 0)[..., None]
    views = np.zeros((n_f, n_p), dtype=np.int64)
    views[cand_frame, slot] = n_views_c
    affinity = np.full((n_f, n_p), np.nan)
    affinity[cand_frame, slot] = cand_aff
    body_world = np.full((n_f, n_p, _BODY.size, 3), np.nan)
    body_world[cand_frame, slot] = body_xyz
    assigned = np.zeros((n_f, n_v, n_d), dtype=bool)
    fi, pi, vi = np.nonzero(detection >= 0)
    assigned[fi, vi, detection[fi, pi, vi]] = True
    has_hand = np.zeros((n_f, n_p, n_v, 2), dtype=bool)
    for h, part in enumerate(_HANDS):
        hk = np.any(np.nan_to_num(det[..., TOTAL_137.slices[part], 2], nan=0.0) > 0, axis=-1)  # (f, v, d)
        has_hand[fi, pi, vi, h] = hk[fi, vi, detection[fi, pi, vi]]
    return Association(
        detection=detection,
        hand_kept=kept,
        n_views=views,
        affinity=affinity,
        body_world=body_world,
        n_persons=n_persons,
        n_ignored=n_ignored.astype(np.int64),
        n_unassigned=np.sum(usable & ~assigned, axis=(1, 2)).astype(np.int64),
        n_hands_dropped=np.sum(has_hand & ~kept, axis=(1, 2, 3)).astype(np.int64),
    )


def person_detections(detections: np.ndarray, association: Association) -> np.ndarray:
    """(frame, person, view, 137, 3) float64: each person's detections, dropped hands and absent views missing.

    Args:
        detections: (frame, view, detection, 137, 3) as given to `associate`.
        association: its result.
    """
    det = np.asarray(detections, dtype=np.float64)
    a = association.detection  # (frame, person, view)
    n_f, n_p, n_v = a.shape
    if det.shape[:2] != (n_f, n_v):
        raise ValueError(f"detections: expected (frame, view) = ({n_f}, {n_v}) as the association, got {det.shape}")
    f = np.arange(n_f)[:, None, None]
    v = np.arange(n_v)[None, None, :]
    out = det[f, v, np.maximum(a, 0)]  # (frame, person, view, 137, 3)
    out[a < 0] = (np.nan, np.nan, 0.0)
    for h, part in enumerate(_HANDS):
        drop = (a >= 0) & ~association.hand_kept[..., h]
        sl = out[:, :, :, TOTAL_137.slices[part]]
        sl[drop] = (np.nan, np.nan, 0.0)
        out[:, :, :, TOTAL_137.slices[part]] = sl
    return out


def triangulate_persons(
    detections: np.ndarray, association: Association, cameras: CameraArrays, config: AssociationConfig
) -> PersonKeypoints:
    """Triangulate every associated person's 137 keypoints (robust triangulation, one call for all).

    Args:
        detections: (frame, view, detection, 137, 3) as given to `associate`.
        association: its result.
        cameras: the views. config: its `triangulate` settings are used.
    """
    per = person_detections(detections, association)  # (frame, person, view, 137, 3)
    n_f, n_p, n_v = per.shape[:3]
    flat = per.reshape(n_f * n_p, n_v, _N_KP, 3)
    live = np.flatnonzero(association.n_views.reshape(-1) > 0)
    tri = triangulate(flat[live], cameras, TOTAL_137.group, config.triangulate)
    xyz = np.full((n_f * n_p, _N_KP, 3), np.nan)
    conf = np.zeros((n_f * n_p, _N_KP), dtype=np.float32)
    n_in = np.zeros((n_f * n_p, _N_KP), dtype=np.int16)
    err = np.full((n_f * n_p, _N_KP), np.nan, dtype=np.float32)
    xyz[live], conf[live], n_in[live], err[live] = tri.xyz, tri.confidence, tri.inlier_views, tri.reprojection_error
    shape = (n_f, n_p, _N_KP)
    return PersonKeypoints(xyz.reshape(*shape, 3), conf.reshape(shape), n_in.reshape(shape), err.reshape(shape))


@dataclasses.dataclass(frozen=True)
class Split:
    """The views of one associated person shared between two tracks (`split_person`)."""

    views: np.ndarray
    """(2, view) bool: the views each of the two takes (a view to at most one)."""
    body_world: np.ndarray
    """(2, 25, 3) float64 body keypoints of each, triangulated from its views, metres; NaN where unsupported."""


def split_person(
    detections: np.ndarray,
    predicted_world: np.ndarray,
    cameras: CameraArrays,
    gate_px: float,
    margin: float,
    min_views: int,
    config: AssociationConfig,
) -> Split | None:
    """Share the views of one associated person between two tracked people seen as that one person.

    Two people close together are often each detected in some views only (one detection per view, of either
    person), and the association, which never puts two detections of one view together, can then group the views
    of both into one person. Given the two people's predicted bodies, a view goes to the one whose reprojected body
    lies within `gate_px` (median over the view's confident body keypoints, pixels at 1920 px width) of its
    detection and `margin` times nearer than the other's; ambiguous views go to neither. The split holds when each
    of the two gets `min_views` views and its body, triangulated from them (`config.triangulate`), lies nearer its
    own prediction than the other's; else None (the views cannot tell the two apart).

    Args:
        detections: (view, 137, 3) the person's detections, pixels and confidence; NaN / 0 = none.
        predicted_world: (2, 25, 3) the two people's predicted bodies, metres, world; NaN = unknown.
        cameras: the views (with image sizes).
        gate_px, margin, min_views: as above.
        config: the association's confidence and keypoint thresholds and its triangulation.
    """
    det = np.asarray(detections, dtype=np.float64)
    pred = np.asarray(predicted_world, dtype=np.float64)
    n_v = cameras.n_views
    if det.shape != (n_v, _N_KP, 3):
        raise ValueError(f"detections: expected shape (view, {_N_KP}, 3) with view = {n_v}, got {det.shape}")
    if pred.shape != (2, _BODY.size, 3):
        raise ValueError(f"predicted_world: expected shape (2, {_BODY.size}, 3), got {pred.shape}")
    body = det[:, _BODY]  # (view, 25, 3)
    ok = np.isfinite(body[..., 0]) & np.isfinite(body[..., 1]) & (np.nan_to_num(body[..., 2]) >= config.min_confidence)
    ok &= np.nan_to_num(body[..., 2]) > 0
    usable = ok.sum(axis=-1) >= config.min_body_keypoints  # (view,)
    uv = project_points(np.nan_to_num(pred, nan=0.0), cameras.K, cameras.dist, cameras.R, cameras.t).uv
    uv = np.where(np.isfinite(pred[None, ..., :1]), uv, np.nan)  # (view, 2, 25, 2)
    d = np.linalg.norm(body[:, None, :, :2] - uv, axis=-1)  # (view, 2, 25)
    d = np.where(ok[:, None] & np.isfinite(d), d, np.inf)
    n_common = np.sum(np.isfinite(d), axis=-1)
    scale = cameras.image_sizes()[:, 0] / 1920.0
    cost = np.where(n_common >= config.min_common_keypoints, _finite_median(d), np.inf) / scale[:, None]  # (v, 2)
    near = np.argmin(cost, axis=1)
    best = cost[np.arange(n_v), near]
    other = cost[np.arange(n_v), 1 - near]
    clear = usable & (best < gate_px) & (best * margin <= other)
    views = np.stack([clear & (near == 0), clear & (near == 1)])  # (2, view)
    if (views.sum(axis=1) < min_views).any():
        return None
    both = np.where(views[..., None, None], body[None], np.array([np.nan, np.nan, 0.0]))  # (2, view, 25, 3)
    tri = triangulate(both, cameras, np.full(_BODY.size, GROUP_BODY, np.int8), config.triangulate)
    xyz = tri.xyz  # (2, 25, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a body with no keypoint
        dist = np.nanmean(np.linalg.norm(xyz[:, None] - pred[None], axis=-1), axis=-1)  # (own, pred)
    if not (np.isfinite(xyz[..., 0]).sum(axis=1) >= config.min_body_keypoints_3d).all():
        return None
    if not (dist[0, 0] < dist[0, 1] and dist[1, 1] < dist[1, 0]):
        return None
    return Split(views, xyz)


# ------------------------------------------------------------------------------------------------ internals
def _check(detections: np.ndarray, cameras: CameraArrays, config: AssociationConfig) -> np.ndarray:
    if not isinstance(cameras, CameraArrays):
        raise TypeError(f"cameras: expected CameraArrays, got {type(cameras).__name__}")
    if not isinstance(config, AssociationConfig):
        raise TypeError(f"config: expected AssociationConfig, got {type(config).__name__}")
    det = np.asarray(detections, dtype=np.float64)
    n_v = cameras.n_views
    if det.ndim != 5 or det.shape[1] != n_v or det.shape[3:] != (_N_KP, 3):
        raise ValueError(
            f"detections: expected shape (frame, view, detection, {_N_KP}, 3) with view = {n_v}, got {det.shape}"
        )
    return det


def _rays(uv: np.ndarray, ok: np.ndarray, cameras: CameraArrays) -> np.ndarray:
    """Unit world directions (..., 3) of the camera rays through pixels uv (frame, view, ..., 2); 0 where not ok."""
    K_inv = np.linalg.inv(cameras.K)  # (view, 3, 3)
    n_v = cameras.n_views
    u = np.where(ok, uv[..., 0], 0.0)
    v = np.where(ok, uv[..., 1], 0.0)
    extra = (None,) * (u.ndim - 2)
    ki = K_inv[(slice(None), slice(None), slice(None)) + extra]  # (view, 3, 3, 1...) for broadcasting below
    xd = ki[:, 0, 0] * u + ki[:, 0, 1] * v + ki[:, 0, 2]  # (frame, view, ...)
    yd = ki[:, 1, 1] * v + ki[:, 1, 2]
    dist = cameras.dist.reshape((1, n_v) + (1,) * (u.ndim - 2) + (5,))
    x, y = undistort_normalized_xy(xd, yd, dist)
    d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)  # (frame, view, ..., 3)
    Rt = cameras.R.transpose(0, 2, 1).reshape((1, n_v) + (1,) * (u.ndim - 2) + (3, 3))
    d_world = np.einsum("...ab,...b->...a", Rt, d_cam)  # R^T d
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    return np.where(ok[..., None], d_world, 0.0)


def _cluster(
    origin: np.ndarray, dirs: np.ndarray, ok: np.ndarray, view: np.ndarray, config: AssociationConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy average-linkage clustering of N detections, at most one per view in a cluster.

    Args:
        origin: (N, 3) camera centres of the detections, metres; dirs: (N, 25, 3) unit ray directions;
        ok: (N, 25) confident keypoints; view: (N,) view of each detection.

    Returns:
        labels (N,) cluster of each detection (the index of one of its members), and (N,) the mean pairwise
        affinity inside the cluster of that index (NaN for a single detection).
    """
    n = view.size
    n_v = int(view.max()) + 1
    iu, ju = np.triu_indices(n, 1)
    other_view = view[iu] != view[ju]
    iu, ju = iu[other_view], ju[other_view]
    # Components first, (3, N, 25), so that every product below is a flat (pair, keypoint) array.
    d = np.moveaxis(dirs, -1, 0)
    d1, d2 = d[:, iu], d[:, ju]  # (3, M, 25)
    w0 = (origin[iu] - origin[ju]).T[:, :, None]  # (3, M, 1): p1 - p2
    # Closest approach of the rays p1 + s d1 and p2 + t d2 (unit d): with b = d1.d2, e1 = d1.w0, e2 = d2.w0,
    # s = (b e2 - e1) / (1 - b^2), t = (e2 - b e1) / (1 - b^2).
    b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]  # (M, 25)
    e1 = d1[0] * w0[0] + d1[1] * w0[1] + d1[2] * w0[2]
    e2 = d2[0] * w0[0] + d2[1] * w0[1] + d2[2] * w0[2]
    den = 1.0 - b * b  # |d1 x d2|^2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e2 - e1) / den
        t = (e2 - b * e1) / den
        gap = w0 + s * d1 - t * d2  # (3, M, 25): between the two closest points
        dist = np.sqrt(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2])
    common = ok[iu] & ok[ju] & (den > 1e-12) & (s > 0) & (t > 0)
    n_common = common.sum(axis=1)
    aff_k = np.clip(1.0 - np.where(common, dist, np.inf) / config.ray_distance_m, 0.0, 1.0)
    aff = aff_k.sum(axis=1) / np.maximum(n_common, 1)
    known = n_common >= config.min_common_keypoints
    S = np.zeros((n, n))
    W = np.zeros((n, n))
    S[iu, ju] = S[ju, iu] = np.where(known, aff, 0.0)
    W[iu, ju] = W[ju, iu] = known
    L = np.full((n, n), -np.inf)
    has = W > 0
    L[has] = S[has] / W[has]
    occ = np.zeros((n, n_v), dtype=bool)
    occ[np.arange(n), view] = True
    labels = np.arange(n)
    intra_s = np.zeros(n)
    intra_w = np.zeros(n)
    alive = np.ones(n, dtype=bool)
    for _ in range(n - 1):
        k = int(np.argmax(L))
        a, b = divmod(k, n)
        if not L[a, b] >= config.min_affinity:
            break
        intra_s[a] += intra_s[b] + S[a, b]
        intra_w[a] += intra_w[b] + W[a, b]
        S[a] += S[b]
        W[a] += W[b]
        S[:, a] = S[a]
        W[:, a] = W[a]
        occ[a] |= occ[b]
        alive[b] = False
        L[b] = -np.inf
        L[:, b] = -np.inf
        labels[labels == b] = a
        allowed = alive & ~np.any(occ & occ[a], axis=1) & (W[a] > 0)
        row = np.full(n, -np.inf)
        row[allowed] = S[a, allowed] / W[a, allowed]
        L[a] = row
        L[:, a] = row
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_aff = np.where(intra_w > 0, intra_s / intra_w, np.nan)
    return labels, mean_aff


def _merge_duplicates(
    frame: np.ndarray, vmap: np.ndarray, body_xyz: np.ndarray, distance_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Merge persons of one frame whose bodies lie within `distance_m` (mean over common body keypoints).

    The person with more views absorbs the other (closest pairs first); in a view both have, it keeps its own
    detection. Returns the maps (person, view) and (person,) bool, merged into another (to be removed).
    """
    vmap = vmap.copy()
    n = frame.size
    gone = np.zeros(n, dtype=bool)
    if n < 2:
        return vmap, gone
    iu, ju = np.triu_indices(n, 1)
    same = frame[iu] == frame[ju]
    iu, ju = iu[same], ju[same]
    d = np.linalg.norm(body_xyz[iu] - body_xyz[ju], axis=-1)  # (pair, 25), NaN where either is missing
    n_common = np.sum(np.isfinite(d), axis=1)
    mean_d = np.where(n_common > 0, np.nansum(d, axis=1) / np.maximum(n_common, 1), np.inf)
    close = np.flatnonzero(mean_d < distance_m)
    for k in close[np.argsort(mean_d[close])]:
        a, b = iu[k], ju[k]
        if gone[a] or gone[b]:
            continue
        if (vmap[b] >= 0).sum() > (vmap[a] >= 0).sum():
            a, b = b, a
        vmap[a] = np.where(vmap[a] >= 0, vmap[a], vmap[b])
        vmap[b] = -1
        gone[b] = True
    return vmap, gone


def _gather(arr: np.ndarray, frame: np.ndarray, vmap: np.ndarray) -> np.ndarray:
    """(cand, view, ...) rows arr[frame, view, vmap] of (frame, view, detection, ..., 3) keypoints, missing where
    vmap < 0."""
    n_v = vmap.shape[1]
    out = arr[frame[:, None], np.arange(n_v)[None], np.maximum(vmap, 0)].copy()
    out[vmap < 0] = (np.nan, np.nan, 0.0)
    return out


def _gather_mask(mask: np.ndarray, frame: np.ndarray, vmap: np.ndarray) -> np.ndarray:
    n_v = vmap.shape[1]
    return mask[frame[:, None], np.arange(n_v)[None], np.maximum(vmap, 0)] & (vmap >= 0)[..., None]


def _claim(
    body: np.ndarray,
    ok: np.ndarray,
    usable: np.ndarray,
    frame: np.ndarray,
    vmap: np.ndarray,
    affinity: np.ndarray,
    body_xyz: np.ndarray,
    cameras: CameraArrays,
    config: AssociationConfig,
) -> np.ndarray:
    """Step 4: the person -> detection maps (person, view) after the claims.

    Per frame, persons in order of decreasing views (then affinity): in every view a person lacks, it takes the
    usable detection, left over or held by a weaker person that it fits better than its holder (or that is a
    fragment of it: most of whose detections fit it), whose confident body keypoints lie closest to its reprojected
    body (median distance below `attach_gate_px`, pixels at 1920 px width).

    `body`: (frame, view, detection, 25, 3) detections; `ok`: their confident keypoints; `usable`: (frame, view,
    detection); `frame`, `vmap`, `affinity`, `body_xyz`: the persons (person,), (person, view), (person,),
    (person, 25, 3).
    """
    vmap = vmap.copy()
    if frame.size == 0:
        return vmap
    n_v, n_d = usable.shape[1:]
    uv = project_points(np.nan_to_num(body_xyz, nan=0.0), cameras.K, cameras.dist, cameras.R, cameras.t).uv
    uv = np.where(np.isfinite(body_xyz[None, ..., :1]), uv, np.nan)  # (view, person, 25, 2)
    scale = cameras.image_sizes()[:, 0] / 1920.0  # (view,)
    views = np.arange(n_v)
    for f in np.unique(frame):
        persons = np.flatnonzero(frame == f)
        persons = persons[np.lexsort((-np.nan_to_num(affinity[persons]), -(vmap[persons] >= 0).sum(axis=1)))]
        rank = np.full(vmap.shape[0], np.iinfo(np.int64).max)
        rank[persons] = np.arange(persons.size)
        owner = np.full((n_v, n_d), -1)
        p_i, v_i = np.nonzero(vmap[persons] >= 0)
        owner[v_i, vmap[persons[p_i], v_i]] = persons[p_i]
        # cost[i, v, d]: median distance of detection d of view v to the reprojected body of persons[i]
        d = np.linalg.norm(body[f, None, :, :, :, :2] - uv[:, persons].transpose(1, 0, 2, 3)[:, :, None], axis=-1)
        d = np.where(ok[f][None] & np.isfinite(d), d, np.inf)  # (person, view, detection, 25)
        n_common = np.sum(np.isfinite(d), axis=-1)
        cost = np.where(n_common >= config.min_common_keypoints, _finite_median(d), np.inf) / scale[:, None]
        for r, p in enumerate(persons):
            lacking = vmap[p] < 0  # (view,)
            held = owner >= 0
            holder = np.where(held, rank[np.maximum(owner, 0)], 0)  # (view, detection) row of the holder in cost
            holder_cost = np.where(held, cost[holder, views[:, None], np.arange(n_d)[None]], np.inf)
            # a weaker person most of whose detections fit this one's body is a fragment of it
            their = vmap[persons]  # (person, view)
            fits = (cost[r][views[None, :], np.maximum(their, 0)] < config.attach_gate_px) & (their >= 0)
            fragment = (2 * fits.sum(axis=1) > (their >= 0).sum(axis=1)) & (np.arange(persons.size) > r)
            weaker_and_worse = held & (holder > r) & ((cost[r] < holder_cost) | fragment[holder])
            free = usable[f] & lacking[:, None] & (~held | weaker_and_worse)
            if not free.any():
                continue
            c = np.where(free, cost[r], np.inf)
            best = np.argmin(c, axis=1)  # (view,)
            take = np.flatnonzero(c[views, best] < config.attach_gate_px)
            for v in take:
                prev = owner[v, best[v]]
                if prev >= 0:
                    vmap[prev, v] = -1
                vmap[p, v] = best[v]
                owner[v, best[v]] = p
    return vmap


def _human_sized(body_xyz: np.ndarray, scale_range: tuple[float, float]) -> np.ndarray:
    """(person,) bool: the median ratio of the body's bone lengths (person, 25, 3) to typical adult ones lies in
    `scale_range` (at least 3 bones known)."""
    length = np.linalg.norm(body_xyz[:, _BONES[:, 0]] - body_xyz[:, _BONES[:, 1]], axis=-1)  # (person, bone)
    ratio = length / _BONE_LENGTH_M
    known = np.isfinite(ratio)
    med = _finite_median(np.where(known, ratio, np.inf))
    return (known.sum(axis=1) >= 3) & (med >= scale_range[0]) & (med <= scale_range[1])


def _expected_views(
    body_xyz: np.ndarray,
    frame: np.ndarray,
    vmap: np.ndarray,
    body: np.ndarray,
    ok: np.ndarray,
    usable: np.ndarray,
    cameras: CameraArrays,
    min_keypoints: int,
) -> np.ndarray:
    """(person,) number of views that should see each person: its own views, and those where at least
    `min_keypoints` of its body (person, 25, 3) project in front of the camera and inside the image without half
    of its projected body box being covered by the box of the detection of a person nearer to that camera.

    `frame`, `vmap`: the persons' frames (person,) and detections (person, view); `body`, `ok`, `usable`: the
    detections (frame, view, detection, 25, 3), their confident keypoints and usable detections.
    """
    n_v = cameras.n_views
    proj = project_points(np.nan_to_num(body_xyz, nan=0.0), cameras.K, cameras.dist, cameras.R, cameras.t)
    size = cameras.image_sizes().astype(np.float64)[:, None, None, :]  # (view, 1, 1, 2)
    uv = proj.uv  # (view, person, 25, 2)
    inside = np.all((uv >= 0) & (uv <= size - 1), axis=-1) & (proj.depth > 0) & np.isfinite(body_xyz[None, ..., 0])
    in_image = (inside.sum(axis=-1) >= min_keypoints).T  # (person, view)
    pts = np.where(inside[..., None], uv, np.nan).transpose(1, 0, 2, 3)  # (person, view, 25, 2)
    p_lo, p_hi = _boxes(pts)  # (person, view, 2)
    d_pts = np.where(ok[..., None], body[..., :2], np.nan)[frame]  # (person, view, detection, 25, 2)
    d_lo, d_hi = _boxes(d_pts)  # (person, view, detection, 2)
    ov = np.clip(np.minimum(p_hi[:, :, None], d_hi) - np.maximum(p_lo[:, :, None], d_lo), 0.0, None)
    area = np.prod(p_hi - p_lo, axis=-1)  # (person, view)
    with np.errstate(invalid="ignore", divide="ignore"):
        cover = np.nan_to_num(ov[..., 0] * ov[..., 1] / area[..., None], nan=0.0)  # (person, view, detection)
    # occluders: detections of other persons nearer to the camera (unassigned detections hide nobody)
    n_f, _, n_d = usable.shape
    owner = np.full((n_f, n_v, n_d), -1)
    p_i, v_i = np.nonzero(vmap >= 0)
    owner[frame[p_i], v_i, vmap[p_i, v_i]] = p_i
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # bodies with no keypoint
        depth = np.nanmedian(np.where(np.isfinite(body_xyz[None, ..., 0]), proj.depth, np.nan), axis=-1).T  # (p, v)
    occ = owner[frame]  # (person, view, detection)
    occ_depth = np.where(occ >= 0, depth[np.maximum(occ, 0), np.arange(n_v)[None, :, None]], np.inf)
    nearer = (occ >= 0) & (occ != np.arange(frame.size)[:, None, None]) & (occ_depth < depth[..., None] - 0.1)
    covered = np.any(nearer & (cover >= 0.5), axis=-1)
    return np.sum((in_image & ~covered) | (vmap >= 0), axis=1)


def _boxes(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes (..., 2) low and high corners of points (..., n, 2), NaN = missing (box NaN if none)."""
    finite = np.isfinite(pts[..., 0])
    lo = np.min(np.where(finite[..., None], pts, np.inf), axis=-2)
    hi = np.max(np.where(finite[..., None], pts, -np.inf), axis=-2)
    empty = ~finite.any(axis=-1)
    return np.where(empty[..., None], np.nan, lo), np.where(empty[..., None], np.nan, hi)


def _finite_median(d: np.ndarray) -> np.ndarray:
    """Median over the last axis of the finite entries of `d` (inf = missing); inf where none."""
    n = np.sum(np.isfinite(d), axis=-1)
    srt = np.sort(d, axis=-1)  # missing (inf) last
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[..., None], axis=-1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), np.inf)


def _check_hands(
    det: np.ndarray,
    frame: np.ndarray,
    vmap: np.ndarray,
    body_xyz: np.ndarray,
    cameras: CameraArrays,
    config: AssociationConfig,
) -> np.ndarray:
    """Step 5: (person, view, 2) bool, the left / right hand of each detection of each person is kept.

    A hand is dropped when the ray of its wrist keypoint passes farther than `hand_wrist_gate_m` from the
    person's triangulated body wrist (or that wrist is behind the camera); kept when either is missing.
    """
    n_v = vmap.shape[1]
    kept = np.ones(vmap.shape + (2,), dtype=bool)
    if frame.size == 0:
        return kept
    hw = det[frame[:, None], np.arange(n_v)[None], np.maximum(vmap, 0)][:, :, _HAND_WRIST]  # (person, view, 2, 3)
    ok = np.isfinite(hw[..., 0]) & np.isfinite(hw[..., 1]) & (np.nan_to_num(hw[..., 2], nan=0.0) > 0)
    ok &= (vmap >= 0)[..., None]
    dirs = _rays(hw[None, ..., :2].transpose(0, 2, 1, 3, 4), ok[None].transpose(0, 2, 1, 3), cameras)[0]
    dirs = dirs.transpose(1, 0, 2, 3)  # (person, view, 2, 3)
    wrist = body_xyz[:, _BODY_WRIST]  # (person, 2, 3)
    rel = wrist[:, None] - cameras.centres_world[None, :, None]  # (person, view, 2, 3)
    along = np.einsum("pvhd,pvhd->pvh", rel, dirs)
    off = np.linalg.norm(rel - along[..., None] * dirs, axis=-1)
    known = ok & np.all(np.isfinite(wrist), axis=-1)[:, None]
    bad = known & ~((along > 0) & (off <= config.hand_wrist_gate_m))
    return kept & ~bad


__all__ = [
    "Association",
    "PersonKeypoints",
    "Split",
    "associate",
    "person_detections",
    "split_person",
    "triangulate_persons",
]
