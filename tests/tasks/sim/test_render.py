"""Ray-cast rendering: camera dome, exact lens distortion, masks vs depth vs projected meshes, shading."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, vertex_normals
from totalcapture.tasks.sim.render import (
    REGION_SHIRT,
    background_image,
    cast_view,
    dome_cameras,
    mesh_roi,
    random_appearance,
    rasterize_triangles,
    shade_view,
    value_noise,
)

W, H = 320, 240


def _sphere(centre=(0.0, -1.0, 0.0), radius=0.3):
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=40)
    verts = np.asarray(m.vertices) + np.asarray(centre)
    return verts, np.asarray(m.triangles)


def _rig(n_fit=6, n_eval=2, seed=0):
    return dome_cameras(n_fit, n_eval, W, H, np.random.default_rng(seed), max_k1=0.08)[0]


def _raster(verts, faces, K, dist, R, t):
    """Mask of the projected triangles (pixel centres inside) for one camera."""
    uv = project_points(verts, K[None], dist[None], R[None], t[None]).uv[0]
    return rasterize_triangles(uv[faces], W, H)


def test_dome_cameras_look_at_subject():
    cams, is_eval = dome_cameras(10, 4, W, H, np.random.default_rng(0), max_k1=0.08)
    assert cams.K.shape == (14, 3, 3) and is_eval.sum() == 4 and cams.image_size(13) == (W, H)
    centres = cams.centres_world
    r = np.linalg.norm(centres - [0.0, -0.95, 0.0], axis=1)
    assert np.all((r > 2.45) & (r < 3.05))
    assert centres[:, 1].min() < -2.0 and centres[:, 1].max() > -1.0  # varied heights (y down)
    uv = project_points(np.array([[0.0, -0.95, 0.0]]), cams.K, cams.dist, cams.R, cams.t).uv[:, 0]
    assert np.all(np.abs(uv - [W / 2, H / 2]) < 0.15 * W)
    assert np.any(cams.dist[:, 0] != 0)


def test_depth_and_mask_agree_and_distortion_is_exact():
    verts, faces = _sphere()
    scene = raycasting_scene(verts, faces)
    cams = _rig()
    for v in range(3):
        K, d, R, t = cams.K[v], cams.dist[v], cams.R[v], cams.t[v]
        hits = cast_view(scene, cams.select(v))
        assert np.array_equal(hits.mask, hits.depth > 0)
        # back-project hit pixels with their depth, re-project with the camera model: the same pixel
        vv, uu = np.nonzero(hits.mask)
        from totalcapture.tasks.geometry.camera import undistort_pixels

        xy = undistort_pixels(np.stack([uu, vv], -1)[None].astype(float), K[None], d[None])[0]
        z = hits.depth[vv, uu].astype(float)
        p_world = (np.concatenate([xy * z[:, None], z[:, None]], 1) - t) @ R
        radius = np.linalg.norm(p_world - [0.0, -1.0, 0.0], axis=1)
        assert np.all(np.abs(radius - 0.3) < 2e-3)  # on the (tessellated) sphere
        uv = project_points(p_world, K[None], d[None], R[None], t[None]).uv[0]
        assert np.abs(uv - np.stack([uu, vv], -1)).max() < 0.02
        # the ROI-restricted render is identical
        roi = mesh_roi(verts, cams.select(v))[0]
        hits_roi = cast_view(scene, cams.select(v), roi)
        assert np.array_equal(hits_roi.triangle, hits.triangle)


def test_mask_matches_projected_mesh():
    verts, faces = _sphere(radius=0.45)
    verts = verts * [1.0, 1.6, 0.7] + [0.0, 0.6, 0.0]  # an ellipsoid, so silhouettes are not circles
    scene = raycasting_scene(verts, faces)
    cams = _rig()
    for v in range(4):
        K, d, R, t = cams.K[v], cams.dist[v], cams.R[v], cams.t[v]
        mask = cast_view(scene, cams.select(v)).mask
        raster = _raster(verts, faces, K, d, R, t)
        iou = (mask & raster).sum() / (mask | raster).sum()
        assert iou >= 0.995, (v, iou)


def test_rasterize_triangles_pixel_centres():
    uv = np.array([[[1.0, 1.0], [5.0, 1.0], [1.0, 5.0]]])
    m = rasterize_triangles(uv, 8, 8)
    assert m.sum() == 15 and m[1, 1] and m[5, 1] and m[1, 5] and not m[5, 5]  # 5+4+3+2+1 centres
    assert np.array_equal(m, rasterize_triangles(uv[:, ::-1], 8, 8))  # winding does not matter


def test_shading_is_deterministic_textured_and_keeps_background():
    verts, faces = _sphere()
    scene = raycasting_scene(verts, faces)
    cams = _rig()
    hits = cast_view(scene, cams.select(0))
    bg = background_image(W, H, seed=3)
    assert bg.shape == (H, W, 3) and np.array_equal(bg, background_image(W, H, seed=3))
    app = random_appearance(np.random.default_rng(1))
    region = np.full(len(verts), REGION_SHIRT, np.int8)
    n = vertex_normals(verts, faces)
    img1 = shade_view(hits, faces, n, verts, region, app, bg, np.random.default_rng(5), sensor_noise=0.0)
    img2 = shade_view(hits, faces, n, verts, region, app, bg, np.random.default_rng(5), sensor_noise=0.0)
    assert img1.dtype == np.uint8 and img1.shape == (H, W, 3)
    assert np.array_equal(img1, img2)
    expected_bg = np.clip(bg * 255 + 0.5, 0, 255).astype(np.uint8)
    assert np.array_equal(img1[~hits.mask], expected_bg[~hits.mask])
    # fine texture: neighbouring person pixels differ (gradients for optical flow)
    person = img1.astype(float).mean(axis=2)
    gx = np.abs(np.diff(person, axis=1))[hits.mask[:, 1:] & hits.mask[:, :-1]]
    assert np.median(gx) > 1.0
    noisy = shade_view(hits, faces, n, verts, region, app, bg, np.random.default_rng(5), sensor_noise=2.0)
    diff = noisy.astype(float) - img1
    assert 1.5 < diff.std() < 2.5


@pytest.mark.parametrize("dims", [2, 3])
def test_value_noise_range_and_smoothness(dims):
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2000, dims))
    v = value_noise(p, 0.1, seed=4)
    assert v.min() >= 0.0 and v.max() <= 1.0 and v.std() > 0.05
    v2 = value_noise(p + 1e-4, 0.1, seed=4)
    assert np.abs(v2 - v).max() < 0.01
    assert not np.allclose(value_noise(p, 0.1, seed=5), v)
