"""Fitting clothes and hair (paper §5.2, eq. 11): a per-vertex displacement along the normal onto the point cloud.

Each vertex moves to ``v_i + n_i delta_i``. The sparse linear least-squares problem behind eq. (11), written with
vertex areas ``m_i`` so that its weights do not depend on the mesh resolution::

    E(delta) = sum_i m_i c_i (delta_i - d_i)^2                       data: d_i = n_i . (p_i - v_i), p_i the
                                                                     closest cloud point, c_i = 1 if it passes
                                                                     the distance / normal-angle gate, else 0
             + ell^4 sum_xyz |L (N delta)_xyz|^2_M                   Laplace-Beltrami smoothness of the
                                                                     displacement field N delta (L = M^-1 S)
             + sum_i m_i (keep_weight [i in keep_mask] + ridge) delta_i^2   W: keep face / hands on the model

``|n_i delta_i - (p_i - v_i)|^2`` equals ``(delta_i - d_i)^2`` up to a constant, so the data rows of eq. (11) are
the first term. ``ell`` (metres) is the smoothing length. The normal equations are one sparse SPD system
(``scipy.sparse.linalg.spsolve``); with no correspondence the right-hand side and so ``delta`` are exactly 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from totalcapture.tasks.geometry.mesh import match_to_cloud, vertex_normals


def cotangent_laplacian(verts: np.ndarray, faces: np.ndarray) -> sp.csr_array:
    """(vertex, vertex) symmetric cotangent Laplacian S: ``(S f)_i = sum_j w_ij (f_j - f_i)``, ``w_ij`` half the
    sum of the cotangents of the angles opposite edge ij (negative semi-definite; rows sum to 0).

    Args:
        verts: (vertex, 3) metres.
        faces: (triangle, 3) int vertex indices.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n_v = verts.shape[0]
    rows, cols, vals = [], [], []
    for k in range(3):  # corner k, opposite edge (i, j)
        i, j, c = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        e1, e2 = verts[i] - verts[c], verts[j] - verts[c]
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        cot = (e1 * e2).sum(axis=1) / np.maximum(cross, 1e-12 * (e1 * e1).sum(axis=1) + 1e-300)
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    off = sp.coo_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_v, n_v)).tocsr()
    off.sum_duplicates()
    diag = sp.diags_array(np.asarray(off.sum(axis=1)).ravel())
    return sp.csr_array(off - diag)


def vertex_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(vertex,) barycentric vertex areas (a third of each incident triangle's area), square metres."""
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=verts.shape[0])


@dataclasses.dataclass(frozen=True)
class NormalOffsets:
    """Result of `fit_normal_offsets`."""

    offsets: np.ndarray
    """(vertex,) float64 metres: delta, the displacement along each vertex normal."""
    normals: np.ndarray
    """(vertex, 3) unit vertex normals of the input surface."""
    matched: np.ndarray
    """(vertex,) bool: the vertex had a cloud correspondence that passed the gates."""
    verts_displaced: np.ndarray
    """(vertex, 3) metres: verts + normals * offsets[:, None]."""


