"""Shared inputs of the reliability tests: a small valid sequence with every optional modality, and per-format
calibrations written from it."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from totalcapture.pipeline.io.calibration_formats import read_cameras, write_cameras
from totalcapture.pipeline.io.panoptic import write_pointcloud
from totalcapture.pipeline.io.video import write_video
from totalcapture.pipeline.sim.stick_sample import write_sample


@pytest.fixture(scope="session")
def valid_master(tmp_path_factory) -> Path:
    """3 frames, 3 views, 64x48 px: calibration, OpenPose JSON, sequence.yaml, one image, one point cloud and
    per-format calibrations under formats/ (toml, easymocap, opencv); copy it before modifying it."""
    root = tmp_path_factory.mktemp("valid")
    seq = write_sample(root / "seq", n_frames=3, n_views=3, width=64, height=48, seed=1)
    cams, _ = read_cameras(seq / "calibration_sample.json")
    img = np.zeros((48, 64, 3), np.uint8)
    img[10:20, 10:30] = 200
    (seq / "hdImgs" / cams[0].name).mkdir(parents=True)
    cv2.imwrite(str(seq / "hdImgs" / cams[0].name / f"{cams[0].name}_00000000.png"), img)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)) * 50.0
    write_pointcloud(
        seq / "ptclouds" / "ptcloud_00000000.ply", pts / 100.0, pts / np.linalg.norm(pts, axis=1)[:, None], 0.01
    )
    fmts = root / "formats"
    write_cameras(fmts / "toml" / "Calib.toml", cams, "toml")
    write_cameras(fmts / "easymocap", cams, "easymocap")
    write_cameras(fmts / "opencv", cams, "opencv")
    write_video(root / "video.mp4", [img] * 3)
    (root / "dataset.yaml").write_text(json.dumps({"sequences": [str(seq)]}))
    (root / "config.yaml").write_text("triangulate:\n  inlier_threshold_px: 20.0\n")
    return root


@pytest.fixture
def valid(valid_master, tmp_path) -> Path:
    dst = tmp_path / "valid"
    shutil.copytree(valid_master, dst, symlinks=True)
    ds = dst / "dataset.yaml"
    ds.write_text(json.dumps({"sequences": [str(dst / "seq")]}))
    return dst
