"""Accuracy and temporal metrics of captured keypoints: errors against ground truth, surface distances,
acceleration error and jitter, bone-length variation, reprojection error against 2D detections, coverage, and the
zero-phase Butterworth low-pass that users of Pose2Sim apply (the baseline smoother the flow passes must beat).

Conventions, stated once: keypoint arrays are in the TOTAL_137 layout, `(frame, keypoint, 3)` world coordinates in
one length unit (metres in the pipeline; every length result is in that unit, the caller scales to mm); `frames`
are the frame numbers (ascending, unique) of the frame axis. Temporal differences are taken only between
consecutive frame numbers, never across a gap; NaN marks anything missing and propagates to the results that
need it, and the summaries ignore it.
"""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, GROUP_BODY, GROUP_FACE, GROUP_HAND, HAND_21, TOTAL_137
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import point_to_surface

KEYPOINT_GROUPS: dict[str, np.ndarray] = {
    name: np.flatnonzero(TOTAL_137.group == g)
    for name, g in (("body", GROUP_BODY), ("hands", GROUP_HAND), ("face", GROUP_FACE))
}
"""TOTAL_137 keypoint indices of each group: body (BODY_25), hands (both HAND_21), face (FACE_70)."""


def _bones() -> tuple[tuple[str, int, int], ...]:
    out = []
    for part, layout in (("body25", BODY_25), ("hand_left", HAND_21), ("hand_right", HAND_21)):
        start = TOTAL_137.slices[part].start
        for a, b in layout.edges:
            out.append((f"{part}.{layout.names[a]}-{layout.names[b]}", start + a, start + b))
    return tuple(out)


TOTAL_BONES: tuple[tuple[str, int, int], ...] = _bones()
"""(name, parent keypoint, child keypoint) of every bone of TOTAL_137: the BODY_25 skeleton edges and the 20
finger-chain edges of each hand (wrist to each finger base, then along the finger), indices into TOTAL_137."""

BODY_LIMBS: dict[str, str] = {
    "right upper arm": "body25.RShoulder-RElbow",
    "right forearm": "body25.RElbow-RWrist",
    "left upper arm": "body25.LShoulder-LElbow",
    "left forearm": "body25.LElbow-LWrist",
    "right thigh": "body25.RHip-RKnee",
    "right shin": "body25.RKnee-RAnkle",
    "left thigh": "body25.LHip-LKnee",
    "left shin": "body25.LKnee-LAnkle",
}
"""The rigid long bones of the body (limb name -> bone name in `TOTAL_BONES`): the bones whose length variation
over a sequence measures identity drift (the joints at both ends are well defined in every model)."""

LIMB_KEYPOINTS = np.asarray(
    [
        BODY_25.index(n)
        for n in (
            "RShoulder",
            "RElbow",
            "RWrist",
            "LShoulder",
            "LElbow",
            "LWrist",
            "RHip",
            "RKnee",
            "RAnkle",
            "LHip",
            "LKnee",
            "LAnkle",
        )
    ]
)
"""TOTAL_137 indices of the limb keypoints (shoulders, elbows, wrists, hips, knees, ankles)."""


def bone_index(names: tuple[str, ...] | list[str] | None = None) -> np.ndarray:
    """(bone, 2) int parent/child TOTAL_137 indices of the bones `names` (default: every bone of TOTAL_BONES)."""
    by_name = {n: (a, b) for n, a, b in TOTAL_BONES}
    if names is None:
        return np.asarray([(a, b) for _, a, b in TOTAL_BONES], dtype=np.int64)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown bones {unknown}; bones are named like {TOTAL_BONES[3][0]!r}")
    return np.asarray([by_name[n] for n in names], dtype=np.int64).reshape(-1, 2)


def keypoint_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean errors (frame, keypoint), metres; NaN where either side is missing.

    Args:
        estimate, truth: (frame, keypoint, 3) metres, same frames and layout.
    """
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.shape != truth.shape or estimate.shape[-1] != 3:
        raise ValueError(f"estimate {estimate.shape} and truth {truth.shape} must both be (frame, keypoint, 3)")
    return np.linalg.norm(estimate - truth, axis=-1)


def _check_frames(frames: np.ndarray, n: int, what: str) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.shape != (n,):
        raise ValueError(f"frames: expected shape ({n},) to match the frame axis of {what}, got {frames.shape}")
    if n > 1 and not np.all(np.diff(frames) > 0):
        raise ValueError(f"frames must be ascending and unique, got {frames.tolist()[:20]}")
    return frames.astype(np.int64)


def acceleration(points: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Second finite difference `x[t+1] - 2 x[t] + x[t-1]` per frame, in length units per frame².

    Only frames whose neighbours t-1 and t+1 are both present (consecutive frame numbers) get a value; the others
    (sequence ends, both sides of a gap in `frames`) are NaN, as is any frame where a neighbour is NaN.

    Args:
        points: (frame, ..., 3) positions (e.g. metres).
        frames: (frame,) int frame numbers, ascending.
    Returns:
        (frame, ..., 3) float64 accelerations.
    """
    x = np.asarray(points, np.float64)
    if x.ndim < 2 or x.shape[-1] != 3:
        raise ValueError(f"points: expected shape (frame, ..., 3), got {x.shape}")
    frames = _check_frames(frames, x.shape[0], "points")
    acc = np.full_like(x, np.nan)
    if x.shape[0] < 3:
        return acc
    ok = (frames[1:-1] - frames[:-2] == 1) & (frames[2:] - frames[1:-1] == 1)  # (frame - 2,) both steps are 1
    inner = x[2:] - 2.0 * x[1:-1] + x[:-2]  # (frame - 2, ..., 3), centred on frames[1:-1]
    acc[1:-1][ok] = inner[ok]
    return acc


