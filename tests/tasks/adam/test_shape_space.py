"""The PCA shape space (tasks.adam.shape_space): a population from a known low-rank basis is recovered."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.tasks.adam.shape_space import fit_shape_space

N_VERTS, RANK = 300, 5


def _population(n_meshes: int, seed: int, noise: float = 0.0, sample_seed: int | None = None):
    """Meshes mean + basis @ coeffs (+ noise); `seed` fixes the mean and basis, `sample_seed` the coefficients."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(N_VERTS, 3))
    basis, _ = np.linalg.qr(rng.normal(size=(3 * N_VERTS, RANK)))  # (3V, R) orthonormal
    if sample_seed is not None:
        rng = np.random.default_rng(sample_seed)
    coeffs = rng.normal(size=(n_meshes, RANK)) * np.array([0.1, 0.05, 0.03, 0.02, 0.01])
    verts = mean + (coeffs @ basis.T).reshape(n_meshes, N_VERTS, 3)
    return verts + rng.normal(0, noise, size=verts.shape), basis


def test_reconstructs_meshes_of_a_known_low_rank_basis_exactly():
    verts, basis = _population(40, seed=0)
    space = fit_shape_space(verts, RANK)
    np.testing.assert_allclose(space.reconstruct(space.project(verts)), verts, rtol=0, atol=1e-12)
    # the subspace is the generating one: principal angles all zero
    comp = space.components.reshape(RANK, -1)
    cosines = np.linalg.svd(comp @ basis, compute_uv=False)
    np.testing.assert_allclose(cosines, 1.0, atol=1e-10)
    np.testing.assert_allclose(comp @ comp.T, np.eye(RANK), atol=1e-12)
    np.testing.assert_allclose(space.explained_variance_ratio.sum(), 1.0, atol=1e-12)
    assert np.all(np.diff(space.stddev) <= 0)
    # coefficients are in standard-deviation units over the training meshes
    coeffs = space.project(verts)
    np.testing.assert_allclose(coeffs.std(axis=0, ddof=1), 1.0, atol=1e-12)
    assert space.basis.shape == (N_VERTS, 3, RANK)
    np.testing.assert_allclose(space.mean + space.basis @ coeffs[3], verts[3], atol=1e-12)


def test_fewer_components_keep_the_largest_variance_and_held_out_meshes_project():
    verts, basis = _population(60, seed=1, noise=1e-4)
    space = fit_shape_space(verts, 3)
    assert 0.9 < space.explained_variance_ratio.sum() < 1.0
    held_out, _ = _population(10, seed=1, sample_seed=99)  # same mean and basis, new meshes
    err = np.abs(space.reconstruct(space.project(held_out)) - held_out).max()
    full = fit_shape_space(verts, RANK)
    err_full = np.abs(full.reconstruct(full.project(held_out)) - held_out).max()
    assert err_full < 1e-3 < err


def test_clear_errors():
    verts, _ = _population(5, seed=2)
    with pytest.raises(ValueError, match=r"verts: 5 meshes, but num_components = 40 needs at least 41"):
        fit_shape_space(verts, 40)
    with pytest.raises(ValueError, match=r"span only 2 shape directions, fewer than num_components = 3"):
        fit_shape_space(np.concatenate([verts[:3]] * 2), 3)
    with pytest.raises(ValueError, match=r"verts: shape \(5, 300\)"):
        fit_shape_space(verts[..., 0], 2)
    bad = verts.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"mesh 2 has non-finite"):
        fit_shape_space(bad, 2)
    space = fit_shape_space(verts, 2)
    with pytest.raises(ValueError, match=r"coeffs: shape \(4, 3\), expected \(mesh, 2\)"):
        space.reconstruct(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"verts: shape \(1, 10, 3\), expected \(mesh, 300, 3\)"):
        space.project(np.zeros((1, 10, 3)))
