"""Optical-flow propagation of a fitted mesh to a neighbouring frame (paper §5.4).

For each fitting view: the mesh vertices visible in that view (a ray test against the mesh itself) are projected,
dense optical flow is computed between the two frames on a crop around the projected meshes only (OpenCV DIS or
Farnebäck), each vertex is moved by the flow, and a forward–backward consistency check drops unreliable moves
(occlusion, flow breakdown). The moved 2D positions are then triangulated across views with the robust
multiview triangulation, giving each propagated vertex a 3D position in the target frame and its support.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.tasks.capture.triangulation import GROUP_BODY, triangulate
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, segments_occluded, vertex_normals

_DIS = threading.local()


def even_vertex_subset(num_verts: int, count: int) -> np.ndarray:
    """(min(count, num_verts),) int64 evenly spaced vertex indices."""
    if count >= num_verts:
        return np.arange(num_verts, dtype=np.int64)
    return np.linspace(0, num_verts - 1, count).round().astype(np.int64)


def visible_vertices(verts: np.ndarray, faces: np.ndarray, centres: np.ndarray, vertex_ids: np.ndarray,
                     tolerance: float = 0.01, nthreads: int = 0) -> np.ndarray:  # fmt: skip
    """(view, M) bool: vertex `vertex_ids[m]` is seen by the camera at `centres[view]`: it faces the camera and no
    surface lies on the ray from the camera towards it closer to the camera than `tolerance` metres before it.

    Only the rays of vertices that face the camera are cast (the others are hidden anyway), as occlusion tests (any
    hit on the segment, `tasks.geometry.mesh.segments_occluded`, float32) rather than first hits: a quarter of the
    rays' cost, the same answer up to float32 ties at the segment's end (2 of 480,000 tests differ on 20 meshes of
    the demo). Building the mesh's ray-casting structure is most of what remains.

    Args:
        verts: (V, 3) mesh vertices, metres; faces: (F, 3).
        centres: (view, 3) camera centres, metres.
    """
    pts = verts[vertex_ids]  # (M, 3)
    normals = vertex_normals(verts, faces)[vertex_ids]
    dirs = pts[None] - centres[:, None]  # (view, M, 3)
    facing = np.einsum("vma,ma->vm", dirs, normals) < 0
    view, m = np.nonzero(facing)
    seg = dirs[view, m]
    seg *= (1.0 - tolerance / np.maximum(np.linalg.norm(seg, axis=1), 1e-9))[:, None]  # ends `tolerance` short
    out = np.zeros(facing.shape, bool)
    out[view, m] = ~segments_occluded(raycasting_scene(verts, faces), centres[view], seg, nthreads)
    return out


def crop_box(uv: np.ndarray, width: int, height: int, margin: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) integer pixel box around the finite points `uv` (N, 2) plus `margin`, clipped to the image;
    None when no point is finite or the box is empty."""
    x, y = uv[:, 0], uv[:, 1]
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return None
    x, y = x[ok], y[ok]
    x0, y0 = int(max(0, np.floor(x.min()) - margin)), int(max(0, np.floor(y.min()) - margin))
    x1, y1 = int(min(width, np.ceil(x.max()) + margin + 1)), int(min(height, np.ceil(y.max()) + margin + 1))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return x0, y0, x1, y1


def dense_flow(a: np.ndarray, b: np.ndarray, method: str = "dis", preset: str = "medium") -> np.ndarray:
    """(H, W, 2) float32 flow from grey image `a` to `b` (both (H, W) uint8): pixel p of a moves to p + flow[p]."""
    import cv2

    if method == "dis":
        cache = _DIS.__dict__.setdefault("by_preset", {})  # one object per thread and preset (calc is stateful)
        dis = cache.get(preset)
        if dis is None:
            presets = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                       "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}  # fmt: skip
            dis = cache[preset] = cv2.DISOpticalFlow_create(presets[preset])
        return dis.calc(a, b, None)
    if method == "farneback":
        return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 3, 5, 1.1, 0)
    raise ValueError(f"unknown flow method {method!r} (dis or farneback)")


