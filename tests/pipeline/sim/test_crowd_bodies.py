"""`simulate-crowd --bodies` (issue 15): a crowd of clothed model meshes with the cloud of the whole scene and
ground-truth meshes per person; the cloud split per person by nearest surface (the per-person ICP's share). Tiny:
2 people, 2 frames, 6 views of 480x270, the cloud cast at 960 pixels (a few seconds)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.io.panoptic import discover_sequence, read_pointcloud
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.tasks.capture.cloud_share import nearest_person
from totalcapture.tasks.geometry.mesh import point_to_surface

PEOPLE, FRAMES, VIEWS = 2, 2, 6


@pytest.fixture(scope="module")
def bodies(tmp_path_factory):
    root, seq = write_crowd(
        tmp_path_factory.mktemp("bodies") / "seq",
        PEOPLE,
        FRAMES,
        VIEWS,
        width=480,
        height=270,
        seed=3,
        bodies=True,
        preset="legacy",
        cloud_width=960,
    )
    return root, seq


def test_bodies_crowd_writes_clouds_and_gt_meshes_with_every_person_in_the_cloud(bodies):
    root, seq = bodies
    man = discover_sequence(root)
    assert man.modalities.ptclouds and man.frames == tuple(range(FRAMES))
    gt = np.load(layout.gt_keypoints_file(root))
    assert gt["body25"].shape == (FRAMES, PEOPLE, 25, 3) and gt["present"].all()
    regions = np.load(layout.gt_regions_file(root))
    n_v = regions["surface_region"].shape[1]
    assert regions["surface_region"].shape == (PEOPLE, n_v) and regions["height_m"].shape == (PEOPLE,)
    info = json.loads((layout.gt_simulation_file(root)).read_text())["bodies"]
    assert len(set(info["person_seeds"])) == PEOPLE  # one identity per person
    for f in range(FRAMES):
        pts, nrm = read_pointcloud(layout.pointcloud_file(root, f), man.unit_scale)  # metres
        assert pts.ndim == 2 and pts.shape[1] == 3 and nrm.shape == pts.shape
        meshes = [read_mesh(layout.gt_mesh_file(root, f, person=k)) for k in range(PEOPLE)]
        assert all(v.shape == (n_v, 3) for v, _ in meshes) and meshes[0][1].shape == meshes[1][1].shape
        # the ground-truth keypoints lie inside their own mesh's box (the keypoints and the mesh move together)
        for k, (v, _) in enumerate(meshes):
            body = gt["body25"][f, k]
            assert np.all(body >= v.min(axis=0) - 0.05) and np.all(body <= v.max(axis=0) + 0.05)
        d = np.stack([point_to_surface(pts, v, tri) for v, tri in meshes])  # (person, point) metres
        near = d < 0.015
        assert all(near[k].sum() > 300 for k in range(PEOPLE)), near.sum(axis=1)  # every person is in the cloud
        assert np.mean(near.any(axis=0)) > 0.9  # and little else (outliers)


def test_cloud_points_near_a_person_go_to_that_person(bodies):
    root, _ = bodies
    pts, _ = read_pointcloud(root / "ptclouds" / "ptcloud_00000000.ply", 0.01)
    meshes = [read_mesh(root / "gt" / "meshes" / f"person_{k}" / "mesh_00000000.ply") for k in range(PEOPLE)]
    owner, dist = nearest_person(pts, [v for v, _ in meshes] + [None])  # a third, empty slot gets nothing
    d = np.stack([point_to_surface(pts, v, tri) for v, tri in meshes])
    for k in range(PEOPLE):
        on_k = (d[k] < 0.01) & (d[1 - k] > 0.05)  # on person k's surface, away from the other
        assert on_k.sum() > 300 and np.all(owner[on_k] == k)
    assert not np.any(owner == 2) and np.all(np.isfinite(dist))


def test_only_keeps_the_same_person_alone_and_the_keypoint_crowd_is_unchanged(bodies, tmp_path):
    root, _ = bodies
    one, seq = write_crowd(
        tmp_path / "one",
        PEOPLE,
        FRAMES,
        VIEWS,
        width=480,
        height=270,
        seed=3,
        bodies=True,
        preset="legacy",
        cloud_width=960,
        only=(1,),
    )
    np.testing.assert_array_equal(
        np.load(layout.gt_keypoints_file(one))["body25"][:, 0], np.load(layout.gt_keypoints_file(root))["body25"][:, 1]
    )
    a, _ = read_mesh(one / "gt" / "meshes" / "person_0" / "mesh_00000001.ply")
    b, _ = read_mesh(root / "gt" / "meshes" / "person_1" / "mesh_00000001.ply")
    np.testing.assert_array_equal(a, b)
    assert seq.keypoints_world.shape[1] == 1
    plain, _ = write_crowd(tmp_path / "plain", PEOPLE, FRAMES, VIEWS, width=480, height=270, seed=3)
    assert not (plain / "ptclouds").exists() and not (plain / "gt" / "meshes").exists()
    with pytest.raises(ValueError, match="only: selecting people needs bodies=True"):
        write_crowd(tmp_path / "bad", PEOPLE, FRAMES, VIEWS, seed=3, only=(0,))
    with pytest.raises(ValueError, match=r"only: expected distinct people in 0\.\.1"):
        write_crowd(
            tmp_path / "bad",
            PEOPLE,
            FRAMES,
            VIEWS,
            width=480,
            height=270,
            seed=3,
            bodies=True,
            preset="legacy",
            only=(2,),
        )


def test_cli_simulate_crowd_with_bodies(tmp_path, capsys):
    from totalcapture.pipeline.cli import main

    out = tmp_path / "c"
    args = [
        "simulate-crowd",
        str(out),
        "--people",
        "2",
        "--frames",
        "1",
        "--views",
        "6",
        "--width",
        "480",
        "--height",
        "270",
        "--bodies",
        "--preset",
        "legacy",
        "--cloud-width",
        "480",
    ]
    assert main(args) == 0
    assert "point clouds in" in capsys.readouterr().out
    assert (out / "ptclouds" / "ptcloud_00000000.ply").is_file()
    assert sorted(p.name for p in (out / "gt" / "meshes").iterdir()) == ["person_0", "person_1"]
