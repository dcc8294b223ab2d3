"""The on-disk names of a sequence folder, spelled out: they are a contract with Panoptic downloads, the
simulator's samples users already have, and other tools (a change here breaks them)."""

from __future__ import annotations

from pathlib import Path

from totalcapture.pipeline.io import layout


def test_panoptic_names():
    root = Path("/data/seq")
    assert layout.image_file(root, "00_03", 7) == root / "hdImgs/00_03/00_03_00000007.jpg"
    assert layout.image_file(root, "00_03", 7, "png") == root / "hdImgs/00_03/00_03_00000007.png"
    assert layout.openpose_file(root, "00_03", 123) == "/data/seq/openpose/00_03/00_03_00000123_keypoints.json"
    assert layout.pointcloud_file(root, 5) == root / "ptclouds/ptcloud_00000005.ply"
    files = layout.panoptic3d_files(root, 9)
    assert files["body"] == root / "hdPose3d_stage1_coco19/body3DScene_00000009.json"
    assert files["hands"] == root / "hdHand3d/handRecon3D_hd00000009.json"
    assert files["face"] == root / "hdFace3d/faceRecon3D_hd00000009.json"
    assert layout.empty_studio_file(root, "00_01", 2, "png") == root / "background/00_01/00_01_00000002.png"


def test_ground_truth_and_run_names():
    root = Path("seq")
    assert layout.gt_keypoints_file(root) == Path("seq/gt/keypoints3d.npz")
    assert layout.gt_mesh_file(root, 12) == Path("seq/gt/meshes/mesh_00000012.ply")
    assert layout.gt_mesh_file(root, 12, person=1) == Path("seq/gt/meshes/person_1/mesh_00000012.ply")
    assert layout.gt_mask_file(root, "00_02", 3) == Path("seq/gt/masks/00_02/00_02_00000003.png")
    assert layout.gt_regions_file(root) == Path("seq/gt/regions.npz")
    assert layout.gt_simulation_file(root) == Path("seq/gt/simulation.json")
    assert layout.mesh_file_name(4, "obj") == "mesh_00000004.obj"
    assert layout.frame_name("x", 123456789, "y") == "x_123456789.y"  # wider than 8 digits: not truncated
