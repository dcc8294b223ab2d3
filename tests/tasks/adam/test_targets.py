"""tasks.adam.targets: rigid alignment of the population's samples, the regressor's padded rows, the fit gate."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation
from totalcapture.tasks.adam.regressor import apply_regressor, learn_keypoint_regressor
from totalcapture.tasks.adam.targets import (
    apply_rigid,
    fit_keypoint_error,
    padded_rows,
    regressor_from_rows,
    rigid_to_reference,
)


def test_rigid_to_reference_undoes_known_motions_without_reflections():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(300, 3)) * [0.2, 0.8, 0.1]
    rot = Rotation.random(5, random_state=1).as_matrix()
    t = rng.normal(size=(5, 3))
    moved = np.einsum("sij,vj->svi", rot, ref) + t[:, None]
    r, tt = rigid_to_reference(moved, ref)
    np.testing.assert_allclose(apply_rigid(moved, r, tt), np.broadcast_to(ref, moved.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    mirrored = moved * [-1.0, 1.0, 1.0]  # no rotation maps a mirror image onto the reference: stays a rotation
    r, _ = rigid_to_reference(mirrored, ref)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def test_aligned_learning_gives_a_regressor_that_holds_for_the_samples_as_captured():
    """Samples facing every direction: learned on the aligned samples, the rows predict the unaligned ones."""
    rng = np.random.default_rng(2)
    base = rng.uniform(-0.3, 0.3, size=(200, 3))
    near = [np.argsort(np.linalg.norm(base - base[c], axis=1))[:3] for c in (3, 90)]  # local rows, as keypoints
    cols = [*near[0], *near[1][:2]]
    truth = sp.csr_array(([0.5, 0.3, 0.2, 0.6, 0.4], ([0, 0, 0, 1, 1], cols)), shape=(2, 200))
    local = base[None] + rng.normal(0, 0.01, size=(40, 200, 3))
    rot = Rotation.from_euler("y", rng.uniform(-np.pi, np.pi, (40, 1))).as_matrix()
    verts = np.einsum("sij,svj->svi", rot, local) + rng.uniform(-1, 1, size=(40, 1, 3))
    kps = apply_regressor(truth, verts)
    r, t = rigid_to_reference(verts, verts[0])
    reg = learn_keypoint_regressor(
        apply_rigid(verts, r, t), apply_rigid(kps, r, t), np.ones((40, 2), bool), radius=0.15, max_support=8
    )
    np.testing.assert_allclose(apply_regressor(reg, verts), kps, atol=1e-6)
    index, weight = padded_rows(reg, np.array([4, 1]), 6, 8)
    assert index.shape == (6, 8) and np.all(index[[0, 2, 3, 5]] == -1) and np.all(weight[[0, 2, 3, 5]] == 0)
    back = regressor_from_rows(index, weight, 200)
    np.testing.assert_allclose(back.toarray()[[4, 1]], reg.toarray(), atol=0)


def test_fit_keypoint_error_is_the_median_over_the_used_keypoints():
    fit = np.zeros((2, 4, 3))
    det = np.zeros((2, 4, 3))
    det[0, :, 0] = [0.01, 0.02, 0.03, 5.0]  # keypoint 3 is not used
    det[1] = np.nan
    err = fit_keypoint_error(fit, det, np.array([True, True, True, False]))
    np.testing.assert_allclose(err[0], 0.02)
    assert np.isnan(err[1])
