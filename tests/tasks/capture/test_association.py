"""Cross-view association: exact recovery of shuffled people, missing views, false detections, hand mix-ups."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import AssociationConfig, CrowdConfig
from totalcapture.tasks.capture.association import associate, person_detections, split_person, triangulate_persons
from totalcapture.tasks.sim.crowd import crowd_keypoints, simulate_crowd
from totalcapture.tasks.sim.render import dome_cameras

LEFT_HAND = TOTAL_137.slices["hand_left"]
CONFIG = AssociationConfig()


def _cams(n_view=16, seed=0):
    return dome_cameras(n_view, 0, 1920, 1080, np.random.default_rng(seed), radius_m=(3.0, 3.4))[0]


def _crowd(cams, seed, **kw):
    base = dict(people=3, frames=8, false_per_view=0.0, mixup_probability=0.0)
    return simulate_crowd(cams, CrowdConfig(**(base | kw)), np.random.default_rng(seed))


def _true_person(seq, assoc):
    """(frame, person) the true person of each associated person, -2 if its detections are of several (or
    false), -1 for padding."""
    n_f, n_p, _ = assoc.detection.shape
    out = np.full((n_f, n_p), -1)
    for f in range(n_f):
        for p in range(n_p):
            views = np.flatnonzero(assoc.detection[f, p] >= 0)
            if views.size:
                who = np.unique(seq.person[f, views, assoc.detection[f, p, views]])
                out[f, p] = who[0] if who.size == 1 and who[0] >= 0 else -2
    return out


def _assigned_views(seq, assoc, who, person):
    """(frame,) number of views assigned to the associated person that is `person` (0 if none)."""
    return np.array([(assoc.detection[f, who[f] == person] >= 0).sum() for f in range(who.shape[0])])


def test_permuted_people_per_view_are_recovered_exactly():
    cams = _cams()
    seq = _crowd(cams, 1, noise_scale=0.3)
    assoc = associate(seq.detections, cams, CONFIG)
    who = _true_person(seq, assoc)
    np.testing.assert_array_equal(assoc.n_persons, 3)
    assert np.all(np.sort(who, axis=1) == [0, 1, 2])  # each true person exactly once per frame, nobody mixed
    for p in range(3):  # every detection of every person is used
        np.testing.assert_array_equal(_assigned_views(seq, assoc, who, p), seq.views_detected[:, p])
    assert np.all(assoc.n_unassigned == 0) and np.all(assoc.n_ignored == 0)
    # and the triangulated bodies are those people
    xyz = triangulate_persons(seq.detections, assoc, cams, CONFIG).xyz
    for f in range(seq.person.shape[0]):
        for p in range(3):
            err = np.linalg.norm(xyz[f, who[f] == p][0, :25] - seq.keypoints_world[f, p, :25], axis=-1)
            assert np.nanmedian(err) < 0.03


def _views_seeing(seq, person, n):
    """The first `n` views that report `person` in every frame."""
    return np.flatnonzero(np.all(np.any(seq.person == person, axis=2), axis=0))[:n]


@pytest.mark.parametrize(
    ("n_kept", "config"),
    [
        (8, CONFIG),  # seen by half of the cameras
        (3, AssociationConfig(min_view_fraction=0.0)),  # by 3, negative evidence switched off
    ],
    ids=["half", "three"],
)
def test_people_missing_in_some_views_are_found_with_the_views_that_see_them(n_kept, config):
    cams = _cams()
    seq = _crowd(cams, 2)
    det = seq.detections.copy()
    kept_views = _views_seeing(seq, 0, n_kept)
    assert kept_views.size == n_kept
    hidden = ~np.isin(np.arange(16), kept_views)
    det[(seq.person == 0) & hidden[None, :, None]] = (np.nan, np.nan, 0.0)
    assoc = associate(det, cams, config)
    who = _true_person(seq, assoc)
    seen = np.any(seq.person == 0, axis=2) & ~hidden  # (frame, view)
    np.testing.assert_array_equal(_assigned_views(seq, assoc, who, 0), seen.sum(axis=1))
    for p in (1, 2):
        np.testing.assert_array_equal(_assigned_views(seq, assoc, who, p), seq.views_detected[:, p])
    assert not (who == -2).any()


def test_a_person_seen_by_too_few_of_the_cameras_that_should_see_it_is_rejected():
    cams = _cams()
    seq = _crowd(cams, 2)
    det = seq.detections.copy()
    det[(seq.person == 0) & ~np.isin(np.arange(16), _views_seeing(seq, 0, 3))[None, :, None]] = (np.nan, np.nan, 0.0)
    who = _true_person(seq, associate(det, cams, CONFIG))  # 3 of 16 unoccluded views < min_view_fraction 0.3
    assert not (who == 0).any() and np.all(np.sort(who, axis=1)[:, -2:] == [1, 2])


def test_false_detections_are_rejected():
    cams = _cams()
    seq = _crowd(cams, 3, false_per_view=1.0, max_false_per_view=3)
    assert seq.false_detection.sum() > 80  # more than 10 per frame
    assoc = associate(seq.detections, cams, CONFIG)
    who = _true_person(seq, assoc)
    np.testing.assert_array_equal(assoc.n_persons, 3)
    assert np.all(np.sort(who, axis=1) == [0, 1, 2])  # no person holds a false detection
    n_true = (seq.person >= 0).sum()
    assert assoc.n_unassigned.sum() - seq.false_detection.sum() <= 0.01 * n_true  # >= 99 % of the true ones used


def test_a_hand_of_another_person_is_dropped_for_that_view_only():
    cams = _cams()
    cfg = CrowdConfig(people=2, frames=1, noise_scale=0.3, false_per_view=0.0, mixup_probability=0.0)
    kp, _, _ = crowd_keypoints(CrowdConfig(people=2, frames=1), np.random.default_rng(4))
    seq = simulate_crowd(cams, cfg, np.random.default_rng(5), keypoints_world=kp)
    det = seq.detections.copy()
    views = np.flatnonzero(np.all([(seq.person[0] == p).any(axis=1) for p in (0, 1)], axis=0))
    v = views[0]
    d0 = np.flatnonzero(seq.person[0, v] == 0)[0]
    d1 = np.flatnonzero(seq.person[0, v] == 1)[0]
    assert det[0, v, d1, LEFT_HAND, 2].min() > 0
    det[0, v, d0, LEFT_HAND] = det[0, v, d1, LEFT_HAND]  # person 0's left hand in view v is person 1's
    assoc = associate(det, cams, CONFIG)
    who = _true_person(seq, assoc)
    p0 = np.flatnonzero(who[0] == 0)[0]
    assert not assoc.hand_kept[0, p0, v, 0]
    assert assoc.n_hands_dropped[0] == 1
    per = person_detections(det, assoc)
    assert np.all(per[0, p0, v, LEFT_HAND, 2] == 0)
    others = (assoc.detection[0, p0] >= 0) & (np.arange(16) != v)
    assert np.all(assoc.hand_kept[0, p0, others, 0])
    # person 0's left hand triangulates where it is, not between the two people
    xyz = triangulate_persons(det, assoc, cams, CONFIG).xyz
    err = np.linalg.norm(xyz[0, p0, LEFT_HAND] - kp[0, 0, LEFT_HAND], axis=-1)
    assert np.nanmedian(err) < 0.02


def test_a_realistic_sequence_with_mix_ups_and_ghosts_finds_everyone_once():
    cams = _cams(seed=1)
    seq = _crowd(cams, 6, frames=10, false_per_view=0.3, mixup_probability=0.5)
    assoc = associate(seq.detections, cams, CONFIG)
    who = _true_person(seq, assoc)
    assert np.all(np.sort(who, axis=1) == [0, 1, 2])


def test_views_without_body_keypoints_are_ignored_and_counted_and_bad_input_is_named():
    cams = _cams(n_view=6)
    seq = _crowd(cams, 7, frames=2)
    det = seq.detections.copy()
    v, d = np.nonzero(seq.person[0] == 1)
    det[0, v[0], d[0], :25] = (np.nan, np.nan, 0.0)  # only hands and face left
    assoc = associate(det, cams, CONFIG)
    assert assoc.n_ignored.tolist() == [1, 0]
    with pytest.raises(ValueError, match=r"detections: expected shape \(frame, view, detection, 137, 3\)"):
        associate(det[:, :5], cams, CONFIG)
    with pytest.raises(TypeError, match="config: expected AssociationConfig"):
        associate(det, cams, CrowdConfig())


def test_a_close_pair_detected_apart_in_the_views_is_never_one_person():
    # Issue 25, undoing merges: two people shoulder to shoulder (pelvises 0.22-0.27 m apart), each reported by
    # the detector in every view where the other covers less than 60 % of them (the simulator's bottom-up
    # detector), are two persons in every frame, each made of their own detections only. When the views do
    # separate a pair, the association does too; a merge (`tasks.capture.tracking`, step 5) comes from views that
    # hold one detection for both, which no re-association can split (docs/people.md, "Two people so close they
    # overlap").
    cams = _cams(10, seed=3)
    seq = _crowd(cams, 4, people=2, frames=30, arena_radius_m=0.12, min_separation_m=0.0)
    sep = np.linalg.norm(seq.keypoints_world[:, 0, 8] - seq.keypoints_world[:, 1, 8], axis=-1)
    assert 0.2 < sep.min() and sep.max() < 0.3
    assert seq.occluded.any()  # one hides the other in some views
    assoc = associate(seq.detections, cams, CONFIG)
    np.testing.assert_array_equal(assoc.n_persons, 2)
    who = _true_person(seq, assoc)
    assert np.all(np.sort(who, axis=1) == [0, 1])


def _close_pair_views(n_frames=1, seed=5):
    """Two people side by side 0.22-0.27 m apart, 10 cameras, exact projections: (cams, keypoints (frame, 2, 137,
    3), uv (frame, view, 2, 137, 3) with confidence 1)."""
    from totalcapture.tasks.geometry.camera import project_points

    cams = _cams(10, seed=3)
    kp, _, _ = crowd_keypoints(
        CrowdConfig(people=2, frames=n_frames, arena_radius_m=0.12, min_separation_m=0.0), np.random.default_rng(seed)
    )
    uv = project_points(kp, cams.K, cams.dist, cams.R, cams.t).uv  # (view, frame, 2, 137, 2)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1).transpose(1, 0, 2, 3, 4)
    return cams, kp, det


def test_a_person_made_of_two_peoples_views_is_split_by_their_predictions():
    # the association's one person of views 0-5 of A and views 6-9 of B (each view showing one of them): with the
    # two predictions (the truth 3 cm off), each gets its own views back and its body from them
    cams, kp, det = _close_pair_views()
    merged = np.concatenate([det[0, :6, 0], det[0, 6:, 1]])  # (view, 137, 3)
    rng = np.random.default_rng(0)
    predicted = kp[0, :, :25] + rng.normal(0.0, 0.03, size=(2, 25, 3))
    split = split_person(merged, predicted, cams, 40.0, 1.5, 3, CONFIG)
    assert split is not None
    np.testing.assert_array_equal(split.views, [[True] * 6 + [False] * 4, [False] * 6 + [True] * 4])
    np.testing.assert_allclose(split.body_world, kp[0, :, :25], atol=1e-6)
    # in the other order, the same split the other way round
    other = split_person(merged, predicted[::-1], cams, 40.0, 1.5, 3, CONFIG)
    np.testing.assert_array_equal(other.views, split.views[::-1])


def test_no_split_when_the_predictions_cannot_tell_the_views_apart():
    cams, kp, det = _close_pair_views()
    merged = np.concatenate([det[0, :6, 0], det[0, 6:, 1]])
    same = np.stack([kp[0, 0, :25], kp[0, 0, :25] + 0.01])  # both predictions on A: no view is nearer the second
    assert split_person(merged, same, cams, 40.0, 1.5, 3, CONFIG) is None
    only_a = det[0, :, 0]  # every view shows A: B gets no view
    assert split_person(only_a, kp[0, :, :25], cams, 40.0, 1.5, 3, CONFIG) is None
    # B in two views only: fewer than min_views
    two = np.concatenate([det[0, :8, 0], det[0, 8:, 1]])
    assert split_person(two, kp[0, :, :25], cams, 40.0, 1.5, 3, CONFIG) is None
    with pytest.raises(ValueError, match=r"predicted_world: expected shape \(2, 25, 3\)"):
        split_person(merged, kp[0, :1, :25], cams, 40.0, 1.5, 3, CONFIG)
