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
from totalcapture.tasks.capture.triangulation import GROUP_BODY, solve_sym3, triangulate
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, segments_occluded, vertex_normals

_DIS = threading.local()


def even_vertex_subset(num_verts: int, count: int) -> np.ndarray:
    """(min(count, num_verts),) int64 evenly spaced vertex indices."""
    if count >= num_verts:
        return np.arange(num_verts, dtype=np.int64)
    return np.linspace(0, num_verts - 1, count).round().astype(np.int64)


def visible_vertices(
    verts: np.ndarray,
    faces: np.ndarray,
    centres: np.ndarray,
    vertex_ids: np.ndarray,
    tolerance: float = 0.01,
    nthreads: int = 0,
) -> np.ndarray:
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


def crop_box(uv: np.ndarray, width: int, height: int, margin: int, grid: int = 1) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) integer pixel box around the finite points `uv` (N, 2) plus `margin`, its edges moved out to
    multiples of `grid` pixels, clipped to the image; None when no point is finite or the box is empty."""
    x, y = uv[:, 0], uv[:, 1]
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return None
    x, y = x[ok], y[ok]
    x0, y0 = int(max(0, np.floor(x.min()) - margin)), int(max(0, np.floor(y.min()) - margin))
    x1, y1 = int(min(width, np.ceil(x.max()) + margin + 1)), int(min(height, np.ceil(y.max()) + margin + 1))
    if grid > 1:
        x0, y0 = x0 - x0 % grid, y0 - y0 % grid
        x1, y1 = min(width, x1 + (-x1) % grid), min(height, y1 + (-y1) % grid)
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
            presets = {
                "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
                "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
            }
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
    dx = np.minimum(x0 + 1, w - 1) - x0
    dy = (np.minimum(y0 + 1, h - 1) - y0) * w
    corners = flat[np.stack([i00, i00 + dx, i00 + dy, i00 + dy + dx])].astype(np.float64)  # (4, N, C), one gather
    out = (
        corners[0] * (1 - fx) * (1 - fy)
        + corners[1] * fx * (1 - fy)
        + corners[2] * (1 - fx) * fy
        + corners[3] * fx * fy
    )
    out[~inside] = np.nan
    return out


def crop_flows(
    src: np.ndarray, dst: np.ndarray, box: tuple[int, int, int, int], method: str = "dis", preset: str = "medium"
) -> tuple[np.ndarray, np.ndarray]:
    """(forward src -> dst, backward dst -> src) dense flows (h, w, 2) float32 on the crop `box` of two grey images."""
    x0, y0, x1, y1 = box
    a = np.ascontiguousarray(src[y0:y1, x0:x1])
    b = np.ascontiguousarray(dst[y0:y1, x0:x1])
    return dense_flow(a, b, method, preset), dense_flow(b, a, method, preset)


def track_points(
    src: np.ndarray,
    dst: np.ndarray,
    uv: np.ndarray,
    box: tuple[int, int, int, int],
    fb_threshold: float,
    method: str = "dis",
    preset: str = "medium",
    flows: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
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


def triangulate_tracks(
    uv: np.ndarray,
    cameras: CameraArrays,
    start: np.ndarray,
    gate_px: np.ndarray,
    min_views: int = 2,
    iterations: int = 3,
    min_angle_deg: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate tracked points from a known nearby start: Gauss-Newton on the distorted pixel reprojection error.

    A propagated vertex starts where it was in its source frame, a few millimetres to centimetres from where it is
    now, so no hypotheses are needed: the first step fits every view that tracked it, the later ones only the
    views near the current point (the forward-backward check has removed most bad tracks). The
    sums run over the tracked (view, point) pairs only, a third to a half of all pairs.

    Args:
        uv: (view, M, 2) tracked pixel positions (distorted image), NaN where not tracked.
        start: (M, 3) metres, world: where each point starts (finite).
        gate_px: (view,) inlier gate, pixels.
        min_views: inlier views a point needs; with exactly 2, their rays must meet at `min_angle_deg` or more.
        iterations: Gauss-Newton steps: the first on all tracked views, the second with Cauchy weights at the gate's
            scale, the others on the views within the gate.
    Returns (xyz (M, 3) metres, NaN where unsupported; inlier views (M,) int16, 0 where unsupported).
    """
    n_view, m = uv.shape[:2]
    view, pt = np.nonzero(np.isfinite(uv).all(axis=2))
    uo, vo = uv[view, pt, 0], uv[view, pt, 1]
    R = cameras.R[view].reshape(-1, 9).T  # (9, N): row-major entries
    t, K, d = cameras.t[view].T, cameras.K[view], cameras.dist[view].T
    k1, k2, p1, p2, k3 = d
    fx, sk, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    gate2 = (np.asarray(gate_px, np.float64) ** 2)[view]
    X = np.array(start, dtype=np.float64)
    n_obs = view.size

    def project(X):
        """Residuals (2, N) pixels, their Jacobians (2, 3, N), depth (N,)."""
        x0, x1, x2 = X[pt].T
        cz = R[6] * x0 + R[7] * x1 + R[8] * x2 + t[2]
        iz = 1.0 / cz
        x = (R[0] * x0 + R[1] * x1 + R[2] * x2 + t[0]) * iz
        y = (R[3] * x0 + R[4] * x1 + R[5] * x2 + t[1]) * iz
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)  # d radial / d r2
        xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        res = np.stack([fx * xd + sk * yd + cx - uo, fy * yd + cy - vo])
        # d(xd, yd) / d(x, y) = [[a, b], [b, e]]
        a = radial + 2.0 * xx * dr + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * xy * dr + 2.0 * p1 * x + 2.0 * p2 * y
        e = radial + 2.0 * yy * dr + 6.0 * p1 * y + 2.0 * p2 * x
        # d(u, v) / d(x, y) = [[fx, sk], [0, fy]] @ [[a, b], [b, e]], times d(x, y) / d(camera point) =
        # [[1, 0, -x], [0, 1, -y]] / z, times R
        jac = np.empty((2, 3, n_obs))
        for r, (ja, jb) in enumerate(((fx * a + sk * b, fx * b + sk * e), (fy * b, fy * e))):
            ja, jb = ja * iz, jb * iz
            jc = -(ja * x + jb * y)
            for j in range(3):
                jac[r, j] = ja * R[j] + jb * R[3 + j] + jc * R[6 + j]
        return res, jac, cz

    res, jac, depth = project(X)
    weight = np.ones(n_obs)
    for it in range(iterations):
        w = np.where(depth > 0, weight, 0.0)
        sums = np.empty((9, m))
        for q, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
            sums[q] = np.bincount(pt, w * (jac[0, i] * jac[0, j] + jac[1, i] * jac[1, j]), m)
        for i in range(3):
            sums[6 + i] = np.bincount(pt, w * (jac[0, i] * res[0] + jac[1, i] * res[1]), m)
        step = solve_sym3(sums[:6], -sums[6:])
        X = X + np.where(np.isfinite(step), step, 0.0).T
        res, jac, depth = project(X)
        e2 = res[0] * res[0] + res[1] * res[1]
        # after the first step: Cauchy weights at the gate's scale, then the gate itself
        weight = 1.0 / (1.0 + e2 / gate2) if it == 0 else (e2 < gate2).astype(np.float64)
    inl = (depth > 0) & (e2 < gate2) if iterations else np.ones(n_obs, bool)
    n_in = np.bincount(pt, inl, m).astype(np.int64)
    ok = n_in >= min_views
    two = ok & (n_in == 2)
    if two.any() and min_angle_deg > 0:  # two rays meeting at a narrow angle: a near-degenerate depth
        sel = inl & two[pt]
        order = np.argsort(pt[sel], kind="stable")
        vv = view[sel][order].reshape(-1, 2)
        pp = pt[sel][order][::2]
        centres = cameras.centres_world
        a, b = X[pp] - centres[vv[:, 0]], X[pp] - centres[vv[:, 1]]
        cos = np.einsum("ni,ni->n", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        ok[pp[~(cos <= np.cos(np.deg2rad(min_angle_deg)))]] = False
    ok &= np.isfinite(X).all(axis=1)
    return np.where(ok[:, None], X, np.nan), np.where(ok, n_in, 0).astype(np.int16)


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


def propagate_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    vertex_ids: np.ndarray,
    cameras: CameraArrays,
    src_images: list[np.ndarray | None],
    dst_images: list[np.ndarray | None],
    *,
    fb_threshold_px: float,
    inlier_threshold_px: float,
    min_views: int = 2,
    margin_px: int = 24,
    visibility_tolerance: float = 0.01,
    reference_diagonal_px: float = 2202.9,
    method: str = "dis",
    preset: str = "medium",
    verts_dst_guess: np.ndarray | None = None,
    nthreads: int = 0,
    visible: np.ndarray | None = None,
    flows: Callable[[int, tuple[int, int, int, int]], tuple[np.ndarray, np.ndarray]] | None = None,
    triangulation: str = "tracks",
    crop_grid_px: int = 1,
) -> Propagation:
    """Propagate the mesh `verts` (its frame = the source images) into the frame of `dst_images`.

    Args:
        verts: (V, 3) fitted vertices in the source frame, metres, world; faces (F, 3).
        vertex_ids: (M,) vertices to propagate.
        cameras: the fitting views (with image sizes); `src_images`, `dst_images`: per view (H, W) uint8 grey, or
            None where the view has no image (skipped); both may be None where `flows` is given (the crops are then
            laid out on the cameras' image sizes).
        fb_threshold_px, inlier_threshold_px: pixels at the reference diagonal, scaled by each view's diagonal.
        verts_dst_guess: (V, 3) the target frame's own fit, if any: its projection widens the crop so fast motion
            stays inside it. The crop of a view is the box around the projections of the `vertex_ids` of both
            meshes, so the two propagations between a pair of frames (t-1 into t at frame t, t into t-1 at frame
            t-1) crop alike and can share their dense flows.
        nthreads: ray-casting threads (0 = all cores; a task of a parallel run passes 1).
        visible: `visible_vertices(verts, faces, cameras.centres_world, vertex_ids, visibility_tolerance)` when
            the caller has it already.
        flows: flows(view, box) -> `crop_flows(src_images[view], dst_images[view], box, method, preset)`, e.g.
            from a cache of the flows between the two frames, or None where the view has no images (skipped); None
            computes them from the images.
        crop_grid_px: the crop's edges lie on multiples of this (`crop_box`'s grid), so that the crops of two
            frames stay the same while their meshes move by a pixel (the later flow passes reuse the first's flows).
        triangulation: "tracks": `triangulate_tracks` from each vertex's source position (Gauss-Newton, the
            views near the point); "robust": the keypoints' RANSAC triangulation (`triangulation.triangulate`, no
            use of the start; about three times the time, the same points to a fraction of a millimetre).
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
    with_images = src_images is not None and dst_images is not None
    if not with_images and flows is None:
        raise ValueError("propagate_mesh: give the images, or the flows between them")
    for v in range(n_view):
        if not visible[v].any():
            continue
        if with_images:
            src, dst = src_images[v], dst_images[v]
            if src is None or dst is None:
                continue
            h, w = src.shape[:2]
        else:
            src = dst = None
            w, h = (int(x) for x in cameras.image_sizes()[v])
        scale = float(np.hypot(w, h)) / reference_diagonal_px
        seen = np.flatnonzero(visible[v])  # only these are tracked (the others would be NaN throughout)
        box_pts = uv_src[v] if uv_guess is None else np.concatenate([uv_src[v], uv_guess[v]])
        box = crop_box(box_pts, w, h, max(8, int(round(margin_px * scale))), crop_grid_px)
        if box is None:
            continue
        pair = None if flows is None else flows(v, box)
        if flows is not None and pair is None:
            continue
        moved, _ = track_points(src, dst, uv_src[v, seen], box, fb_threshold_px * scale, method, preset, pair)
        ok = np.isfinite(moved).all(axis=1)
        rows = seen[ok]
        tracked[v, rows] = True
        detections[v, rows, :2] = moved[ok]
        detections[v, rows, 2] = 1.0
    if triangulation == "tracks":
        gate = inlier_threshold_px * np.hypot(*cameras.image_sizes().T.astype(np.float64)) / reference_diagonal_px
        xyz, views = triangulate_tracks(detections[..., :2], cameras, verts[vertex_ids], gate, min_views)
        return Propagation(xyz, views, tracked, visible)
    if triangulation != "robust":
        raise ValueError(f"unknown triangulation {triangulation!r} (tracks or robust)")
    config = TriangulateConfig(
        min_confidence=0.5,
        inlier_threshold_px=inlier_threshold_px,
        reference_diagonal_px=reference_diagonal_px,
        adaptive_gate=False,
        min_views_body=min_views,
        min_views_hand=min_views,
        min_views_face=min_views,
    )
    tri = triangulate(detections[None], cameras, np.full(m, GROUP_BODY, np.int8), config)
    return Propagation(tri.xyz[0], tri.inlier_views[0], tracked, visible)
