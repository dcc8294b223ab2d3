"""Learned detection targets (tasks.adam.regressor): a known sparse regressor is recovered from noisy samples."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation
from totalcapture.tasks.adam.regressor import (
    apply_regressor,
    learn_keypoint_regressor,
    mean_position_baseline,
    regressor_error,
)

N_VERTS, N_KP, SUPPORT = 400, 6, 4


def _population(n_samples: int, seed: int, truth: sp.csr_array | None = None, noise: float = 3e-4):
    """Meshes (sample, vertex, 3): a random point set under random rigid motions, bends and 5 mm jitter; keypoints
    from the true regressor plus `noise` metres of Gaussian noise."""
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.25, 0.25, size=(N_VERTS, 3))
    if truth is None:
        rows, cols, vals = [], [], []
        for k, centre in enumerate(rng.choice(N_VERTS, N_KP, replace=False)):
            near = np.argsort(np.linalg.norm(base - base[centre], axis=1))[:10]
            pick = rng.choice(near, SUPPORT, replace=False)
            rows += [k] * SUPPORT
            cols += pick.tolist()
            vals += rng.dirichlet(np.full(SUPPORT, 2.0)).tolist()
        truth = sp.csr_array((vals, (rows, cols)), shape=(N_KP, N_VERTS))
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(rng.normal(0, 0.4, size=(n_samples, 3))).as_matrix()  # (S, 3, 3)
    bend = rng.normal(0, 0.3, size=(n_samples, 1, 3)) * base[None, :, [1]] ** 2  # smooth non-rigid part
    local = base[None] + bend + rng.normal(0, 5e-3, size=(n_samples, N_VERTS, 3))
    verts = np.einsum("sab,svb->sva", rot, local) + rng.uniform(-1, 1, size=(n_samples, 1, 3))
    kps = apply_regressor(truth, verts) + rng.normal(0, noise, size=(n_samples, N_KP, 3))
    return verts, kps, np.ones((n_samples, N_KP), dtype=bool), truth


@pytest.fixture(scope="module")
def learned():
    verts, kps, valid, truth = _population(60, seed=1)
    return learn_keypoint_regressor(verts, kps, valid, radius=0.15, max_support=8), truth


def test_rows_are_sparse_non_negative_and_sum_to_one(learned):
    reg, _ = learned
    assert isinstance(reg, sp.csr_array) and reg.shape == (N_KP, N_VERTS)
    assert reg.data.min() > 0
    assert np.abs(reg.sum(axis=1) - 1.0).max() < 1e-6
    assert np.diff(reg.indptr).max() <= 8


def test_recovers_the_known_sparse_regressor(learned):
    reg, truth = learned
    diff = np.abs(reg.toarray() - truth.toarray()).sum(axis=1)  # L1 per row
    assert diff.max() < 0.1, diff
    # the true support is found: every true vertex carries weight
    assert np.all(reg.toarray()[truth.toarray() > 0.05] > 0.02)


def test_beats_the_mean_position_and_nearest_vertex_baselines_on_held_out_samples(learned):
    reg, truth = learned
    verts, kps, valid, _ = _population(40, seed=2, truth=truth)
    err = regressor_error(reg, verts, kps, valid)
    mean_pos = mean_position_baseline(kps, valid)
    err_mean = float(np.sqrt(((kps - mean_pos[None]) ** 2).sum(axis=2).mean()))
    nearest = np.argmin(np.linalg.norm(verts.mean(0)[None] - kps.mean(0)[:, None], axis=2), axis=1)
    one_hot = sp.csr_array((np.ones(N_KP), (np.arange(N_KP), nearest)), shape=(N_KP, N_VERTS))
    err_nearest = regressor_error(one_hot, verts, kps, valid)
    assert err < 1e-3  # noise is 0.3 mm per axis (0.52 mm RMS in 3D)
    assert err < 0.2 * err_nearest < err_mean


def test_max_support_prunes_and_keeps_the_constraints():
    verts, kps, valid, _ = _population(60, seed=3)
    reg = learn_keypoint_regressor(verts, kps, valid, radius=0.15, max_support=2)
    assert np.diff(reg.indptr).max() <= 2
    assert reg.data.min() > 0 and np.abs(reg.sum(axis=1) - 1.0).max() < 1e-6


def test_invalid_samples_are_ignored():
    verts, kps, valid, truth = _population(60, seed=4)
    valid[::3, 0] = False
    kps[::3, 0] = np.nan  # garbage where invalid must not matter
    reg = learn_keypoint_regressor(verts, kps, valid, radius=0.15, max_support=8)
    assert np.abs(reg.toarray()[0] - truth.toarray()[0]).sum() < 0.1


def test_bad_input_gives_clear_errors():
    verts, kps, valid, _ = _population(10, seed=5)
    with pytest.raises(ValueError, match=r"keypoints: shape \(9, 6, 3\), expected \(10, keypoint, 3\)"):
        learn_keypoint_regressor(verts, kps[:9], valid)
    with pytest.raises(ValueError, match=r"verts: shape"):
        learn_keypoint_regressor(verts[..., :2], kps, valid)
    with pytest.raises(ValueError, match=r"valid: shape"):
        learn_keypoint_regressor(verts, kps, valid[:, :3])
    few = valid.copy()
    few[3:, 2] = False
    with pytest.raises(ValueError, match=r"1 keypoint\(s\) have fewer than min_samples = 5 valid samples: 'c' \(3\)"):
        learn_keypoint_regressor(verts, kps, few, keypoint_names=list("abcdef"))
    far = kps.copy()
    far[:, 1] += 10.0
    with pytest.raises(ValueError, match=r"keypoint '1': no vertex within radius = 0.1 m"):
        learn_keypoint_regressor(verts, far, valid)
    nan = kps.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ValueError, match=r"sample 0, keypoint '0' is marked valid but not finite"):
        learn_keypoint_regressor(verts, nan, valid)


def _blurred(n_samples: int, seed: int):
    """A keypoint 4 mm off vertex 0 (which moves with the pose) and vertex 1, which sits 3 cm to one side or the
    other in every sample, so that on the samples' mean mesh it lies on the keypoint's mean position (the blur of a
    finger seen in different poses); vertices 2.. are far away."""
    rng = np.random.default_rng(seed)
    p = np.array([0.05, 0.0, 0.0]) + rng.normal(0, 0.005, (n_samples, 3))
    side = np.where(np.arange(n_samples) % 2 == 0, 1.0, -1.0)[:, None] * np.array([0.0, 0.03, 0.0])
    far = np.array([0.3, 0.3, 0.3]) + rng.normal(0, 0.01, (n_samples, 10, 3))
    offset = np.array([0.004, 0.0, 0.0])
    verts = np.concatenate([p[:, None], (p.mean(axis=0) + offset + side)[:, None], far], axis=1)
    return verts, (p + offset)[:, None], np.ones((n_samples, 1), bool)


def test_per_sample_candidates_keep_to_vertices_near_the_keypoint_in_every_pose():
    """With one candidate: on the mean mesh the nearest vertex is the one the blur puts there (3 cm off in every
    sample); the per-sample median distance picks the vertex that moves with the keypoint."""
    verts, kps, valid = _blurred(40, 0)
    held_v, held_k, _ = _blurred(20, 1)
    err, support = {}, {}
    for how in ("mean_mesh", "per_sample"):
        reg = learn_keypoint_regressor(verts, kps, valid, radius=0.05, max_support=1, max_candidates=1, candidates=how)
        support[how] = sorted(reg.indices.tolist())
        err[how] = np.linalg.norm(apply_regressor(reg, held_v) - held_k, axis=-1).mean()
    assert support == {"mean_mesh": [1], "per_sample": [0]}, support
    assert err["per_sample"] < 0.0045 and err["mean_mesh"] > 0.025, err
    with pytest.raises(ValueError, match="candidates: 'x'"):
        learn_keypoint_regressor(verts, kps, valid, candidates="x")