def sample_bilinear(field: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, C) bilinear samples of `field` (H, W, C) at pixel positions `uv` (N, 2) (x right, y down; pixel centres
    at integers); NaN outside the field."""
    h, w = field.shape[:2]
    x, y = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):  # NaN compares False: outside
        inside = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    xs, ys = np.where(inside, x, 0.0), np.where(inside, y, 0.0)
    x0 = np.minimum(np.floor(xs).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(ys).astype(np.int64), h - 2 if h > 1 else 0)
    fx, fy = (xs - x0)[:, None], (ys - y0)[:, None]
    flat = field.reshape(h * w, -1)
    i00 = y0 * w + x0
    i01 = i00 + (np.minimum(x0 + 1, w - 1) - x0)
    i10 = i00 + (np.minimum(y0 + 1, h - 1) - y0) * w
    i11 = i10 + (i01 - i00)
    out = (flat[i00] * (1 - fx) * (1 - fy) + flat[i01] * fx * (1 - fy)
           + flat[i10] * (1 - fx) * fy + flat[i11] * fx * fy)  # fmt: skip
    out = out.astype(np.float64)
    out[~inside] = np.nan
    return out


def crop_flows(src: np.ndarray, dst: np.ndarray, box: tuple[int, int, int, int], method: str = "dis",
               preset: str = "medium") -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(forward src -> dst, backward dst -> src) dense flows (h, w, 2) float32 on the crop `box` of two grey images."""
    x0, y0, x1, y1 = box
    a = np.ascontiguousarray(src[y0:y1, x0:x1])
    b = np.ascontiguousarray(dst[y0:y1, x0:x1])
    return dense_flow(a, b, method, preset), dense_flow(b, a, method, preset)


