"""Point-cloud preparation for ICP: unit sanity check, voxel downsampling, normals (pure; open3d geometry)."""

from __future__ import annotations

import numpy as np


class CloudError(ValueError):
    """A point cloud that cannot be used (empty, non-finite, implausible extent)."""


def robust_extent(points: np.ndarray) -> float:
    """Diagonal (same units as points) of the 5-95 percentile bounding box of (N, 3) points."""
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def prepare_cloud(
    points: np.ndarray,
    normals: np.ndarray | None,
    voxel_size: float,
    max_points: int,
    normal_radius: float,
    min_extent: float,
    max_extent: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Check, downsample and give normals to a cloud already converted to metres.

    Args:
        points: (N, 3) metres, world frame. normals: (N, 3) or None (then estimated, oriented away from the
            cloud's centroid axis, which suits a single person).
    Returns (points (M, 3) float32, unit normals (M, 3) float32), M <= max_points.
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudError(f"points: expected shape (N, 3), got {points.shape}")
    finite = np.isfinite(points).all(axis=1)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise CloudError(f"normals: shape {normals.shape} differs from points {points.shape}")
        finite &= np.isfinite(normals).all(axis=1) & (np.linalg.norm(normals, axis=1) > 1e-9)
    points = points[finite]
    normals = None if normals is None else normals[finite]
    if points.shape[0] < 10:
        raise CloudError(f"cloud has {points.shape[0]} usable points")
    extent = robust_extent(points)
    if not (min_extent <= extent <= max_extent):
        hint = " (centimetres read as metres?)" if extent > max_extent else " (millimetres or wrong scale?)"
        raise CloudError(
            f"cloud spans {extent:.3g} m, outside the plausible {min_extent}..{max_extent} m for a person{hint}"
        )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    pcd = pcd.voxel_down_sample(voxel_size)
    if normals is None:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    if normals is None:  # orient away from the vertical axis through the centroid
        centre = pts.mean(axis=0)
        out = pts - centre
        # remove the component along the principal (long) axis so that limbs and torso point outwards
        _, _, vt = np.linalg.svd(out - out.mean(0), full_matrices=False)
        axis = vt[0]
        radial = out - np.outer(out @ axis, axis)
        flip = np.einsum("na,na->n", nrm, radial) < 0
        nrm[flip] *= -1
    if pts.shape[0] > max_points:
        keep = np.linspace(0, pts.shape[0] - 1, max_points).round().astype(np.int64)
        pts, nrm = pts[keep], nrm[keep]
    return pts.astype(np.float32), nrm.astype(np.float32)
