"""The BlazePose / hand / face-mesh -> BODY_25 / HAND_21 / FACE_70 tables."""

import numpy as np
import pytest
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.detect.mediapipe_layout import (
    BODY25_FROM_BLAZEPOSE,
    FACE68_FROM_FACEMESH,
    body25_from_blazepose,
    face70_from_facemesh,
    holistic_to_total137,
)


def test_tables_are_valid_indices():
    assert BODY25_FROM_BLAZEPOSE.shape == (25,) and BODY25_FROM_BLAZEPOSE.max() < 33
    assert FACE68_FROM_FACEMESH.shape == (68,) and len(set(FACE68_FROM_FACEMESH.tolist())) == 68
    assert FACE68_FROM_FACEMESH.max() < 468


def test_body25_copies_midpoints_and_missing_toes():
    pose = np.column_stack([np.arange(33) * 10.0, np.arange(33) * 5.0, np.linspace(0.5, 1, 33)])
    b = body25_from_blazepose(pose)
    assert b[2, 0] == 120 and b[5, 0] == 110  # RShoulder = right_shoulder (12), LShoulder = left (11)
    assert b[4, 0] == 160 and b[7, 0] == 150  # wrists
    np.testing.assert_allclose(b[1, :2], (pose[11, :2] + pose[12, :2]) / 2)  # Neck
    np.testing.assert_allclose(b[8, :2], (pose[23, :2] + pose[24, :2]) / 2)  # MidHip
    assert b[8, 2] == min(pose[23, 2], pose[24, 2])
    assert np.isnan(b[[20, 23], :2]).all() and (b[[20, 23], 2] == 0).all()
    assert b[19, 0] == 310 and b[22, 0] == 320  # big toes = foot_index


def test_face70_pupils_from_irises_or_eye_contours():
    face = np.random.default_rng(0).uniform(0, 100, (478, 2))
    f = face70_from_facemesh(face)
    np.testing.assert_allclose(f[:68], face[FACE68_FROM_FACEMESH])
    np.testing.assert_allclose(f[68], face[468])
    np.testing.assert_allclose(f[69], face[473])
    f468 = face70_from_facemesh(face[:468])
    np.testing.assert_allclose(f468[68], face[FACE68_FROM_FACEMESH[36:42]].mean(axis=0))
    with pytest.raises(ValueError, match=r"face_px: expected shape \(468, 2\) or \(478, 2\)"):
        face70_from_facemesh(face[:10])


def test_holistic_assembles_total137_and_drops_points_outside_the_image():
    pose = np.column_stack([np.full(33, 50.0), np.full(33, 40.0), np.full(33, 0.9)])
    hand = np.full((21, 2), 30.0)
    hand[0] = (500.0, 30.0)  # outside a 100 px wide image
    out = holistic_to_total137(pose, hand, None, np.full((468, 2), 20.0), (100, 80), part_confidence=0.8)
    s = TOTAL_137.slices
    assert out.shape == (137, 3) and out.dtype == np.float32
    assert np.isnan(out[s["hand_left"]][0, :2]).all() and out[s["hand_left"]][0, 2] == 0
    np.testing.assert_allclose(out[s["hand_left"]][1:, 2], 0.8 * 0.9, rtol=1e-6)
    assert (out[s["hand_right"], 2] == 0).all()
    np.testing.assert_allclose(out[s["face70"], 2], 0.72, rtol=1e-6)
    assert holistic_to_total137(None, None, None, None, (100, 80))[:, 2].max() == 0
