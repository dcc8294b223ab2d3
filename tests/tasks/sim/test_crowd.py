"""Crowd simulator: ground-truth paths, exact projections under the shuffle, occlusion, mix-ups, ghosts."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.sim.crowd import crowd_keypoints, simulate_crowd
from totalcapture.tasks.sim.render import dome_cameras

LEFT_HAND = TOTAL_137.slices["hand_left"]


def _cams(n_view=8, seed=0):
    return dome_cameras(n_view, 0, 1920, 1080, np.random.default_rng(seed), radius_m=(3.0, 3.4))[0]


def _exact(n_people=3, frames=10, **kw):
    """A config with exact projections and no false detections nor mix-ups (overridable)."""
    base = dict(
        people=n_people, frames=frames, noise_scale=0.0, limb_swaps=False, false_per_view=0.0, mixup_probability=0.0
    )
    return CrowdConfig(**(base | kw))


def test_people_have_distinct_statures_stay_apart_and_enter_when_told():
    cfg = CrowdConfig(people=3, frames=40)
    kp, present, heights = crowd_keypoints(cfg, np.random.default_rng(1), enter_frame=np.array([0, 0, 15]))
    assert kp.shape == (40, 3, 137, 3)
    np.testing.assert_allclose(np.sort(heights), [1.55, 1.75, 1.95])
    assert present[:15, 2].sum() == 0 and present[15:].all() and present[:, :2].all()
    assert np.isnan(kp[:15, 2]).all() and np.isfinite(kp[15:, 2]).all()
    hips = kp[:, :, BODY_25.index("MidHip")][..., [0, 2]]  # (frame, person, 2) floor positions
    sep = np.linalg.norm(hips[:, :, None] - hips[:, None], axis=-1)
    both = present[:, :, None] & present[:, None] & ~np.eye(3, dtype=bool)
    assert sep[both].min() >= cfg.min_separation_m - 0.02
    assert np.linalg.norm(hips, axis=-1)[present].max() <= cfg.arena_radius_m + 1e-9
    # the tallest person's head is higher (y down: more negative) than the shortest's
    tall, short = np.argmax(heights), np.argmin(heights)
    assert kp[20, tall, BODY_25.index("Nose"), 1] < kp[20, short, BODY_25.index("Nose"), 1] - 0.3


def test_shuffled_detections_are_the_exact_projections_of_their_labelled_person():
    cams = _cams()
    seq = simulate_crowd(cams, _exact(), np.random.default_rng(2))
    n_f, n_v, n_d = seq.person.shape
    assert seq.detections.shape == (n_f, n_v, n_d, 137, 3)
    uv = project_points(seq.keypoints_world, cams.K, cams.dist, cams.R, cams.t).uv  # (view, frame, person, k, 2)
    f, v, d = np.nonzero(seq.person >= 0)
    det = seq.detections[f, v, d]
    truth = uv[v, f, seq.person[f, v, d]]
    seen = det[..., 2] > 0
    np.testing.assert_allclose(det[seen][:, :2], truth[seen], atol=1e-6)
    # the order differs between views: the slot of person 0 is not the same everywhere
    slot0 = np.argmax(seq.person == 0, axis=-1)[np.any(seq.person == 0, axis=-1)]
    assert np.unique(slot0).size > 1
    # every reported person is counted once per view
    counts = np.stack([(seq.person == p).sum(axis=(1, 2)) for p in range(3)], axis=-1)
    np.testing.assert_array_equal(counts, seq.views_detected)
    assert np.all((seq.person >= 0) == np.any(seq.detections[..., 2] > 0, axis=-1))


def test_a_person_behind_another_is_not_reported_in_that_view():
    cams = _cams(n_view=6)
    cfg = _exact(n_people=2, frames=1)
    kp, _, _ = crowd_keypoints(CrowdConfig(people=1, frames=1), np.random.default_rng(3))
    centre = cams.centres_world[0]
    hip = kp[0, 0, BODY_25.index("MidHip")]
    towards = (centre - hip) * np.array([1.0, 0.0, 1.0])
    towards /= np.linalg.norm(towards)
    near = kp[0, 0] + 0.8 * towards  # the same body, 0.8 m closer to camera 0 on the same ray
    both = np.stack([kp[0, 0], near])[None]
    seq = simulate_crowd(cams, cfg, np.random.default_rng(4), keypoints_world=both)
    assert seq.occluded[0, 0, 0] and not seq.occluded[0, 0, 1]
    assert not np.any(seq.person[0, 0] == 0) and np.any(seq.person[0, 0] == 1)


def test_hands_near_another_persons_hand_are_mixed_up_and_labelled():
    cams = _cams(n_view=6)
    kp, _, _ = crowd_keypoints(CrowdConfig(people=1, frames=1), np.random.default_rng(5))
    a = kp[0, 0]
    b = a + np.array([0.5, 0.0, 0.0])
    b[LEFT_HAND] = a[LEFT_HAND] + np.array([0.02, 0.0, 0.01])  # b's left hand on a's left hand (a hand-shake)
    gt = np.stack([a, b])[None]
    seq = simulate_crowd(
        cams, _exact(n_people=2, frames=1, mixup_probability=1.0), np.random.default_rng(6), keypoints_world=gt
    )
    mixed = (seq.hand_from >= 0) & (seq.hand_from != seq.person[..., None])
    assert mixed[..., 0].sum() >= 2  # in most views one of the two left hands was swapped
    f, v, d = np.nonzero(mixed[..., 0])
    uv = project_points(gt, cams.K, cams.dist, cams.R, cams.t).uv  # (view, frame, person, k, 2)
    src = seq.hand_from[f, v, d, 0]
    got = seq.detections[f, v, d][:, LEFT_HAND]  # (n, 21, 3)
    # the receiving wrist may lie nearest either hand of the other person
    src_left = uv[v, f, src][:, LEFT_HAND]
    src_right = uv[v, f, src][:, TOTAL_137.slices["hand_right"]]
    ok = got[..., 2] > 0
    err = np.minimum(
        np.where(ok, np.linalg.norm(got[..., :2] - src_left, axis=-1), 0).max(axis=1),
        np.where(ok, np.linalg.norm(got[..., :2] - src_right, axis=-1), 0).max(axis=1),
    )
    np.testing.assert_allclose(err, 0.0, atol=1e-6)
    assert not mixed[..., 1].any()  # the right hands are far apart


def test_false_detections_are_flagged_and_unlabelled():
    cams = _cams()
    cfg = _exact(false_per_view=1.5, max_false_per_view=2)
    seq = simulate_crowd(cams, cfg, np.random.default_rng(7))
    assert seq.false_detection.sum() > 0.5 * cfg.frames * cams.n_views
    assert np.all(seq.person[seq.false_detection] == -1)
    assert np.all(np.any(seq.detections[seq.false_detection][..., 2] > 0, axis=-1))
    assert seq.detections.shape[2] == 3 + 2


def test_same_generator_state_gives_the_same_sequence_and_bad_input_is_named():
    cams = _cams(n_view=4)
    cfg = CrowdConfig(people=2, frames=5)
    a = simulate_crowd(cams, cfg, np.random.default_rng(8))
    b = simulate_crowd(cams, cfg, np.random.default_rng(8))
    np.testing.assert_array_equal(a.detections, b.detections)
    np.testing.assert_array_equal(a.person, b.person)
    with pytest.raises(ValueError, match="keypoints_world: expected shape"):
        simulate_crowd(cams, cfg, np.random.default_rng(8), keypoints_world=np.zeros((5, 3, 137, 3)))
    with pytest.raises(ValueError, match="height_m"):
        CrowdConfig(height_m=(1.9, 1.5))
