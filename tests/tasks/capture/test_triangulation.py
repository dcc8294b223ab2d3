"""Robust triangulation: exactness, noise-consistent accuracy, outlier rejection, groups, missing data, contract."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import totalcapture.tasks.capture.triangulation as triangulation_module
from rig_toys import cams as _cams
from rig_toys import detect as _detect
from rig_toys import rig as _rig
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.tasks.capture.triangulation import Triangulation, triangulate
from totalcapture.tasks.geometry.camera import projection_matrices


def _body(n_kp: int) -> np.ndarray:
    return np.zeros(n_kp, dtype=np.int8)


def test_two_views_noiseless_match_cv2_triangulate_points():
    rng = np.random.default_rng(10)
    K, dist, R, t, width = _rig(rng, 2, distortion=False)
    points = rng.uniform(-0.7, 0.7, size=(3, 40, 3))
    det = _detect(points, K, dist, R, t)
    res = triangulate(det, _cams(K, dist, R, t, width), _body(40), TriangulateConfig())
    P = projection_matrices(K, R, t)
    uv = det[..., :2].reshape(3, 2, -1, 2)  # (frame, view, keypoint, 2)
    ref_h = cv2.triangulatePoints(P[0], P[1], uv[:, 0].reshape(-1, 2).T, uv[:, 1].reshape(-1, 2).T)
    ref = (ref_h[:3] / ref_h[3]).T.reshape(3, 40, 3)
    np.testing.assert_allclose(res.xyz, ref, rtol=1e-6, atol=1e-6 * 0.7)
    np.testing.assert_allclose(res.xyz, points, atol=1e-9)
    assert np.all(res.inlier_views == 2) and np.all(res.inlier_mask)
    assert np.all(res.reprojection_error < 1e-6)


def test_noisy_outlier_views_error_consistent_with_noise():
    """Points seen by 8-31 of 31 cameras, sigma = 1 px noise, 30% outlier views (30-300 px off).

    Bound: a view at distance d with focal f constrains the point in the two directions orthogonal to its ray,
    with standard deviation sigma * d / f each. Fisher information of n views is
    sum_v (f / (sigma d))^2 (I - r_v r_v^T); for rays spread over the sphere E[I - r r^T] = 2/3 I, so per axis
    sigma_3D = sigma * d / (f * sqrt(2 n / 3)) and the RMS 3D error is
    sqrt(3) sigma_3D = (3 / sqrt(2)) * sigma * d / (f * sqrt(n)), with n the number of (true) inlier views.
    Here (sigma = 1, d ~ 3 m, f ~ 1500, n ~ 6-22) that is about 1-2 mm. The maximum-likelihood estimate
    reaches this bound at small noise; the confidence weights (0.5-1, not matched to the noise) lose a few
    percent. We assert the RMS error over all points is below 1.5 times the bound averaged over the points,
    and that >= 95% of outlier detections are rejected and >= 95% of good ones kept.
    """
    rng = np.random.default_rng(11)
    n_view, n_frame, n_kp, sigma = 31, 4, 100, 1.0
    K, dist, R, t, width = _rig(rng, n_view)
    points = rng.uniform(-0.6, 0.6, size=(n_frame, n_kp, 3))
    det = _detect(points, K, dist, R, t)
    seen = np.zeros((n_frame, n_view, n_kp), dtype=bool)
    n_seen = rng.integers(8, n_view + 1, size=(n_frame, n_kp))
    for f in range(n_frame):  # test-data construction only
        for j in range(n_kp):
            seen[f, rng.choice(n_view, n_seen[f, j], replace=False), j] = True
    outlier = seen & (rng.random(seen.shape) < 0.3)
    det[..., :2] += rng.normal(0, sigma, det[..., :2].shape)
    angle = rng.uniform(0, 2 * np.pi, outlier.sum())
    det[outlier, :2] += rng.uniform(30, 300, outlier.sum())[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    det[..., 2] = np.where(outlier, rng.uniform(0.3, 0.9, seen.shape), rng.uniform(0.5, 1.0, seen.shape))
    det[~seen] = 0.0

    res = triangulate(det, _cams(K, dist, R, t, width), _body(n_kp), TriangulateConfig())

    good = seen & ~outlier
    n_good = good.sum(axis=1)  # (frame, keypoint)
    d = np.linalg.norm(points[:, None] - (-np.einsum("vji,vj->vi", R, t))[None, :, None], axis=-1)  # (f, v, j)
    d_mean = (np.where(good, d, 0).sum(axis=1)) / n_good
    f_mean = K[:, 0, 0].mean()
    bound_ms = ((3 / np.sqrt(2)) * sigma * d_mean / (f_mean * np.sqrt(n_good))) ** 2  # (frame, keypoint)
    err2 = np.sum((res.xyz - points) ** 2, axis=-1)
    assert np.all(np.isfinite(err2))
    rms, rms_bound = np.sqrt(err2.mean()), np.sqrt(bound_ms.mean())
    assert rms < 1.5 * rms_bound, f"RMS 3D error {rms * 1e3:.3f} mm vs bound {rms_bound * 1e3:.3f} mm"
    rejected = 1.0 - (res.inlier_mask & outlier).sum() / outlier.sum()
    kept = (res.inlier_mask & good).sum() / good.sum()
    assert rejected >= 0.95 and kept >= 0.95, (rejected, kept)
    # Reported statistics are consistent with the data.
    np.testing.assert_array_equal(res.inlier_views, res.inlier_mask.sum(axis=1))
    assert np.all(res.reprojection_error < 12.0) and np.median(res.reprojection_error) < 2.5 * sigma
    assert np.all((res.confidence >= 0.5) & (res.confidence <= 1.0))


def test_groups_minimum_views():
    rng = np.random.default_rng(12)
    K, dist, R, t, width = _rig(rng, 6)
    points = rng.uniform(-0.5, 0.5, size=(2, 6, 3))
    det = _detect(points, K, dist, R, t)
    group = np.array([0, 0, 1, 1, 2, 2], dtype=np.int8)
    det[:, 3:, :] = 0.0  # every keypoint seen by 3 views only
    det[:, 2, 0] = np.nan  # keypoint 0: 2 views
    cfg = TriangulateConfig(min_views_body=2, min_views_hand=3, min_views_face=4)
    res = triangulate(det, _cams(K, dist, R, t, width), group, cfg)
    supported = np.array([True, True, True, True, False, False])
    for f in range(2):
        np.testing.assert_array_equal(np.isfinite(res.xyz[f]).all(axis=1), supported)
        np.testing.assert_array_equal(res.inlier_views[f], [2, 3, 3, 3, 0, 0])
    np.testing.assert_allclose(res.xyz[:, supported], points[:, supported], atol=1e-6)
    assert np.all(res.confidence[:, ~supported] == 0) and np.all(res.confidence[:, supported] == 1)
    assert np.all(np.isnan(res.reprojection_error[:, ~supported]))
    assert not res.inlier_mask[:, :, ~supported].any()


def test_nan_inf_and_low_confidence_detections_are_ignored():
    rng = np.random.default_rng(13)
    K, dist, R, t, width = _rig(rng, 8)
    points = rng.uniform(-0.5, 0.5, size=(3, 10, 3))
    det = _detect(points, K, dist, R, t)
    det[..., :2] += rng.normal(0, 0.5, det[..., :2].shape)
    det[..., 2] = rng.uniform(0.3, 1.0, det.shape[:-1])
    bad = det.copy()
    bad[0, 0, :, 0] = np.nan
    bad[0, 1, :, 1] = np.inf
    bad[1, 2, :, 2] = np.nan
    bad[1, 3, :, 2] = -np.inf
    bad[2, 4, :, :2] = 1e300  # finite but absurd: undistortion overflows
    bad[2, 5, :, 2] = 0.05  # below min_confidence
    bad[2, 5, :, :2] = 5.0  # ... and wrong
    dropped = det.copy()
    dropped[0, :2, :, 2] = 0
    dropped[1, 2:4, :, 2] = 0
    dropped[2, 4:6, :, 2] = 0
    cfg = TriangulateConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = triangulate(bad, _cams(K, dist, R, t, width), _body(10), cfg)
    ref = triangulate(dropped, _cams(K, dist, R, t, width), _body(10), cfg)
    np.testing.assert_allclose(res.xyz, ref.xyz, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.inlier_mask, ref.inlier_mask)
    assert not res.inlier_mask[0, :2].any() and not res.inlier_mask[2, 4:6].any()
    np.testing.assert_allclose(res.xyz, points, atol=5e-3)


def test_all_missing_frames_give_nan_without_warnings():
    rng = np.random.default_rng(14)
    K, dist, R, t, width = _rig(rng, 5)
    det = np.full((4, 5, 137, 3), np.nan)
    det[1] = 0.0
    det[2, :, :, 2] = 1.0  # confident but NaN positions
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = triangulate(det, _cams(K, dist, R, t, width), _body(137), TriangulateConfig())
    assert np.isnan(res.xyz).all() and np.isnan(res.reprojection_error).all()
    assert not res.confidence.any() and not res.inlier_views.any() and not res.inlier_mask.any()


def test_output_contract_and_blocking(monkeypatch):
    """dtypes and shapes; results independent of how frames are split into blocks."""
    rng = np.random.default_rng(15)
    K, dist, R, t, width = _rig(rng, 7)
    n_frame, n_kp = 5, 9
    points = rng.uniform(-0.5, 0.5, size=(n_frame, n_kp, 3))
    det = _detect(points, K, dist, R, t).astype(np.float32)
    det[..., :2] += rng.normal(0, 1.0, det[..., :2].shape).astype(np.float32)
    det[:, 0, :, :2] += 80.0  # one outlier view
    group = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2], dtype=np.int8)
    res = triangulate(det, _cams(K, dist, R, t, width), group, TriangulateConfig())
    assert isinstance(res, Triangulation)
    for name, shape, dtype in [
        ("xyz", (n_frame, n_kp, 3), np.float64),
        ("confidence", (n_frame, n_kp), np.float32),
        ("inlier_views", (n_frame, n_kp), np.int16),
        ("reprojection_error", (n_frame, n_kp), np.float32),
        ("inlier_mask", (n_frame, 7, n_kp), np.bool_),
    ]:
        value = getattr(res, name)
        assert value.shape == shape and value.dtype == dtype, (name, value.shape, value.dtype)
    assert not res.inlier_mask[:, 0].any() and res.inlier_mask[:, 1:].all()
    monkeypatch.setattr(triangulation_module, "_BLOCK_ELEMENTS", 1)  # one frame per block
    res_blocks = triangulate(det, _cams(K, dist, R, t, width), group, TriangulateConfig())
    for name in ("xyz", "confidence", "inlier_views", "reprojection_error", "inlier_mask"):
        np.testing.assert_array_equal(getattr(res_blocks, name), getattr(res, name))
    empty = triangulate(det[:0], _cams(K, dist, R, t, width), group, TriangulateConfig())
    assert empty.xyz.shape == (0, n_kp, 3) and empty.inlier_mask.shape == (0, 7, n_kp)


def test_input_errors_name_the_argument():
    rng = np.random.default_rng(16)
    K, dist, R, t, width = _rig(rng, 3)
    det = np.zeros((2, 3, 4, 3))
    group = _body(4)
    cfg = TriangulateConfig()
    with pytest.raises(ValueError, match=r"detections: expected shape \(frame, view, keypoint, 3\) with view = 3"):
        triangulate(np.zeros((2, 4, 4, 3)), _cams(K, dist, R, t, width), group, cfg)
    with pytest.raises(ValueError, match=r"size: expected \(view, 2\) = \(3, 2\) positive pixel sizes"):
        triangulate(det, _cams(K, dist, R, t, width[:2]), group, cfg)
    with pytest.raises(ValueError, match=r"keypoint_group: expected shape \(keypoint,\) = \(4,\), got \(5,\)"):
        triangulate(det, _cams(K, dist, R, t, width), _body(5), cfg)
    with pytest.raises(ValueError, match=r"keypoint_group: values must be 0 \(body\).*got \[7\]"):
        triangulate(det, _cams(K, dist, R, t, width), np.array([0, 1, 2, 7], dtype=np.int8), cfg)
    with pytest.raises(ValueError, match=r"R: expected shape \(view, 3, 3\)"):
        triangulate(det, _cams(K, dist, R[:2], t, width), group, cfg)
    with pytest.raises(TypeError, match="config: expected TriangulateConfig"):
        triangulate(det, _cams(K, dist, R, t, width), group, {"min_confidence": 0.1})
    with pytest.raises(TypeError, match="cameras: expected CameraArrays, got tuple"):
        triangulate(det, (K, dist, R, t), group, cfg)


def test_a_face_or_hand_far_from_its_body_anchor_is_dropped(caplog):
    """`detached_parts` / the stage's `drop_detached`: a face whose keypoints' centre lies 0.77 m from the nose (the
    views agreed on a face that is not this person's: measured on a 1080p render through the built-in detector) is
    dropped with a warning; one 8 cm from it, a hand at its wrist, a part with a missing anchor or without keypoints
    are kept."""
    import logging

    from totalcapture.pipeline.stages.triangulate import drop_detached
    from totalcapture.schemas.config import TriangulateConfig
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.triangulation import detached_parts

    names = list(TOTAL_137.names)
    sl = TOTAL_137.slices
    rng = np.random.default_rng(0)
    xyz = np.full((4, len(names), 3), np.nan)
    for p in range(4):
        xyz[p, sl["body25"]] = rng.normal(0, 0.3, (25, 3)) + [0, 1.0, 0]
        nose, lw, rw = (xyz[p, names.index(f"body25.{n}")] for n in ("Nose", "LWrist", "RWrist"))
        xyz[p, sl["face70"]] = nose + [0, 0, -0.08] + rng.normal(0, 0.05, (70, 3))
        for face_kp, head_kp in (("NoseBridge3", "Nose"), ("RPupil", "REye"), ("LPupil", "LEye")):
            xyz[p, names.index(f"face70.{face_kp}")] = xyz[p, names.index(f"body25.{head_kp}")] + 0.01
        xyz[p, sl["hand_left"]] = lw + rng.normal(0, 0.04, (21, 3))
        xyz[p, sl["hand_right"]] = rw + rng.normal(0, 0.04, (21, 3))
    xyz[1, sl["face70"]] += [0.77, 0, 0]  # a face that is not this person's
    xyz[1, sl["hand_right"]] = xyz[1, names.index("body25.LWrist")]  # the right hand at the left wrist: 0.3+ m
    xyz[2, names.index("body25.Nose")] = np.nan  # no anchor: kept
    xyz[3, sl["face70"]] = np.nan  # no face: nothing to drop
    limits = {"face70": 0.3, "hand_left": 0.3, "hand_right": 0.3}
    far = detached_parts(xyz, names, limits)
    right_gap = np.linalg.norm(xyz[1, names.index("body25.LWrist")] - xyz[1, names.index("body25.RWrist")])
    assert far.tolist() == [[False] * 3, [True, False, right_gap > 0.3], [False] * 3, [False] * 3]
    xyzc = np.concatenate([xyz, np.ones(xyz.shape[:2] + (1,))], axis=-1)
    views = np.full(xyz.shape[:2], 5)
    error = np.ones(xyz.shape[:2])
    caplog.set_level(logging.WARNING)
    drop_detached(xyzc, views, error, TriangulateConfig(), frame=3)
    face = sl["face70"]
    assert np.isnan(xyzc[1, face, :3]).all() and (xyzc[1, face, 3] == 0).all() and (views[1, face] == 0).all()
    assert np.isfinite(xyzc[0, face, :3]).all() and np.isfinite(xyzc[1, sl["hand_left"], :3]).all()
    assert "frame 3 person 1: the face70 lies more than 0.30 m from the body's Nose; dropped" in caplog.text


def _ring_cameras(angles_deg, radius=3.0):
    """Cameras on a horizontal circle (z up) at `angles_deg` around the origin, looking at it, HD, no distortion."""
    K, R, t = [], [], []
    for a in np.deg2rad(angles_deg):
        centre = radius * np.array([np.cos(a), np.sin(a), 0.0])
        z = -centre / radius
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        K.append([[1500.0, 0.0, 960.0], [0.0, 1500.0, 540.0], [0.0, 0.0, 1.0]])
        R.append(rot)
        t.append(-rot @ centre)
    n = len(angles_deg)
    return np.array(K), np.zeros((n, 5)), np.array(R), np.array(t), np.full(n, 1920.0)


def test_a_face_is_triangulated_from_the_views_that_see_its_front():
    """`face_view_angles` / `retriangulate_face_from_front`: a head at the origin facing +x, 8 cameras around it.
    The angles are the cameras' azimuths (known answer). The three cameras within 30 degrees of the face's front see
    it where it is; the five at the sides and the back agree on a face 0.25 m behind and aside (a face detector's answer on the
    back of a head, as on the 1080p renders through the built-in detector), so without the gate the most-inlier
    hypothesis is the wrong face; with it (45 degrees) the face is exact and the body untouched. Side views that
    agree with the front ones stay; a keypoint the front views put 0.5 m off the nose keeps every view's point. With
    two front views 10 degrees apart or one front view left (too few without the others) and for a head without
    ears every view stays."""
    from totalcapture.schemas.keypoints import GROUP_FACE, TOTAL_137
    from totalcapture.tasks.capture.triangulation import face_view_angles, retriangulate_face_from_front

    names = list(TOTAL_137.names)
    group = TOTAL_137.group
    azimuths = [0, 30, -30, 90, -90, 135, 180, -135]
    K, dist, R, t, width = _ring_cameras(azimuths)
    cameras = _cams(K, dist, R, t, width)
    rng = np.random.default_rng(4)
    truth = rng.uniform(-0.5, 0.5, (1, len(names), 3)) + [0.0, 0.0, 0.0]
    truth[0, names.index("body25.Nose")] = 0.0
    truth[0, names.index("body25.LEar")] = [-0.1, 0.07, 0.0]
    truth[0, names.index("body25.REar")] = [-0.1, -0.07, 0.0]
    face = group == GROUP_FACE
    truth[0, face] = rng.normal(0, 0.04, (face.sum(), 3)) + [-0.03, 0.0, 0.0]
    det = _detect(truth, K, dist, R, t)  # (1, view, keypoint, 3)
    back_face = truth.copy()
    back_face[0, face] += [-0.2, 0.12, 0.08]
    det_back = _detect(back_face, K, dist, R, t)
    sides = np.abs(np.array(azimuths)) > 45
    det[0][np.ix_(sides, face)] = det_back[0][np.ix_(sides, face)]

    angles = face_view_angles(truth, names, cameras.centres_world)
    np.testing.assert_allclose(angles[0], np.abs(azimuths), atol=1e-9)

    first = triangulate(det, cameras, group, TriangulateConfig(max_face_view_angle_deg=180))
    kept, dropped = retriangulate_face_from_front(
        det, first, cameras, group, names, TriangulateConfig(max_face_view_angle_deg=180)
    )
    assert kept is first and not dropped.any()
    assert np.nanmedian(np.linalg.norm(first.xyz[0, face] - truth[0, face], axis=-1)) > 0.15  # the back face won

    res, dropped = retriangulate_face_from_front(det, first, cameras, group, names, TriangulateConfig())
    assert dropped[0].tolist() == sides.tolist()
    np.testing.assert_allclose(res.xyz[0, face], truth[0, face], atol=1e-6)
    assert (res.inlier_views[0, face] == 3).all() and not res.inlier_mask[0][np.ix_(sides, face)].any()
    np.testing.assert_array_equal(res.xyz[0, ~face], first.xyz[0, ~face])

    honest = _detect(truth, K, dist, R, t)  # the side views right too (a detector good in profile): they stay
    honest_first = triangulate(honest, cameras, group, TriangulateConfig())
    again, none = retriangulate_face_from_front(honest, honest_first, cameras, group, names, TriangulateConfig())
    assert not none.any() and (again.inlier_views[0, face] == len(azimuths)).all()
    np.testing.assert_allclose(again.xyz[0, face], truth[0, face], atol=1e-6)
    j = np.nonzero(face)[0][5]  # the front views meet 0.5 m off the nose for one keypoint: every view's point stays
    far = truth.copy()
    far[0, j] += [0.3, 0.3, 0.3]
    wild = honest.copy()
    wild[0][np.ix_(~sides, [j])] = _detect(far, K, dist, R, t)[0][np.ix_(~sides, [j])]
    wild_first = triangulate(wild, cameras, group, TriangulateConfig())
    kept_wild, _ = retriangulate_face_from_front(wild, wild_first, cameras, group, names, TriangulateConfig())
    np.testing.assert_allclose(kept_wild.xyz[0, j], truth[0, j], atol=1e-6)

    lone = det.copy()  # one view left that sees the front: too few to triangulate without the others
    lone[0][np.ix_(np.isin(azimuths, [30, -30]), face)] = np.nan
    lone_first = triangulate(lone, cameras, group, TriangulateConfig())
    assert retriangulate_face_from_front(lone, lone_first, cameras, group, names, TriangulateConfig())[0] is lone_first

    close = [0, 10, 90, -90, 180]  # two front views 10 degrees apart: too close to fix the depth alone
    Kc, dc, Rc, tc, wc = _ring_cameras(close)
    cams_close = _cams(Kc, dc, Rc, tc, wc)
    det_close = _detect(truth, Kc, dc, Rc, tc)
    off = np.abs(np.array(close)) > 45
    det_close[0][np.ix_(off, face)] = _detect(back_face, Kc, dc, Rc, tc)[0][np.ix_(off, face)]
    close_first = triangulate(det_close, cams_close, group, TriangulateConfig())
    assert retriangulate_face_from_front(det_close, close_first, cams_close, group, names, TriangulateConfig())[0] is (
        close_first
    )

    no_ears = first.xyz.copy()
    no_ears[0, names.index("body25.LEar")] = np.nan
    assert np.isnan(face_view_angles(no_ears, names, cameras.centres_world)).all()
    blind = Triangulation(no_ears, first.confidence, first.inlier_views, first.reprojection_error, first.inlier_mask)
    assert not retriangulate_face_from_front(det, blind, cameras, group, names, TriangulateConfig())[1].any()


def test_a_face_whose_nose_and_pupils_miss_the_head_is_dropped(caplog):
    """`face_head_gap`: the median of the nose-tip / pupil distances to the body's nose / eyes (known answers: 3
    pairs, 2 pairs, none); the stage drops a face 90 mm off the head (two views agreeing on a face off in depth, as
    on the 1080p test renders), keeps one 30 mm off and one it cannot compare."""
    import logging

    from totalcapture.pipeline.stages.triangulate import drop_detached
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.triangulation import face_head_gap

    names = list(TOTAL_137.names)
    ix = names.index
    xyz = np.zeros((3, len(names), 3))
    xyz[:, ix("body25.Nose")] = [0.0, 1.6, 0.1]
    xyz[:, ix("body25.REye")] = [-0.03, 1.64, 0.08]
    xyz[:, ix("body25.LEye")] = [0.03, 1.64, 0.08]
    xyz[:, TOTAL_137.slices["face70"]] = [0.0, 1.6, 0.05]
    offsets = {0: ([0.09, 0, 0], [0.0, 0.09, 0], [0.0, 0.0, 0.2]), 1: ([0.01, 0, 0], [0.03, 0, 0], [0.05, 0, 0])}
    for p, offs in offsets.items():
        for (face_kp, head_kp), off in zip((("NoseBridge3", "Nose"), ("RPupil", "REye"), ("LPupil", "LEye")), offs):
            xyz[p, ix(f"face70.{face_kp}")] = xyz[p, ix(f"body25.{head_kp}")] + off
    xyz[1, ix("face70.LPupil")] = np.nan  # two pairs left: 10 and 30 mm
    xyz[2, ix("face70.NoseBridge3")] = xyz[2, ix("face70.RPupil")] = xyz[2, ix("face70.LPupil")] = np.nan
    np.testing.assert_allclose(face_head_gap(xyz, names)[:2], [0.09, 0.02], atol=1e-12)
    assert np.isnan(face_head_gap(xyz, names)[2])

    xyzc = np.concatenate([xyz, np.ones(xyz.shape[:2] + (1,))], axis=-1)
    views, error = np.full(xyz.shape[:2], 4), np.ones(xyz.shape[:2])
    caplog.set_level(logging.WARNING)
    drop_detached(xyzc, views, error, TriangulateConfig(), frame=5)
    face = TOTAL_137.slices["face70"]
    assert np.isnan(xyzc[0, face, :3]).all() and (views[0, face] == 0).all() and np.isnan(error[0, face]).all()
    assert np.isfinite(xyzc[0, TOTAL_137.slices["body25"], :3]).all()
    assert (views[1:, face] == 4).all()
    assert "frame 5 person 0: the face's nose and pupils lie 90 mm from the body's nose and eyes" in caplog.text


def test_a_wrist_far_from_its_elbow_is_dropped_and_its_hand_kept(caplog):
    """`stray_wrists`: a body wrist 0.5 m from its elbow (two views agreeing on a wrong wrist, seed 201 of a
    realistic 8-view simulation) is dropped with a warning, and its hand, right where the true wrist is, is kept
    rather than dropped as detached from that wrist; a wrist 0.27 m from its elbow and a missing elbow are kept.
    Where the elbow has fewer views (or as many and a larger reprojection error), the elbow goes instead."""
    import logging

    from totalcapture.pipeline.stages.triangulate import drop_detached
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.triangulation import stray_wrists

    names = TOTAL_137.names
    ix = names.index
    xyz = np.full((3, len(names), 3), np.nan)
    for p in range(3):
        xyz[p, ix("body25.LElbow")] = [0.3, 1.1, 0.0]
        xyz[p, ix("body25.LWrist")] = [0.3, 0.83, 0.0]  # a 0.27 m forearm
        xyz[p, ix("body25.RElbow")] = [-0.3, 1.1, 0.0]
        xyz[p, ix("body25.RWrist")] = [-0.3, 0.83, 0.0]
        xyz[p, TOTAL_137.slices["hand_left"]] = [0.3, 0.78, 0.0]
    xyz[0, ix("body25.LWrist")] = [0.3, 0.6, 0.0] + np.array([0.0, 0.0, 0.5])  # 0.71 m from the elbow
    xyz[2, ix("body25.RElbow")] = np.nan
    xyz[2, ix("body25.RWrist")] = [3.0, 0.0, 0.0]  # far from everything, but no elbow to tell
    assert stray_wrists(xyz, names).tolist() == [[True, False], [False, False], [False, False]]
    xyzc = np.concatenate([xyz, np.ones(xyz.shape[:2] + (1,))], axis=-1)
    views, error = np.full(xyz.shape[:2], 3), np.ones(xyz.shape[:2])
    caplog.set_level(logging.WARNING)
    drop_detached(xyzc, views, error, TriangulateConfig(), frame=0)
    assert np.isnan(xyzc[0, ix("body25.LWrist"), :3]).all() and views[0, ix("body25.LWrist")] == 0
    assert np.isfinite(xyzc[:, TOTAL_137.slices["hand_left"], :3]).all()  # every left hand kept
    assert (
        "frame 0 person 0: the body's LWrist lies more than 0.45 m from its elbow; the wrist is dropped" in caplog.text
    )
    # an elbow fewer views agree on (or as many, with a larger reprojection error) is the one dropped
    for elbow_views, elbow_error in ((2, 1.0), (3, 5.0)):
        xyzc = np.concatenate([xyz, np.ones(xyz.shape[:2] + (1,))], axis=-1)
        views, error = np.full(xyz.shape[:2], 3), np.ones(xyz.shape[:2])
        views[0, ix("body25.LElbow")], error[0, ix("body25.LElbow")] = elbow_views, elbow_error
        caplog.clear()
        drop_detached(xyzc, views, error, TriangulateConfig(), frame=0)
        assert np.isnan(xyzc[0, ix("body25.LElbow"), :3]).all() and np.isfinite(xyzc[0, ix("body25.LWrist"), :3]).all()
        assert (
            f"the elbow is dropped ({elbow_views} views, {elbow_error:.1f} px, against 3 views, 1.0 px" in caplog.text
        )


def test_the_face_views_the_fits_match_in_2d():
    """`face_views`: a head at the origin facing +x, 8 cameras around it, its face not triangulated. The fits get
    the face detections of the three views within 45 degrees of the front (known answer: the detections
    themselves), none of the side or back views, none of a keypoint that has a 3D point, none below
    `min_confidence`, and none of a front view whose face lies 12 cm off the head (another person's face): its
    nose tip and pupils miss the body's projected nose and eyes by more than `max_face_head_gap_m`."""
    from totalcapture.schemas.keypoints import GROUP_FACE, TOTAL_137
    from totalcapture.tasks.capture.triangulation import face_views

    names = list(TOTAL_137.names)
    group = TOTAL_137.group
    face = group == GROUP_FACE
    azimuths = [0, 30, -30, 90, -90, 135, 180, -135]
    K, dist, R, t, width = _ring_cameras(azimuths)
    cameras = _cams(K, dist, R, t, width)
    rng = np.random.default_rng(6)
    truth = rng.uniform(-0.5, 0.5, (1, len(names), 3))
    truth[0, face] = rng.normal(0, 0.04, (face.sum(), 3)) + [0.05, 0.0, 0.0]
    truth[0, names.index("body25.Nose")] = [0.1, 0.0, 0.0]
    truth[0, names.index("body25.LEar")] = [0.0, 0.07, 0.0]
    truth[0, names.index("body25.REar")] = [0.0, -0.07, 0.0]
    truth[0, names.index("face70.NoseBridge3")] = [0.105, 0.0, 0.0]
    for side in "LR":
        truth[0, names.index(f"body25.{side}Eye")] = truth[0, names.index(f"face70.{side}Pupil")] = [0.08, 0.03, 0.04]
    det = _detect(truth, K, dist, R, t)  # (1, view, keypoint, 3), confidence 1
    xyz = truth.copy()
    xyz[0, face] = np.nan
    front = np.abs(np.array(azimuths)) <= 45

    out = face_views(det, xyz, cameras, group, names, TriangulateConfig())
    assert out.shape == det.shape and np.isnan(out[:, :, ~face]).all()
    np.testing.assert_array_equal(out[0][np.ix_(front, face)], det[0][np.ix_(front, face)])
    assert np.isnan(out[0][np.ix_(~front, face)]).all()

    some = xyz.copy()  # keypoints with a 3D point are fitted in 3D: not handed over in 2D
    j = np.nonzero(face)[0][:10]
    some[0, j] = truth[0, j]
    part = face_views(det, some, cameras, group, names, TriangulateConfig())
    assert np.isnan(part[0][:, j]).all() and np.isfinite(part[0][np.ix_(front, np.nonzero(face)[0][10:])]).all()

    weak = det.copy()
    weak[0, 1, face, 2] = 0.05  # below min_confidence (0.1) in the 30-degree view
    other = truth.copy()
    other[0, face] += [0.0, 0.12, 0.0]  # the 0-degree view's face belongs to someone 12 cm aside
    weak[0, 0] = np.where(face[:, None], _detect(other, K, dist, R, t)[0, 0], weak[0, 0])
    kept = face_views(weak, xyz, cameras, group, names, TriangulateConfig())
    seen = np.isfinite(kept[0][:, face, 0]).any(axis=1)
    assert seen.tolist() == [False, False, True, False, False, False, False, False]
    assert not np.isfinite(
        face_views(det, xyz, cameras, group, names, TriangulateConfig(max_face_view_angle_deg=20))[0][1:]
    ).any()


def test_the_hand_views_the_fits_match_in_2d():
    """`hand_views`: the hands not triangulated, seen by 4 cameras. The fits get each hand's detections (known answer:
    the detections themselves) in every view where they hang from the body's wrist on their side; none of a keypoint
    that has a 3D point, none of a view whose detection lies on the other wrist (a left hand where the right one is)
    or 15 cm from it, none with fewer than `HAND_MIN_KEYPOINTS` keypoints, none where the body's wrist is unknown."""
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.triangulation import HAND_MIN_KEYPOINTS, hand_views

    names = list(TOTAL_137.names)
    sl = TOTAL_137.slices
    K, dist, R, t, width = _ring_cameras([0, 90, 180, 270])
    cameras = _cams(K, dist, R, t, width)
    rng = np.random.default_rng(3)
    truth = rng.uniform(-0.5, 0.5, (1, len(names), 3))
    for part, wrist, centre in (
        ("hand_left", "body25.LWrist", [0.0, 0.3, 0.0]),
        ("hand_right", "body25.RWrist", [0.0, -0.3, 0.0]),
    ):
        truth[0, sl[part]] = rng.normal(0, 0.05, (21, 3)) + centre
        truth[0, names.index(wrist)] = truth[0, sl[part].start]  # the body's wrist where the hand's is
    det = _detect(truth, K, dist, R, t)
    hands = np.zeros(len(names), bool)
    hands[sl["hand_left"]] = hands[sl["hand_right"]] = True
    xyz = truth.copy()
    xyz[0, hands] = np.nan

    out = hand_views(det, xyz, cameras, names, TriangulateConfig())
    assert out.shape == det.shape and np.isnan(out[:, :, ~hands]).all()
    np.testing.assert_array_equal(out[0][:, hands], det[0][:, hands])

    some = xyz.copy()  # a keypoint with a 3D point is fitted in 3D
    some[0, sl["hand_left"].start + 5] = truth[0, sl["hand_left"].start + 5]
    assert np.isnan(hand_views(det, some, cameras, names, TriangulateConfig())[0][:, sl["hand_left"].start + 5]).all()

    moved = det.copy()
    moved[0, 0, sl["hand_left"]] = det[0, 0, sl["hand_right"]]  # view 0: a left hand detected on the right wrist
    other = truth.copy()
    other[0, sl["hand_right"]] += [0.0, 0.0, 0.15]  # view 1: the right hand's detection 15 cm off its wrist
    moved[0, 1, sl["hand_right"]] = _detect(other, K, dist, R, t)[0, 1, sl["hand_right"]]
    moved[0, 2, sl["hand_left"].start + HAND_MIN_KEYPOINTS - 1 :] = np.nan  # view 2: 10 of the left hand's keypoints
    moved[0, 2, sl["hand_right"]] = det[0, 2, sl["hand_right"]]
    kept = hand_views(moved, xyz, cameras, names, TriangulateConfig())
    seen_left = np.isfinite(kept[0][:, sl["hand_left"], 0]).any(axis=1)
    seen_right = np.isfinite(kept[0][:, sl["hand_right"], 0]).any(axis=1)
    assert seen_left.tolist() == [False, True, False, True] and seen_right.tolist() == [True, False, True, True]

    no_wrist = xyz.copy()
    no_wrist[0, names.index("body25.RWrist")] = np.nan
    assert not np.isfinite(hand_views(det, no_wrist, cameras, names, TriangulateConfig())[0][:, sl["hand_right"]]).any()
