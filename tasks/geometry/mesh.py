"""Triangle-mesh utilities: vertex normals, adjacency, closest points, ray casting (the one open3d scene helper).

Meshes are ``verts`` (vertex, 3) float64 metres and ``faces`` (triangle, 3) int vertex indices, counter-clockwise
seen from outside. Barycentric weights ``bary`` (..., 3) weight the triangle's corners ``faces[tri, 0..2]``.
open3d's `RaycastingScene` works in float32; every function here that uses it says so. open3d is imported inside
the functions that need it (capture code imports this module for `vertex_normals` alone).
"""

from __future__ import annotations

import collections
import hashlib
import threading
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    import open3d as o3d

INVALID_ID = np.uint32(0xFFFFFFFF)
"""open3d's primitive id of a ray that hits nothing."""


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(vertex, 3) unit area-weighted vertex normals of a triangle mesh (counter-clockwise = outside)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = np.cross(b - a, c - a)  # (T, 3), |fn| = 2 area
    n = np.zeros_like(verts)
    for k in range(3):
        for d in range(3):
            n[:, d] += np.bincount(faces[:, k], weights=fn[:, d], minlength=verts.shape[0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def vertex_adjacency(faces: np.ndarray, num_verts: int) -> sp.csr_array:
    """(V, V) symmetric 0/1 adjacency of a triangle mesh."""
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    a = sp.csr_array((np.ones(i.size), (i, j)), shape=(num_verts, num_verts))
    a.data[:] = 1.0
    return a


def shared_edge_vertices(faces: np.ndarray, mask_a: np.ndarray, mask_b: np.ndarray) -> np.ndarray:
    """Sorted vertex indices on the edges shared by a triangle of `mask_a` and one of `mask_b` ((triangle,) bool)."""

    def edges(mask):
        f = faces[mask]
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        return {tuple(sorted(x)) for x in e.tolist()}

    shared = edges(mask_a) & edges(mask_b)
    return np.unique(np.array(sorted(shared), dtype=np.int64).ravel())


def barycentric_matrix(faces: np.ndarray, tri: np.ndarray, bary: np.ndarray, n_verts: int) -> sp.csr_array:
    """(Q, n_verts) sparse interpolation matrix of surface points (tri (Q,), bary (Q, 3))."""
    rows = np.repeat(np.arange(len(tri)), 3)
    m = sp.csr_array((bary.ravel(), (rows, faces[tri].ravel())), shape=(len(tri), n_verts))
    m.sum_duplicates()
    m.eliminate_zeros()
    return m


# ------------------------------------------------------------------------------------------------ ray casting
def stack_meshes(verts: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Several meshes of one topology (people) as one mesh.

    Args:
        verts: (mesh, vertex, 3); faces: (triangle, 3) of one mesh; keep: (mesh,) bool, the meshes to keep.
    Returns:
        verts (n * vertex, 3), faces (n * triangle, 3) int64 (the k-th kept mesh's indices offset by k * vertex)
        and mesh (n * vertex,) int64 the index of each vertex's mesh, for the n kept meshes.
    """
    verts = np.asarray(verts)
    keep = np.asarray(keep)
    if verts.ndim != 3 or verts.shape[2] != 3 or keep.shape != verts.shape[:1]:
        raise ValueError(f"verts, keep: expected (mesh, vertex, 3) and (mesh,), got {verts.shape}, {keep.shape}")
    who = np.flatnonzero(keep)
    n_v = verts.shape[1]
    offsets = np.arange(who.size) * n_v  # (n,)
    all_faces = (np.asarray(faces, np.int64)[None] + offsets[:, None, None]).reshape(-1, 3)  # (n * triangle, 3)
    return verts[who].reshape(-1, 3), all_faces, np.repeat(who, n_v)


def raycasting_scene(verts: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An open3d ray-casting scene holding one triangle mesh (stored as float32 vertices, uint32 faces).

    Args:
        verts: (vertex, 3) metres.
        faces: (triangle, 3) vertex indices.
    """
    import open3d as o3d

    verts = np.asarray(verts)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"verts, faces: expected (vertex, 3) and (triangle, 3), got {verts.shape}, {faces.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(verts, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    return scene


class RayHits(NamedTuple):
    """First hits of a batch of rays (leading dims ``...`` those of the rays)."""

    t_hit: np.ndarray
    """(...,) float32: ray parameter of the hit in units of |dir| (inf = miss)."""
    triangle: np.ndarray
    """(...,) int64: hit triangle, -1 = miss."""
    uv: np.ndarray
    """(..., 2) float32: barycentric (u, v) of the hit: point = (1 - u - v) a + u b + v c."""
    normal: np.ndarray
    """(..., 3) float32: unit geometric normal of the hit triangle."""


def cast_rays(
    scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, dirs: np.ndarray, nthreads: int = 0
) -> RayHits:
    """First hits of rays ``origins + s dirs`` (float32 inside open3d).

    Args:
        scene: from `raycasting_scene`.
        origins: (..., 3) metres; dirs: (..., 3); the two broadcast against each other.
        nthreads: open3d threads (0 = all cores).
    """
    import open3d as o3d

    o, d = np.broadcast_arrays(np.asarray(origins), np.asarray(dirs))
    rays = np.concatenate([o, d], axis=-1).astype(np.float32)
    out = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)), nthreads=nthreads)
    prim = out["primitive_ids"].numpy()
    tri = prim.astype(np.int64)
    tri[prim == INVALID_ID] = -1
    return RayHits(out["t_hit"].numpy(), tri, out["primitive_uvs"].numpy(), out["primitive_normals"].numpy())


def segments_occluded(
    scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, dirs: np.ndarray, nthreads: int = 0
) -> np.ndarray:
    """(...,) bool: the segment from ``origins`` to ``origins + dirs`` hits the mesh (any hit, not the first: an
    occlusion test, cheaper than `cast_rays`; float32 inside open3d).

    Args:
        scene: from `raycasting_scene`.
        origins: (..., 3) metres; dirs: (..., 3); the two broadcast against each other.
        nthreads: open3d threads (0 = all cores).
    """
    import open3d as o3d

    o, d = np.broadcast_arrays(np.asarray(origins), np.asarray(dirs))
    rays = np.concatenate([o, d], axis=-1).astype(np.float32)
    hit = scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(rays)), tnear=0.0, tfar=1.0, nthreads=nthreads)
    return hit.numpy().astype(bool)


