"""The studio simulator end to end: a short sample read back through the project's readers."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh, read_point_cloud
from totalcapture.pipeline.io.panoptic import discover_sequence, read_calibration, read_frame_detections
from totalcapture.pipeline.sim.simulate import (
    CM,
    SIMULATOR_VERSION,
    make_rig,
    simulate,
    simulate_main,
    simulation_is_current,
)
from totalcapture.schemas.config import TriangulateConfig
from totalcapture.schemas.keypoints import COCO19_TO_BODY25, TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene
from totalcapture.tasks.sim.render import rasterize_triangles

SAMPLE = SimulationConfig(frames=2, views=16, eval_views=2, width=480, height=270, seed=1)


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    return simulate(tmp_path_factory.mktemp("sim") / "seq", SAMPLE, scheduler="synchronous", progress=False)


def _files(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "simulation.json"  # timings differ between runs
    }


def test_a_cached_simulation_is_current_only_for_its_config_and_simulator_version(sample, tmp_path):
    """The demo and the benchmark suite re-simulate a cached sample when its config or the simulator changed."""
    assert simulation_is_current(sample, SAMPLE)
    assert not simulation_is_current(sample, SAMPLE.model_copy(update={"seed": 2}))
    copy = tmp_path / "seq"
    (copy / "gt").mkdir(parents=True)
    stamp = json.loads((layout.gt_simulation_file(sample)).read_text())
    assert stamp["simulator_version"] == SIMULATOR_VERSION
    for broken in (
        {**stamp, "simulator_version": SIMULATOR_VERSION - 1},
        {k: v for k, v in stamp.items() if k != "simulator_version"},
    ):
        (layout.gt_simulation_file(copy)).write_text(json.dumps(broken))
        assert not simulation_is_current(copy, SAMPLE)
    (layout.gt_simulation_file(copy)).write_text("{not json")
    assert not simulation_is_current(copy, SAMPLE)
    assert not simulation_is_current(tmp_path / "missing", SAMPLE)


def test_layout_reads_back(sample):
    man = discover_sequence(sample)
    assert man.units == "cm" and man.y_down and man.fps == 30.0
    assert man.frames == (0, 1)
    assert len(man.rig.fit_cameras) == 16 and len(man.rig.eval_cameras) == 2
    assert man.modalities.images and man.modalities.ptclouds and man.modalities.panoptic3d and man.modalities.gt
    det, people = read_frame_detections(man, 0, man.rig.fit_cameras)
    assert det.shape == (16, len(TOTAL_137), 3) and np.all(people == 1)
    assert (det[..., 2] > 0).mean() > 0.5
    for name in ("README.md", "keypoints3d.npz", "params.npz", "visibility.npz"):
        assert (sample / "gt" / name).is_file()
    readme = (sample / "gt" / "README.md").read_text()
    assert "metres" in readme and "y points down" in readme and "centimetres" in readme
    for cam in man.rig.eval_cameras:
        assert (sample / "gt" / "masks" / cam / f"{cam}_00000001.png").is_file()
    assert (sample / "hdImgs" / "00_00" / "00_00_00000000.jpg").is_file()


def test_centimetre_y_down_conversion_round_trips(sample):
    man = discover_sequence(sample)
    cameras, fit, ev = make_rig(SAMPLE)
    read = {c.name: c for c in read_calibration(man.calibration_file, man.unit_scale)}
    for c in cameras:
        assert np.allclose(read[c.name].t_array, c.t_array, atol=1e-12)
        assert np.allclose(read[c.name].R_array, c.R_array) and np.allclose(read[c.name].K_array, c.K_array)
    assert list(man.rig.fit_cameras) == fit and list(man.rig.eval_cameras) == ev
    gt = np.load(layout.gt_keypoints_file(sample))
    body = gt["body25"][0]
    # Panoptic 3D JSON in cm, same axes
    j19 = json.loads((sample / "hdPose3d_stage1_coco19" / "body3DScene_00000000.json").read_text())
    joints = np.asarray(j19["bodies"][0]["joints19"]).reshape(19, 4)[:, :3] * CM
    assert np.allclose(joints, body[list(COCO19_TO_BODY25)], atol=1e-5)
    face = json.loads((sample / "hdFace3d" / "faceRecon3D_hd00000000.json").read_text())
    assert np.allclose(np.reshape(face["people"][0]["face70"]["landmarks"], (70, 3)) * CM, gt["face70"][0], atol=1e-5)
    # y points down: the head is above (more negative y than) the ankles, the feet stand on y = 0
    mesh_verts, mesh_faces = read_mesh(sample / "gt" / "meshes" / "mesh_00000000.ply")
    assert body[0, 1] < body[11, 1] - 1.2
    assert abs(mesh_verts[:, 1].max()) < 0.03
    # the point cloud (cm) lies on the ground-truth surface (m)
    cloud_points, cloud_normals = read_point_cloud(sample / "ptclouds" / "ptcloud_00000000.ply")
    scene = raycasting_scene(mesh_verts, mesh_faces)
    import open3d as o3d

    d = scene.compute_distance(o3d.core.Tensor((cloud_points * CM).astype(np.float32))).numpy()
    assert np.median(d) < 0.006 and np.mean(d < 0.02) > 0.95
    assert np.allclose(np.linalg.norm(cloud_normals, axis=1), 1.0, atol=1e-4)


def test_masks_match_projected_gt_mesh_and_depth(sample):
    man = discover_sequence(sample)
    cams = {c.name: c for c in read_calibration(man.calibration_file, man.unit_scale)}
    mesh_verts, mesh_faces = read_mesh(sample / "gt" / "meshes" / "mesh_00000001.ply")
    for name in man.rig.eval_cameras:
        c = cams[name]
        mask = cv2.imread(str(sample / "gt" / "masks" / name / f"{name}_00000001.png"), cv2.IMREAD_GRAYSCALE) > 0
        uv = project_points(
            mesh_verts, c.K_array[None], np.asarray(c.distortion)[None], c.R_array[None], c.t_array[None]
        ).uv[0]
        raster = rasterize_triangles(uv[mesh_faces], *c.resolution)
        iou = (mask & raster).sum() / (mask | raster).sum()
        assert iou >= 0.99, (name, iou)


def test_visible_body_keypoints_triangulate_within_5mm(sample):
    man = discover_sequence(sample)
    fit = man.rig.fit_cameras
    det = np.stack([read_frame_detections(man, f, fit)[0] for f in man.frames])
    tri = triangulate(det, man.rig.arrays(fit), TOTAL_137.group, TriangulateConfig())
    gt = np.load(layout.gt_keypoints_file(sample))["body25"]
    vis = np.load(sample / "gt" / "visibility.npz")
    names = list(vis["cameras"])
    fit_idx = [names.index(c) for c in fit]
    n_visible = vis["visible"][:, fit_idx, :25].sum(axis=1)  # (frame, 25)
    est = tri.xyz[:, :25]
    ok = (n_visible >= 2) & np.all(np.isfinite(est), axis=-1)
    assert ok.mean() > 0.9
    err_mm = np.linalg.norm(est - gt, axis=-1)[ok] * 1000
    assert np.mean(err_mm) < 5.0, np.mean(err_mm)
    assert np.median(err_mm) < 4.0


def test_occluded_keypoints_are_not_confidently_visible(sample):
    man = discover_sequence(sample)
    vis = np.load(sample / "gt" / "visibility.npz")
    names = list(vis["cameras"])
    n_occluded = 0
    for f in man.frames:
        det, _ = read_frame_detections(man, f, tuple(names))
        occl = vis["occluded"][f]
        assert np.all(det[..., 2][occl] <= SimulationConfig().occluded_max_confidence + 1e-3)
        n_occluded += int(occl[:, :25].sum())
        # a body keypoint hidden behind the torso in a view is reported at most weakly there
    assert n_occluded > 0


def test_same_seed_same_files_other_seed_differs(tmp_path):
    cfg = SimulationConfig(frames=1, views=3, eval_views=1, width=96, height=64, seed=4, point_min_views=2)
    a = simulate(tmp_path / "a", cfg, scheduler="synchronous", progress=False)
    b = simulate(tmp_path / "b", cfg, scheduler="threads", workers=2, progress=False)
    c = simulate(tmp_path / "c", cfg.model_copy(update={"seed": 5}), scheduler="synchronous", progress=False)
    fa, fb, fc = _files(a), _files(b), _files(c)
    assert fa == fb
    assert set(fa) == set(fc)
    assert sum(fa[k] != fc[k] for k in fa) > 0.9 * len(fa)


def test_cli_entry_point_with_preview(tmp_path):
    args = argparse.Namespace(
        out=str(tmp_path / "seq"),
        frames=1,
        views=2,
        eval_views=0,
        width=96,
        height=64,
        seed=None,
        motion="hands",
        clothing=False,
        noise_scale=None,
        preview=str(tmp_path / "preview.png"),
        scheduler="synchronous",
        workers=None,
    )
    with pytest.raises(ValueError, match="point_min_views"):
        simulate_main(args)
    args.views = 4
    assert simulate_main(args) == 0
    img = cv2.imread(str(tmp_path / "preview.png"))
    assert img is not None and img.shape[0] > 64
    cfg = json.loads((tmp_path / "seq" / "gt" / "simulation.json").read_text())["config"]
    assert cfg["motion"] == "hands" and cfg["clothing"] is False and cfg["frames"] == 1