def fit_normal_offsets(
    verts: np.ndarray,
    faces: np.ndarray,
    cloud: np.ndarray,
    cloud_normals: np.ndarray | None = None,
    keep_mask: np.ndarray | None = None,
    max_distance: float = 0.05,
    max_normal_angle_deg: float = 60.0,
    smoothing_length: float = 0.02,
    keep_weight: float = 1e3,
    ridge: float = 1e-6,
    smooth_scalar: bool = False,
) -> NormalOffsets:
    """Per-vertex displacements along the normal that bring a fitted surface onto a point cloud (eq. 11).

    Args:
        verts: (vertex, 3) metres: the fitted (posed) surface, world frame.
        faces: (triangle, 3) int, counter-clockwise seen from outside.
        cloud: (point, 3) metres, world frame.
        cloud_normals: (point, 3) unit outward normals of the cloud, or None (then no angle gate).
        keep_mask: (vertex,) bool: vertices held near the model (face, hands), or None.
        max_distance: metres; a correspondence farther than this is ignored.
        max_normal_angle_deg: degrees; a correspondence whose cloud normal is farther than this from the vertex
            normal is ignored.
        smoothing_length: metres, ell in the module docstring (0 turns the smoothness off).
        keep_weight: weight of ``delta_i^2`` on `keep_mask` vertices, relative to a data term's 1.
        ridge: weight of ``delta_i^2`` everywhere (keeps the system definite where nothing is observed).
        smooth_scalar: smooth the scalar field delta (``|L delta|^2``) instead of the paper's displacement field
            N delta; the paper's form also penalises a uniform offset on a curved surface (``|L n| = 2H``, e.g.
            about 1250 / m^2 on a 4 cm-radius arm), the scalar form does not.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    cloud = np.asarray(cloud, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3 or verts.shape[0] == 0:
        raise ValueError(f"verts: shape {verts.shape}, expected (vertex, 3)")
    n_v = verts.shape[0]
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
        raise ValueError(f"faces: shape {faces.shape}, expected (triangle, 3)")
    if faces.min() < 0 or faces.max() >= n_v:
        raise ValueError(f"faces: indices in [{faces.min()}, {faces.max()}], expected in [0, {n_v})")
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"cloud: shape {cloud.shape}, expected (point, 3)")
    if cloud_normals is not None:
        cloud_normals = np.asarray(cloud_normals, dtype=np.float64)
        if cloud_normals.shape != cloud.shape:
            raise ValueError(f"cloud_normals: shape {cloud_normals.shape}, expected {cloud.shape} like cloud")
    keep = np.zeros(n_v, dtype=bool) if keep_mask is None else np.asarray(keep_mask, dtype=bool)
    if keep.shape != (n_v,):
        raise ValueError(f"keep_mask: shape {keep.shape}, expected ({n_v},)")
    if smoothing_length < 0 or keep_weight < 0 or ridge <= 0:
        raise ValueError(
            f"smoothing_length / keep_weight / ridge: {smoothing_length} / {keep_weight} / {ridge}, expected "
            ">= 0 / >= 0 / > 0"
        )
    normals = vertex_normals(verts, faces)
    data = np.zeros(n_v)
    matched = np.zeros(n_v, dtype=bool)
    if cloud.shape[0]:
        matched, idx = match_to_cloud(verts, normals, cloud, cloud_normals, max_distance, max_normal_angle_deg)
        data = np.where(matched, (normals * (cloud[idx] - verts)).sum(axis=1), 0.0)
    area = vertex_areas(verts, faces)
    area = np.maximum(area, 1e-9 * max(area.max(), 1e-300))  # unreferenced vertices: a tiny, finite mass
    c = matched.astype(np.float64)
    hessian = sp.diags_array(area * (c + keep_weight * keep + ridge))
    if smoothing_length > 0:
        lap = cotangent_laplacian(verts, faces)  # S
        bilap = lap @ sp.diags_array(1.0 / area) @ lap  # S M^-1 S (S symmetric)
        if smooth_scalar:
            smooth = bilap
        else:  # sum over xyz of D_a S M^-1 S D_a, D_a = diag(normals[:, a])
            smooth = sum(sp.diags_array(normals[:, a]) @ bilap @ sp.diags_array(normals[:, a]) for a in range(3))
        hessian = hessian + smoothing_length**4 * smooth
    rhs = area * c * data
    if not rhs.any():
        offsets = np.zeros(n_v)
    else:
        offsets = spla.spsolve(sp.csc_array(hessian), rhs)
    return NormalOffsets(
        offsets=offsets,
        normals=normals,
        matched=matched,
        verts_displaced=verts + normals * offsets[:, None],
    )
