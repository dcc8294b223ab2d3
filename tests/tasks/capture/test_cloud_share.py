"""Per-person ICP shares: every cloud point goes to the nearest person's surface, no point to two people."""

import numpy as np
import pytest
from totalcapture.tasks.capture.cloud_share import nearest_person, person_shares


def _sphere(centre, radius, n, rng):
    d = rng.normal(size=(n, 3))
    return np.asarray(centre) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_points_go_to_the_person_whose_surface_they_lie_on():
    rng = np.random.default_rng(0)
    a, b = _sphere((0, 0, 0), 0.3, 400, rng), _sphere((0.7, 0, 0), 0.3, 400, rng)  # 0.1 m apart at the gap
    pts = np.concatenate([_sphere((0, 0, 0), 0.3, 300, rng), _sphere((0.7, 0, 0), 0.3, 200, rng)])
    pts += rng.normal(scale=0.005, size=pts.shape)
    owner, dist = nearest_person(pts, [a, None, b])  # an empty slot in the middle gets nothing
    np.testing.assert_array_equal(owner, np.r_[np.zeros(300, int), np.full(200, 2)])
    assert dist.max() < 0.1
    shares = person_shares(pts, -pts, [a, None, b])
    assert [len(s[0]) for s in shares] == [300, 0, 200]
    np.testing.assert_array_equal(shares[2][1], -pts[300:])  # normals travel with their points


def test_no_surface_at_all_assigns_nothing_and_bad_shapes_fail():
    owner, dist = nearest_person(np.zeros((5, 3)), [None, np.full((4, 3), np.nan)])
    assert (owner == -1).all() and np.isinf(dist).all()
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        nearest_person(np.zeros((5, 2)), [None])
