"""Camera poses from people (`tasks.calib.extrinsics`, `tasks.calib.world`): known answers on the simulator's
figure walking through a 4-camera rig, with noisy detections (2 px, 3 % gross outliers), and the bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.calibration import ExtrinsicsConfig, WorldConfig
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.calib.extrinsics import CalibrationError, PairEdge, calibrate_from_people, spanning_tree
from totalcapture.tasks.calib.geometry import compare_rigs, triangulation_reprojection, umeyama
from totalcapture.tasks.calib.synthetic import EYE_HEIGHT_M, people_scene
from totalcapture.tasks.calib.world import world_frame

HEIGHT_M = EYE_HEIGHT_M / WorldConfig().eye_height_ratio


@pytest.fixture(scope="module")
def solved():
    scene = people_scene(n_views=4, n_frames=100, sigma_px=2.0, outlier_rate=0.03, seed=11)
    c = scene.cameras
    res = calibrate_from_people(scene.detections, c.K, c.dist, c.size)
    return scene, res


def _in_world(res, height):
    wf = world_frame(res.points, res.R, res.t, WorldConfig(person_height_m=height))
    R, t = wf.similarity.apply_to_cameras(res.R, res.t)
    return wf, R, t


@pytest.mark.parametrize("height", [HEIGHT_M, None], ids=["height", "bone_prior"])
def test_recovers_the_rig_within_the_targets(solved, height):
    scene, res = solved
    c = scene.cameras
    wf, R, t = _in_world(res, height)
    cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 1.0, cmp
    assert cmp.centre_mm.max() < 50.0, cmp
    # the world frame: y down along the true vertical (a rigid alignment turns about y only), metres
    rigid = umeyama(-np.einsum("vba,vb->va", R, t), -np.einsum("vba,vb->va", c.R, c.t), with_scale=False)
    assert np.degrees(np.arccos(np.clip(rigid.rotation[1, 1], -1, 1))) < 1.0
    assert abs(cmp.scale - 1.0) < (0.02 if height else 0.06), (wf.scale_source, cmp.scale)
    assert wf.scale_source == ("person_height" if height else "bone_prior")
    assert wf.floor_from == "foot_plane"
    # the floor at y = 0: the lowest foot keypoint of each frame 2 cm above it (y down), as in the scene
    X = wf.similarity.apply(res.points)
    lowest = np.nanmax(X[:, [11, 14, 19, 20, 21, 22, 23, 24], 1], axis=1)
    truth = np.nanmax(scene.keypoints[res.frames][:, [11, 14, 19, 20, 21, 22, 23, 24], 1], axis=1)
    assert abs(np.median(lowest) - np.median(truth)) < 0.01


def test_reprojection_is_as_good_as_the_true_calibrations(solved):
    scene, res = solved
    c = scene.cameras
    _, R, t = _in_world(res, HEIGHT_M)
    est = CameraArrays(c.K, c.dist, R, t, c.size)
    err_true, _ = triangulation_reprojection(scene.detections, c)
    err_est, per_view = triangulation_reprojection(scene.detections, est)
    assert err_est <= 1.2 * err_true, (err_est, err_true)
    assert per_view.shape == (4,) and np.all(np.isfinite(per_view))


def test_outliers_are_dropped_and_rounds_reported(solved):
    scene, res = solved
    assert len(res.rounds) == ExtrinsicsConfig().rounds
    assert res.rounds[-1]["median_px"] < 3.0
    used = res.used.sum()
    seen = (scene.detections[res.frames][:, :, :25, 2] >= 0.4).sum()
    assert 0.85 * seen < used < seen  # most detections kept, the gross outliers not
    assert np.nanmedian(res.residual_px) < 3.0
    assert set(res.seconds) >= {"pairs", "chain", "bundle", "total"}


def test_too_few_frames():
    scene = people_scene(n_views=3, n_frames=12, seed=2)
    c = scene.cameras
    with pytest.raises(CalibrationError, match="only 12 frames .* at least 20"):
        calibrate_from_people(scene.detections, c.K, c.dist, c.size)


def test_a_person_who_never_moves():
    scene = people_scene(n_views=3, n_frames=40, seed=3, outlier_rate=0.0)
    det = np.repeat(scene.detections[:1], 40, axis=0)  # the same pose every frame (no noise either)
    c = scene.cameras
    with pytest.raises(CalibrationError, match="degenerate motion"):
        calibrate_from_people(det, c.K, c.dist, c.size)


def test_cameras_with_no_overlap_are_named():
    scene = people_scene(n_views=4, n_frames=60, seed=4)
    det = scene.detections.copy()
    det[:30, 2:] = (np.nan, np.nan, 0.0)  # cameras 2, 3 see the person only in the second half,
    det[30:, :2] = (np.nan, np.nan, 0.0)  # cameras 0, 1 only in the first
    c = scene.cameras
    with pytest.raises(CalibrationError, match=r"no overlap: .*\{A, B\}; \{C, D\}"):
        calibrate_from_people(det, c.K, c.dist, c.size, names=["A", "B", "C", "D"])


def test_spanning_tree_keeps_the_strongest_edges():
    e = lambda i, j, w: PairEdge(i, j, w, w, np.eye(3), np.zeros(3))  # noqa: E731
    tree, comps = spanning_tree(4, [e(0, 1, 10), e(1, 2, 5), e(0, 2, 7), e(2, 3, 1)])
    assert [(t.i, t.j) for t in tree] == [(0, 1), (0, 2), (2, 3)]
    assert comps == [[0, 1, 2, 3]]
    _, comps = spanning_tree(4, [e(0, 1, 10)])
    assert comps == [[0, 1], [2], [3]]


def test_the_built_in_detectors_error_model_stays_within_the_targets():
    """Heavy-tailed, limb- and time-correlated errors with left/right swaps (`tasks.sim.detector_noise`)."""
    scene = people_scene(n_views=4, n_frames=100, seed=1, detector_like=True)
    c = scene.cameras
    res = calibrate_from_people(scene.detections, c.K, c.dist, c.size)
    _, R, t = _in_world(res, HEIGHT_M)
    cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 1.0 and cmp.centre_mm.max() < 50.0, cmp
    err_true, _ = triangulation_reprojection(scene.detections, c)
    err_est, _ = triangulation_reprojection(scene.detections, CameraArrays(c.K, c.dist, R, t, c.size))
    assert err_est <= 1.2 * err_true