def point_to_surface(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) in metres from points (N, 3) to the mesh (float32 inside open3d)."""
    import open3d as o3d

    scene = raycasting_scene(verts, faces)
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


# ------------------------------------------------------------------------------------------------ closest points
_TREES: collections.OrderedDict = collections.OrderedDict()
_TREES_LOCK = threading.Lock()
CLOUD_TREES = 64
"""KD-trees a process keeps (`cloud_tree`, about 0.8 MB each at 20k points): the stages that fit one frame's cloud
(identity, fit_icp_1/2, the three flow passes, each solve round) query the same points, and building the tree costs
about twice a query of 2,500 vertices. On the demo (60 frames, synchronous) the fits ask for 316 trees: 8 kept
build 220 of them, 32 build 109, 64 build 60, one per frame."""


def cloud_tree(points: np.ndarray):
    """scipy's `cKDTree` of `points` (N, 3), built once per content among the last `CLOUD_TREES` clouds asked for
    (keyed by a digest of the array: the same answers as a fresh tree)."""
    from scipy.spatial import cKDTree

    points = np.ascontiguousarray(points)
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((points.dtype.str, points.shape)).encode())
    h.update(points.data)
    key = h.digest()
    with _TREES_LOCK:
        tree = _TREES.get(key)
        if tree is not None:
            _TREES.move_to_end(key)
            return tree
    tree = cKDTree(points)
    with _TREES_LOCK:
        _TREES[key] = tree
        while len(_TREES) > CLOUD_TREES:
            _TREES.popitem(last=False)
    return tree


def match_to_cloud(
    query: np.ndarray,
    query_normals: np.ndarray | None,
    points: np.ndarray,
    point_normals: np.ndarray | None,
    max_distance: float,
    max_normal_angle_deg: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The closest cloud point of each query point, kept when it is within `max_distance` and, with both normals
    and an angle given, when its normal is within `max_normal_angle_deg` of the query's (the ICP gate of paper
    §4 and the clothing offsets of §5.2).

    query: (Q, 3) metres, query_normals: (Q, 3) unit or None; points: (N, 3) metres, point_normals: (N, 3) unit or
    None. Returns matched (Q,) bool and index (Q,) int64 into `points` (0 where not matched).
    """
    if points.shape[0] == 0:
        return np.zeros(len(query), bool), np.zeros(len(query), np.int64)
    dist, idx = cloud_tree(points).query(query, k=1, distance_upper_bound=max_distance)
    matched = np.isfinite(dist)
    idx = np.where(matched, idx, 0)
    if max_normal_angle_deg is not None and query_normals is not None and point_normals is not None:
        cos = np.einsum("ma,ma->m", query_normals, point_normals[idx])
        matched &= cos >= np.cos(np.deg2rad(max_normal_angle_deg))
        idx = np.where(matched, idx, 0)
    return matched, idx


