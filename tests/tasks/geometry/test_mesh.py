"""Mesh utilities: normals, adjacency, shared edges, closest points (both variants), ray casting, distances."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from totalcapture.tasks.geometry.mesh import (
    barycentric_matrix,
    cast_rays,
    closest_points_barycentric,
    closest_points_exact,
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
