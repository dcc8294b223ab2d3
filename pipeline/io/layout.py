"""Every file name inside a sequence folder, in one place: the Panoptic layout the readers take (images, OpenPose
JSON, point clouds, the 3D keypoint JSON), the simulator's ground truth (`gt/`) and empty-studio frames, and the
per-frame mesh files a run writes. The simulator writes and the readers, evaluation, report and benchmarks read
through these functions, so a name is spelled once. Frames are Panoptic HD frame numbers, zero-padded to 8 digits.
"""

from __future__ import annotations

import os
from pathlib import Path

GT_DIR = "gt"
"""The simulator's ground-truth folder of a sequence."""


def frame_name(stem: str, frame: int, ext: str) -> str:
    """``<stem>_<frame:08d>.<ext>`` (the pattern of every per-frame file)."""
    return f"{stem}_{int(frame):08d}.{ext}"


# ------------------------------------------------------------------------------------------ Panoptic layout
def image_file(root: str | Path, camera: str, frame: int, ext: str = "jpg") -> Path:
    """ROOT/hdImgs/<camera>/<camera>_<frame:08d>.<ext>."""
    return Path(root) / "hdImgs" / camera / frame_name(camera, frame, ext)


def openpose_file(root: str | Path, camera: str, frame: int) -> str:
    """ROOT/openpose/<camera>/<camera>_<frame:08d>_keypoints.json, as a string (built for many files a frame)."""
    return f"{os.fspath(root)}/openpose/{camera}/{camera}_{int(frame):08d}_keypoints.json"


def pointcloud_file(root: str | Path, frame: int) -> Path:
    """ROOT/ptclouds/ptcloud_<frame:08d>.ply."""
    return Path(root) / "ptclouds" / frame_name("ptcloud", frame, "ply")


def panoptic3d_files(root: str | Path, frame: int) -> dict[str, Path]:
    """The Panoptic 3D keypoint JSON of a frame: body (coco19), hands and face."""
    root = Path(root)
    return {
        "body": root / "hdPose3d_stage1_coco19" / f"body3DScene_{int(frame):08d}.json",
        "hands": root / "hdHand3d" / f"handRecon3D_hd{int(frame):08d}.json",
        "face": root / "hdFace3d" / f"faceRecon3D_hd{int(frame):08d}.json",
    }


def empty_studio_dir(root: str | Path, camera: str) -> Path:
    """ROOT/background/<camera>/: the empty-studio frames of `camera` (silhouettes by background subtraction)."""
    return Path(root) / "background" / camera


def empty_studio_file(root: str | Path, camera: str, k: int, ext: str) -> Path:
    """The k-th empty-studio frame of `camera`: ROOT/background/<camera>/<camera>_<k:08d>.<ext>."""
    return empty_studio_dir(root, camera) / frame_name(camera, k, ext)


# ------------------------------------------------------------------------------------------ ground truth (gt/)
def gt_dir(root: str | Path) -> Path:
    return Path(root) / GT_DIR


def gt_keypoints_file(root: str | Path) -> Path:
    """gt/keypoints3d.npz: frames and per group (frame, [person,] keypoint, 3) metres."""
    return gt_dir(root) / "keypoints3d.npz"


def gt_mesh_file(root: str | Path, frame: int, person: int | None = None) -> Path:
    """gt/meshes/mesh_<frame:08d>.ply (one person) or gt/meshes/person_<person>/mesh_<frame:08d>.ply."""
    folder = gt_dir(root) / "meshes"
    if person is not None:
        folder = folder / f"person_{int(person)}"
    return folder / mesh_file_name(frame, "ply")


def gt_mask_file(root: str | Path, camera: str, frame: int) -> Path:
    """gt/masks/<camera>/<camera>_<frame:08d>.png: the true silhouette."""
    return gt_dir(root) / "masks" / camera / frame_name(camera, frame, "png")


def gt_regions_file(root: str | Path) -> Path:
    """gt/regions.npz: surface_region per vertex (0 body, 1 hand, 2 face), height_m."""
    return gt_dir(root) / "regions.npz"


def gt_simulation_file(root: str | Path) -> Path:
    """gt/simulation.json: what was simulated (config, simulator version)."""
    return gt_dir(root) / "simulation.json"


# ------------------------------------------------------------------------------------------ run outputs
def mesh_file_name(frame: int, fmt: str) -> str:
    """mesh_<frame:08d>.<ply|obj>: a fitted (or true) mesh of one frame."""
    return frame_name("mesh", frame, fmt)
