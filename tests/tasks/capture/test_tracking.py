"""Tracking: identities through crossings and occlusions, people entering, too many people, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.multiperson import TrackingConfig
from totalcapture.tasks.capture.tracking import to_slots, track_persons

FPS = 30.0


def _body(rng: np.random.Generator) -> np.ndarray:
    """(25, 3) a person-sized random body around its pelvis, metres (y down)."""
    return rng.uniform([-0.25, -0.9, -0.15], [0.25, 0.8, 0.15], size=(25, 3))


def _walk(n_frames, start, velocity, body):
    """(frame, 25, 3) a rigid body moving at constant velocity (metres per second) from `start`."""
    t = np.arange(n_frames)[:, None] / FPS
    return body[None] + (np.asarray(start) + t * np.asarray(velocity))[:, None, :]


def _shuffle(xyz, support, rng):
    """Shuffle the person order of every frame (as association does); returns arrays and the permutations."""
    perm = np.argsort(rng.random(xyz.shape[:2]), axis=1)
    return np.take_along_axis(xyz, perm[..., None, None], 1), np.take_along_axis(support, perm, 1), perm


def _ids_of(tracks, perm, person):
    """(frame,) the id given to the true `person` (-1 where not tracked)."""
    slot = np.argmax(perm == person, axis=1)
    return tracks.id_of_person[np.arange(perm.shape[0]), slot]


def test_two_people_crossing_with_one_hidden_for_several_frames_keep_their_ids():
    rng = np.random.default_rng(0)
    n_f = 60
    # A walks +x, B walks -x 0.35 m beside it (they pass each other at frame 30); B is hidden in frames 24-35;
    # the same body shape for both, so only their motion tells them apart
    body = _body(rng)
    a = _walk(n_f, [-1.5, 0.0, 0.0], [1.5, 0.0, 0.0], body)
    b = _walk(n_f, [1.5, 0.0, 0.35], [-1.5, 0.0, 0.0], body)
    xyz = np.stack([a, b], axis=1)
    xyz[24:36, 1] = np.nan
    xyz, support, perm = _shuffle(xyz, np.full((n_f, 2), 10.0), rng)
    tracks = track_persons(xyz, support, TrackingConfig())
    ids_a, ids_b = _ids_of(tracks, perm, 0), _ids_of(tracks, perm, 1)
    assert np.all(ids_a == ids_a[0])
    hidden = np.zeros(n_f, dtype=bool)
    hidden[24:36] = True
    assert np.all(ids_b[~hidden] == ids_b[0]) and np.all(ids_b[hidden] == -1)
    assert ids_a[0] != ids_b[0] and tracks.n_ids == 2
    # slots are stable: each person always in the same slot, empty (-1) while hidden
    slot_of_b = np.flatnonzero(tracks.person_id[0] == ids_b[0])[0]
    np.testing.assert_array_equal(tracks.person_id[~hidden, slot_of_b], ids_b[0])
    np.testing.assert_array_equal(tracks.person_id[hidden, slot_of_b], -1)


def test_the_constant_velocity_prediction_is_what_finds_a_hidden_person_again():
    """B reappears 0.6 m from where it was last seen: within the gate of its predicted position, not of its last
    one (no gate growth); a stationary prediction (speed clipped to ~0) gives B a new id."""
    rng = np.random.default_rng(0)
    n_f = 60
    body = _body(rng)
    xyz = np.stack(
        [_walk(n_f, [-1.5, 0.0, 0.0], [1.5, 0.0, 0.0], body), _walk(n_f, [1.5, 0.0, 0.35], [-1.5, 0.0, 0.0], body)],
        axis=1,
    )
    xyz[24:36, 1] = np.nan
    support = np.full((n_f, 2), 10.0)
    moving = track_persons(xyz, support, TrackingConfig(gate_growth_m=0.0))
    static = track_persons(xyz, support, TrackingConfig(gate_growth_m=0.0, max_speed_m_s=1e-6))
    assert np.all(moving.id_of_person[36:, 1] == moving.id_of_person[0, 1]) and moving.n_ids == 2
    assert np.all(static.id_of_person[36:, 1] == 2) and static.n_ids == 3


def test_a_person_entering_late_gets_a_new_id_and_the_others_keep_theirs():
    rng = np.random.default_rng(1)
    n_f = 40
    people = [
        _walk(n_f, [-1.0, 0.0, -0.5], [0.5, 0.0, 0.0], _body(rng)),
        _walk(n_f, [1.0, 0.0, 0.5], [-0.5, 0.0, 0.0], _body(rng)),
        _walk(n_f, [0.0, 0.0, 1.2], [0.0, 0.0, -0.4], _body(rng)),
    ]
    xyz = np.stack(people, axis=1)
    xyz[:20, 2] = np.nan  # person 2 enters at frame 20
    xyz, support, perm = _shuffle(xyz, np.full((n_f, 3), 8.0), rng)
    tracks = track_persons(xyz, support, TrackingConfig())
    ids = [_ids_of(tracks, perm, p) for p in range(3)]
    assert np.all(ids[0] == ids[0][0]) and np.all(ids[1] == ids[1][0])
    assert np.all(ids[2][:20] == -1) and np.all(ids[2][20:] == 2)
    assert tracks.n_ids == 3


def test_more_people_than_the_maximum_keeps_the_best_supported_and_reports_the_rest():
    rng = np.random.default_rng(2)
    n_f = 10
    people = [_walk(n_f, [x, 0.0, 0.0], [0.0, 0.0, 0.3], _body(rng)) for x in (-1.0, 0.0, 1.0)]
    xyz = np.stack(people, axis=1)
    support = np.tile([12.0, 3.0, 9.0], (n_f, 1))  # person 1 is seen by the fewest views
    tracks = track_persons(xyz, support, TrackingConfig(max_people=2))
    np.testing.assert_array_equal(tracks.dropped, np.tile([False, True, False], (n_f, 1)))
    assert np.all(tracks.id_of_person[:, 1] == -1)
    assert np.all(tracks.id_of_person[:, 0] == 0) and np.all(tracks.id_of_person[:, 2] == 1)
    assert tracks.person_id.shape == (n_f, 2) and np.all(np.sort(tracks.person_id, axis=1) == [0, 1])


def test_a_track_missing_longer_than_allowed_ends_and_its_person_returns_with_a_new_id():
    rng = np.random.default_rng(3)
    n_f = 40
    xyz = _walk(n_f, [0.0, 0.0, 0.0], [0.3, 0.0, 0.0], _body(rng))[:, None]
    xyz[10:25] = np.nan  # 15 frames missing
    tracks = track_persons(xyz, np.ones((n_f, 1)), TrackingConfig(max_missed_frames=5))
    assert np.all(tracks.id_of_person[:10, 0] == 0) and np.all(tracks.id_of_person[25:, 0] == 1)
    kept = track_persons(xyz, np.ones((n_f, 1)), TrackingConfig(max_missed_frames=20))
    assert np.all(kept.id_of_person[25:, 0] == 0) and kept.n_ids == 1


def test_to_slots_moves_each_person_to_its_track_slot():
    rng = np.random.default_rng(4)
    n_f = 12
    xyz = np.stack([_walk(n_f, [x, 0.0, 0.0], [0.0, 0.0, 0.5], _body(rng)) for x in (-0.8, 0.8)], axis=1)
    xyz_s, support, perm = _shuffle(xyz, np.ones((n_f, 2)), rng)
    tracks = track_persons(xyz_s, support, TrackingConfig(max_people=3))
    slots = to_slots(xyz_s, tracks)  # (frame, 3, 25, 3)
    assert slots.shape == (n_f, 3, 25, 3)
    s0 = np.flatnonzero(tracks.person_id[0] == _ids_of(tracks, perm, 0)[0])[0]
    np.testing.assert_allclose(slots[:, s0], xyz[:, 0])
    empty = tracks.person_id[0] < 0
    assert empty.sum() == 1 and np.isnan(slots[:, empty]).all()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"keypoints_world: expected shape \(frame, person, 25 or 137, 3\)"):
        track_persons(np.zeros((3, 2, 10, 3)), np.ones((3, 2)), TrackingConfig())
    with pytest.raises(ValueError, match=r"support: expected shape \(frame, person\) = \(3, 2\)"):
        track_persons(np.zeros((3, 2, 25, 3)), np.ones((3, 1)), TrackingConfig())


def _close_pair(n_f: int, rng):
    """Two people walking side by side 0.6 m apart (x), then (frames 20-29) so close that the association finds
    one person where the two are (at their mean), then apart again: (frame, person, 25, 3) with person 1 absent
    (NaN) in the merged frames, and the merged frames."""
    body = _body(rng)
    a = _walk(n_f, [-0.3, 0.0, -1.0], [0.0, 0.0, 1.0], body)
    b = _walk(n_f, [0.3, 0.0, -1.0], [0.0, 0.0, 1.0], body)
    merged = np.zeros(n_f, bool)
    merged[20:30] = True
    a[merged] = 0.5 * (a[merged] + b[merged])  # one observed person between the two
    b[merged] = np.nan
    return np.stack([a, b], axis=1), merged


def test_two_people_seen_as_one_are_reported_as_merged_in_exactly_those_frames():
    rng = np.random.default_rng(3)
    n_f = 40
    xyz, merged = _close_pair(n_f, rng)
    tracks = track_persons(xyz, np.full((n_f, 2), 10.0), TrackingConfig())
    m = tracks.merged_with
    assert (m[~merged] == -1).all()
    # each merged frame: one slot holds the one person seen (either may get it: it is as near to both), the
    # other's track is unobserved and reported merged into that slot
    for f in np.flatnonzero(merged):
        (lost,) = np.flatnonzero(m[f] >= 0)
        assert m[f, lost] == 1 - lost and tracks.person_id[f, lost] == -1 and tracks.person_id[f, 1 - lost] >= 0
    assert tracks.n_ids == 2  # the ten frames are within max_missed_frames: both identities kept


def test_a_hidden_person_passing_another_is_not_a_merge():
    # the crossing of the first test: B hidden from frame 24, before A comes within the gate of B's prediction
    rng = np.random.default_rng(0)
    n_f = 60
    body = _body(rng)
    a = _walk(n_f, [-1.5, 0.0, 0.0], [1.5, 0.0, 0.0], body)
    b = _walk(n_f, [1.5, 0.0, 0.35], [-1.5, 0.0, 0.0], body)
    xyz = np.stack([a, b], axis=1)
    xyz[24:36, 1] = np.nan
    tracks = track_persons(xyz, np.full((n_f, 2), 10.0), TrackingConfig())
    assert (tracks.merged_with == -1).all()
