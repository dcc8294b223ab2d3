"""Crowd with bodies (issue 15): rigid placement on the paths, one mesh of the scene, scaled cloud cameras."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.tasks.sim.crowd_bodies import place_on_path, scale_cameras, scene_mesh
from totalcapture.tasks.sim.render import dome_cameras


def test_place_on_path_puts_the_pelvis_on_the_path_facing_along_it_and_is_rigid():
    rng = np.random.default_rng(0)
    n_f, facing = 5, 0.7
    pelvis = rng.normal(size=(n_f, 3))
    fwd = np.array([-np.sin(facing), 0.0, -np.cos(facing)])  # the subject's facing (tasks.sim.subject)
    pts = np.concatenate(
        [pelvis[:, None], pelvis[:, None] + fwd, pelvis[:, None] + rng.normal(size=(n_f, 6, 3))], axis=1
    )
    centre, heading = rng.uniform(-1, 1, (n_f, 2)), rng.uniform(-np.pi, np.pi, n_f)
    out = place_on_path(pts, pelvis, facing, centre, heading)
    np.testing.assert_allclose(out[:, 0, [0, 2]], centre, atol=1e-12)
    np.testing.assert_allclose(out[:, 0, 1], pelvis[:, 1], atol=1e-12)  # heights unchanged
    want = np.stack([-np.sin(heading), np.zeros(n_f), -np.cos(heading)], axis=1)  # the crowd's heading convention
    np.testing.assert_allclose(out[:, 1] - out[:, 0], want, atol=1e-12)
    d_in = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(out[:, :, None] - out[:, None], axis=-1), d_in, atol=1e-12)
    with pytest.raises(ValueError, match=r"centre_xz, heading: expected \(5, 2\), \(5,\)"):
        place_on_path(pts, pelvis, facing, centre[:, :1], heading)


def test_scene_mesh_offsets_each_present_person():
    verts = np.arange(3 * 4 * 3, dtype=float).reshape(3, 4, 3)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    v, f, who = scene_mesh(verts, faces, np.array([True, False, True]))
    np.testing.assert_array_equal(v, np.concatenate([verts[0], verts[2]]))
    np.testing.assert_array_equal(f, np.concatenate([faces, faces + 4]))
    np.testing.assert_array_equal(who, [0, 0, 0, 0, 2, 2, 2, 2])


def test_scale_cameras_projects_to_the_same_place_scaled():
    from totalcapture.tasks.geometry.camera import project_points

    cams = dome_cameras(3, 0, 1920, 1080, np.random.default_rng(0))[0]
    small = scale_cameras(cams, 480)
    assert small.image_sizes().tolist() == [[480, 270]] * 3
    x = np.random.default_rng(1).normal(scale=0.3, size=(20, 3)) + [0.0, -1.0, 0.0]
    a = project_points(x, cams.K, cams.dist, cams.R, cams.t).uv
    b = project_points(x, small.K, small.dist, small.R, small.t).uv
    np.testing.assert_allclose((b + 0.5) * 4.0 - 0.5, a, atol=1e-9)
