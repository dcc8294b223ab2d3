"""Several people per image (issue 25): the geometry of the multi-person detector, pure numpy.

The built-in detector finds people the way MediaPipe's own pose pipeline finds its one person, for every person:

- a **region of interest** (ROI) per person: a rotated square in pixels, `(centre x, centre y, side, rotation)`,
  rotation clockwise in radians (MediaPipe's `NormalizedRect` in pixels). `alignment_roi` is MediaPipe's
  construction from two alignment points, a centre (the mid-hip) and a point that encodes the body's size and
  direction (the person detector's keypoints 0 and 1, or the pose model's two auxiliary landmarks): side = 2 x
  their distance x `scale` (1.25, the margin the models were trained with), rotated so that the second point lies
  straight above the first. `body_roi` builds the same square from BODY_25 points (a track's last body, or a 3D
  person projected into a view): centre the mid-hip, radius the farthest body point, up the hip -> neck axis;
- **the same person twice**: two detections of one view whose confident body keypoints lie within a fraction of
  the person's size of each other (`same_person`) are one person (two ROIs that converged onto the same body), and
  so is a detection most of whose body lies inside an earlier one's (`inside_fraction`: a landmark model that
  locked onto parts of a person already found); `keep_distinct` keeps the first of each such group, in priority
  order (older tracks first).
"""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.keypoints import BODY_25

ROI_SCALE = 1.25
"""MediaPipe's margin around the body circle (pose detection -> ROI, landmarks -> ROI)."""
_MID_HIP, _NECK = BODY_25.index("MidHip"), BODY_25.index("Neck")
_HIPS = [BODY_25.index("RHip"), BODY_25.index("LHip")]
_SHOULDERS = [BODY_25.index("RShoulder"), BODY_25.index("LShoulder")]


def _wrap(angle: float) -> float:
    return float(angle - 2.0 * np.pi * np.floor((angle + np.pi) / (2.0 * np.pi)))


def alignment_roi(centre: np.ndarray, scale_point: np.ndarray, scale: float = ROI_SCALE) -> np.ndarray:
    """(4,) ROI from a centre and a size-and-direction point, pixels (MediaPipe's AlignmentPointsRects followed by
    RectTransformation with `scale` and square_long)."""
    d = np.asarray(scale_point, np.float64) - np.asarray(centre, np.float64)
    rotation = _wrap(0.5 * np.pi - np.arctan2(-d[1], d[0]))
    return np.array([centre[0], centre[1], 2.0 * np.hypot(d[0], d[1]) * scale, rotation])


def body_roi(
    body25: np.ndarray, min_points: int = 6, margin: float = 1.1, scale: float = ROI_SCALE
) -> np.ndarray | None:
    """(4,) ROI around one person's BODY_25 points (25, 2+) pixels (NaN = missing), or None with fewer than
    `min_points` points or no body axis. Radius: the farthest point from the mid-hip times `margin`."""
    pts = np.asarray(body25, np.float64)[:, :2]
    ok = np.all(np.isfinite(pts), axis=1)
    if ok.sum() < min_points:
        return None

    def mean_of(idx):
        sel = [i for i in idx if ok[i]]
        return pts[sel].mean(axis=0) if sel else None

    hip = pts[_MID_HIP] if ok[_MID_HIP] else mean_of(_HIPS)
    top = pts[_NECK] if ok[_NECK] else mean_of(_SHOULDERS)
    if hip is None or top is None or np.allclose(hip, top):
        return None
    radius = float(np.max(np.linalg.norm(pts[ok] - hip, axis=1))) * margin
    up = (top - hip) / np.linalg.norm(top - hip)
    return alignment_roi(hip, hip + radius * up, scale)


def roi_corners(roi: np.ndarray) -> np.ndarray:
    """(4, 2) corners of a ROI, pixels."""
    cx, cy, side, rot = (float(x) for x in roi)
    c, s = np.cos(rot), np.sin(rot)
    half = 0.5 * side
    local = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return np.stack([cx + local[:, 0] * c - local[:, 1] * s, cy + local[:, 0] * s + local[:, 1] * c], axis=1)


def roi_visible(roi: np.ndarray, width: int, height: int, min_fraction: float = 0.25) -> bool:
    """Whether at least `min_fraction` of the ROI's bounding box lies inside the image."""
    c = roi_corners(roi)
    lo, hi = c.min(axis=0), c.max(axis=0)
    area = float(np.prod(hi - lo))
    inside = np.clip(np.minimum(hi, [width, height]) - np.maximum(lo, 0.0), 0.0, None)
    return area > 0 and float(np.prod(inside)) >= min_fraction * area


