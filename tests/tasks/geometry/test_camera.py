"""Camera model: projection, distortion and undistortion against OpenCV; round trips; shape contracts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from totalcapture.tasks.geometry.camera import (
    distort_normalized,
    project_points,
    projection_matrices,
    undistort_normalized,
    undistort_pixels,
)


def _rig(rng: np.random.Generator, n_view: int, radius: float = 3.0):
    """Cameras on a sphere looking at the origin: K (V,3,3) HD intrinsics, Panoptic-like dist (V,5), R, t."""
    K, dist, R, t, rvec = [], [], [], [], []
    for _ in range(n_view):
        centre = rng.normal(size=3)
        centre *= radius / np.linalg.norm(centre)
        z = -centre / np.linalg.norm(centre)
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        f = rng.uniform(1400, 1600)
        K.append([[f, 0.0, 960 + rng.normal(0, 5)], [0.0, f * 1.001, 540 + rng.normal(0, 5)], [0.0, 0.0, 1.0]])
        dist.append([rng.uniform(-0.3, -0.15), rng.uniform(0.05, 0.2), rng.normal(0, 5e-4), rng.normal(0, 5e-4), -0.02])
        R.append(rot)
        t.append(-rot @ centre)
        rvec.append(cv2.Rodrigues(rot)[0][:, 0])
    return np.array(K), np.array(dist), np.array(R), np.array(t), np.array(rvec)


def test_project_points_matches_cv2():
    rng = np.random.default_rng(0)
    K, dist, R, t, rvec = _rig(rng, 5)
    points = rng.uniform(-0.8, 0.8, size=(200, 3))
    uv, depth = project_points(points, K, dist, R, t)
    assert uv.shape == (5, 200, 2) and depth.shape == (5, 200)
    assert uv.dtype == np.float64 and depth.dtype == np.float64
    for v in range(5):
        ref, _ = cv2.projectPoints(points, rvec[v], t[v], K[v], dist[v])
        np.testing.assert_allclose(uv[v], ref[:, 0], rtol=1e-9, atol=1e-9 * 1000)
        np.testing.assert_allclose(depth[v], (points @ R[v].T + t[v])[:, 2], rtol=1e-12)


def test_project_points_batch_dims_and_behind_camera():
    rng = np.random.default_rng(1)
    K, dist, R, t, _ = _rig(rng, 3)
    points = rng.uniform(-0.5, 0.5, size=(2, 4, 7, 3)).astype(np.float32)
    uv, depth = project_points(points, K, dist, R, t)
    assert uv.shape == (3, 2, 4, 7, 2) and depth.shape == (3, 2, 4, 7)
    uv_flat, _ = project_points(points.reshape(-1, 3), K, dist, R, t)
    np.testing.assert_array_equal(uv.reshape(3, -1, 2), uv_flat)
    # A point behind camera 0 (at its centre minus its viewing direction) gets NaN there, not elsewhere.
    centre0 = -R[0].T @ t[0]
    behind = (centre0 - 0.5 * R[0][2])[None]
    uv_b, depth_b = project_points(behind, K, dist, R, t)
    assert depth_b[0, 0] < 0 and np.all(np.isnan(uv_b[0, 0]))
    assert np.all(np.isfinite(uv_b[1:][depth_b[1:] > 0]))


def test_distort_broadcasts_and_zero_distortion_is_identity():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-0.6, 0.6, size=(4, 10, 2))
    np.testing.assert_array_equal(distort_normalized(xy, np.zeros(5)), xy)
    dist = rng.normal(0, 0.1, size=(4, 1, 5))
    out = distort_normalized(xy, dist)
    assert out.shape == (4, 10, 2)
    np.testing.assert_allclose(out[2], distort_normalized(xy[2], dist[2, 0]))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_undistort_inverts_distort(dtype):
    """Round trip over the whole HD image for Panoptic-like distortion (k1 down to -0.3)."""
    rng = np.random.default_rng(3)
    K, dist, _, _, _ = _rig(rng, 4)
    u, v = np.meshgrid(np.linspace(0, 1919, 25), np.linspace(0, 1079, 15))
    xy = np.stack([(u - 960) / 1500, (v - 540) / 1500], axis=-1).reshape(-1, 2)  # undistorted, up to the corners
    xy_d = distort_normalized(xy.astype(dtype), dist[:, None, :])  # (view, point, 2)
    assert xy_d.dtype == np.float64
    back = undistort_normalized(xy_d, dist[:, None, :], iterations=40)
    np.testing.assert_allclose(back, np.broadcast_to(xy.astype(dtype), back.shape), atol=1e-12)
    # The default 10 iterations are good to a thousandth of a pixel at f = 1600.
    back10 = undistort_normalized(xy_d, dist[:, None, :])
    assert np.max(np.abs(back10 - xy.astype(dtype))) * 1600 < 1e-3


@pytest.mark.parametrize("iterations", [5, 10, 20])
def test_undistort_pixels_matches_cv2(iterations):
    rng = np.random.default_rng(4)
    K, dist, _, _, _ = _rig(rng, 3)
    uv = rng.uniform([0, 0], [1920, 1080], size=(3, 6, 50, 2))
    xy = undistort_pixels(uv, K, dist, iterations)
    assert xy.shape == uv.shape and xy.dtype == np.float64
    criteria = (cv2.TERM_CRITERIA_COUNT, iterations, 0.0)
    for v in range(3):
        ref = cv2.undistortPoints(uv[v].reshape(-1, 1, 2), K[v], dist[v], criteria=criteria)
        np.testing.assert_allclose(xy[v].reshape(-1, 2), ref[:, 0], atol=1e-12)


def test_undistort_pixels_nan_stays_nan_without_warning():
    rng = np.random.default_rng(5)
    K, dist, _, _, _ = _rig(rng, 2)
    uv = np.full((2, 3, 2), np.nan)
    uv[0, 1] = [100.0, 200.0]
    uv[1, 2, 0] = np.inf
    with np.errstate(all="raise"):
        xy = undistort_pixels(uv, K, dist)
    assert np.all(np.isfinite(xy[0, 1])) and np.isnan(xy[0, 0]).all() and not np.isfinite(xy[1, 2]).all()


def test_projection_matrices_match_distortion_free_projection():
    rng = np.random.default_rng(6)
    K, _, R, t, _ = _rig(rng, 4)
    points = rng.uniform(-0.5, 0.5, size=(30, 3))
    P = projection_matrices(K, R, t)
    assert P.shape == (4, 3, 4) and P.dtype == np.float64
    hom = np.einsum("vij,nj->vni", P, np.concatenate([points, np.ones((30, 1))], axis=1))
    uv, _ = project_points(points, K, np.zeros((4, 5)), R, t)
    np.testing.assert_allclose(hom[..., :2] / hom[..., 2:], uv, rtol=1e-12)


def test_shape_errors_name_the_argument():
    K = np.tile(np.eye(3), (2, 1, 1))
    R = np.tile(np.eye(3), (2, 1, 1))
    t = np.zeros((2, 3))
    dist = np.zeros((2, 5))
    with pytest.raises(ValueError, match=r"K: expected shape \(view, 3, 3\), got \(3, 3\)"):
        project_points(np.zeros((1, 3)), np.eye(3), dist, R, t)
    with pytest.raises(ValueError, match=r"dist: expected shape \(view, 5\).*got \(2, 4\)"):
        project_points(np.zeros((1, 3)), K, np.zeros((2, 4)), R, t)
    with pytest.raises(ValueError, match=r"t: expected shape \(view, 3\).*got \(2, 3, 1\)"):
        projection_matrices(K, R, t[..., None])
    with pytest.raises(ValueError, match=r"points_world: expected shape \(\.\.\., point, 3\), got \(4, 2\)"):
        project_points(np.zeros((4, 2)), K, dist, R, t)
    with pytest.raises(ValueError, match=r"uv: expected shape \(view, \.\.\., 2\) with view = 2, got \(3, 5, 2\)"):
        undistort_pixels(np.zeros((3, 5, 2)), K, dist)
    with pytest.raises(ValueError, match=r"xy: expected shape \(\.\.\., 2\), got \(5, 3\)"):
        distort_normalized(np.zeros((5, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="R: camera arrays must be finite"):
        project_points(np.zeros((1, 3)), K, dist, np.full((2, 3, 3), np.nan), t)
