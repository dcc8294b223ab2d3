"""The shape space (paper §5.3): PCA over unposed meshes -> mean shape and K identity components.

Coefficients are in standard-deviation units (as SMPL's and Adam's betas): ``mesh = mean + basis @ coeffs`` with
``basis[:, :, k] = stddev_k * component_k``, so the coefficients of the training meshes have unit variance and a
model's shape prior is a plain ``|coeffs|^2``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

_RANK_TOL = 1e-10
"""A singular value below this times the largest marks a direction the data does not span."""


@dataclasses.dataclass(frozen=True)
class ShapeSpace:
    """A linear shape space: mean (vertex, 3), orthonormal components and their standard deviations."""

    mean: np.ndarray
    """(vertex, 3) float64, metres: the mean unposed mesh."""
    components: np.ndarray
    """(component, vertex, 3) float64: orthonormal directions (as flattened (vertex * 3,) vectors), by variance."""
    stddev: np.ndarray
    """(component,) float64, metres: standard deviation of the training meshes along each component."""
    explained_variance_ratio: np.ndarray
    """(component,) float64: each component's share of the training meshes' total variance."""

    @property
    def basis(self) -> np.ndarray:
        """(vertex, 3, component) metres per unit coefficient (the `BodyModel.shapedirs` layout)."""
        return np.moveaxis(self.components * self.stddev[:, None, None], 0, 2)

    def project(self, verts: np.ndarray) -> np.ndarray:
        """(mesh, component) coefficients (standard-deviation units) of meshes (mesh, vertex, 3) metres."""
        verts = self._check(verts, "verts")
        flat = (verts - self.mean).reshape(verts.shape[0], -1)  # (M, 3V)
        return (flat @ self.components.reshape(self.components.shape[0], -1).T) / self.stddev

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """(mesh, vertex, 3) metres from coefficients (mesh, component)."""
        coeffs = np.asarray(coeffs, dtype=np.float64)
        n_k = self.stddev.shape[0]
        if coeffs.ndim != 2 or coeffs.shape[1] != n_k:
            raise ValueError(f"coeffs: shape {coeffs.shape}, expected (mesh, {n_k})")
        flat = (coeffs * self.stddev) @ self.components.reshape(n_k, -1)  # (M, 3V)
        return self.mean + flat.reshape(coeffs.shape[0], *self.mean.shape)

    def _check(self, verts: np.ndarray, name: str) -> np.ndarray:
        verts = np.asarray(verts, dtype=np.float64)
        if verts.ndim != 3 or verts.shape[1:] != self.mean.shape:
            raise ValueError(f"{name}: shape {verts.shape}, expected (mesh, {self.mean.shape[0]}, 3)")
        return verts


def fit_shape_space(verts: np.ndarray, num_components: int) -> ShapeSpace:
    """PCA of unposed meshes (one topology) by a thin SVD of the centred data, float64.

    Args:
        verts: (mesh, vertex, 3) metres, rest pose.
        num_components: K, the number of components kept; needs at least K + 1 meshes spanning K directions.
    """
    verts = np.asarray(verts, dtype=np.float64)
    if verts.ndim != 3 or verts.shape[2] != 3 or verts.shape[1] == 0:
        raise ValueError(f"verts: shape {verts.shape}, expected (mesh, vertex, 3)")
    n_m, n_v, _ = verts.shape
    k = int(num_components)
    if k < 1:
        raise ValueError(f"num_components: {num_components}, expected >= 1")
    if n_m < k + 1:
        raise ValueError(
            f"verts: {n_m} meshes, but num_components = {k} needs at least {k + 1} (the mean takes one degree of "
            "freedom)"
        )
    if not np.isfinite(verts).all():
        bad = int(np.nonzero(~np.isfinite(verts).all(axis=(1, 2)))[0][0])
        raise ValueError(f"verts: mesh {bad} has non-finite coordinates")
    mean = verts.mean(axis=0)
    centred = (verts - mean).reshape(n_m, 3 * n_v)  # (M, 3V)
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)  # sing (min(M, 3V),), vt (., 3V)
    rank = int(np.count_nonzero(sing > _RANK_TOL * max(sing[0], 1e-300)))
    if rank < k:
        raise ValueError(f"verts: the {n_m} meshes span only {rank} shape directions, fewer than num_components = {k}")
    var = sing**2 / (n_m - 1)
    # a deterministic sign: the largest-magnitude entry of each component is positive
    comp = vt[:k]
    sign = np.sign(comp[np.arange(k), np.argmax(np.abs(comp), axis=1)])
    comp = comp * sign[:, None]
    return ShapeSpace(
        mean=mean,
        components=comp.reshape(k, n_v, 3),
        stddev=np.sqrt(var[:k]),
        explained_variance_ratio=var[:k] / var.sum(),
    )
