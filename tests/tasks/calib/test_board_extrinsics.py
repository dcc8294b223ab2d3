"""Camera poses from a board seen by several cameras at once (`tasks.calib.board_extrinsics`): a checkerboard
rendered into a simulated rig at moments each seen by two cameras, the poses forgotten and recovered in metres;
the corner order every camera agrees on; refined with a walking person; the errors for cameras that never see
the board with another one and for boards whose orientation is ambiguous."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.calibration import BoardConfig, BoardExtrinsicsConfig
from totalcapture.tasks.calib.board import detect_board
from totalcapture.tasks.calib.board_extrinsics import calibrate_from_board, refine_with_people
from totalcapture.tasks.calib.extrinsics import CalibrationError
from totalcapture.tasks.calib.geometry import centres, compare_rigs, rotation_angle_deg
from totalcapture.tasks.calib.synthetic import (
    board_pose,
    board_rig_scene,
    checkerboard_image,
    people_scene,
    render_board_view,
)
from totalcapture.tasks.calib.world import board_world_frame

CFG = BoardConfig(corners=(4, 7), square_mm=100)


@pytest.fixture(scope="module")
def rig():
    """4 cameras (960 x 540, 3.6-4.2 m from the volume's centre), a 4 x 7 checkerboard of 100 mm squares at 24
    moments, each seen by two cameras; the detected views per camera."""
    people = people_scene(n_views=4, n_frames=60, width=960, height=540, sigma_px=2.0, outlier_rate=0.03, seed=3)
    scene = board_rig_scene(people.cameras, 24, corners=(4, 7), square_m=0.1, seed=3)
    views = [{} for _ in range(4)]
    for v, m in zip(*np.nonzero(scene.visible)):
        d = detect_board(scene.images[v][m], CFG, oriented=True)
        if d.view is not None:
            views[v][f"{m:03d}"] = d.view
    return people, scene, views


def test_the_oriented_corners_are_the_same_physical_corners_in_every_camera(rig):
    _, scene, views = rig
    n = 0
    for v, per in enumerate(views):
        for k, view in per.items():
            err = np.linalg.norm(view.image_points - scene.corners_uv[v, int(k)], axis=1)
            assert err.max() < 1.5, (v, k, err.max())
            np.testing.assert_allclose(view.object_points, scene.object_points, atol=1e-6)
            n += 1
    assert n >= 40
    # the camera turned upside down (the image rotated by 180 degrees): the same corners, not the turned order
    v, k = 0, sorted(views[0])[0]
    img = scene.images[v][int(k)][::-1, ::-1]
    turned = detect_board(img, CFG, oriented=True).view
    h, w = img.shape
    expected = np.array([w - 1, h - 1]) - scene.corners_uv[v, int(k)]
    assert np.linalg.norm(turned.image_points - expected, axis=1).max() < 1.5


def test_poses_from_the_board_in_metres(rig):
    people, scene, views = rig
    c = people.cameras
    cal = calibrate_from_board(views, c.K, c.dist, c.size)
    cmp = compare_rigs(c.K, cal.R, cal.t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 0.3 and cmp.centre_mm.max() < 15.0, cmp
    assert abs(cmp.scale - 1.0) < 0.005 and cmp.centre_rigid_mm.max() < 15.0, cmp  # metric from the squares
    assert cal.rounds[-1]["median_view_rms_px"] < 0.4
    assert cal.used.sum() == sum(len(p) for p in views) - sum(cal.dropped.values())
    # no moment shows the board to every camera: the poses were chained over pairs
    assert max(len([v for v in range(4) if k in views[v]]) for k in cal.moments) < 4
    # the world: the board of the reference moment, on the floor
    m = int(cal.moments[cal.reference])
    R, t = board_world_frame(cal.Q[cal.reference], cal.d[cal.reference]).apply_to_cameras(cal.R, cal.t)
    Rt, tt = board_world_frame(scene.Q[m], scene.d[m]).apply_to_cameras(c.R, c.t)
    assert rotation_angle_deg(R, Rt).max() < 0.5
    assert 1000 * np.linalg.norm(centres(R, t) - centres(Rt, tt), axis=1).max() < 40.0


def test_board_world_frame_axes():
    # a board lying on a floor at y = 0 (y down), face up: its normal points down into the floor
    Q = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # board x = world x, board y = world -z, board z = world y
    d = np.array([0.3, 0.0, -0.2])
    sim = board_world_frame(Q, d)
    P = np.array([[0.0, 0, 0], [0.5, 0, 0], [0, 0.4, 0], [0.1, 0.2, 0]])  # board points
    np.testing.assert_allclose(sim.apply(P @ Q.T + d), P @ Q.T, atol=1e-12)  # the world of the board = the floor


def test_refined_with_the_people(rig):
    people, _, views = rig
    c = people.cameras
    cal = calibrate_from_board(views, c.K, c.dist, c.size)
    joint = refine_with_people(cal, people.detections, c.K, c.dist, c.size)
    before = compare_rigs(c.K, cal.R, cal.t, c.K, c.R, c.t)
    after = compare_rigs(c.K, joint.R, joint.t, c.K, c.R, c.t)
    assert after.rotation_deg.max() < 0.1 and after.centre_mm.max() < 5.0, after
    assert after.centre_mm.max() <= before.centre_mm.max()
    assert abs(after.scale - 1.0) < 0.003  # the board still sets the scale
    assert joint.board_weight > 1.0 and joint.board_median_px < 0.5
    assert np.isfinite(joint.points).any() and np.nanmedian(joint.residual_px) < 3.0


def test_a_camera_that_never_sees_the_board_with_another_one(rig):
    people, _, views = rig
    c = people.cameras
    lonely = [dict(p) for p in views]
    lonely[2] = {f"alone_{k}": view for k, view in views[2].items()}  # its moments match no other camera's
    n = len(views[2])
    with pytest.raises(
        CalibrationError,
        match=rf"camera cam2 sees the board in {n} views \({n} found\), none at the "
        "same moment as another camera",
    ):
        calibrate_from_board(lonely, c.K, c.dist, c.size, names=["cam0", "cam1", "cam2", "cam3"])


def test_too_few_cameras_and_a_split_rig(rig):
    people, _, views = rig
    c = people.cameras
    only = [views[0], {}, {}, {}]
    with pytest.raises(CalibrationError, match=r"board views from 1 camera\(s\) \(a\); .* at least two cameras"):
        calibrate_from_board(only, c.K, c.dist, c.size, names=list("abcd"))
    # keep only the moments of two camera pairs that share no camera: two groups
    cal = calibrate_from_board(views, c.K, c.dist, c.size)
    pairs = [(e.i, e.j) for e in cal.edges]
    groups = next((p, q) for p in pairs for q in pairs if not set(p) & set(q))
    split = [{} for _ in range(4)]
    for group in groups:
        for k in set(views[group[0]]) & set(views[group[1]]):
            for v in group:
                split[v][k] = views[v][k]
    with pytest.raises(CalibrationError, match=r"the board views split the cameras into \{.+\}; \{.+\}"):
        calibrate_from_board(split, c.K, c.dist, c.size, names=list("abcd"))
    with pytest.raises(CalibrationError, match=r"world moment 'nope': not among the moments"):
        calibrate_from_board(views, c.K, c.dist, c.size, BoardExtrinsicsConfig(world_moment="nope"))


def test_a_board_whose_turn_looks_the_same_is_refused_for_poses():
    cfg = BoardConfig(corners=(5, 7), square_mm=60)  # 6 x 8 squares: turned by 180 degrees it looks the same
    rng = np.random.default_rng(0)
    K = np.array([[610.0, 0, 480], [0, 610.0, 270], [0, 0, 1]])
    tex = checkerboard_image(5, 7, square_px=60, margin_px=60)
    mid = ((tex.shape[1] / 2 - 119.5) * 0.001, (tex.shape[0] / 2 - 119.5) * 0.001)
    img = render_board_view(
        tex, 0.001, (119.5, 119.5), K, np.zeros(5), *board_pose(rng, (0.9, 1.2), 20, mid), (960, 540), rng, blur_px=0.6
    )
    assert detect_board(img, cfg).view is not None  # fine for the intrinsics
    det = detect_board(img, cfg, oriented=True)
    assert det.view is None and det.reason.startswith("ambiguous orientation")


def test_poses_from_a_charuco_board():
    # 1920 x 1080: the markers of 100 mm squares must be large enough in the image to be read at 4 m
    people = people_scene(n_views=4, n_frames=20, seed=3)
    c = people.cameras
    scene = board_rig_scene(c, 16, corners=(5, 7), square_m=0.1, seed=3, kind="charuco")
    cfg = BoardConfig(kind="charuco", corners=(5, 7), square_mm=100)
    views = [{} for _ in range(4)]
    for v, m in zip(*np.nonzero(scene.visible)):
        d = detect_board(scene.images[v][m], cfg, oriented=True)
        if d.view is not None:
            views[v][f"{m:03d}"] = d.view
            # the corners are known by their markers: each matches its true projection
            idx = np.argmin(np.linalg.norm(scene.object_points[None] - d.view.object_points[:, None], axis=2), 1)
            assert np.linalg.norm(d.view.image_points - scene.corners_uv[v, m][idx], axis=1).max() < 1.5
    cal = calibrate_from_board(views, c.K, c.dist, c.size)
    cmp = compare_rigs(c.K, cal.R, cal.t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 0.3 and cmp.centre_mm.max() < 15.0 and abs(cmp.scale - 1) < 0.005, cmp
