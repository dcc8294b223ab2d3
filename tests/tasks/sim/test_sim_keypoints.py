"""The simulator's own keypoints disagree with the fitter's regressors by a realistic margin."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND, TOTAL_137
from totalcapture.tasks.geometry.mesh import vertex_normals
from totalcapture.tasks.models.lbs import forward
from totalcapture.tasks.sim.keypoints import JAW, define_keypoints, jaw_contour, posed_keypoints


@pytest.fixture(scope="module")
def gt_model():
    from totalcapture.pipeline.sim.simulate import GROUNDTRUTH_MODEL, load_groundtruth_model

    if not GROUNDTRUTH_MODEL.exists():
        pytest.skip("assets/anny_groundtruth.npz missing")
    return load_groundtruth_model()


def _posed(model, rng):
    p = model.default_params()
    sl = model.param_slices["body_pose"]
    p[sl] = rng.normal(scale=0.15, size=sl.stop - sl.start)
    return forward(model, p)


def test_definition_disagrees_with_the_regressors(gt_model):
    """Mean distance between the simulator's and the regressor's keypoints on the same posed body: body 8-22 mm
    (hips ~4 cm), hands 2.5-8 mm, face 1.5-5 mm -- the size of the disagreement between annotation conventions
    (COCO hips vs femoral heads, surface vs joint-centre finger keypoints)."""
    rest = forward(gt_model, gt_model.default_params())
    defs = define_keypoints(gt_model, rest, np.random.default_rng(3))
    out = _posed(gt_model, np.random.default_rng(0))
    own = posed_keypoints(defs, gt_model, out)
    d = np.linalg.norm(own - out.keypoints, axis=1) * 1000
    for group, lo, hi in ((GROUP_BODY, 8, 22), (GROUP_HAND, 2.5, 8), (GROUP_FACE, 1.5, 5)):
        m = d[TOTAL_137.group == group].mean()
        assert lo < m < hi, (group, m)
    # rigidly attached: the joint keypoints keep their distance to their joint under any pose
    j = np.flatnonzero(defs.joint >= 0)
    r_rest = np.linalg.norm(defs.rest_point[j] - rest.joints_rest[defs.joint[j]], axis=1)
    r_pose = np.linalg.norm(own[j] - out.joints[defs.joint[j]], axis=1)
    np.testing.assert_allclose(r_pose, r_rest, atol=1e-6)


def test_jaw_contour_depends_on_the_view(gt_model):
    rest = forward(gt_model, gt_model.default_params())
    defs = define_keypoints(gt_model, rest, np.random.default_rng(3))
    n = vertex_normals(rest.verts, gt_model.faces)
    head = posed_keypoints(defs, gt_model, rest)[JAW].mean(axis=0)
    centres = head + np.array([[0.0, 0.0, 3.0], [3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])  # front, left, right
    jaw = jaw_contour(defs, rest.verts, n, centres)  # (3, 17, 3)
    assert jaw.shape == (3, 17, 3)
    moved = np.linalg.norm(jaw[0] - jaw[1], axis=-1).max()
    assert 0.003 < moved < 0.06  # the contour slides over the jaw, but stays near the landmark
