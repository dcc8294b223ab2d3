"""Clothes and hair displacements (tasks.adam.clothing): the cotangent Laplacian and the eq. (11) solve."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay
from totalcapture.tasks.adam.clothing import cotangent_laplacian, fit_normal_offsets, vertex_areas

BUMP_HEIGHT, BUMP_SIGMA = 0.03, 0.1


def _grid(n: int, size: float = 1.0):
    """A flat n x n vertex grid in z = 0 over [-size/2, size/2]^2, two counter-clockwise triangles per cell."""
    u = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, faces


def _interior(verts, margin):
    return np.all(np.abs(verts[:, :2]) < 0.5 - margin, axis=1)


def _bump(xy):
    return BUMP_HEIGHT * np.exp(-(xy**2).sum(axis=1) / (2 * BUMP_SIGMA**2))


def _bump_cloud(seed: int, noise: float = 1e-3):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.5, 0.5, size=(40000, 2))
    return np.column_stack([xy, _bump(xy) + rng.normal(0, noise, len(xy))])


def test_constant_and_linear_fields_have_zero_laplacian_inside_an_irregular_flat_mesh():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, size=(600, 2))
    tri = Delaunay(xy).simplices
    verts = np.column_stack([xy, np.zeros(len(xy))])
    lap = cotangent_laplacian(verts, tri)
    hull = np.zeros(len(xy), dtype=bool)
    hull[Delaunay(xy).convex_hull.ravel()] = True
    inner = ~hull
    assert np.abs(lap @ np.ones(len(xy))).max() < 1e-12
    for field in (xy[:, 0], xy[:, 1], 0.3 * xy[:, 0] - 2.0 * xy[:, 1] + 5.0):
        assert np.abs((lap @ field)[inner]).max() < 1e-10 * np.abs(lap.data).max()
    # but not a quadratic: Laplace-Beltrami of x^2 + y^2 is 4 (exactly so on a regular grid)
    g_verts, g_faces = _grid(21)
    g_lap = cotangent_laplacian(g_verts, g_faces)
    q = (g_verts[:, :2] ** 2).sum(axis=1)
    inside = _interior(g_verts, 0.03)
    np.testing.assert_allclose((g_lap @ q / vertex_areas(g_verts, g_faces))[inside], 4.0, rtol=1e-9)
    assert abs(lap - lap.T).max() < 1e-15 and lap.diagonal().max() < 0


def test_a_bump_on_a_grid_is_recovered():
    verts, faces = _grid(41)
    fit = fit_normal_offsets(verts, faces, _bump_cloud(1), smoothing_length=0.02)
    truth = _bump(verts[:, :2])
    inside = _interior(verts, 0.05)
    err = np.abs(fit.offsets - truth)[inside]
    assert fit.matched.all()
    assert err.max() < 0.1 * BUMP_HEIGHT and np.sqrt((err**2).mean()) < 0.03 * BUMP_HEIGHT
    np.testing.assert_allclose(fit.verts_displaced, verts + fit.normals * fit.offsets[:, None])


def test_smoothing_removes_noise():
    verts, faces = _grid(41)
    cloud = _bump_cloud(2, noise=5e-3)
    truth = _bump(verts[:, :2])
    inside = _interior(verts, 0.05)
    rough = fit_normal_offsets(verts, faces, cloud, smoothing_length=0.0).offsets
    smooth = fit_normal_offsets(verts, faces, cloud, smoothing_length=0.03).offsets
    assert np.abs(smooth - truth)[inside].mean() < 0.7 * np.abs(rough - truth)[inside].mean()


def test_masked_vertices_stay_on_the_model():
    verts, faces = _grid(41)
    keep = np.linalg.norm(verts[:, :2], axis=1) < 0.08  # the top of the bump
    fit = fit_normal_offsets(verts, faces, _bump_cloud(3), keep_mask=keep)
    core = np.linalg.norm(verts[:, :2], axis=1) < 0.05
    assert np.abs(fit.offsets[core]).max() < 0.03 * BUMP_HEIGHT
    ring = (np.linalg.norm(verts[:, :2], axis=1) > 0.2) & _interior(verts, 0.05)
    np.testing.assert_allclose(fit.offsets[ring], _bump(verts[ring, :2]), atol=0.1 * BUMP_HEIGHT)


def test_gates_and_no_correspondence_give_zero():
    verts, faces = _grid(21)
    far = _bump_cloud(4) + [0.0, 0.0, 1.0]  # 1 m above
    fit = fit_normal_offsets(verts, faces, far)
    assert not fit.matched.any() and np.array_equal(fit.offsets, np.zeros(len(verts)))
    empty = fit_normal_offsets(verts, faces, np.zeros((0, 3)))
    assert np.array_equal(empty.offsets, np.zeros(len(verts)))
    # a cloud whose normals face away fails the angle gate
    cloud = _bump_cloud(5)
    down = np.tile([0.0, 0.0, -1.0], (len(cloud), 1))
    assert not fit_normal_offsets(verts, faces, cloud, cloud_normals=down).matched.any()
    up = -down
    assert fit_normal_offsets(verts, faces, cloud, cloud_normals=up).matched.all()


def test_the_paper_smoothness_shrinks_a_uniform_layer_on_a_small_sphere_and_the_scalar_one_does_not():
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.04, resolution=30)  # an arm's radius
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    d = np.random.default_rng(8).normal(size=(60000, 3))
    cloud = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True)
    paper = fit_normal_offsets(verts, faces, cloud, smoothing_length=0.02).offsets
    scalar = fit_normal_offsets(verts, faces, cloud, smoothing_length=0.02, smooth_scalar=True).offsets
    assert paper.mean() < 0.009  # shrunk by the |L n|^2 term
    np.testing.assert_allclose(scalar, 0.01, atol=5e-4)


def test_a_uniform_layer_on_a_sphere_is_recovered():
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.15, resolution=30)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    rng = np.random.default_rng(6)
    d = rng.normal(size=(60000, 3))
    cloud = 0.16 * d / np.linalg.norm(d, axis=1, keepdims=True)  # 1 cm of clothing everywhere
    fit = fit_normal_offsets(verts, faces, cloud, smoothing_length=0.02)
    assert (fit.normals * verts).sum(1).min() > 0  # outward normals
    np.testing.assert_allclose(fit.offsets, 0.01, atol=1e-3)


def test_sizes_and_bad_input():
    verts, faces = _grid(11)
    fit = fit_normal_offsets(verts, faces, _bump_cloud(7))
    assert fit.offsets.shape == (121,) and fit.normals.shape == (121, 3) and fit.matched.shape == (121,)
    with pytest.raises(ValueError, match=r"keep_mask: shape \(3,\), expected \(121,\)"):
        fit_normal_offsets(verts, faces, _bump_cloud(7), keep_mask=np.ones(3, bool))
    with pytest.raises(ValueError, match=r"cloud: shape \(5, 2\)"):
        fit_normal_offsets(verts, faces, np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"faces: indices in \[0, 121\], expected in \[0, 121\)"):
        fit_normal_offsets(verts, np.vstack([faces, [0, 1, 121]]), _bump_cloud(7))
    with pytest.raises(ValueError, match=r"cloud_normals: shape"):
        fit_normal_offsets(verts, faces, np.zeros((5, 3)), cloud_normals=np.zeros((4, 3)))
