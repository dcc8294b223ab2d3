"""A multiview-stereo-like point cloud fused from rendered depth maps.

Each fitting view's depth map is sampled every `stride` pixels and back-projected; the samples of all views are
fused in a voxel grid (one point per voxel: the mean of its samples, the mean of their surface normals). Voxels
seen by fewer than `min_views` views are dropped (holes where few views see the surface, as MVS needs several
views to agree), hand and face voxels are thinned (MVS is sparser there), every point gets isotropic Gaussian
noise, normals a small random tilt, and a fraction of outliers is scattered around the subject.

Realism options (issue 12): `normals="estimated"` replaces the mesh normals by PCA normals of each point's
neighbourhood in the fused cloud (open3d), oriented towards the cameras that saw the voxel; `static_points` adds
the floor and clutter objects of the studio (`floor_points`, `clutter_points`) with the same point noise.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.tasks.geometry.camera import CameraArrays, undistort_pixels
from totalcapture.tasks.sim.render import ViewHits, interpolate


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """A fused point cloud, world frame."""

    points: np.ndarray
    """(point, 3) float32 metres."""
    normals: np.ndarray
    """(point, 3) float32 unit normals (pointing out of the surface, towards the cameras that saw it)."""
    views: np.ndarray
    """(point,) int16 number of views that saw the voxel (0 for outliers)."""


def backproject(hits: ViewHits, camera: CameraArrays, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of the hit pixels of one view on a `stride` grid.

    Args:
        hits: the view's ray-cast result. camera: its camera (view = 1).

    Returns:
        points_world (N, 3) metres, triangle (N,), bary (N, 2) of the samples.
    """
    depth = hits.depth[::stride, ::stride]
    tri = hits.triangle[::stride, ::stride]
    sel = tri >= 0
    vv, uu = np.nonzero(sel)
    uv = np.stack([uu * stride, vv * stride], axis=-1).astype(np.float64)[None]
    xy = undistort_pixels(uv, camera.K, camera.dist)[0]  # (N, 2)
    R, t = camera.R[0], camera.t[0]
    z = depth[sel].astype(np.float64)
    points_cam = np.concatenate([xy * z[:, None], z[:, None]], axis=1)
    points_world = (points_cam - t) @ R  # R^T (x - t) for row vectors
    return points_world, tri[sel], hits.bary[::stride, ::stride][sel]


def fuse_point_cloud(
    views_hits: list[ViewHits],
    cameras: CameraArrays,
    faces: np.ndarray,
    normals_world: np.ndarray,
    vertex_sparse_region: np.ndarray,
    rng: np.random.Generator,
    stride: int = 2,
    voxel_size: float = 0.008,
    min_views: int = 3,
    sigma: float = 0.003,
    outlier_rate: float = 0.01,
    keep_hands: float = 0.35,
    keep_face: float = 0.6,
    normal_noise: float = 0.08,
    normals: str = "mesh",
    static_points: tuple[np.ndarray, np.ndarray] | None = None,
) -> PointCloud:
    """Fuse the depth maps of the fitting views into an MVS-like point cloud (module docstring).

    Args:
        views_hits: one `ViewHits` per fitting view.
        cameras: those views' cameras.
        faces: (triangle, 3) mesh triangles; normals_world: (vertex, 3) unit vertex normals, world frame.
        vertex_sparse_region: (vertex,) int8: 0 body, 1 hand, 2 face (thinned with keep_hands / keep_face).
        rng: random generator (thinning, noise, outliers).
        stride: depth-map sampling step, pixels. voxel_size: fusion voxel edge, metres.
        min_views: minimum number of views that saw a voxel. sigma: point noise, metres.
        outlier_rate: outliers as a fraction of the kept points. normal_noise: normal tilt sigma, radians.
        normals: "mesh" (interpolated mesh normals, tilted) or "estimated" (from the cloud, oriented towards the
            cameras that saw each voxel; no extra tilt).
        static_points: (points (N, 3), normals (N, 3)) of the floor and clutter, world, added with the point noise.
    """
    if normals not in ("mesh", "estimated"):
        raise ValueError(f"normals: expected 'mesh' or 'estimated', got {normals!r}")
    if len(views_hits) != cameras.n_views:
        raise ValueError(f"views_hits: {len(views_hits)} views, expected {cameras.n_views} (one per camera)")
    pts, tris, barys, view_of = [], [], [], []
    for v, hits in enumerate(views_hits):
        p, tri, b = backproject(hits, cameras.select(v), stride)
        pts.append(p)
        tris.append(tri)
        barys.append(b)
        view_of.append(np.full(p.shape[0], v, dtype=np.int64))
    points = np.concatenate(pts)
    if points.shape[0] == 0:
        empty = np.zeros((0, 3), dtype=np.float32)
        return PointCloud(empty, empty.copy(), np.zeros(0, dtype=np.int16))
    tri = np.concatenate(tris)
    bary = np.concatenate(barys)
    view_of = np.concatenate(view_of)
    normals_s = interpolate(normals_world, faces, tri, bary)
    centres = -np.einsum("vba,vb->va", cameras.R, cameras.t)  # (view, 3)
    region = vertex_sparse_region[faces[tri, 0]]

    # voxel fusion: voxel id per sample, then per-voxel means and distinct-view counts
    cell = np.floor(points / voxel_size).astype(np.int64)
    cell -= cell.min(axis=0)
    extent = cell.max(axis=0) + 1
    key = (cell[:, 0] * extent[1] + cell[:, 1]) * extent[2] + cell[:, 2]  # one int64 per voxel (row-major)
    _, voxel, counts = np.unique(key, return_inverse=True, return_counts=True)
    voxel = voxel.ravel()
    n_vox = counts.shape[0]
    mean = np.stack([np.bincount(voxel, weights=points[:, d], minlength=n_vox) for d in range(3)], axis=1)
    mean /= counts[:, None]
    if normals == "estimated":  # the sum of the directions towards the cameras that saw the voxel's samples
        to_cam = centres[view_of] - points
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        normals_s = to_cam
    nsum = np.stack([np.bincount(voxel, weights=normals_s[:, d], minlength=n_vox) for d in range(3)], axis=1)
    pair = np.unique(voxel * cameras.n_views + view_of)
    n_views = np.bincount(pair // cameras.n_views, minlength=n_vox)
    reg = np.zeros(n_vox, dtype=np.int64)
    reg[voxel] = region  # any sample's region (voxels are small)

    keep = n_views >= min_views
    u = rng.random(n_vox)
    keep &= ~((reg == 1) & (u >= keep_hands)) & ~((reg == 2) & (u >= keep_face))
    mean, nsum, n_views = mean[keep], nsum[keep], n_views[keep]
    nrm = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-12)
    mean = mean + rng.normal(scale=sigma, size=mean.shape)
    if static_points is not None and len(static_points[0]):
        sp, sn = static_points
        mean = np.concatenate([mean, sp + rng.normal(scale=sigma, size=sp.shape)])
        nrm = np.concatenate([nrm, sn])
        n_views = np.concatenate([n_views, np.full(len(sp), min_views, dtype=n_views.dtype)])
    if normals == "estimated":
        nrm = estimate_normals(mean, nrm, 3.0 * voxel_size)
    else:
        nrm = nrm + rng.normal(scale=normal_noise, size=nrm.shape)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

    n_out = int(rng.binomial(mean.shape[0], outlier_rate)) if mean.shape[0] else 0
    if n_out:
        lo, hi = mean.min(axis=0) - 0.15, mean.max(axis=0) + 0.15
        out_pts = rng.uniform(lo, hi, size=(n_out, 3))
        out_nrm = rng.normal(size=(n_out, 3))
        out_nrm /= np.linalg.norm(out_nrm, axis=1, keepdims=True)
        mean = np.concatenate([mean, out_pts])
        nrm = np.concatenate([nrm, out_nrm])
        n_views = np.concatenate([n_views, np.zeros(n_out, dtype=n_views.dtype)])
    return PointCloud(mean.astype(np.float32), nrm.astype(np.float32), n_views.astype(np.int16))


