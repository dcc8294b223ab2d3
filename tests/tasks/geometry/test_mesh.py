"""Mesh utilities: normals, adjacency, shared edges, closest points (both variants), ray casting, distances."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from totalcapture.tasks.geometry.mesh import (
    barycentric_matrix,
    cast_rays,
    closest_on_triangles,
    closest_points_barycentric,
    closest_points_exact,
    match_to_cloud,
    point_to_surface,
    raycasting_scene,
    shared_edge_vertices,
    vertex_adjacency,
    vertex_normals,
)


def _sphere(centre=(0.0, -1.0, 0.0), radius=0.3):
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=30)
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.triangles, dtype=np.int64)


def test_vertex_normals_point_outwards():
    verts, faces = _sphere()
    n = vertex_normals(verts, faces)
    radial = (verts - [0.0, -1.0, 0.0]) / 0.3
    assert np.all(np.einsum("vd,vd->v", n, radial) > 0.99)


def test_adjacency_is_symmetric_and_matches_edges():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    a = vertex_adjacency(faces, 5).toarray()
    assert np.array_equal(a, a.T) and set(a.ravel()) <= {0.0, 1.0}
    assert a[0, 2] == 1 and a[1, 3] == 0 and a[4].sum() == 0 and a.sum() == 2 * 5


def test_shared_edge_vertices():
    faces = np.array([[0, 1, 2], [0, 2, 3], [3, 2, 4]])
    assert shared_edge_vertices(faces, np.array([1, 0, 0], bool), np.array([0, 1, 1], bool)).tolist() == [0, 2]
    assert shared_edge_vertices(faces, np.array([1, 0, 0], bool), np.array([0, 0, 1], bool)).size == 0


def test_closest_points_lie_on_the_surface_and_agree():
    verts, faces = _sphere()
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    query = [0.0, -1.0, 0.0] + d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.1, 0.6, (200, 1))
    tri, bary, pts = closest_points_barycentric(verts, faces, query)
    tri_e, bary_e = closest_points_exact(verts, faces, query)
    assert np.array_equal(tri, tri_e)
    for b in (bary, bary_e):
        assert np.all(b >= -1e-6) and np.allclose(b.sum(1), 1.0)
    pts_e = np.einsum("nk,nka->na", bary_e, verts[faces[tri_e]])
    np.testing.assert_allclose(pts, pts_e, atol=1e-6)
    np.testing.assert_allclose(point_to_surface(query, verts, faces), np.linalg.norm(query - pts, axis=1), atol=1e-5)
    m = barycentric_matrix(faces, tri, bary, len(verts))
    np.testing.assert_allclose(m @ verts, pts, atol=1e-12)


def test_exact_closest_point_is_exact_at_corners_and_edges():
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2]])
    _, b = closest_points_exact(verts, faces, np.array([[-1.0, -1.0, 0.3], [0.5, -1.0, 0.0], [0.2, 0.2, 1.0]]))
    assert b[0].tolist() == [1.0, 0.0, 0.0]
    assert b[1].tolist() == [0.5, 0.5, 0.0]
    np.testing.assert_allclose(b[2], [0.6, 0.2, 0.2])


def test_cast_rays_hits_and_misses():
    verts, faces = _sphere(centre=(0.0, 0.0, 0.0), radius=1.0)
    scene = raycasting_scene(verts, faces)
    origins = np.array([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0]])
    hits = cast_rays(scene, origins, np.array([0.0, 0.0, 1.0]))
    assert hits.triangle[0] >= 0 and hits.triangle[1] == -1 and np.isinf(hits.t_hit[1])
    assert abs(hits.t_hit[0] - 4.0) < 0.02 and hits.normal[0, 2] < -0.99
    grid = cast_rays(scene, np.zeros((4, 5, 3)) + [0.0, 0.0, -5.0], np.array([0.0, 0.0, 1.0]))
    assert grid.t_hit.shape == (4, 5) and grid.uv.shape == (4, 5, 2)


def test_scene_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"verts, faces: expected \(vertex, 3\)"):
        raycasting_scene(np.zeros((4, 2)), np.zeros((1, 3), int))


def test_closest_on_triangles_matches_a_dense_search_in_every_region():
    rng = np.random.default_rng(1)
    a, b, c = (rng.normal(size=(300, 3)) for _ in range(3))
    p = rng.normal(size=(300, 3)) * 2.0  # many fall outside: corner and edge regions too
    w = closest_on_triangles(p, a, b, c)
    assert np.all(w >= -1e-12) and np.allclose(w.sum(1), 1.0)
    got = np.linalg.norm(w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c - p, axis=1)
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = u + v <= 1.0
    u, v = u[keep], v[keep]
    grid = a[:, None] + u[None, :, None] * (b - a)[:, None] + v[None, :, None] * (c - a)[:, None]  # (300, G, 3)
    dense = np.linalg.norm(grid - p[:, None], axis=2).min(1)
    assert np.all(got <= dense + 1e-12)  # never worse than any sampled point
    np.testing.assert_allclose(got, dense, atol=2e-2)
    regions = {tuple(np.flatnonzero(np.abs(x) < 1e-15)) for x in w}
    assert {(), (0,), (1,), (2,), (0, 1), (0, 2), (1, 2)} <= regions  # inside, three edges, three corners


def test_match_to_cloud_gates_distance_and_normal_angle():
    query = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    up = np.tile([0.0, 0.0, 1.0], (3, 1))
    tilt = np.radians(50.0)
    points = np.array([[0.0, 0.0, 0.01], [1.0, 0.0, 0.01], [2.5, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [np.sin(tilt), 0.0, np.cos(tilt)], [0.0, 0.0, 1.0]])
    matched, idx = match_to_cloud(query, up, points, normals, max_distance=0.1, max_normal_angle_deg=45.0)
    assert matched.tolist() == [True, False, False] and idx.tolist() == [0, 0, 0]
    matched, idx = match_to_cloud(query, up, points, normals, max_distance=0.1, max_normal_angle_deg=60.0)
    assert matched.tolist() == [True, True, False] and idx[:2].tolist() == [0, 1]
    matched, _ = match_to_cloud(query, None, points, None, max_distance=1.0)
    assert matched.all()
    matched, idx = match_to_cloud(query, up, np.zeros((0, 3)), np.zeros((0, 3)), 1.0, 45.0)
    assert not matched.any() and idx.shape == (3,)
