"""`adam_with_targets`: one build's targets on another's assembled Adam give the regressor `build_adam` assembles
with those targets itself; None gives the base's hand-made keypoints."""

import numpy as np
import pytest
from adam_toys import synthetic_build_inputs
from totalcapture.tasks.adam.retarget import adam_with_targets
from totalcapture.tasks.models.adam import build_adam, seam_loops_of


@pytest.fixture(scope="module")
def build():
    rng = np.random.default_rng(0)
    fm, space = synthetic_build_inputs(rng)
    m = fm.model
    args = (m, seam_loops_of(fm), space.mean, space.components, space.stddev, space.explained_variance_ratio)
    k = m.num_keypoints
    index = rng.integers(0, m.num_verts_out, size=(k, 3))
    index[:, 2] = -1  # two vertices per target
    weight = np.full((k, 3), 0.5)
    weight[:, 2] = 0.0
    learned = np.arange(k) % 3 == 0
    return m, args, (index, weight, learned)


def test_targets_on_an_assembled_adam_equal_those_assembled_with_it(build):
    base, args, targets = build
    plain = build_adam(*args, joint_samples=8)
    with_them = build_adam(*args, targets=targets, joint_samples=8)
    moved = adam_with_targets(plain, base, targets, {"targets_source": "x"})
    np.testing.assert_allclose(moved.model.keypoint_regressor.toarray(), with_them.model.keypoint_regressor.toarray())
    assert (
        moved.model.metadata["keypoints_learned"]
        == int(targets[2].sum())
        == with_them.model.metadata["keypoints_learned"]
    )
    assert moved.model.metadata["targets_source"] == "x" and plain.model.metadata.get("targets_source") is None
    back = adam_with_targets(with_them, base, None)  # the learned rows back to the hand-made keypoints
    np.testing.assert_allclose(back.model.keypoint_regressor.toarray(), plain.model.keypoint_regressor.toarray())
    assert back.model.metadata["keypoints_learned"] == 0
    np.testing.assert_array_equal(back.model.verts_template, with_them.model.verts_template)


def test_targets_of_another_layout_are_refused(build):
    base, args, (index, weight, learned) = build
    plain = build_adam(*args, joint_samples=8)
    with pytest.raises(ValueError, match=r"targets: vertex_index \(3, 3\).*expected \("):
        adam_with_targets(plain, base, (index[:3], weight[:3], learned[:3]))
