"""`totalcapture simulate-dataset`: a population of clothed subjects in a few poses, training and held-out lists."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence
from totalcapture.pipeline.sim.dataset import OUTFITS, outfit_class, plan_population, simulate_dataset
from totalcapture.schemas.dataset import DatasetManifest
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.sim.clothing import random_garments
from totalcapture.tasks.sim.subject import SEED_CLOTHING, seeded_rng

TINY = SimulationConfig(views=8, eval_views=1, width=320, height=180, point_stride_px=1, point_min_views=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("population")
    return simulate_dataset(
        out, subjects=3, poses=2, held_out=2, seed=5, base=TINY, scheduler="synchronous", progress=False
    )


def test_dataset_files_list_the_training_and_held_out_subjects(dataset):
    train = DatasetManifest.load(dataset)
    held = DatasetManifest.load(dataset.parent / "held_out" / "dataset.yaml")
    names = [s.display_name for s in train.sequences]
    held_names = [s.display_name for s in held.sequences]
    assert len(names) == 3 and len(held_names) == 2
    assert not set(names) & set(held_names)
    for s in train.sequences + held.sequences:
        man = discover_sequence(s.path)  # the same layout `totalcapture simulate` writes
        assert man.frames == (0, 1) and len(man.rig.fit_cameras) == 8 and len(man.rig.eval_cameras) == 1
        assert man.modalities.images and man.modalities.openpose and man.modalities.ptclouds and man.modalities.gt
    assert all(Path(s.path).parent == dataset.parent for s in train.sequences)
    assert all(Path(s.path).parent == dataset.parent / "held_out" for s in held.sequences)


def test_subjects_differ_in_height_build_outfit_and_pose(dataset):
    pop = json.loads((dataset.parent / "population.json").read_text())["population"]
    heights = {}
    for p in pop:
        seq = dataset.parent / p["path"]
        heights[p["name"]] = float(np.load(layout.gt_regions_file(seq))["height_m"])
        assert abs(heights[p["name"]] - p["height_m"]) < 0.01  # the stature asked for is the one simulated
        assert 1.45 < heights[p["name"]] < 2.05
        kp = np.load(layout.gt_keypoints_file(seq))["body25"]
        wrists = kp[:, [4, 7]]  # the poses differ: the wrists move by centimetres between poses
        assert np.linalg.norm(wrists[1] - wrists[0], axis=-1).max() > 0.05
    for split in ("train", "held_out"):
        h = sorted(heights[p["name"]] for p in pop if p["split"] == split)
        assert min(np.diff(h)) > 0.4 / len(h) * 0.5 - 0.01  # stratified over 1.50-2.00 m
    assert len({p["build_scale"] for p in pop}) == len(pop)
    assert len({tuple(p["outfit"]) for p in pop}) == len(pop)  # five subjects, five outfit classes
    identities = [_body_identity(dataset.parent / p["path"]) for p in pop]
    assert min(np.abs(a - b).max() for i, a in enumerate(identities) for b in identities[i + 1 :]) > 0.1


def _body_identity(seq: Path) -> np.ndarray:
    gt = np.load(seq / "gt" / "params.npz")
    names, sizes = list(gt["block_names"]), gt["block_sizes"]
    start = int(sizes[: names.index("body_identity")].sum())
    return gt["params"][0, start : start + int(sizes[names.index("body_identity")])]


def test_outfit_classes_are_met_by_each_subjects_own_clothing_draw():
    specs = plan_population(12, 0, seed=2)
    assert {s.outfit for s in specs} == set(OUTFITS)  # twelve subjects cover every class
    for s in specs:
        assert outfit_class(random_garments(seeded_rng(s.seed, SEED_CLOTHING), (0.01, 0.04))) == s.outfit
    assert len({s.seed for s in specs}) == 12


def test_check_reads_the_dataset_file(dataset, capsys):
    assert main(["check", str(dataset)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 3 and all("2 frames (0..1), 8 fitting and 1 evaluation cameras" in line for line in out)


def test_bad_counts_are_clear_errors(tmp_path, capsys):
    assert main(["simulate-dataset", str(tmp_path / "a"), "--subjects", "0", "--scheduler", "synchronous"]) == 2
    assert "subjects: expected >= 1" in capsys.readouterr().err
    assert main(["simulate-dataset", str(tmp_path / "b"), "--poses", "0", "--scheduler", "synchronous"]) == 2
    assert "poses: expected >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="held_out: expected >= 0"):
        plan_population(2, -1)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_held_out_split_alone_gives_the_same_subjects(dataset, tmp_path):
    """`splits=("held_out",)` simulates only the held-out subjects of the same plan (an existing build's training
    population is never re-simulated), with the same images; bad splits are refused."""
    only = simulate_dataset(
        tmp_path,
        subjects=3,
        poses=2,
        held_out=2,
        seed=5,
        base=TINY,
        scheduler="synchronous",
        progress=False,
        splits=("held_out",),
    )
    assert not only.exists() and not any(tmp_path.glob("subject_*"))  # no training subject
    held = DatasetManifest.load(tmp_path / "held_out" / "dataset.yaml")
    names = [s.display_name for s in held.sequences]
    assert names == [
        s.display_name for s in DatasetManifest.load(dataset.parent / "held_out" / "dataset.yaml").sequences
    ]
    for name in names:
        for f in ("gt/keypoints3d.npz", "gt/params.npz"):
            a, b = np.load(tmp_path / "held_out" / name / f), np.load(dataset.parent / "held_out" / name / f)
            assert all(np.array_equal(a[k], b[k]) for k in a.files)
    pop = json.loads((tmp_path / "population.json").read_text())
    assert pop["splits"] == ["held_out"] and {p["split"] for p in pop["population"]} == {"held_out"}
    with pytest.raises(ValueError, match="splits"):
        simulate_dataset(tmp_path, subjects=3, poses=2, held_out=2, base=TINY, splits=("test",))
