"""Detector-like noise: matched statistics, limb and time correlation, limb-consistent swaps, no oracle."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.geometry.mesh import raycasting_scene
from totalcapture.tasks.sim import detector_noise as dn
from totalcapture.tasks.sim.detections import simulate_detector_detections
from totalcapture.tasks.sim.render import look_at


def test_student_t_fit_reproduces_the_targets():
    rng = np.random.default_rng(0)
    for median, p90 in (dn.BODY_PX, dn.HAND_PX, dn.FACE_PX):
        scale, nu = dn.student_t_fit(median, p90)
        e = rng.standard_normal((200_000, 2)) * np.sqrt(nu / rng.chisquare(nu, 200_000))[:, None] * scale
        r = np.linalg.norm(e, axis=1)
        assert abs(np.median(r) / median - 1) < 0.02
        assert abs(np.percentile(r, 90) / p90 - 1) < 0.03
    with pytest.raises(ValueError, match="median < p90"):
        dn.student_t_fit(5.0, 4.0)


def test_series_is_limb_and_time_correlated_and_swaps_more_from_behind():
    rng = np.random.default_rng(1)
    n_f, n_v = 400, 6
    back = np.zeros((n_f, n_v), dtype=bool)
    back[:, 3:] = True
    s = dn.draw_series(rng, back)
    g = s.gauss[..., 0]  # (F, V, K)
    elbow, wrist, knee = (BODY_25.index(n) for n in ("RElbow", "RWrist", "LKnee"))
    same = np.corrcoef(g[:, :, elbow].ravel(), g[:, :, wrist].ravel())[0, 1]
    other = np.corrcoef(g[:, :, elbow].ravel(), g[:, :, knee].ravel())[0, 1]
    assert 0.45 < same < 0.75 and abs(other) < 0.08
    lag1 = np.corrcoef(g[1:, :, elbow].ravel(), g[:-1, :, elbow].ravel())[0, 1]
    assert lag1 > 0.55
    front_rate, back_rate = s.swaps[:, :3].mean(), s.swaps[:, 3:].mean()
    assert back_rate > 2.5 * front_rate > 0
    assert not (s.swaps[..., 0] & ~s.swaps[..., 2]).any()  # hand crops follow the wrists


def _setup(n_views=8, depth=dn.REFERENCE_DEPTH_M):
    """Cameras on a ring of radius `depth` around keypoints spread over a 1.7 m body, a far-away mesh (no
    occlusion)."""
    rng = np.random.default_rng(2)
    kp = rng.uniform([-0.3, -1.7, -0.1], [0.3, 0.0, 0.1], (len(TOTAL_137), 3))
    ang = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    centres = np.stack([depth * np.sin(ang), np.full(n_views, -0.85), depth * np.cos(ang)], axis=1)
    R, t = look_at(centres, np.tile([0.0, -0.85, 0.0], (n_views, 1)))
    K = np.tile(np.array([[1175.0, 0, 960], [0, 1175.0, 540], [0, 0, 1]]), (n_views, 1, 1))
    cams = CameraArrays(K=K, dist=np.zeros((n_views, 5)), R=R, t=t, size=np.tile([1920, 1080], (n_views, 1)))
    tri = np.array([[0, 1, 2]])
    scene = raycasting_scene(np.array([[50.0, 50, 50], [50.1, 50, 50], [50, 50.1, 50]]), tri)
    return kp, cams, scene


def test_core_errors_match_the_scaled_targets_and_confidence_is_no_oracle():
    kp, cams, scene = _setup()
    n_v = cams.n_views
    cfg = SimulationConfig(width=1920, height=1080, outlier_rate=0.0)
    rng = np.random.default_rng(3)
    errs, confs = [], []
    for _ in range(30):
        series = dn.draw_series(rng, np.zeros((1, n_v), dtype=bool))
        series = dn.DetectorSeries(
            series.gauss, series.mix, np.zeros_like(series.swaps), series.conf_jitter, np.zeros_like(series.miss_u)
        )
        det = simulate_detector_detections(
            np.repeat(kp[None], n_v, 0), scene, cams, cfg, series, np.zeros((n_v, len(TOTAL_137))), rng
        )
        ok = det.keypoints[..., 2] > 0
        depth = np.einsum("vab,kb->vka", cams.R, kp)[..., 2] + cams.t[:, None, 2]
        e = np.linalg.norm(det.keypoints[..., :2] - det.uv, axis=-1) * depth / dn.REFERENCE_DEPTH_M
        errs.append(np.where(ok, e, np.nan))
        confs.append(np.where(ok, det.keypoints[..., 2], np.nan))
    e, c = np.stack(errs), np.stack(confs)
    body = TOTAL_137.group == 0
    eb = e[:, :, body]
    target = dn.BODY_PX[0] * dn.SCALE_CALIBRATION[0]
    assert abs(np.nanmedian(eb) / target - 1) < 0.12
    ratio = np.nanpercentile(eb, 90) / np.nanmedian(eb)
    assert abs(ratio / (dn.BODY_PX[1] / dn.BODY_PX[0]) - 1) < 0.12
    # without occlusion or blur the confidence carries no information about the drawn error: not an oracle
    # (within one group: the groups differ in both base confidence and error scale)
    eb, cb = e[:, :, body], c[:, :, body]
    ok = np.isfinite(eb) & np.isfinite(cb)
    from scipy.stats import spearmanr

    assert abs(spearmanr(eb[ok], cb[ok]).statistic) < 0.05


def test_swaps_move_whole_limbs_and_keep_confidence():
    kp, cams, scene = _setup()
    n_v = cams.n_views
    cfg = SimulationConfig(width=1920, height=1080, outlier_rate=0.0, noise_scale=0.0)
    s = dn.draw_series(np.random.default_rng(4), np.zeros((1, n_v), dtype=bool))
    swaps = np.zeros_like(s.swaps)
    swaps[0, 0, [0, 2]] = True  # arms (and so the hands, as `draw_series` couples them) swapped in view 0
    swaps[0, 1, 1] = True  # legs swapped in view 1
    s = dn.DetectorSeries(s.gauss, s.mix, swaps, s.conf_jitter, np.zeros_like(s.miss_u))
    det = simulate_detector_detections(
        np.repeat(kp[None], n_v, 0), scene, cams, cfg, s, np.zeros((n_v, len(TOTAL_137))), np.random.default_rng(5)
    )
    xy = det.keypoints[..., :2]
    arms, legs, hands = dn.SWAP_INDEX
    np.testing.assert_allclose(xy[0, arms[:, 0]], det.uv[0, arms[:, 1]], atol=1e-3)
    np.testing.assert_allclose(xy[0, arms[:, 1]], det.uv[0, arms[:, 0]], atol=1e-3)
    np.testing.assert_allclose(
        xy[0, hands[:, 0]][det.keypoints[0, hands[:, 0], 2] > 0],
        det.uv[0, hands[:, 1]][det.keypoints[0, hands[:, 0], 2] > 0],
        atol=1e-3,
    )
    np.testing.assert_allclose(xy[0, legs[:, 0]], det.uv[0, legs[:, 0]], atol=1e-3)  # legs untouched in view 0
    np.testing.assert_allclose(xy[1, legs[:, 0]], det.uv[1, legs[:, 1]], atol=1e-3)
    np.testing.assert_allclose(xy[1, arms[:, 0]], det.uv[1, arms[:, 0]], atol=1e-3)
    assert det.outlier[0, arms].all() and not det.outlier[2].any()
    conf = det.keypoints[..., 2]
    assert abs(conf[0, arms.ravel()].mean() - conf[2, arms.ravel()].mean()) < 0.15  # swaps look confident


def test_small_parts_are_missed_more_often():
    small = dn.part_found_probability(np.array([20.0]), np.array([0.0]), dn.HAND_SIZE50_PX)
    large = dn.part_found_probability(np.array([200.0]), np.array([0.0]), dn.HAND_SIZE50_PX)
    blurred = dn.part_found_probability(np.array([200.0]), np.array([80.0]), dn.HAND_SIZE50_PX)
    assert small[0] < 0.05 < 0.9 < large[0] and blurred[0] < 0.3 * large[0]
