"""Detection targets learned on fits of the truth (`adam build --anchor truth`): the truth detections of a simulated
population (`pipeline.sim.truth_detections`) and a known answer, a detector that puts the hips 5 cm in front of the
truth: targets learned on fits of its own detections learn little of that offset, targets learned on fits of the
truth learn it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.build.adam_build import build_adam_file
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, read_openpose, write_openpose
from totalcapture.pipeline.sim.dataset import simulate_dataset
from totalcapture.pipeline.sim.truth_detections import (
    truth_detections,
    truth_keypoints,
    write_truth_dataset,
)
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig, AdamTargetsConfig
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.dataset import DatasetManifest
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.models import lbs

TINY = SimulationConfig(views=8, eval_views=1, width=320, height=180, point_stride_px=1, point_min_views=2)
BUILD = PipelineConfig(
    adam=AdamConfig(
        build=True, targets=AdamTargetsConfig(min_samples=4, cv_folds=0), shape=AdamShapeConfig(components=4)
    )
)
HIPS = [TOTAL_137.names.index(n) for n in ("body25.MidHip", "body25.RHip", "body25.LHip")]
OFFSET_M = 0.05


@pytest.fixture(scope="module")
def population(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("population")
    return simulate_dataset(
        out, subjects=4, poses=2, held_out=0, seed=5, base=TINY, scheduler="synchronous", progress=False
    )


def _front(xyz: np.ndarray) -> np.ndarray:
    """(frame, 3) unit vectors out of the body's front, from the truth's hips and neck."""
    names = list(TOTAL_137.names)
    r, le, neck, mid = (names.index(f"body25.{n}") for n in ("RHip", "LHip", "Neck", "MidHip"))
    f = np.cross(xyz[:, r] - xyz[:, le], xyz[:, neck] - xyz[:, mid])
    f *= np.sign(np.einsum("fi,fi->f", f, xyz[:, names.index("body25.Nose")] - xyz[:, neck]))[:, None]
    return f / np.linalg.norm(f, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def biased(population, tmp_path_factory) -> Path:
    """The population with detections of the truth whose hips sit OFFSET_M in front of the truth's."""
    out = tmp_path_factory.mktemp("biased")
    path = write_truth_dataset(population, out)
    for entry in DatasetManifest.load(path).sequences:
        manifest = discover_sequence(entry.path)
        xyz = truth_keypoints(entry.path, manifest.frames)
        xyz[:, HIPS] += OFFSET_M * _front(xyz)[:, None]
        names = [*manifest.rig.fit_cameras, *manifest.rig.eval_cameras]
        det = truth_detections(xyz, manifest.rig.arrays(names))
        for v, cam in enumerate(names):
            for i, frame in enumerate(manifest.frames):
                write_openpose(layout.openpose_file(entry.path, cam, frame), [det[i, v]])
    return path


def test_truth_detections_are_the_truth_projected(population, tmp_path):
    path = write_truth_dataset(population, tmp_path / "truth")
    entry = DatasetManifest.load(path).sequences[0]
    manifest = discover_sequence(entry.path)
    assert entry.display_name == DatasetManifest.load(population).sequences[0].display_name
    assert not (Path(entry.path) / "openpose").is_symlink() and (Path(entry.path) / "gt").is_symlink()
    xyz = truth_keypoints(entry.path, manifest.frames)
    cam = manifest.rig.fit_cameras[0]
    kp, _ = read_openpose(layout.openpose_file(entry.path, cam, manifest.frames[0]))
    kp = np.asarray(kp, np.float64)
    arrays = manifest.rig.arrays([cam])
    p_cam = xyz[0] @ arrays.R[0].T + arrays.t[0]
    seen = kp[:, 2] > 0
    assert seen.sum() > 100 and np.all(kp[seen, 2] == 1.0)
    # without distortion the projection is K (x/z, y/z); the simulator's lenses distort a little
    uv = (p_cam[:, :2] / p_cam[:, 2:]) @ arrays.K[0, :2, :2].T + arrays.K[0, :2, 2]
    assert np.median(np.linalg.norm(kp[seen, :2] - uv[seen], axis=1)) < 3.0
    size = arrays.image_sizes()[0]
    outside = ~((uv >= 0) & (uv < size)).all(axis=1)
    assert not seen[outside & (np.linalg.norm(kp[:, :2] - uv, axis=1) > 10)].any()


