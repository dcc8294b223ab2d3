"""Triangulation defaults for real rigs: gates scale with the image diagonal, adapt to the detector noise per
group and camera, and a 2-view point needs a minimum triangulation angle."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.tasks.capture.triangulation import triangulate

_spec = importlib.util.spec_from_file_location("_tri", Path(__file__).with_name("test_triangulation.py"))
_tri = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tri)


def _scene(seed, n_view=4, n_frame=20, n_kp=25, size=(1920, 1080)):
    rng = np.random.default_rng(seed)
    K, dist, R, t, _ = _tri._rig(rng, n_view, distortion=False)
    K[:, 0, 2], K[:, 1, 2] = size[0] / 2, size[1] / 2
    cams = CameraArrays(K, dist, R, t, np.tile(size, (n_view, 1)))
    pts = rng.uniform(-0.5, 0.5, (n_frame, n_kp, 3))
    return rng, cams, pts, _tri._detect(pts, K, dist, R, t)


def test_portrait_camera_gets_the_landscape_gate():
    rng, cams, pts, det = _scene(0, size=(1088, 1920))
    det[..., :2] += rng.normal(0, 4.0, det[..., :2].shape)  # 4 px noise: inside a 12 px gate, outside 6.8 px
    cfg = TriangulateConfig(adaptive_gate=False)
    res = triangulate(det, cams, np.zeros(25, np.int8), cfg)
    assert res.inlier_views.mean() > 3.9  # the width-scaled gate (6.8 px) would drop ~1 view in 6


def test_adaptive_gate_keeps_noisy_cameras_and_rejects_gross_outliers():
    rng, cams, pts, det = _scene(1)
    det[..., :2] += rng.normal(0, 1.0, det[..., :2].shape)
    det[:, 2:, :, :2] += rng.normal(0, 15.0, det[:, 2:, :, :2].shape)  # two cameras 15 px off
    swap = rng.random(det.shape[:3]) < 0.03  # 3 % gross outliers (300 px)
    det[..., 0] += np.where(swap, 300.0, 0.0)
    groups = np.zeros(25, np.int8)
    fixed = triangulate(det, cams, groups, TriangulateConfig(adaptive_gate=False))
    adaptive = triangulate(det, cams, groups, TriangulateConfig())
    assert adaptive.inlier_views.mean() > fixed.inlier_views.mean() + 0.5
    assert (adaptive.inlier_mask & swap).sum() <= 0.1 * swap.sum()  # gross outliers stay out (but 2-view ties)
    err = np.linalg.norm(adaptive.xyz - pts, axis=-1)
    assert np.isfinite(err).mean() > 0.99 and np.nanmedian(err) < 0.03


def test_adaptive_gate_changes_nothing_at_low_noise():
    rng, cams, pts, det = _scene(2, n_view=8)
    det[..., :2] += rng.normal(0, 1.0, det[..., :2].shape)
    a = triangulate(det, cams, np.zeros(25, np.int8), TriangulateConfig())
    b = triangulate(det, cams, np.zeros(25, np.int8), TriangulateConfig(adaptive_gate=False))
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    np.testing.assert_allclose(a.xyz, b.xyz)


def test_two_view_points_need_a_triangulation_angle():
    rng, cams, pts, det = _scene(3, n_view=2, n_frame=2, n_kp=3)
    centres = cams.centres_world
    a, b = pts[0, 0] - centres[0], pts[0, 0] - centres[1]
    angle = np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
    ok = triangulate(det, cams, np.zeros(3, np.int8), TriangulateConfig(min_angle_deg=angle - 1))
    narrow = triangulate(det, cams, np.zeros(3, np.int8), TriangulateConfig(min_angle_deg=angle + 1))
    assert np.isfinite(ok.xyz[0, 0]).all() and ok.inlier_views[0, 0] == 2
    assert np.isnan(narrow.xyz[0, 0]).all() and narrow.inlier_views[0, 0] == 0 and not narrow.inlier_mask[0, :, 0].any()
