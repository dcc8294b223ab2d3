"""Regressing detection targets (paper §5.1): sparse, non-negative vertex weightings that predict detections.

Given fitted meshes and the detector's triangulated keypoints of the same frames, each keypoint k gets a row
``w_k`` of a (keypoint, vertex) matrix with ``w_k >= 0``, ``sum(w_k) = 1`` and at most `max_support` non-zeros,
chosen among the vertices near the keypoint, so that ``w_k @ verts ≈ keypoint_k`` over all frames (the recipe
of SMPL's joint regressor, Loper et al. 2015: non-negative least squares, then keep the largest weights and
solve again).

Solver. For keypoint k with valid frames ``s`` and candidate vertices ``c`` the problem is
``min_w sum_s |sum_i w_i v_si - x_s|^2`` s.t. ``w >= 0, sum w = 1``. Every frame is first centred on the mean
of its candidate vertices ``r_s``: with ``sum w = 1`` this changes nothing (``sum_i w_i (v_si - r_s) = x_s - r_s``)
but removes the common translation that makes the columns nearly collinear. The equality becomes one extra row
``rho * (1^T w) = rho`` with ``rho`` large against the columns' norm, solved by `scipy.optimize.nnls`
(Lawson-Hanson active set, exact for this size); the residual sum error is then removed by dividing by the sum.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls
from scipy.spatial import cKDTree

_SUM_ROW_WEIGHT = 1e3
"""Weight of the sum-to-one row relative to the RMS column norm of the centred system."""


def _solve_simplex_ls(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """w (n,) >= 0 with sum 1 minimising |a w - b|, for a (m, n), b (m,) (centred coordinates, metres)."""
    rho = _SUM_ROW_WEIGHT * max(float(np.sqrt((a * a).sum() / a.shape[1])), 1e-12)
    a_ext = np.vstack([a, np.full((1, a.shape[1]), rho)])
    b_ext = np.concatenate([b, [rho]])
    w, _ = nnls(a_ext, b_ext, maxiter=50 * a.shape[1])
    total = w.sum()
    if total <= 0:
        raise ValueError("keypoint regressor: the non-negative solve returned all-zero weights")
    return w / total


def _per_sample_nearest(verts: np.ndarray, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The `k` vertices with the smallest median (over samples) distance to the samples' detections: distances (k,)
    metres ascending and vertex indices (k,). verts (n, V, 3), x (n, 3) metres."""
    d = np.empty((len(x), verts.shape[1]), np.float32)
    for i in range(len(x)):  # one sample at a time: (V, 3) temporaries, not (n, V, 3)
        d[i] = np.linalg.norm(verts[i] - x[i], axis=1)
    med = np.median(d, axis=0)
    cand = np.argpartition(med, k - 1)[:k] if k < med.size else np.arange(med.size)
    order = np.argsort(med[cand], kind="stable")
    return med[cand][order].astype(np.float64), cand[order]