def test_a_sequence_without_truth_is_an_error_naming_it(population, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(Path(population).parent, copy, symlinks=True)
    first = DatasetManifest.load(copy / Path(population).name).sequences[0]
    layout.gt_keypoints_file(first.path).unlink()
    with pytest.raises(InputError, match=rf"sequence '{first.display_name}': .*keypoints3d\.npz: cannot read"):
        write_truth_dataset(copy / Path(population).name, tmp_path / "truth")


def _rest_hips(path) -> tuple[np.ndarray, np.ndarray]:
    """The model file's learned hips (3, 3) metres on its rest mesh, and the unit vector out of its front."""
    from totalcapture.pipeline.io.model_files import load_adam

    m = load_adam(path).model
    rest = lbs.forward(m, m.default_params())
    names = [str(n) for n in m.keypoint_names]
    kp = {n: rest.keypoints[names.index(f"body25.{n}")] for n in ("RHip", "LHip", "Neck", "MidHip", "Nose")}
    f = np.cross(kp["RHip"] - kp["LHip"], kp["Neck"] - kp["MidHip"])
    f *= np.sign(f @ (kp["Nose"] - kp["Neck"]))
    return rest.keypoints[[names.index(TOTAL_137.names[k]) for k in HIPS]], f / np.linalg.norm(f)


def test_targets_learned_on_the_truth_learn_the_detectors_offset(biased, tmp_path):
    """Each build fits its detections (hips 5 cm in front of the truth); `--anchor truth` learns the targets on the
    truth's fits instead. Its learned hips sit about 5 cm in front of the hips learned from unbiased detections;
    those of the fits of the biased detections themselves, which follow them, sit closer."""

    fits_path, _, _ = build_adam_file(
        biased, str(tmp_path / "w1"), tmp_path / "fits.npz", BUILD, "synchronous", progress=False
    )
    truth_path, adam, results = build_adam_file(
        biased, str(tmp_path / "w2"), tmp_path / "truth.npz", BUILD, "synchronous", progress=False, anchor="truth"
    )
    assert adam.model.metadata["targets_anchor"].startswith("truth")
    truth_ds = Path(tmp_path / "w2" / "truth" / "dataset" / "dataset.yaml")
    unbiased_path, _, _ = build_adam_file(
        truth_ds, str(tmp_path / "w3"), tmp_path / "unbiased.npz", BUILD, "synchronous", progress=False
    )
    ref, front = _rest_hips(unbiased_path)  # hips learned from the truth's own detections: no offset
    along = {name: (_rest_hips(p)[0] - ref) @ front for name, p in (("fits", fits_path), ("truth", truth_path))}
    assert np.all(np.abs(along["truth"] - OFFSET_M) < 0.015), along
    assert np.all(along["truth"] > along["fits"] + 0.006), along


def test_hand_keypoints_learn_from_vertices_within_hand_radius():
    """`adam.targets.hand_radius`: a finger joint's row keeps to vertices that close (per-sample distance); a hand
    keypoint with none that close (the wrist, deep in the arm) falls back to `radius`; body rows are unchanged."""
    from totalcapture.pipeline.stages.adam import _learn_rows

    rng = np.random.default_rng(0)
    n = 30
    base = rng.uniform(-0.1, 0.1, (200, 3))
    verts = base[None] + rng.normal(0, 0.003, (n, 200, 3))
    tip, wrist, hip = (TOTAL_137.names.index(k) for k in ("hand_left.Index4", "hand_left.Wrist", "body25.MidHip"))
    near = np.argsort(np.linalg.norm(base - base[0], axis=1))
    kps = np.stack(
        [
            verts[:, near[:3]].mean(axis=1),  # a fingertip among its nearest vertices
            verts[:, near[:3]].mean(axis=1) + np.array([0.0, 0.0, 0.2]),  # 20 cm from every vertex
            verts[:, near[60:64]].mean(axis=1),
        ],
        axis=1,
    )
    valid = np.ones((n, 3), bool)
    targets = AdamTargetsConfig(hand_radius=0.02, candidates="per_sample", radius=0.3)
    reg = _learn_rows(targets, verts, kps, valid, np.array([tip, wrist, hip]))
    assert reg.shape == (3, 200)
    d = np.linalg.norm(base[reg[[0]].indices] - kps[:, 0].mean(axis=0), axis=1)
    assert d.max() <= 0.02 + 0.01 and reg[[1]].nnz >= 1  # the "wrist" fell back to radius (0.3 m)
    plain = _learn_rows(AdamTargetsConfig(candidates="per_sample", radius=0.3), verts, kps, valid, [tip, wrist, hip])
    assert (plain[[2]] != reg[[2]]).nnz == 0
