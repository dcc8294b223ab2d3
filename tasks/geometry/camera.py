"""Pinhole camera with Brown-Conrady lens distortion (OpenCV / Panoptic convention), in pure numpy.

Conventions, stated once for the whole module:

- `x_cam = R @ X_world + t` (metres); the camera looks down its +z axis.
- normalized coordinates `(x, y) = x_cam[:2] / z`, on the z = 1 plane.
- pixel `= K @ [distort(x, y), 1]`, distortion coefficients `(k1, k2, p1, p2, k3)` as in OpenCV:
  `r2 = x^2 + y^2`, `radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3`,
  `x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)`, `y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y`.
- camera arrays are stacked over views: K (view, 3, 3), dist (view, 5), R (view, 3, 3), t (view, 3) metres;
  above these primitives cameras travel as one `CameraArrays` value (`schemas.camera`, re-exported here).

Everything is computed in float64. Leading batch dimensions are handled by `_flatten_middle`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from totalcapture.schemas.camera import CameraArrays


class Projection(NamedTuple):
    """Pixels and depths of world points projected into every view."""

    uv: np.ndarray
    """(view, ..., point, 2) float64, pixels (distorted image coordinates); NaN where depth <= 0."""
    depth: np.ndarray
    """(view, ..., point) float64, metres: z of the point in each camera frame."""


def _flatten_middle(
    x: np.ndarray, n_lead: int, n_trail: int
) -> tuple[np.ndarray, Callable[[np.ndarray, int, int], np.ndarray]]:
    """Merge the dims between `n_lead` leading and `n_trail` trailing dims into one; return it and the inverse.

    `x` of shape (*lead, *middle, *trail) becomes (*lead, prod(middle), *trail). The returned
    `unflatten(y, n_lead_y, n_trail_y)` reshapes an output (*lead_y, prod(middle), *trail_y) back to
    (*lead_y, *middle, *trail_y).
    """
    lead = x.shape[:n_lead]
    middle = x.shape[n_lead : x.ndim - n_trail]
    trail = x.shape[x.ndim - n_trail :]
    flat = x.reshape(*lead, int(np.prod(middle, dtype=np.int64)), *trail)

    def unflatten(y: np.ndarray, n_lead_y: int, n_trail_y: int) -> np.ndarray:
        return y.reshape(*y.shape[:n_lead_y], *middle, *y.shape[y.ndim - n_trail_y :])

    return flat, unflatten


def scaled_cameras(cameras: CameraArrays, scale) -> CameraArrays:
    """The cameras seen at `scale` (a float, or (view,) per view) times their image sizes: the intrinsics scaled
    about the image corner (pixel centres at integers, so c' = s (c + 0.5) - 0.5), the same distortion (it acts on
    normalized coordinates) and pose, the sizes rounded to whole pixels (at least 1)."""
    s = np.broadcast_to(np.asarray(scale, np.float64), (cameras.n_views,))
    if not np.all(s > 0):
        raise ValueError(f"scale: expected > 0, got {scale}")
    K = cameras.K.copy()
    K[:, :2, :2] *= s[:, None, None]
    K[:, :2, 2] = s[:, None] * (K[:, :2, 2] + 0.5) - 0.5
    size = np.maximum(1, np.round(cameras.image_sizes() * s[:, None])).astype(np.int64)
    return CameraArrays(K=K, dist=cameras.dist, R=cameras.R, t=cameras.t, size=size)


def as_camera_arrays(
    K: np.ndarray, dist: np.ndarray | None, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check stacked camera arrays and return them as float64 (the checks of `schemas.camera.CameraArrays`).

    Args:
        K: (view, 3, 3) intrinsics, pixels.
        dist: (view, 5) distortion (k1, k2, p1, p2, k3); None means no distortion (zeros are returned).
        R: (view, 3, 3) world-to-camera rotations.
        t: (view, 3) world-to-camera translations, metres.

    Raises:
        ValueError: naming the argument, the shape got and the shape expected, or non-finite values.
    """
    c = CameraArrays(K, dist, R, t)
    return c.K, c.dist, c.R, c.t


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply lens distortion to normalized coordinates.

    Args:
        xy: (..., 2) undistorted normalized coordinates (z = 1 plane).
        dist: (..., 5) distortion (k1, k2, p1, p2, k3); its leading dims broadcast against those of `xy`.

    Returns:
        (..., 2) float64 distorted normalized coordinates.
    """
    xy = np.asarray(xy, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ValueError(f"xy: expected shape (..., 2), got {xy.shape}")
    if dist.ndim < 1 or dist.shape[-1] != 5:
        raise ValueError(f"dist: expected shape (..., 5), got {dist.shape}")
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack(np.broadcast_arrays(xd, yd), axis=-1)


def undistort_normalized(xy_distorted: np.ndarray, dist: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Invert `distort_normalized` by OpenCV's fixed-point iteration.

    Each step sets `xy = (xy_d - tangential(xy)) / radial(xy)`, starting from `xy_d`. As in OpenCV, a point
    whose radial factor turns non-positive (the iteration left the valid region) is returned undistorted as
    its input. Non-finite inputs give non-finite outputs.

    Args:
        xy_distorted: (..., 2) distorted normalized coordinates.
        dist: (..., 5) distortion (k1, k2, p1, p2, k3); its leading dims broadcast against those of `xy_distorted`.
        iterations: number of fixed-point steps (>= 1).

    Returns:
        (..., 2) float64 undistorted normalized coordinates.
    """
    xy_distorted = np.asarray(xy_distorted, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    if xy_distorted.ndim < 1 or xy_distorted.shape[-1] != 2:
        raise ValueError(f"xy_distorted: expected shape (..., 2), got {xy_distorted.shape}")
    if dist.ndim < 1 or dist.shape[-1] != 5:
        raise ValueError(f"dist: expected shape (..., 5), got {dist.shape}")
    if int(iterations) < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    x, y = undistort_normalized_xy(xy_distorted[..., 0], xy_distorted[..., 1], dist, iterations)
    return np.stack([x, y], axis=-1)


# Fixed-point steps done on all points before the converged ones are set aside.
_UNDISTORT_STEPS_BEFORE_COMPACTION = 8


def undistort_normalized_xy(
    x_distorted: np.ndarray, y_distorted: np.ndarray, dist: np.ndarray, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """`undistort_normalized` on separate x and y arrays (no stacking); returns (x, y) float64 arrays.

    `x_distorted`, `y_distorted`: (...) distorted normalized coordinates; `dist`: (..., 5), broadcasting against
    them. Points that reach an exact fixed point of the iteration (bitwise unchanged by a step) are set aside,
    since further steps cannot change them; the result is the same as running all `iterations` steps on all
    points.
    """
    dist = np.asarray(dist, dtype=np.float64)
    if int(iterations) < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    iterations = int(iterations)
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    x0 = np.asarray(x_distorted, dtype=np.float64)
    y0 = np.asarray(y_distorted, dtype=np.float64)
    shape = np.broadcast_shapes(x0.shape, y0.shape, k1.shape)
    x0, y0 = (np.array(np.broadcast_to(a, shape)) for a in (x0, y0))
    with np.errstate(all="ignore"):
        # Coefficients as full contiguous arrays: broadcasting them in every step costs more than one copy.
        coef = tuple(np.array(np.broadcast_to(c, shape)) for c in (k1, k2, 2.0 * p1, p2, p1, 2.0 * p2, k3))
        x, y, failed = x0, y0, None
        n_first = min(iterations, _UNDISTORT_STEPS_BEFORE_COMPACTION)
        for i in range(n_first):
            x_new, y_new, bad = _undistort_step(x, y, x0, y0, coef)
            if bad is not None:
                failed = bad if failed is None else failed | bad
            if i + 1 == n_first and iterations > n_first:
                moving = (x_new != x) | (y_new != y)  # NaN keeps moving
            x, y = x_new, y_new
        if iterations > n_first:
            # Continue on the points still moving only, as flat arrays; the others are at a fixed point.
            idx = np.flatnonzero(moving)
            xs, ys = x.reshape(-1)[idx], y.reshape(-1)[idx]
            x0s, y0s = x0.reshape(-1)[idx], y0.reshape(-1)[idx]
            coef_s = tuple(c.reshape(-1)[idx] for c in coef)
            failed_s = None
            for _ in range(n_first, iterations):
                xs, ys, bad = _undistort_step(xs, ys, x0s, y0s, coef_s)
                if bad is not None:
                    failed_s = bad if failed_s is None else failed_s | bad
            x.reshape(-1)[idx] = xs
            y.reshape(-1)[idx] = ys
            if failed_s is not None:
                failed = _set_failed(failed, shape, idx[failed_s])
        if failed is not None:
            x = np.where(failed, x0, x)
            y = np.where(failed, y0, y)
    return x, y


def _set_failed(failed: np.ndarray | None, shape: tuple[int, ...], flat_idx: np.ndarray) -> np.ndarray:
    if failed is None:
        failed = np.zeros(shape, dtype=bool)
    failed.reshape(-1)[flat_idx] = True
    return failed


def _undistort_step(x, y, x0, y0, coef):
    """One fixed-point step; returns x, y and the points whose radial factor is finite and <= 0 (or None)."""
    k1, k2, p1_2, p2, p1, p2_2, k3 = coef
    xx = x * x
    yy = y * y
    r2 = xx + yy
    radial = r2 * k3
    radial += k2
    radial *= r2
    radial += k1
    radial *= r2
    radial += 1.0
    bad = radial <= 0.0
    if bad.any():
        bad &= np.isfinite(radial)
    else:
        bad = None
    xx *= 2.0
    xx += r2
    xx *= p2  # p2 (r2 + 2 x^2)
    yy *= 2.0
    yy += r2
    yy *= p1  # p1 (r2 + 2 y^2)
    xy = p1_2 * x
    xy *= y
    xy += xx  # dx = 2 p1 x y + p2 (r2 + 2 x^2)
    yx = p2_2 * x
    yx *= y
    yx += yy  # dy = p1 (r2 + 2 y^2) + 2 p2 x y
    x_new = x0 - xy
    x_new /= radial
    y_new = y0 - yx
    y_new /= radial
    return x_new, y_new, bad


def projection_matrices(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Distortion-free 3x4 projection matrices `K [R | t]`.

    Args:
        K: (view, 3, 3) intrinsics, pixels.
        R: (view, 3, 3) world-to-camera rotations.
        t: (view, 3) world-to-camera translations, metres.

    Returns:
        (view, 3, 4) float64; `P @ [X, 1]` gives homogeneous undistorted pixel coordinates.
    """
    K, _, R, t = as_camera_arrays(K, None, R, t)
    Rt = np.concatenate([R, t[:, :, None]], axis=2)  # (view, 3, 4)
    return K @ Rt


def project_points(
    points_world: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
) -> Projection:
    """Project world points into every view, with lens distortion.

    Args:
        points_world: (..., point, 3) metres, world frame.
        K: (view, 3, 3) intrinsics, pixels.
        dist: (view, 5) distortion (k1, k2, p1, p2, k3).
        R: (view, 3, 3) world-to-camera rotations.
        t: (view, 3) world-to-camera translations, metres.

    Returns:
        `Projection(uv, depth)`: uv (view, ..., point, 2) pixels, NaN for points with depth <= 0;
        depth (view, ..., point) metres.
    """
    K, dist, R, t = as_camera_arrays(K, dist, R, t)
    points_world = np.asarray(points_world, dtype=np.float64)
    if points_world.ndim < 2 or points_world.shape[-1] != 3:
        raise ValueError(f"points_world: expected shape (..., point, 3), got {points_world.shape}")
    pts, unflatten = _flatten_middle(points_world, 0, 1)  # (M, 3), M = prod(..., point)
    points_cam = pts[None] @ R.transpose(0, 2, 1) + t[:, None, :]  # (view, M, 3) = R_v @ X_m + t_v
    depth = points_cam[..., 2]
    with np.errstate(all="ignore"):
        xy = points_cam[..., :2] / depth[..., None]  # (view, M, 2)
        xy_d = distort_normalized(xy, dist[:, None, :])
        u = K[:, None, 0, 0] * xy_d[..., 0] + K[:, None, 0, 1] * xy_d[..., 1] + K[:, None, 0, 2]
        v = K[:, None, 1, 1] * xy_d[..., 1] + K[:, None, 1, 2]
    uv = np.stack([u, v], axis=-1)
    uv[~(depth > 0)] = np.nan
    return Projection(uv=unflatten(uv, 1, 1), depth=unflatten(depth, 1, 0))


def project_with_jacobian(
    points: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray, want_jac: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Project each point into its own camera, with the Jacobian of its pixels (distortion included).

    Args:
        points: (n, 3) world points, metres.
        K, dist, R, t: (n, 3, 3), (n, 5), (n, 3, 3), (n, 3): each point's camera.

    Returns:
        uv (n, 2) pixels (distorted image), depth (n,) metres and, with `want_jac`, d uv / d point (n, 2, 3)
        (else None). Points at depth <= 0 give non-finite values; callers mask them.
    """
    pc = np.einsum("nab,nb->na", R, points) + t
    z = pc[:, 2]
    with np.errstate(all="ignore"):
        x, y = pc[:, 0] / z, pc[:, 1] / z
    k1, k2, p1, p2, k3 = (dist[:, i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([K[:, 0, 0] * xd + K[:, 0, 1] * yd + K[:, 0, 2], K[:, 1, 1] * yd + K[:, 1, 2]], axis=1)
    if not want_jac:
        return uv, z, None
    dr = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3))  # d radial / d r2, times 2 (d r2 = 2x dx + 2y dy)
    jd = np.empty((x.size, 2, 2))  # d (xd, yd) / d (x, y)
    jd[:, 0, 0] = radial + x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
    jd[:, 0, 1] = x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
    jd[:, 1, 0] = x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
    jd[:, 1, 1] = radial + y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
    jn = np.zeros((x.size, 2, 3))  # d (x, y) / d camera point
    with np.errstate(all="ignore"):
        jn[:, 0, 0] = jn[:, 1, 1] = 1.0 / z
        jn[:, 0, 2] = -x / z
        jn[:, 1, 2] = -y / z
    return uv, z, K[:, :2, :2] @ jd @ jn @ R


def undistort_pixels(uv: np.ndarray, K: np.ndarray, dist: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Map distorted pixels to undistorted normalized coordinates (ideal pinhole, z = 1 plane).

    Args:
        uv: (view, ..., 2) pixels, distorted image coordinates.
        K: (view, 3, 3) intrinsics, pixels.
        dist: (view, 5) distortion (k1, k2, p1, p2, k3).
        iterations: fixed-point steps of `undistort_normalized`.

    Returns:
        (view, ..., 2) float64 undistorted normalized coordinates.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K: expected shape (view, 3, 3), got {K.shape}")
    dist = np.asarray(dist, dtype=np.float64)
    if dist.shape != (K.shape[0], 5):
        raise ValueError(f"dist: expected shape (view, 5) = {(K.shape[0], 5)}, got {dist.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim < 2 or uv.shape[0] != K.shape[0] or uv.shape[-1] != 2:
        raise ValueError(f"uv: expected shape (view, ..., 2) with view = {K.shape[0]}, got {uv.shape}")
    flat, unflatten = _flatten_middle(uv, 1, 1)  # (view, M, 2)
    K_inv = np.linalg.inv(K)  # (view, 3, 3)
    with np.errstate(all="ignore"):
        # K^-1 [u, v, 1]; the last row of K is (0, 0, 1), so the result has z = 1.
        xd = K_inv[:, None, 0, 0] * flat[..., 0] + K_inv[:, None, 0, 1] * flat[..., 1] + K_inv[:, None, 0, 2]
        yd = K_inv[:, None, 1, 1] * flat[..., 1] + K_inv[:, None, 1, 2]
    xy = undistort_normalized(np.stack([xd, yd], axis=-1), dist[:, None, :], iterations)
    return unflatten(xy, 1, 1)
