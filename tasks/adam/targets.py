"""The detection-target build over a population (paper §5.1): samples gathered, failed fits gated, rigidly aligned.

`tasks.adam.regressor.learn_keypoint_regressor` picks each keypoint's candidate vertices on the mean mesh of its
samples; subjects captured facing any direction and standing anywhere average to a mesh shrunk across the
horizontal (and arms in different poses to a blur), on which `radius` no longer means metres on the subject. Because
every learned row sums to one, the regressor commutes with any rigid motion applied to a mesh and its keypoints
together (``w @ (V R^T + t) = (w @ V) R^T + t``), so each sample is moved onto a reference sample (Kabsch on all
vertices) before learning; the learned weights are the same for the samples as captured.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.geometry.rotations import procrustes


def fit_keypoint_error(fit_keypoints: np.ndarray, keypoints: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(sample,) median distance (metres) between a fit's own keypoints and the triangulated ones, over the
    keypoints `use` (keypoint,) bool where both are finite; NaN where none are.

    fit_keypoints: (sample, keypoint, 3) metres; keypoints: (sample, keypoint, 3) metres (NaN = unsupported)."""
    d = np.linalg.norm(np.asarray(fit_keypoints, np.float64) - np.asarray(keypoints, np.float64), axis=-1)
    d = np.where(np.asarray(use, bool)[None], d, np.nan)
    out = np.full(d.shape[0], np.nan)
    any_finite = np.isfinite(d).any(axis=1)
    out[any_finite] = np.nanmedian(d[any_finite], axis=1)
    return out


def rigid_to_reference(verts: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample the rotation R (sample, 3, 3) and translation t (sample, 3) with ``verts[s] @ R[s].T + t[s]``
    closest to `reference` in least squares (Kabsch, no reflection).

    verts: (sample, vertex, 3) metres; reference: (vertex, 3) metres (same topology)."""
    verts = np.asarray(verts, np.float64)
    reference = np.asarray(reference, np.float64)
    if verts.ndim != 3 or verts.shape[1:] != reference.shape:
        raise ValueError(f"verts {verts.shape} and reference {reference.shape}: expected (sample, V, 3) and (V, 3)")
    _, rot, t, _ = procrustes(verts, np.broadcast_to(reference, verts.shape))
    return rot, t


def apply_rigid(points: np.ndarray, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(sample, n, 3): ``points[s] @ rot[s].T + t[s]``; NaN stays NaN."""
    return np.einsum("sij,snj->sni", rot, np.asarray(points, np.float64)) + t[:, None]


def nearest_vertex_distance(mean_verts: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(keypoint,) distance (metres) from each position (keypoint, 3) to its nearest vertex of (V, 3); NaN stays."""
    from scipy.spatial import cKDTree

    out = np.full(len(positions), np.nan)
    ok = np.isfinite(positions).all(axis=1)
    if ok.any():
        out[ok] = cKDTree(mean_verts).query(positions[ok])[0]
    return out


def padded_rows(regressor: sp.csr_array, rows: np.ndarray, n_rows: int, support: int) -> tuple[np.ndarray, np.ndarray]:
    """A (learned keypoint, vertex) CSR regressor as fixed-size arrays over every keypoint: vertex indices
    (n_rows, support) int32 (-1 = unused) and weights (n_rows, support) float64 (0 = unused); learned row i goes to
    keypoint rows[i]."""
    index = np.full((n_rows, support), -1, np.int32)
    weight = np.zeros((n_rows, support))
    counts = np.diff(regressor.indptr)
    if counts.size and counts.max() > support:
        raise ValueError(f"regressor rows have up to {counts.max()} non-zeros, more than support = {support}")
    for i, k in enumerate(rows):  # one short row per keypoint (137 at most)
        sl = slice(regressor.indptr[i], regressor.indptr[i + 1])
        n = sl.stop - sl.start
        index[k, :n] = regressor.indices[sl]
        weight[k, :n] = regressor.data[sl]
    return index, weight


def regressor_from_rows(index: np.ndarray, weight: np.ndarray, n_verts: int) -> sp.csr_array:
    """The (keypoint, vertex) CSR regressor of padded rows (`padded_rows`' output)."""
    k, j = np.nonzero(index >= 0)
    return sp.csr_array((weight[k, j], (k, index[k, j])), shape=(index.shape[0], n_verts))
