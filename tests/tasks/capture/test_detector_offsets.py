"""tasks.capture.detector_offsets: constant offsets in the palm's and the head's frames, learned and taken off."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.detector_offsets import (
    PALM,
    DetectorOffsets,
    head_frames,
    learn_offsets,
    palm_frames,
    remove_offsets,
)

NAMES = list(TOTAL_137.names)
LEFT, RIGHT, FACE = (TOTAL_137.slices[p] for p in ("hand_left", "hand_right", "face70"))
HEAD = [NAMES.index(n) for n in ("body25.Nose", "body25.LEar", "body25.REar")]


def _people(n: int, seed: int = 0) -> np.ndarray:
    """(n, 137, 3) metres: one left hand, its mirror image as the right hand, a head and a face, each sample
    rotated and moved at random."""
    rng = np.random.default_rng(seed)
    hand = rng.normal(scale=0.03, size=(21, 3))
    hand[list(PALM)] = [[0, 0, 0], [0.08, 0.03, 0.0], [0.09, 0.0, 0.0], [0.07, -0.04, 0.0]]  # wrist, knuckles
    rest = rng.normal(scale=0.3, size=(137, 3))
    rest[LEFT] = hand + [0.3, 0, 0]
    rest[RIGHT] = hand * [-1, 1, 1] - [0.3, 0, 0]  # the mirror image across x = 0
    rest[HEAD] = [[0, 1.6, 0.1], [0.08, 1.6, 0.0], [-0.08, 1.6, 0.0]]  # nose forward (+z), ears left / right
    rest[FACE] = [0, 1.6, 0.05] + rng.normal(scale=0.04, size=(70, 3))
    rot = Rotation.random(n, random_state=seed).as_matrix()
    return np.einsum("nij,kj->nki", rot, rest) + rng.normal(scale=1.0, size=(n, 1, 3))


def _offsets(seed: int = 1, palm_zero: bool = True) -> DetectorOffsets:
    rng = np.random.default_rng(seed)
    hand = rng.normal(scale=0.01, size=(21, 3))
    if palm_zero:
        hand[list(PALM)] = 0.0
    face = rng.normal(scale=0.01, size=(70, 3))
    return DetectorOffsets(hand, face, np.ones(21, int), np.ones(70, int))


def _displace(truth: np.ndarray, off: DetectorOffsets) -> np.ndarray:
    """truth with the offsets added in each part's frame (built from the truth)."""
    out = truth.copy()
    out[:, LEFT] += np.einsum("nji,kj->nki", palm_frames(truth[:, LEFT], False), off.hand)
    out[:, RIGHT] += np.einsum("nji,kj->nki", palm_frames(truth[:, RIGHT], True), off.hand)
    out[:, FACE] += np.einsum("nji,kj->nki", head_frames(truth), off.face)
    return out