def closest_triangles(verts: np.ndarray, faces: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """open3d's closest surface points of `query` (N, 3): triangle (N,) int64 and barycentrics (N, 3) float64 (of
    open3d's float32 answer)."""
    import open3d as o3d

    scene = raycasting_scene(verts, faces)
    res = scene.compute_closest_points(o3d.core.Tensor(np.asarray(query, np.float32)))
    uv = res["primitive_uvs"].numpy().astype(np.float64)
    return res["primitive_ids"].numpy().astype(np.int64), np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)


def closest_points_barycentric(
    verts: np.ndarray, faces: np.ndarray, query: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of `query` (N, 3) on a mesh: triangle (N,) (open3d, float32), barycentrics (N, 3) float64
    of the query's projection onto that triangle clamped to it (open3d's where the projection falls outside),
    points (N, 3)."""
    tri, o3d_bary = closest_triangles(verts, faces, query)
    a, b, c = (verts[faces[tri, k]] for k in range(3))
    q = query
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1.0)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1.0 - bv - bw, bv, bw], 1), 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    outside = (np.stack([1.0 - bv - bw, bv, bw], 1) < -1e-9).any(1)
    bary[outside] = o3d_bary[outside]
    points = np.einsum("nk,nka->na", bary, np.stack([a, b, c], 1))
    return tri, bary, points


def closest_points_exact(verts: np.ndarray, faces: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points: triangle (Q,) found by open3d (float32), barycentrics (Q, 3) float64 of the exact
    closest point of that triangle (Ericson's region test: exact zeros on edges and corners)."""
    query = np.asarray(query, np.float64)
    tri = closest_triangles(verts, faces, query)[0]
    a, b, c = (np.asarray(verts, np.float64)[faces[tri, i]] for i in range(3))
    return tri, closest_on_triangles(query, a, b, c)


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(Q, 3) barycentric weights of the closest point to p on triangle abc (each (Q, 3)), by the Voronoi regions
    of Ericson, Real-Time Collision Detection §5.1.5, in the book's order (the first region that holds wins)."""

    def dot(x, y):
        return np.einsum("qa,qa->q", x, y)

    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    v_in, w_in = vb * denom, vc * denom
    zero, one = np.zeros_like(d1), np.ones_like(d1)
    regions = [  # (condition, barycentrics), tested in order
        ((d1 <= 0) & (d2 <= 0), (one, zero, zero)),
        ((d3 >= 0) & (d4 <= d3), (zero, one, zero)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), (1 - v_ab, v_ab, zero)),
        ((d6 >= 0) & (d5 <= d6), (zero, zero, one)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), (1 - w_ac, zero, w_ac)),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), (zero, 1 - w_bc, w_bc)),
    ]
    out = np.stack([1 - v_in - w_in, v_in, w_in], 1)
    taken = np.zeros(len(d1), bool)
    for cond, weights in regions:
        sel = cond & ~taken
        out[sel] = np.stack(weights, 1)[sel]
        taken |= sel
    return out


def decimate(verts: np.ndarray, faces: np.ndarray, target_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (open3d) to about `target_verts` vertices; returns (verts (V', 3), faces (T', 3) int64)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(verts, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.array(faces, dtype=np.int32)),
    )
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=int(2 * target_verts))
    out.remove_unreferenced_vertices()
    out.remove_degenerate_triangles()
    out.remove_unreferenced_vertices()
    return np.asarray(out.vertices, dtype=np.float64), np.asarray(out.triangles, dtype=np.int64)
