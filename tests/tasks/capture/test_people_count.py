"""Counting the people of a sequence (issue 25, `tasks.capture.tracking.count_people`) and the slots of people who
enter and leave."""

import numpy as np
from totalcapture.schemas.multiperson import TrackingConfig
from totalcapture.tasks.capture.tracking import count_people, track_persons


def _body(x: float, z: float) -> np.ndarray:
    """(25, 3) a standing body at floor position (x, z), metres (y down)."""
    rng = np.random.default_rng(0)
    return np.stack([np.full(25, x), -np.linspace(0.1, 1.7, 25), np.full(25, z)], axis=1) + rng.normal(0, 0.01, (25, 3))


def _scene(n_f=40):
    """A walks all along, B enters at 10 and leaves at 25, C enters at 28 (after B left), a bystander D stands
    far away seen by two views, a phantom E has 4 views in two frames."""
    xyz = np.full((n_f, 5, 25, 3), np.nan)
    views = np.zeros((n_f, 5), np.int64)
    for f in range(n_f):
        xyz[f, 0], views[f, 0] = _body(-1.0 + 0.02 * f, 0.0), 8
        if 10 <= f < 25:
            xyz[f, 1], views[f, 1] = _body(1.0, 0.5 - 0.02 * f), 6
        if f >= 28:
            xyz[f, 2], views[f, 2] = _body(0.0, 1.0 + 0.01 * f), 5
        xyz[f, 3], views[f, 3] = _body(4.0, 4.0), 2
        if f in (5, 6):
            xyz[f, 4], views[f, 4] = _body(-2.0, -2.0), 4
    return xyz, views


def test_participants_bystanders_and_phantoms():
    xyz, views = _scene()
    count = count_people(xyz, views, TrackingConfig(), min_views=3, min_frame_fraction=0.1, max_people=8)
    assert count.people == 3 and count.n_frames == 40
    assert count.frames_supported[count.participants].tolist() == [40, 15, 12]  # most supported first
    assert count.bystanders.size == 1 and count.max_views[count.bystanders[0]] == 2
    assert count.over.size == 0
    capped = count_people(xyz, views, TrackingConfig(), max_people=2)
    assert capped.people == 2 and capped.over.size == 1
    assert count_people(np.full((5, 1, 25, 3), np.nan), np.zeros((5, 1)), TrackingConfig()).people == 0


def test_a_person_entering_after_another_left_gets_a_slot_of_their_own():
    xyz, views = _scene()
    keep = [0, 1, 2]
    tracks = track_persons(xyz[:, keep], views[:, keep].astype(float), TrackingConfig(max_people=3))
    slot_of = {}
    for f, s in zip(*np.nonzero(tracks.person_id >= 0)):
        slot_of.setdefault(int(tracks.person_id[f, s]), set()).add(int(s))
    assert tracks.n_ids == 3 and sorted(min(s) for s in slot_of.values()) == [0, 1, 2]
    assert all(len(s) == 1 for s in slot_of.values())
    two = track_persons(xyz[:, keep], views[:, keep].astype(float), TrackingConfig(max_people=2))
    assert two.n_ids == 3 and two.ended_early.sum() == 1  # two slots: B, still coasting, makes room for C