def track_points(src: np.ndarray, dst: np.ndarray, uv: np.ndarray, box: tuple[int, int, int, int],
                 fb_threshold: float, method: str = "dis", preset: str = "medium",
                 flows: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Move points from image `src` to image `dst` by dense flow on the crop `box`, with a forward–backward check.

    Args:
        src, dst: (H, W) uint8 grey images of one view at two frames.
        uv: (N, 2) pixel positions in `src` (NaN = not tracked).
        box: (x0, y0, x1, y1) the crop flow is computed on.
        fb_threshold: pixels; a point whose round trip src -> dst -> src misses its start by more is dropped.
        flows: `crop_flows(src, dst, box, method, preset)` when the caller has them already.
    Returns (uv in dst (N, 2), NaN where dropped; forward–backward error (N,) pixels, NaN where not tracked).
    """
    x0, y0, x1, y1 = box
    fwd, bwd = flows if flows is not None else crop_flows(src, dst, box, method, preset)
    off = np.array([x0, y0], np.float64)
    p = uv - off
    q = p + sample_bilinear(fwd, p)
    back = q + sample_bilinear(bwd, q)
    fb = np.linalg.norm(back - p, axis=1)
    ok = np.isfinite(fb) & (fb <= fb_threshold)
    out = np.where(ok[:, None], q + off, np.nan)
    return out, fb


@dataclasses.dataclass(frozen=True)
class Propagation:
    """A mesh propagated from one frame into another."""

    xyz: np.ndarray
    """(M, 3) metres, triangulated positions in the target frame; NaN where unsupported."""
    views: np.ndarray
    """(M,) int16: views whose consistent flow the triangulation kept as inliers."""
    tracked: np.ndarray
    """(view, M) bool: visible in the source frame and passed the forward–backward check."""
    visible: np.ndarray
    """(view, M) bool: visible in the source frame."""


def propagate_mesh(verts: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray, cameras: CameraArrays,
                   src_images: list[np.ndarray | None], dst_images: list[np.ndarray | None], *,
                   fb_threshold_px: float, inlier_threshold_px: float, min_views: int = 2, margin_px: int = 24,
                   visibility_tolerance: float = 0.01, reference_diagonal_px: float = 2202.9,
                   method: str = "dis", preset: str = "medium", verts_dst_guess: np.ndarray | None = None,
                   nthreads: int = 0, visible: np.ndarray | None = None,
                   flows: Callable[[int, tuple[int, int, int, int]], tuple[np.ndarray, np.ndarray]] | None = None,
                   ) -> Propagation:  # fmt: skip
    """Propagate the mesh `verts` (its frame = the source images) into the frame of `dst_images`.

    Args:
        verts: (V, 3) fitted vertices in the source frame, metres, world; faces (F, 3).
        vertex_ids: (M,) vertices to propagate.
        cameras: the fitting views (with image sizes); `src_images`, `dst_images`: per view (H, W) uint8 grey, or
            None where the view has no image (skipped).
        fb_threshold_px, inlier_threshold_px: pixels at the reference diagonal, scaled by each view's diagonal.
        verts_dst_guess: (V, 3) the target frame's own fit, if any: its projection widens the crop so fast motion
            stays inside it. The crop of a view is the box around the projections of the `vertex_ids` of both
            meshes, so the two propagations between a pair of frames (t-1 into t at frame t, t into t-1 at frame
            t-1) crop alike and can share their dense flows.
        nthreads: ray-casting threads (0 = all cores; a task of a parallel run passes 1).
        visible: `visible_vertices(verts, faces, cameras.centres_world, vertex_ids, visibility_tolerance)` when
            the caller has it already.
        flows: flows(view, box) -> `crop_flows(src_images[view], dst_images[view], box, method, preset)`, e.g.
            from a cache of the flows between the two frames; None computes them.
    """
    n_view, m = cameras.n_views, vertex_ids.size
    centres = cameras.centres_world
    if visible is None:
        visible = visible_vertices(verts, faces, centres, vertex_ids, visibility_tolerance, nthreads)
    uv_src = project_points(verts[vertex_ids], cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (view, M, 2)
    uv_guess = None
    if verts_dst_guess is not None:
        uv_guess = project_points(verts_dst_guess[vertex_ids], cameras.K, cameras.dist, cameras.R, cameras.t).uv
    detections = np.full((n_view, m, 3), np.nan)
    detections[..., 2] = 0.0
    tracked = np.zeros((n_view, m), bool)
    for v in range(n_view):
        src, dst = src_images[v], dst_images[v]
        if src is None or dst is None or not visible[v].any():
            continue
        h, w = src.shape[:2]
        scale = float(np.hypot(w, h)) / reference_diagonal_px
        pts = np.where(visible[v][:, None], uv_src[v], np.nan)
        box_pts = uv_src[v] if uv_guess is None else np.concatenate([uv_src[v], uv_guess[v]])
        box = crop_box(box_pts, w, h, max(8, int(round(margin_px * scale))))
        if box is None:
            continue
        pair = None if flows is None else flows(v, box)
        moved, _ = track_points(src, dst, pts, box, fb_threshold_px * scale, method, preset, pair)
        ok = np.isfinite(moved).all(axis=1)
        tracked[v] = ok
        detections[v, ok, :2] = moved[ok]
        detections[v, ok, 2] = 1.0
    config = TriangulateConfig(
        min_confidence=0.5, inlier_threshold_px=inlier_threshold_px, reference_diagonal_px=reference_diagonal_px,
        adaptive_gate=False, min_views_body=min_views, min_views_hand=min_views, min_views_face=min_views,
    )  # fmt: skip
    tri = triangulate(detections[None], cameras, np.full(m, GROUP_BODY, np.int8), config)
    return Propagation(tri.xyz[0], tri.inlier_views[0], tracked, visible)
