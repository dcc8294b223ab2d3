"""Known-answer tests of the temporal, skeletal and reprojection metrics and of the Butterworth baseline."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.metrics import (
    BODY_LIMBS,
    KEYPOINT_GROUPS,
    TOTAL_BONES,
    acceleration,
    acceleration_error,
    bone_index,
    bone_length_cv,
    bone_lengths,
    butterworth_lowpass,
    coefficient_of_variation,
    coverage,
    group_mean,
    jitter,
    reprojection_errors,
)


def test_acceleration_of_constant_acceleration_trajectory_is_that_acceleration():
    a = np.array([0.003, -0.001, 0.002])  # metres per frame²
    t = np.arange(10, dtype=float)
    x = 0.5 * a * t[:, None] ** 2 + np.array([1.0, 2.0, 3.0]) + 0.01 * t[:, None]  # (frame, 3)
    acc = acceleration(x[:, None], np.arange(10))[:, 0]  # (frame, 3)
    assert np.isnan(acc[[0, -1]]).all()
    np.testing.assert_allclose(acc[1:-1], np.broadcast_to(a, (8, 3)), atol=1e-12)
    np.testing.assert_allclose(jitter(x[:, None], np.arange(10))[1:-1, 0], np.linalg.norm(a), atol=1e-12)
    # against a truth with zero acceleration, the error is |a|; against itself 0
    lin = np.array([1.0, 2.0, 3.0]) + 0.01 * t[:, None]
    err = acceleration_error(x[:, None], lin[:, None], np.arange(10))
    np.testing.assert_allclose(err[1:-1, 0], np.linalg.norm(a), atol=1e-12)
    np.testing.assert_allclose(acceleration_error(x[:, None], x[:, None], np.arange(10))[1:-1], 0.0, atol=1e-15)


def test_acceleration_is_never_differenced_across_a_gap():
    frames = np.array([0, 1, 2, 3, 7, 8, 9, 10])  # a gap between 3 and 7
    x = np.zeros((8, 1, 3))
    x[4:] = 5.0  # a jump across the gap that would be a huge acceleration if differenced
    acc = acceleration(x, frames)[:, 0, 0]
    assert np.isnan(acc[[0, 3, 4, 7]]).all()  # ends of both runs
    np.testing.assert_array_equal(acc[[1, 2, 5, 6]], 0.0)


def test_acceleration_nan_neighbour_gives_nan_and_short_input():
    x = np.zeros((5, 2, 3))
    x[2, 1] = np.nan
    acc = jitter(x, np.arange(5))
    assert np.isnan(acc[1:4, 1]).all() and np.isfinite(acc[1:4, 0]).all()
    assert np.isnan(acceleration(np.zeros((2, 1, 3)), [0, 1])).all()
    with pytest.raises(ValueError, match="ascending"):
        acceleration(np.zeros((3, 1, 3)), [0, 2, 1])
    with pytest.raises(ValueError, match="frames: expected shape"):
        acceleration(np.zeros((3, 1, 3)), [0, 1])


def test_group_mean_uses_the_groups():
    v = np.zeros((2, len(TOTAL_137)))
    v[:, KEYPOINT_GROUPS["hands"]] = 2.0
    v[0, KEYPOINT_GROUPS["face"]] = np.nan
    m = group_mean(v)
    np.testing.assert_array_equal(m["hands"], [2.0, 2.0])
    np.testing.assert_array_equal(m["body"], [0.0, 0.0])
    assert np.isnan(m["face"][0]) and m["face"][1] == 0.0


def _skeleton(n_frames: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(len(TOTAL_137), 3))


def _rotz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_bone_cv_of_rigid_skeleton_is_zero_and_of_scaled_one_is_known():
    base = _skeleton(1)
    moving = np.stack([base @ _rotz(0.1 * f).T + [0.01 * f, 0, 0] for f in range(6)])  # rigid motion
    cv = bone_length_cv(moving)
    assert cv.shape == (len(TOTAL_BONES),)
    np.testing.assert_allclose(cv, 0.0, atol=1e-12)
    scales = np.array([1.0, 1.1, 0.9, 1.2])
    scaled = base[None] * scales[:, None, None]
    expected = scales.std() / scales.mean()  # every bone scales the same way
    np.testing.assert_allclose(bone_length_cv(scaled), expected, rtol=1e-12)


def test_bone_lengths_names_and_missing_frames():
    assert len(TOTAL_BONES) == 24 + 2 * 20
    limbs = bone_index(list(BODY_LIMBS.values()))
    s = TOTAL_137.slices["body25"].start
    assert limbs[0].tolist() == [s + 2, s + 3]  # RShoulder -> RElbow
    x = np.zeros((3, len(TOTAL_137), 3))
    x[:, 3, 0] = [1.0, 2.0, np.nan]  # RElbow moves along x, missing on the last frame
    lengths = bone_lengths(x, limbs[:1])
    np.testing.assert_array_equal(lengths[:2, 0], [1.0, 2.0])
    assert np.isnan(lengths[2, 0])
    np.testing.assert_allclose(coefficient_of_variation(lengths), [0.5 / 1.5])
    assert np.isnan(coefficient_of_variation(lengths[1:]))[0]  # one finite frame is too few
    with pytest.raises(ValueError, match="unknown bones"):
        bone_index(["body25.Nose-body25.Tail"])


def _cameras() -> CameraArrays:
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R = np.stack([np.eye(3), _rotz(0.3) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])])
    t = np.array([[0, 0, 4.0], [0.1, 0.2, 5.0]])
    dist = np.array([[0.0] * 5, [0.05, -0.01, 0.001, 0.0, 0.0]])
    return CameraArrays(np.stack([K, K]), dist, R, t, np.array([[640, 480], [640, 480]]))


def test_reprojection_of_exact_projections_is_zero_and_of_shifted_camera_is_the_shift():
    from totalcapture.tasks.geometry.camera import project_points

    cams = _cameras()
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=0.3, size=(4, len(TOTAL_137), 3))
    uv = np.moveaxis(project_points(pts, cams.K, cams.dist, cams.R, cams.t).uv, 0, 1)  # (frame, view, kp, 2)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    det[0, 1, 5] = [np.nan, np.nan, 0.0]  # a missing detection
    det[1, 0, 7, 2] = 0.0  # zero confidence masks it out
    err = reprojection_errors(pts, det, cams)
    assert err.shape == (4, 2, len(TOTAL_137))
    assert np.isnan(err[0, 1, 5]) and np.isnan(err[1, 0, 7])
    np.testing.assert_allclose(np.nan_to_num(err), 0.0, atol=1e-9)
    shifted = CameraArrays(cams.K.copy(), cams.dist, cams.R, cams.t, cams.size)
    shifted.K[0, 0, 2] += 3.0  # principal point of camera 0 moved 3 px right, 4 px down
    shifted.K[0, 1, 2] += 4.0
    err = reprojection_errors(pts, det, shifted)
    np.testing.assert_allclose(err[:, 0][np.isfinite(err[:, 0])], 5.0, atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(err[:, 1]), 0.0, atol=1e-9)
    pts_missing = pts.copy()
    pts_missing[2, 3] = np.nan
    assert np.isnan(reprojection_errors(pts_missing, det, cams)[2, :, 3]).all()
    with pytest.raises(ValueError, match="detections2d: expected shape"):
        reprojection_errors(pts, det[:, :1], cams)


def test_coverage():
    x = np.zeros((4, len(TOTAL_137), 3))
    hands = KEYPOINT_GROUPS["hands"]
    x[0, hands] = np.nan  # frame 0: no hands
    x[1, hands[:10]] = np.nan  # frame 1: most hand keypoints found
    assert coverage(x, hands) == 0.75
    assert coverage(x, hands, min_fraction=1.0) == 0.5
    with pytest.raises(ValueError, match="min_fraction"):
        coverage(x, hands, min_fraction=0.0)


def test_butterworth_keeps_a_slow_sine_and_attenuates_fast_noise():
    fps, n = 30.0, 300
    t = np.arange(n) / fps
    slow = np.sin(2 * np.pi * 0.5 * t)  # 0.5 Hz, far below the 6 Hz cut-off
    x = np.stack([slow, 2 * slow, -slow], axis=-1)[:, None]  # (frame, 1, 3)
    out = butterworth_lowpass(x, np.arange(n), fps)
    np.testing.assert_allclose(out, x, atol=2e-3)
    rng = np.random.default_rng(0)
    fast = np.sin(2 * np.pi * 12.0 * t)  # 12 Hz: gain of the zero-phase 4th-order filter ~ 0.06
    noisy = x + 0.05 * fast[:, None, None] + 0.01 * rng.normal(size=x.shape)
    out = butterworth_lowpass(noisy, np.arange(n), fps)
    resid_in = np.std((noisy - x)[20:-20])
    resid_out = np.std((out - x)[20:-20])
    assert resid_out < 0.25 * resid_in
    assert jitter(out[:, 0:1], np.arange(n))[1:-1].mean() < 0.2 * jitter(noisy[:, 0:1], np.arange(n))[1:-1].mean()


def test_butterworth_filters_runs_and_keeps_nan_and_short_runs():
    fps, n = 30.0, 60
    rng = np.random.default_rng(2)
    x = rng.normal(size=(n, 2, 3))
    x[20:23, 0] = np.nan  # a NaN run in keypoint 0 only
    frames = np.arange(n)
    frames[40:] += 5  # a gap in frame numbers: frames 40.. form their own run
    out = butterworth_lowpass(x, frames, fps)
    assert out.shape == x.shape
    np.testing.assert_array_equal(np.isnan(out), np.isnan(x))
    assert not np.allclose(out[:20, 0], x[:20, 0])  # 20 frames > padlen 9: filtered
    # keypoint 0's run 23..39 (17 frames) is filtered on its own; keypoint 1's run 0..39 differs
    assert not np.allclose(out[23:40, 0], x[23:40, 0])
    # filtering each run alone gives the same as the whole call (no smearing across the NaN run or the gap)
    np.testing.assert_allclose(out[:20, 0], butterworth_lowpass(x[:20, 0], frames[:20], fps), atol=1e-12)
    np.testing.assert_allclose(out[40:, 1], butterworth_lowpass(x[40:, 1], frames[40:], fps), atol=1e-12)
    short = rng.normal(size=(8, 3))  # shorter than filtfilt's padding: left as is
    np.testing.assert_array_equal(butterworth_lowpass(short, np.arange(8), fps), short)
    with pytest.raises(ValueError, match="cutoff_hz"):
        butterworth_lowpass(x, frames, fps, cutoff_hz=20.0)
    with pytest.raises(ValueError, match="order"):
        butterworth_lowpass(x, frames, fps, order=3)
