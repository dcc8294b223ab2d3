"""Detections of a simulated capture's truth: its keypoints projected exactly into every camera, as OpenPose files.

`write_truth_dataset` copies a dataset of simulated sequences (`totalcapture simulate-dataset`), linking every file
but the detections, and writes each sequence's truth keypoints (`gt/keypoints3d.npz`) projected through its own
calibration as its OpenPose files. Fits of the copy follow the truth instead of a detector, which is what the Adam
build needs to learn where a detector puts each keypoint (`pipeline.build.adam_build`, `anchor="truth"`): fits of
the detector's own detections follow its offsets, and targets learned against them learn little of them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, write_openpose
from totalcapture.schemas.dataset import DatasetManifest
from totalcapture.tasks.geometry.camera import project_points

DETECTIONS_DIR = "openpose"


def truth_keypoints(root: str | Path, frames: tuple[int, ...]) -> np.ndarray:
    """(frame, 137, 3) metres, world: the truth keypoints of the sequence at `root` for `frames` (TOTAL_137 order;
    parts the file lacks are NaN), read by `pipeline.report.evaluate_people.load_gt_people`.

    Raises InputError naming the file where it is missing, unreadable, of several people or lacks a frame."""
    from totalcapture.pipeline.report.evaluate_people import load_gt_people

    path = layout.gt_keypoints_file(root)
    try:
        gt_frames, people = load_gt_people(path.parent)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the truth keypoints ({exc}); a simulated sequence has them") from exc
    if people.shape[1] != 1:
        raise InputError(f"{path}: {people.shape[1]} people; truth detections are written for one person")
    index = {int(f): i for i, f in enumerate(gt_frames)}
    absent = [f for f in frames if f not in index]
    if absent:
        raise InputError(f"{path}: no truth for frame(s) {absent[:5]} of the sequence")
    return people[[index[f] for f in frames], 0]


def truth_detections(xyz: np.ndarray, cameras) -> np.ndarray:
    """(frame, view, 137, 3) pixels (distorted image) and confidence 1 of `xyz` (frame, 137, 3) metres projected
    into `cameras` (`CameraArrays` with image sizes); NaN, NaN, 0 where a keypoint is behind a camera, outside its
    image or not finite."""
    proj = project_points(xyz, cameras.K, cameras.dist, cameras.R, cameras.t)  # uv (view, frame, 137, 2)
    uv = proj.uv.transpose(1, 0, 2, 3)
    size = cameras.image_sizes().astype(np.float64)[None, :, None, :]  # (1, view, 1, 2)
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(uv).all(axis=-1) & (uv >= 0).all(axis=-1) & (uv < size).all(axis=-1)
    out = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    out[~inside] = (np.nan, np.nan, 0.0)
    return out


def write_truth_sequence(source: str | Path, out: str | Path) -> Path:
    """A copy of the simulated sequence `source` at `out`: its files linked (`openpose/` left out), OpenPose files of
    its truth projected into every camera (fitting and evaluation) written. Returns `out`."""
    source, out = Path(source).resolve(), Path(out)
    manifest = discover_sequence(source)
    xyz = truth_keypoints(source, manifest.frames)
    out.mkdir(parents=True, exist_ok=True)
    for item in sorted(os.listdir(source)):
        target = out / item
        if item != DETECTIONS_DIR and not target.exists() and not target.is_symlink():
            target.symlink_to(source / item, target_is_directory=(source / item).is_dir())
    names = [*manifest.rig.fit_cameras, *manifest.rig.eval_cameras]
    det = truth_detections(xyz, manifest.rig.arrays(names))
    for v, name in enumerate(names):
        for i, frame in enumerate(manifest.frames):
            write_openpose(layout.openpose_file(out, name, frame), [det[i, v]])
    return out


def write_truth_dataset(dataset: str | Path, out: str | Path) -> Path:
    """A copy of the dataset file `dataset` under `out` whose sequences are `write_truth_sequence` copies (same names,
    same order). Returns the copy's dataset file. Every sequence must carry its truth (`gt/keypoints3d.npz`, as
    `totalcapture simulate-dataset` writes); errors name the dataset and the sequence."""
    manifest = DatasetManifest.load(dataset)
    out = Path(out)
    entries = []
    for k, entry in enumerate(manifest.sequences):
        name = entry.display_name
        try:
            write_truth_sequence(entry.path, out / f"{k:04d}_{Path(entry.path).name}")
        except InputError as exc:
            raise InputError(f"{dataset}: sequence {name!r}: {exc}") from exc
        entries.append({"path": f"{k:04d}_{Path(entry.path).name}", "name": name})
    path = out / "dataset.yaml"
    path.write_text(yaml.safe_dump({"name": f"{manifest.name or 'dataset'} (truth detections)", "sequences": entries}))
    return path


__all__ = ["truth_detections", "truth_keypoints", "write_truth_dataset", "write_truth_sequence"]