def learn_keypoint_regressor(
    verts: np.ndarray,
    keypoints: np.ndarray,
    valid: np.ndarray,
    radius: float = 0.1,
    max_support: int = 32,
    max_candidates: int = 256,
    min_samples: int = 5,
    keypoint_names: list[str] | None = None,
    candidates: str = "mean_mesh",
) -> sp.csr_array:
    """Learn a sparse, non-negative, sum-to-one (keypoint, vertex) regressor from fitted meshes and detections.

    Args:
        verts: (sample, vertex, 3) float, metres: the fitted meshes (one topology), world frame.
        keypoints: (sample, keypoint, 3) float, metres: the triangulated detections of the same samples (any
            value where not valid, NaN included).
        valid: (sample, keypoint) bool: which detections to use.
        radius: metres; a keypoint's candidate vertices lie within this distance of its mean detected position
            (distance measured on the mean mesh of its valid samples).
        max_support: the most non-zero weights a row keeps.
        max_candidates: the nearest candidates within `radius` the first solve considers.
        min_samples: fewest valid samples a keypoint needs.
        keypoint_names: (keypoint,) names used in error messages.
        candidates: how "near" is measured: "mean_mesh", the distance of each vertex of the samples' mean mesh to
            the mean detected position; "per_sample", the median over the samples of each vertex's distance to that
            sample's detection. The mean mesh of subjects in different poses blurs the limbs (a finger's nearest
            vertices there belong to other fingers in most poses, and a row built on them follows the pose);
            the per-sample median keeps the vertices that stay near the keypoint in every pose.

    Returns:
        (keypoint, vertex) scipy.sparse CSR float64: rows >= 0, summing to 1, at most `max_support` non-zeros.
    """
    verts = np.asarray(verts, dtype=np.float64)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if verts.ndim != 3 or verts.shape[2] != 3 or verts.shape[1] == 0:
        raise ValueError(f"verts: shape {verts.shape}, expected (sample, vertex, 3)")
    n_s, n_v, _ = verts.shape
    if keypoints.ndim != 3 or keypoints.shape[0] != n_s or keypoints.shape[2] != 3:
        raise ValueError(f"keypoints: shape {keypoints.shape}, expected ({n_s}, keypoint, 3) to match verts")
    n_k = keypoints.shape[1]
    if valid.shape != (n_s, n_k):
        raise ValueError(f"valid: shape {valid.shape}, expected ({n_s}, {n_k}) (sample, keypoint)")
    if not np.isfinite(verts).all():
        raise ValueError("verts: non-finite coordinates")
    if not (radius > 0 and max_support >= 1 and max_candidates >= max_support and min_samples >= 1):
        raise ValueError(
            f"radius / max_support / max_candidates / min_samples: {radius} / {max_support} / {max_candidates} / "
            f"{min_samples}, expected radius > 0, 1 <= max_support <= max_candidates, min_samples >= 1"
        )
    if candidates not in ("mean_mesh", "per_sample"):
        raise ValueError(f"candidates: {candidates!r}; expected 'mean_mesh' or 'per_sample'")
    names = list(keypoint_names) if keypoint_names is not None else [str(k) for k in range(n_k)]
    if len(names) != n_k:
        raise ValueError(f"keypoint_names: {len(names)} names, expected {n_k}")
    bad_valid = valid & ~np.isfinite(keypoints).all(axis=2)
    if bad_valid.any():
        s, k = np.argwhere(bad_valid)[0]
        raise ValueError(f"keypoints: sample {s}, keypoint {names[k]!r} is marked valid but not finite")
    counts = valid.sum(axis=0)
    few = np.nonzero(counts < min_samples)[0]
    if few.size:
        listed = ", ".join(f"{names[k]!r} ({counts[k]})" for k in few[:10])
        raise ValueError(
            f"valid: {few.size} keypoint(s) have fewer than min_samples = {min_samples} valid samples: {listed}"
        )
    rows, cols, vals = [], [], []
    tree, tree_key = None, None
    for k in range(n_k):
        s = np.nonzero(valid[:, k])[0]
        x = keypoints[s, k]  # (n, 3)
        if candidates == "per_sample":
            dist, cand = _per_sample_nearest(verts[s], x, min(max_candidates, n_v))
        else:
            if tree_key is None or not np.array_equal(s, tree_key):  # keypoints valid in the same samples share it
                tree, tree_key = cKDTree(verts[s].mean(axis=0)), s  # the mean mesh (V, 3) of these samples
            dist, cand = tree.query(x.mean(axis=0), k=min(max_candidates, n_v))
            dist, cand = np.atleast_1d(dist), np.atleast_1d(cand)
        cand = cand[dist <= radius]
        if cand.size == 0:
            raise ValueError(
                f"keypoint {names[k]!r}: no vertex within radius = {radius} m of its mean detected position "
                f"(nearest at {dist.min():.3f} m)"
            )
        v = verts[np.ix_(s, cand)]  # (n, c, 3)
        ref = v.mean(axis=1, keepdims=True)  # (n, 1, 3) per-sample centre
        a = np.transpose(v - ref, (0, 2, 1)).reshape(-1, cand.size)  # (n*3, c): row 3s + xyz
        b = (x - ref[:, 0]).reshape(-1)  # (n*3,)
        w = _solve_simplex_ls(a, b)
        if np.count_nonzero(w) > max_support:
            keep = np.sort(np.argsort(-w, kind="stable")[:max_support])
            w_keep = _solve_simplex_ls(a[:, keep], b)
            w = np.zeros_like(w)
            w[keep] = w_keep
        nz = np.nonzero(w)[0]
        rows.append(np.full(nz.size, k))
        cols.append(cand[nz])
        vals.append(w[nz])
    reg = sp.csr_array(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_k, n_v), dtype=np.float64
    )
    reg.sum_duplicates()
    reg.sort_indices()
    return reg


def mean_position_baseline(keypoints: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(keypoint, 3) mean detected position of each keypoint over its valid samples (NaN where none)."""
    keypoints = np.asarray(keypoints, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    x = np.where(valid[..., None], keypoints, 0.0)
    n = valid.sum(axis=0)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return x.sum(axis=0) / n


def regressor_error(regressor: sp.csr_array, verts: np.ndarray, keypoints: np.ndarray, valid: np.ndarray) -> float:
    """RMS distance (metres) between ``regressor @ verts`` and the valid detections, over samples and keypoints.

    Args:
        regressor: (keypoint, vertex) sparse.
        verts: (sample, vertex, 3) metres.
        keypoints: (sample, keypoint, 3) metres.
        valid: (sample, keypoint) bool.
    """
    verts = np.asarray(verts, dtype=np.float64)
    pred = apply_regressor(regressor, verts)
    d2 = ((pred - keypoints) ** 2).sum(axis=2)
    return float(np.sqrt(d2[np.asarray(valid, dtype=bool)].mean()))


def apply_regressor(regressor: sp.csr_array, verts: np.ndarray) -> np.ndarray:
    """(sample, keypoint, 3) metres: ``regressor @ verts[s]`` for each sample of verts (sample, vertex, 3)."""
    verts = np.asarray(verts, dtype=np.float64)
    n_s, n_v, _ = verts.shape
    flat = np.transpose(verts, (1, 0, 2)).reshape(n_v, n_s * 3)  # (V, S*3)
    return np.transpose((regressor @ flat).reshape(-1, n_s, 3), (1, 0, 2))