def estimate_normals(points: np.ndarray, orient: np.ndarray, radius: float, max_nn: int = 20) -> np.ndarray:
    """(N, 3) unit PCA normals of each point's neighbourhood (radius metres, at most `max_nn` neighbours; open3d),
    flipped to agree with `orient` (N, 3) (e.g. the directions towards the cameras)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    n = np.asarray(pc.normals)
    if n.shape[0] != points.shape[0]:  # open3d leaves normals empty when no neighbour search was possible
        return orient / np.maximum(np.linalg.norm(orient, axis=1, keepdims=True), 1e-12)
    flip = np.einsum("nd,nd->n", n, orient) < 0
    n[flip] *= -1.0
    return n


def floor_points(centre_xz: np.ndarray, radius: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and normals (N, 3) of the floor y = 0 (world y down: normals -y) on a `spacing` grid within
    `radius` of `centre_xz` (2,), metres."""
    g = np.arange(-radius, radius + 1e-9, spacing)
    xx, zz = np.meshgrid(g, g, indexing="ij")
    keep = xx**2 + zz**2 <= radius**2
    pts = np.stack([xx[keep] + centre_xz[0], np.zeros(keep.sum()), zz[keep] + centre_xz[1]], axis=1)
    nrm = np.tile([0.0, -1.0, 0.0], (len(pts), 1))
    return pts, nrm


def clutter_points(
    rng: np.random.Generator,
    centre_xz: np.ndarray,
    n_objects: int,
    spacing: float,
    distance: tuple[float, float] = (0.9, 1.6),
) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals (N, 3) of `n_objects` boxes (edges 0.2-0.6 m) standing on the floor at
    `distance` metres from `centre_xz`, sampled on a `spacing` grid over their five visible faces, world frame."""
    pts, nrms = [np.zeros((0, 3))], [np.zeros((0, 3))]
    for _ in range(n_objects):
        size = rng.uniform(0.2, 0.6, 3)
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(*distance)
        c = np.array([centre_xz[0] + dist * np.cos(ang), -size[1] / 2, centre_xz[1] + dist * np.sin(ang)])
        for axis in range(3):
            for sign in (-1.0, 1.0):
                if axis == 1 and sign > 0:
                    continue  # the bottom face lies on the floor
                a, b = [k for k in range(3) if k != axis]
                ga = np.arange(-size[a] / 2, size[a] / 2 + 1e-9, spacing)
                gb = np.arange(-size[b] / 2, size[b] / 2 + 1e-9, spacing)
                A, B = np.meshgrid(ga, gb, indexing="ij")
                p = np.zeros((A.size, 3))
                p[:, a], p[:, b], p[:, axis] = A.ravel(), B.ravel(), sign * size[axis] / 2
                n = np.zeros_like(p)
                n[:, axis] = sign
                pts.append(p + c)
                nrms.append(n)
    return np.concatenate(pts), np.concatenate(nrms)