def person_size(keypoints: np.ndarray) -> float:
    """Diagonal of the box of a person's confident body keypoints (137 or 25, 3), pixels (NaN if none)."""
    body = np.asarray(keypoints, np.float64)[:25]
    ok = np.isfinite(body[:, 0]) & (body[:, 2] > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.linalg.norm(body[ok, :2].max(axis=0) - body[ok, :2].min(axis=0)))


def same_person(a: np.ndarray, b: np.ndarray, fraction: float = 0.12, min_common: int = 4) -> bool:
    """Whether two detections (137 or 25, 3) of one image are the same person: the median distance of the body
    keypoints confident in both is below `fraction` of the smaller person's size."""
    a, b = np.asarray(a, np.float64)[:25], np.asarray(b, np.float64)[:25]
    ok = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0]) & (a[:, 2] > 0) & (b[:, 2] > 0)
    if ok.sum() < min_common:
        return False
    size = np.nanmin([person_size(a), person_size(b)])
    if not np.isfinite(size) or size <= 0:
        return False
    return float(np.median(np.linalg.norm(a[ok, :2] - b[ok, :2], axis=1))) < fraction * size


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def convex_hull(points: np.ndarray) -> np.ndarray:
    """(m, 2) the convex hull of points (n, 2), counter-clockwise in a y-up frame (Andrew's monotone chain)."""
    pts = np.unique(np.asarray(points, np.float64), axis=0)
    if len(pts) < 3:
        return pts

    def half(seq):
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2 and _cross(out[-1] - out[-2], p - out[-2]) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def inside_fraction(a: np.ndarray, b: np.ndarray, grow: float = 0.05) -> float:
    """Fraction of the confident body keypoints of detection `a` (137 or 25, 3) inside the convex hull of those of
    `b`, grown by `grow` of b's size about its centroid (0 when either has fewer than 3)."""
    a, b = np.asarray(a, np.float64)[:25], np.asarray(b, np.float64)[:25]
    pa = a[np.isfinite(a[:, 0]) & (a[:, 2] > 0), :2]
    pb = b[np.isfinite(b[:, 0]) & (b[:, 2] > 0), :2]
    if len(pa) < 3 or len(pb) < 3:
        return 0.0
    hull = convex_hull(pb)
    if len(hull) < 3:
        return 0.0
    centre = hull.mean(axis=0)
    size = float(np.linalg.norm(pb.max(axis=0) - pb.min(axis=0)))
    d = hull - centre
    hull = centre + d * (1.0 + grow * size / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9))
    edge = np.roll(hull, -1, axis=0) - hull  # (m, 2)
    rel = pa[:, None, :] - hull[None]  # (n, m, 2)
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return float(inside.mean())


def is_duplicate(new: np.ndarray, old: np.ndarray, fraction: float = 0.12, covered: float = 0.6) -> bool:
    """Whether detection `new` is (a part of) the person `old` of the same image: the same body
    (`same_person`), or at least `covered` of its body keypoints inside old's body (`inside_fraction`) — a landmark
    model that locked onto parts of a person already found."""
    return same_person(old, new, fraction) or inside_fraction(new, old) >= covered


def keep_distinct(people: list[np.ndarray], fraction: float = 0.12, covered: float = 0.6) -> np.ndarray:
    """(n,) bool: each detection (137, 3) of one image kept unless it duplicates an earlier kept one
    (`is_duplicate`)."""
    keep = np.zeros(len(people), bool)
    for i, p in enumerate(people):
        keep[i] = not any(keep[j] and is_duplicate(p, people[j], fraction, covered) for j in range(i))
    return keep


def body_confidence(keypoints: np.ndarray) -> float:
    """Mean body confidence of a detection (137, 3) (missing = 0), the order OpenPose files are read in."""
    return float(np.nan_to_num(np.asarray(keypoints)[:25, 2], nan=0.0).mean())


__all__ = [
    "ROI_SCALE",
    "alignment_roi",
    "body_confidence",
    "body_roi",
    "convex_hull",
    "inside_fraction",
    "is_duplicate",
    "keep_distinct",
    "person_size",
    "roi_corners",
    "roi_visible",
    "same_person",
]