def acceleration_error(estimate: np.ndarray, truth: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """|a_estimate - a_truth| per frame and keypoint, length units per frame² (the acceleration error of
    HMMR / VIBE); NaN where either acceleration is undefined (see `acceleration`).

    Args:
        estimate, truth: (frame, keypoint, 3) positions, same frames and layout.
        frames: (frame,) int frame numbers, ascending.
    Returns:
        (frame, keypoint) float64.
    """
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.shape != truth.shape:
        raise ValueError(f"estimate {estimate.shape} and truth {truth.shape} must have the same shape")
    return np.linalg.norm(acceleration(estimate, frames) - acceleration(truth, frames), axis=-1)


def jitter(points: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """|acceleration| per frame and keypoint of one trajectory, length units per frame²; NaN where undefined.

    Args:
        points: (frame, keypoint, 3) positions.
        frames: (frame,) int frame numbers, ascending.
    Returns:
        (frame, keypoint) float64.
    """
    return np.linalg.norm(acceleration(points, frames), axis=-1)


def group_mean(values: np.ndarray, groups: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """NaN-ignoring mean over each group's keypoints, per frame: {group: (frame,)} (NaN where a frame has none).

    Args:
        values: (frame, keypoint) e.g. errors or accelerations.
        groups: {name: keypoint indices}; default `KEYPOINT_GROUPS`.
    """
    values = np.asarray(values, np.float64)
    out = {}
    for name, idx in (KEYPOINT_GROUPS if groups is None else groups).items():
        v = values[:, idx]
        n = np.isfinite(v).sum(axis=1)
        s = np.where(np.isfinite(v), v, 0.0).sum(axis=1)
        out[name] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return out


def nanmean_or_nan(values: np.ndarray) -> float:
    """Mean of the finite entries, NaN when there is none (no warning)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def bone_lengths(points: np.ndarray, bones: np.ndarray | None = None) -> np.ndarray:
    """Length of each bone per frame, NaN where an end is missing.

    Args:
        points: (frame, keypoint, 3) positions, TOTAL_137 layout (or any layout `bones` indexes).
        bones: (bone, 2) int parent/child keypoint indices; default every bone of `TOTAL_BONES`.
    Returns:
        (frame, bone) float64, length units of `points`.
    """
    x = np.asarray(points, np.float64)
    b = bone_index() if bones is None else np.asarray(bones, np.int64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"points: expected shape (frame, keypoint, 3), got {x.shape}")
    if b.ndim != 2 or b.shape[1] != 2 or (b.size and (b.min() < 0 or b.max() >= x.shape[1])):
        raise ValueError(f"bones: expected (bone, 2) indices into {x.shape[1]} keypoints, got shape {b.shape}")
    return np.linalg.norm(x[:, b[:, 1]] - x[:, b[:, 0]], axis=-1)


def coefficient_of_variation(lengths: np.ndarray, min_frames: int = 2) -> np.ndarray:
    """Coefficient of variation over frames, std / mean (population std, ddof=0), of each column, ignoring NaN.

    Args:
        lengths: (frame, bone) e.g. from `bone_lengths`.
        min_frames: columns with fewer finite frames give NaN.
    Returns:
        (bone,) float64, dimensionless (0.01 = 1 %).
    """
    x = np.asarray(lengths, np.float64)
    if x.ndim != 2:
        raise ValueError(f"lengths: expected shape (frame, bone), got {x.shape}")
    ok = np.isfinite(x)
    n = ok.sum(axis=0)
    x0 = np.where(ok, x, 0.0)
    mean = x0.sum(axis=0) / np.maximum(n, 1)
    var = (np.where(ok, x - mean, 0.0) ** 2).sum(axis=0) / np.maximum(n, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cv = np.sqrt(var) / mean
    return np.where((n >= max(min_frames, 1)) & (mean > 0), cv, np.nan)


def bone_length_cv(points: np.ndarray, bones: np.ndarray | None = None, min_frames: int = 2) -> np.ndarray:
    """Coefficient of variation over frames of each bone's length: (bone,), dimensionless; see `bone_lengths` and
    `coefficient_of_variation`. A rigid skeleton gives 0."""
    return coefficient_of_variation(bone_lengths(points, bones), min_frames)


def reprojection_errors(
    points_world: np.ndarray, detections2d: np.ndarray, cameras: CameraArrays, min_confidence: float = 0.0
) -> np.ndarray:
    """Pixel distance between each 3D keypoint projected into each camera (with distortion) and its 2D detection.

    Args:
        points_world: (frame, keypoint, 3) metres, world frame; NaN = missing.
        detections2d: (frame, view, keypoint, xyc) pixels (distorted image) and confidence; the cameras' order.
        cameras: `CameraArrays` of the `view` axis.
        min_confidence: detections with confidence <= this (and NaN ones) are masked out.
    Returns:
        (frame, view, keypoint) float64 pixels; NaN where the point, the detection or the depth is missing.
    """
    pts = np.asarray(points_world, np.float64)
    det = np.asarray(detections2d, np.float64)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points_world: expected shape (frame, keypoint, 3), got {pts.shape}")
    want = (pts.shape[0], cameras.n_views, pts.shape[1], 3)
    if det.shape != want:
        raise ValueError(f"detections2d: expected shape (frame, view, keypoint, xyc) = {want}, got {det.shape}")
    uv = project_points(pts, cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (view, frame, keypoint, 2)
    uv = np.moveaxis(uv, 0, 1)  # (frame, view, keypoint, 2)
    err = np.linalg.norm(uv - det[..., :2], axis=-1)
    valid = det[..., 2] > min_confidence  # NaN confidences compare False
    return np.where(valid, err, np.nan)


def coverage(points: np.ndarray, keypoints: np.ndarray, min_fraction: float = 0.5) -> float:
    """Fraction of frames in which at least `min_fraction` of `keypoints` are found (finite).

    Args:
        points: (frame, keypoint, 3); NaN = not found.
        keypoints: indices of the keypoints that make the group (e.g. `KEYPOINT_GROUPS["hands"]`).
        min_fraction: in (0, 1]; 1 means every keypoint of the group.
    """
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction}")
    x = np.asarray(points, np.float64)
    if x.ndim != 3 or x.shape[0] == 0:
        raise ValueError(f"points: expected a non-empty (frame, keypoint, 3) array, got {x.shape}")
    found = np.isfinite(x[:, np.asarray(keypoints)]).all(axis=-1).mean(axis=1)  # (frame,)
    return float((found >= min_fraction - 1e-12).mean())


def butterworth_lowpass(
    points: np.ndarray, frames: np.ndarray, fps: float, cutoff_hz: float = 6.0, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth low-pass over time, as Pose2Sim applies it to 3D keypoints.

    As in Pose2Sim, `order` is the order of the whole zero-phase filter: a Butterworth of order `order / 2` is
    run forward and backward (`scipy.signal.filtfilt`, default odd padding): no phase shift, gain 0.5 (-6 dB) at
    `cutoff_hz`, and a roll-off of `order` × 20 dB per decade above it. Each contiguous
    run of finite values over consecutive frame numbers is filtered on its own, per coordinate; runs too short for
    filtfilt's padding (≤ 3 · (order/2 + 1) frames) are left unfiltered, and NaN stays NaN.

    Args:
        points: (frame, ...) positions (any trailing dims, e.g. (frame, keypoint, 3)).
        frames: (frame,) int frame numbers, ascending; a gap in them ends a run.
        fps: frame rate, frames per second.
        cutoff_hz: cut-off frequency, Hz (below fps / 2).
        order: even order of the zero-phase filter (4 = Pose2Sim's default).
    Returns:
        float64 array of the shape of `points`.
    """
    from scipy.signal import butter, filtfilt

    x = np.asarray(points, np.float64)
    if x.ndim < 1 or x.shape[0] == 0:
        raise ValueError(f"points: expected a non-empty (frame, ...) array, got {x.shape}")
    frames = _check_frames(frames, x.shape[0], "points")
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be a positive frame rate, got {fps}")
    if not 0 < cutoff_hz < fps / 2:
        raise ValueError(f"cutoff_hz must be in (0, fps/2) = (0, {fps / 2:g}) Hz, got {cutoff_hz}")
    if order < 2 or order % 2:
        raise ValueError(f"order must be an even integer >= 2 (forward-backward doubles it), got {order}")
    b, a = butter(order // 2, cutoff_hz / (fps / 2), btype="low")
    padlen = 3 * max(len(a), len(b))  # filtfilt's default; a run must be longer than this
    flat = x.reshape(x.shape[0], -1)  # (frame, C)
    out = flat.copy()
    finite = np.isfinite(flat)
    step_ok = np.concatenate([[False], np.diff(frames) == 1])  # (frame,) frame t continues frame t-1
    patterns, inverse = np.unique(finite.T, axis=0, return_inverse=True)  # columns sharing one missing-pattern
    for p, pattern in enumerate(patterns):
        cols = np.flatnonzero(inverse.ravel() == p)
        start = pattern & ~(np.concatenate([[False], pattern[:-1]]) & step_ok)  # (frame,) a run begins here
        run_id = np.cumsum(start)  # runs numbered from 1 at their start frames
        for r in np.unique(run_id[pattern]):
            idx = np.flatnonzero(pattern & (run_id == r))
            if idx.size > padlen:
                out[idx[0] : idx[-1] + 1, cols] = filtfilt(b, a, flat[idx[0] : idx[-1] + 1, cols], axis=0)
    return out.reshape(x.shape)


def surface_distances(
    fit_verts: np.ndarray,
    fit_faces: np.ndarray,
    gt_verts: np.ndarray,
    gt_faces: np.ndarray,
    mask_fit: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Distances from ground-truth surface points to the fitted surface and back (metres).

    The mesh vertices serve as surface samples (both meshes are roughly uniform). `mask_fit` (V_fit,) limits the
    fitted samples (e.g. to drop vertices the ground truth does not cover).
    Returns {"gt_to_fit": (V_gt,), "fit_to_gt": (V_fit',)}.
    """
    fit_pts = fit_verts if mask_fit is None else fit_verts[mask_fit]
    return {
        "gt_to_fit": point_to_surface(gt_verts, fit_verts, fit_faces),
        "fit_to_gt": point_to_surface(fit_pts, gt_verts, gt_faces),
    }


def summarize_distances(d: np.ndarray) -> tuple[float, float]:
    """(mean, 90th percentile) of distances, in millimetres."""
    d = np.asarray(d, np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return float("nan"), float("nan")
    return float(d.mean() * 1000), float(np.percentile(d, 90) * 1000)


SURFACE_REGIONS = ("body", "hands", "face")
"""Region labels of the area-weighted surface error (index = label)."""


def sample_surface(
    verts: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """`n` points drawn uniformly by area on a triangle mesh: points (n, 3) and their triangle (n,).

    Args:
        verts: (V, 3); faces: (T, 3) int. rng: random generator (triangles, then barycentric draws).
    """
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError(f"sample_surface: the mesh has no area (total {total})")
    tri = rng.choice(len(f), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    return pts, tri


def face_region(vertex_region: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) region of each triangle: the majority label of its three vertices (ties: the first vertex's)."""
    lab = np.asarray(vertex_region)[np.asarray(faces)]
    same12 = lab[:, 1] == lab[:, 2]
    return np.where(same12 & (lab[:, 0] != lab[:, 1]), lab[:, 1], lab[:, 0])


def area_surface_distances(
    fit_verts: np.ndarray,
    fit_faces: np.ndarray,
    fit_region: np.ndarray,
    gt_verts: np.ndarray,
    gt_faces: np.ndarray,
    gt_region: np.ndarray,
    n: int = 20000,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Surface distances sampled uniformly by area, both directions, with the region of every sample.

    Args:
        fit_verts, fit_faces: the fitted mesh; fit_region: (V_fit,) its vertices' region (0 body, 1 hands, 2 face).
        gt_verts, gt_faces, gt_region: the same for the ground-truth mesh.
        n: samples per direction. seed: seed of the sampling (same seed, same samples).
    Returns {"gt_to_fit", "fit_to_gt"}: (n,) metres, and {"gt_region", "fit_region"}: (n,) int regions.
    """
    rng = np.random.default_rng(seed)
    gp, gt_tri = sample_surface(gt_verts, gt_faces, n, rng)
    fp, fit_tri = sample_surface(fit_verts, fit_faces, n, rng)
    return {
        "gt_to_fit": point_to_surface(gp, fit_verts, fit_faces),
        "fit_to_gt": point_to_surface(fp, gt_verts, gt_faces),
        "gt_region": face_region(gt_region, gt_faces)[gt_tri],
        "fit_region": face_region(fit_region, fit_faces)[fit_tri],
    }


def region_means(d: np.ndarray, region: np.ndarray) -> dict[str, float]:
    """Mean distance (mm) per surface region name (NaN where a region has no sample)."""
    out = {}
    for r, name in enumerate(SURFACE_REGIONS):
        sel = (region == r) & np.isfinite(d)
        out[name] = float(d[sel].mean() * 1000) if sel.any() else float("nan")
    return out


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks of one shape (1 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"silhouette_iou: mask shapes differ, {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)
