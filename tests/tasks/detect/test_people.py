"""The geometry of the multi-person detector (issue 25): ROIs as MediaPipe builds them, ROIs from bodies, the same
person found twice."""

import numpy as np
import pytest
from totalcapture.tasks.detect.people import (
    alignment_roi,
    body_roi,
    keep_distinct,
    person_size,
    roi_corners,
    roi_visible,
    same_person,
)


def _body(cx=500.0, cy=400.0, h=300.0, conf=0.9) -> np.ndarray:
    """(137, 3) an upright person: BODY_25 points around (cx, cy), height h; the rest missing."""
    kp = np.full((137, 3), np.nan)
    kp[:, 2] = 0.0
    pts = {
        0: (0, -0.45),
        1: (0, -0.3),
        2: (-0.08, -0.3),
        5: (0.08, -0.3),
        3: (-0.1, -0.15),
        6: (0.1, -0.15),
        4: (-0.1, 0.0),
        7: (0.1, 0.0),
        8: (0, 0.0),
        9: (-0.05, 0.0),
        12: (0.05, 0.0),
        10: (-0.05, 0.25),
        13: (0.05, 0.25),
        11: (-0.05, 0.5),
        14: (0.05, 0.5),
    }
    for j, (x, y) in pts.items():
        kp[j] = (cx + x * h, cy + y * h, conf)
    return kp


def test_alignment_roi_is_upright_when_the_scale_point_is_above():
    roi = alignment_roi(np.array([100.0, 200.0]), np.array([100.0, 100.0]))
    np.testing.assert_allclose(roi, [100.0, 200.0, 250.0, 0.0], atol=1e-12)  # side 2 x 100 x 1.25, no rotation
    right = alignment_roi(np.array([100.0, 200.0]), np.array([200.0, 200.0]), scale=1.0)
    np.testing.assert_allclose(right, [100.0, 200.0, 200.0, np.pi / 2], atol=1e-12)  # lying: a quarter turn


def test_body_roi_covers_the_body_and_follows_its_axis():
    kp = _body()
    roi = body_roi(kp[:25])
    assert roi is not None and abs(roi[3]) < 1e-9
    corners = roi_corners(roi)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    ok = kp[:25, 2] > 0
    assert np.all(kp[:25][ok, :2] >= lo) and np.all(kp[:25][ok, :2] <= hi)
    np.testing.assert_allclose(roi[:2], kp[8, :2])  # centred on the mid-hip
    tilted = kp.copy()
    c, s = np.cos(0.3), np.sin(0.3)  # rotate the body clockwise on screen (y down) about the mid-hip
    rel = kp[:25, :2] - kp[8, :2]
    tilted[:25, :2] = kp[8, :2] + rel @ np.array([[c, s], [-s, c]])
    assert body_roi(tilted[:25])[3] == pytest.approx(0.3)
    few = kp[:25].copy()
    few[5:] = np.nan
    assert body_roi(few) is None


def test_roi_visible():
    assert roi_visible(np.array([50.0, 50.0, 40.0, 0.0]), 100, 100)
    assert not roi_visible(np.array([-100.0, 50.0, 40.0, 0.0]), 100, 100)
    assert roi_visible(np.array([0.0, 50.0, 40.0, 0.0]), 100, 100)  # half inside


def test_same_person_and_keep_distinct():
    a = _body()
    assert person_size(a) == pytest.approx(np.hypot(0.2 * 300, 0.95 * 300))
    near = a.copy()
    near[:25, :2] += 8.0  # the same body, a few pixels off
    other = _body(cx=560.0)  # another person, 60 px to the right (overlapping boxes)
    far = _body(cx=900.0)
    assert same_person(a, near) and not same_person(a, other) and not same_person(a, far)
    np.testing.assert_array_equal(keep_distinct([a, near, other, far, other.copy()]), [True, False, True, True, False])
    blank = np.zeros((137, 3))
    assert not same_person(a, blank)
