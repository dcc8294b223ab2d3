"""Simulated OpenPose detections: noise level, confidences, outliers, image bounds, occlusion."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.geometry.mesh import raycasting_scene
from totalcapture.tasks.sim.detections import occlusion, simulate_detections
from totalcapture.tasks.sim.render import dome_cameras

W, H = 960, 540


def _cams(n=8, seed=0):
    return dome_cameras(n, 0, W, H, np.random.default_rng(seed))[0]


def _keypoints(rng):
    """137 keypoints in a 0.8 m box around the dome centre (y down)."""
    return np.array([0.0, -0.95, 0.0]) + rng.uniform(-0.4, 0.4, (len(TOTAL_137), 3))


def _far_scene():
    m = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.1)  # far away: occludes nothing
    return raycasting_scene(np.asarray(m.vertices) + [20.0, 0.0, 20.0], np.asarray(m.triangles))


def _run(config, seed=0, scene=None, kp=None, n=8):
    cams = _cams(n)
    kp = _keypoints(np.random.default_rng(1)) if kp is None else kp
    scene = _far_scene() if scene is None else scene
    det = simulate_detections(kp, scene, cams, config, np.random.default_rng(seed))
    return det, cams


def test_noise_level_scales_with_width_and_noise_scale():
    cfg = SimulationConfig(outlier_rate=0.0)
    stds = []
    for scale in (1.0, 2.0):
        errs = []
        for seed in range(6):
            det, _ = _run(cfg.model_copy(update={"noise_scale": scale}), seed=seed)
            ok = det.keypoints[..., 2] > 0
            body = TOTAL_137.group[None, :].repeat(ok.shape[0], 0) == 0
            errs.append((det.keypoints[..., :2] - det.uv)[ok & body])
        stds.append(np.concatenate(errs).std())
    sigma = 2.0 * W / 1920.0  # 1 px at 960 px
    assert abs(stds[0] - sigma) < 0.15 * sigma
    assert abs(stds[1] - 2 * sigma) < 0.15 * 2 * sigma


def test_confidences_fall_with_noise_and_missing_outside_image():
    det, _ = _run(SimulationConfig(outlier_rate=0.0))
    c = det.keypoints[..., 2]
    reported = c > 0
    assert np.all((c[reported] > 0) & (c[reported] <= 1.0))
    assert np.all(np.isnan(det.keypoints[~reported][:, :2]))
    err = np.linalg.norm(det.keypoints[..., :2] - det.uv, axis=-1)[reported]
    assert np.corrcoef(err, c[reported])[0, 1] < -0.3
    xy = det.keypoints[reported][:, :2]
    assert np.all((xy >= 0) & (xy <= [W - 1, H - 1]))
    # a keypoint far outside every view is missing everywhere
    kp = _keypoints(np.random.default_rng(1))
    kp[0] = [0.0, -30.0, 0.0]
    det2, _ = _run(SimulationConfig(), kp=kp)
    assert np.all(det2.keypoints[:, 0, 2] == 0)


def test_outlier_rate_and_swaps():
    cfg = SimulationConfig(outlier_rate=0.2, swap_fraction=0.5)
    det, _ = _run(cfg, n=16)
    rate = det.outlier.sum() / (det.keypoints[..., 2] > 0).sum()
    assert 0.15 < rate < 0.25
    err = np.linalg.norm(det.keypoints[..., :2] - det.uv, axis=-1)
    assert np.nanmedian(err[det.outlier]) > 10 * np.nanmedian(err[~det.outlier & (det.keypoints[..., 2] > 0)])
    mirror = TOTAL_137.mirror
    at_mirror = np.linalg.norm(det.keypoints[..., :2] - det.uv[:, mirror], axis=-1) < 5.0
    assert np.sum(at_mirror & det.outlier & (mirror != np.arange(len(mirror)))[None]) > 0


def test_same_rng_same_detections():
    a, _ = _run(SimulationConfig(), seed=3)
    b, _ = _run(SimulationConfig(), seed=3)
    c, _ = _run(SimulationConfig(), seed=4)
    assert np.array_equal(a.keypoints, b.keypoints, equal_nan=True)
    assert not np.array_equal(a.keypoints, c.keypoints, equal_nan=True)


def test_keypoint_behind_torso_is_not_confidently_visible():
    cams = _cams(8)
    centres = cams.centres_world
    torso = o3d.geometry.TriangleMesh.create_sphere(radius=0.2, resolution=30)
    tv, tf = np.asarray(torso.vertices) + [0.0, -1.0, 0.0], np.asarray(torso.triangles)
    scene = raycasting_scene(tv, tf)
    kp = np.tile([0.0, -1.0, 0.0], (len(TOTAL_137), 1)).astype(float)
    # keypoint 4 (RWrist) 0.3 m behind the torso centre as seen from view 0; keypoint 7 (LWrist) in front of it
    d0 = (np.array([0.0, -1.0, 0.0]) - centres[0]) / np.linalg.norm(np.array([0.0, -1.0, 0.0]) - centres[0])
    kp[4] = [0.0, -1.0, 0.0] + 0.3 * d0
    kp[7] = [0.0, -1.0, 0.0] - 0.3 * d0
    occl = occlusion(scene, kp, centres, margin_m=0.015)
    assert occl[0, 4] and not occl[0, 7]
    for seed in range(20):
        det = simulate_detections(kp, scene, cams, SimulationConfig(), np.random.default_rng(seed))
        assert det.occluded[0, 4] and not det.visible[0, 4]
        assert det.keypoints[0, 4, 2] <= 0.3
        assert det.visible[0, 7]
    # keypoints on/inside the surface (joint centres) are not self-occluded
    kp2 = kp.copy()
    kp2[1] = [0.0, -1.0, 0.0]  # centre of the sphere, 0.2 m below its surface
    assert not occlusion(scene, kp2, centres, 0.015)[:, 1].any()