def test_frames_are_orthonormal_and_the_right_palm_mirrors_the_left():
    truth = _people(5)
    for f in (palm_frames(truth[:, LEFT], False), palm_frames(truth[:, RIGHT], True), head_frames(truth)):
        np.testing.assert_allclose(np.einsum("nij,nkj->nik", f, f), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    # the same offset in both palm frames lands on mirror-image points: undo the rotation, then compare across x = 0
    off = _offsets(palm_zero=False)
    moved = _displace(truth, off)
    rot = Rotation.random(5, random_state=0).as_matrix()
    left = np.einsum("nji,nkj->nki", rot, moved[:, LEFT] - moved[:, LEFT][:, :1])
    right = np.einsum("nji,nkj->nki", rot, moved[:, RIGHT] - moved[:, RIGHT][:, :1])
    np.testing.assert_allclose(right * [-1, 1, 1], left, atol=1e-12)


def test_learned_offsets_are_the_displacement_in_the_parts_frames():
    """Palm and head keypoints undisplaced (so the frames of the detections are the truth's): exact."""
    truth = _people(40)
    off = _offsets()
    detected = _displace(truth, off)
    learned = learn_offsets(detected, truth)
    np.testing.assert_allclose(learned.hand, off.hand, atol=1e-12)
    np.testing.assert_allclose(learned.face, off.face, atol=1e-12)
    assert learned.hand_samples.tolist() == [80] * 21 and learned.face_samples.tolist() == [40] * 70
    np.testing.assert_allclose(remove_offsets(detected, learned), truth, atol=1e-12)


def test_offsets_on_the_palm_keypoints_too_are_learned_to_a_fraction():
    """The frames then come from displaced palm keypoints (as at run time): the error left is far below the offset."""
    truth = _people(40, seed=3)
    off = _offsets(seed=4, palm_zero=False)
    detected = _displace(truth, off)
    learned = learn_offsets(detected, truth)
    before = np.linalg.norm(detected - truth, axis=-1)[:, LEFT].mean()
    after = np.linalg.norm(remove_offsets(detected, learned) - truth, axis=-1)[:, LEFT].mean()
    assert after < 0.25 * before, (before, after)


def test_missing_keypoints_are_left_alone_and_not_counted():
    truth = _people(6)
    off = _offsets()
    detected = _displace(truth, off)
    detected[0, LEFT.start + 9] = np.nan  # frame 0: the left middle knuckle, so no palm frame
    detected[1, FACE.start + 30] = np.nan  # frame 1: one face point
    detected[2, HEAD[1]] = np.nan  # frame 2: an ear, so no head frame
    learned = learn_offsets(detected, truth)
    assert learned.hand_samples.tolist() == [11] * 21
    assert learned.face_samples[30] == 4 and learned.face_samples[0] == 5
    np.testing.assert_allclose(learned.hand, off.hand, atol=1e-12)
    back = remove_offsets(detected, learned)
    np.testing.assert_array_equal(back[0, LEFT], detected[0, LEFT])  # no frame: as it was
    np.testing.assert_array_equal(back[2, FACE], detected[2, FACE])
    assert np.isnan(back[1, FACE.start + 30]).all()
    np.testing.assert_allclose(back[3:], truth[3:], atol=1e-12)
    body = TOTAL_137.slices["body25"]
    np.testing.assert_array_equal(back[:, body], detected[:, body])


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="expected the same"):
        learn_offsets(np.zeros((3, 137, 3)), np.zeros((3, 136, 3)))
    with pytest.raises(ValueError, match=r"DetectorOffsets.hand: shape \(20, 3\)"):
        DetectorOffsets(np.zeros((20, 3)), np.zeros((70, 3)), np.zeros(21), np.zeros(70))
    with pytest.raises(ValueError, match="DetectorOffsets.face: non-finite"):
        DetectorOffsets(np.zeros((21, 3)), np.full((70, 3), np.nan), np.zeros(21), np.zeros(70))


def test_2d_face_detections_lose_the_projected_offset():
    """Detections of the displaced face, corrected in 2D, land within a fraction of a pixel of the true face's
    projection (the offset is projected at the nose's depth); views of a person without ears are left alone."""
    from rig_toys import cams, rig
    from totalcapture.tasks.capture.detector_offsets import remove_face_offsets_2d
    from totalcapture.tasks.geometry.camera import project_points

    rng = np.random.default_rng(5)
    cameras = cams(*rig(rng, 6, radius=2.7))
    truth = _people(2, seed=6)
    truth -= truth[:, HEAD[0]][:, None]  # the nose at the origin, which the rig looks at
    off = _offsets(seed=7)
    shown = _displace(truth, off)
    uv = project_points(shown, cameras.K, cameras.dist, cameras.R, cameras.t).uv.transpose(1, 0, 2, 3)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)  # (person, view, 137, 3)
    known = truth.copy()
    known[1, HEAD[1]] = np.nan  # person 1: no head frame
    fixed = remove_face_offsets_2d(det, known, off, cameras)
    true_uv = project_points(truth, cameras.K, cameras.dist, cameras.R, cameras.t).uv.transpose(1, 0, 2, 3)
    before = np.linalg.norm(det[0, :, FACE, :2] - true_uv[0, :, FACE], axis=-1)
    after = np.linalg.norm(fixed[0, :, FACE, :2] - true_uv[0, :, FACE], axis=-1)
    assert before.mean() > 3.0 and after.mean() < 0.3 and after.max() < 1.0, (before.mean(), after.mean(), after.max())
    np.testing.assert_array_equal(fixed[1], det[1])
    np.testing.assert_array_equal(fixed[0, :, : FACE.start], det[0, :, : FACE.start])  # body and hands unchanged
