"""The first Adam build stage in the graph: `adam_targets` over a simulated population (dataset reduction)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.runner import load_data_manifest, load_sequences, run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore
from totalcapture.pipeline.sim.dataset import simulate_dataset
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.adam import AdamConfig, AdamTargetsConfig
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.keypoints import GROUP_BODY, TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.adam.regressor import apply_regressor
from totalcapture.tasks.adam.targets import regressor_from_rows

TINY = SimulationConfig(views=8, eval_views=1, width=320, height=180, point_stride_px=1, point_min_views=2)
BUILD = PipelineConfig(adam=AdamConfig(build=True, targets=AdamTargetsConfig(min_samples=4)))
BROKEN = "subject_003"


@pytest.fixture(scope="module")
def population(tmp_path_factory) -> Path:
    """Four subjects x 2 poses; the last one's detections are all empty (its fits fail)."""
    out = tmp_path_factory.mktemp("population")
    path = simulate_dataset(out, subjects=4, poses=2, held_out=0, seed=3, base=TINY, scheduler="synchronous",
                            progress=False)  # fmt: skip
    for f in (out / BROKEN / "openpose").rglob("*.json"):
        f.write_text(json.dumps({"version": 1.3, "people": []}))
    return path


@pytest.fixture(scope="module")
def built(population, tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    result = run_pipeline(population, str(work), BUILD, "synchronous", until="adam_targets", progress=False)
    return work, result


def _targets(result):
    (pi,) = result.plan.instances_of("adam_targets")
    return result.instances[("adam_targets", None)], pi


def test_adam_targets_is_off_by_default(population):
    contexts = load_sequences(population, "")
    plan = G.plan(STAGES, PipelineConfig(), contexts, load_data_manifest())
    assert "adam_targets" in plan.inactive and "adam_targets" not in plan.stage_names
    plan = G.plan(STAGES, BUILD, contexts, load_data_manifest(), until="adam_targets")
    (pi,) = plan.instances_of("adam_targets")
    assert pi.sequence is None  # one instance for the whole dataset
    assert "fit_icp_2" in plan.stage_names and "flow_1" not in plan.stage_names


def test_regressor_is_sparse_non_negative_and_sums_to_one(built):
    _, result = built
    inst, _ = _targets(result)
    assert inst.status()[0] == DONE
    index, weight = inst.read_reduction("vertex_index"), inst.read_reduction("weight")
    learned = inst.read_reduction("learned").astype(bool)
    n_verts = result.instances[("fit_icp_2", "subject_000")].read_all("vertices").shape[2]
    assert index.shape == weight.shape == (len(TOTAL_137), 32)
    assert learned.sum() > 100  # body, hands and most of the face from 6 frames
    assert np.all(learned[TOTAL_137.group == GROUP_BODY][:8])
    assert np.all(weight >= 0) and np.all((index >= 0) == (weight > 0))
    assert index.max() < n_verts
    np.testing.assert_allclose(weight[learned].sum(axis=1), 1.0, atol=1e-9)
    assert np.all(weight[~learned] == 0)
    support = (index >= 0).sum(axis=1)
    assert support[learned].min() >= 1 and support.max() <= 32
    assert len(np.unique(index[learned][index[learned] >= 0])) > 3 * learned.sum()  # rows are local, not shared


def test_learned_targets_predict_the_simulated_keypoints(built, population):
    """Applied to the fitted meshes, the learned rows land on the ground-truth keypoints the detections come from
    (the simulator's "model" keypoint definition) about as well as the fit's own keypoints do."""
    _, result = built
    inst, _ = _targets(result)
    index, weight = inst.read_reduction("vertex_index"), inst.read_reduction("weight")
    learned = inst.read_reduction("learned").astype(bool)
    body = learned & (TOTAL_137.group == GROUP_BODY)
    err_learned, err_model = [], []
    for seq in ("subject_000", "subject_001", "subject_002"):
        fit = result.instances[("fit_icp_2", seq)]
        verts = fit.read_all("vertices")[:, 0]
        reg = regressor_from_rows(index, weight, verts.shape[1])
        gt = np.load(population.parent / seq / "gt" / "keypoints3d.npz")["body25"]
        err_learned.append(
            np.linalg.norm(apply_regressor(reg, verts)[:, :25][:, body[:25]] - gt[:, body[:25]], axis=-1)
        )
        err_model.append(np.linalg.norm(fit.read_all("keypoints")[:, 0, :25][:, body[:25]] - gt[:, body[:25]], axis=-1))
    e_learned, e_model = np.median(np.concatenate(err_learned)), np.median(np.concatenate(err_model))
    print(f"median body keypoint error to the ground truth: learned {e_learned:.4f} m, fit's own {e_model:.4f} m")
    assert e_learned < 0.03, e_learned
    assert e_learned < 1.5 * e_model, (e_learned, e_model)
    rms = inst.read_reduction("rms_learned")
    assert np.all(np.isfinite(rms[learned])) and np.all(np.isnan(rms[~learned]))


def test_reports_subjects_and_frames_used_and_lists_the_failed_subject(built):
    work, result = built
    inst, _ = _targets(result)
    assert result.instances[("fit_torso", BROKEN)].status().tolist() == [FAILED, FAILED]
    assert inst.read_reduction("sequence_used").tolist() == [1, 1, 1, 0]
    assert inst.read_reduction("sequence_frames").tolist() == [2, 2, 2, 0]
    assert inst.read_reduction("sequence_failed").tolist() == [0, 0, 0, 2]  # its fits failed in both frames
    m = result.metrics["adam_targets"]
    assert m["subjects_used"] == 3 and m["subjects_excluded"] == 1 and m["frames_used"] == 6
    assert m["excluded"] == BROKEN
    log = json.loads(sorted((work / "runs").glob("run_*.json"))[-1].read_text())
    assert log["metrics"]["adam_targets"]["excluded"] == BROKEN


def test_fits_off_their_detections_are_failed_fits(built, population, caplog):
    """A gate no fit passes: every frame counts as a failed fit, and the reduction fails naming the sequences;
    the fits themselves are reused (only the reduction reruns)."""
    work, _ = built
    strict = BUILD.model_copy(update={"adam": AdamConfig(build=True, targets=AdamTargetsConfig(max_fit_error_m=1e-4))})
    with caplog.at_level(logging.WARNING, logger="totalcapture.pipeline.stages.adam"):
        result = run_pipeline(population, str(work), strict, "synchronous", until="adam_targets", progress=False)
    assert result.summary.count("fit_icp_2", DONE) == 0  # cached
    (record,) = [r for r in result.summary.records if r.stage == "adam_targets"]
    assert record.status == FAILED and "no sequence has a usable fit" in record.error
    assert "subject_000" in record.error and BROKEN in record.error
    assert "failed fit" in caplog.text and "subject_001" in caplog.text
    store = ArtifactStore(str(work / "store.zarr"), create=False)
    assert len(store.instances("adam_targets")) == 2  # one per config
