"""The Adam build stages in the graph over a simulated population: `adam_targets` and `adam_shape` (dataset
reductions) and `adam_delta` (per frame)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.runner import load_sequences, read_output, run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.sim.dataset import simulate_dataset
from totalcapture.pipeline.stages import STAGES
from totalcapture.pipeline.stages.adam import adam_base_model
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig, AdamTargetsConfig
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.keypoints import FACE_CONTOUR, GROUP_BODY, TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.adam.regressor import apply_regressor
from totalcapture.tasks.adam.targets import regressor_from_rows
from totalcapture.tasks.capture.metrics import area_surface_distances

TINY = SimulationConfig(views=8, eval_views=1, width=320, height=180, point_stride_px=1, point_min_views=2)
BUILD = PipelineConfig(
    adam=AdamConfig(
        build=True, targets=AdamTargetsConfig(min_samples=4, cv_folds=0), shape=AdamShapeConfig(components=4)
    )
)
"""Every keypoint with enough samples learned (no cross-validated check): the regressor's own properties."""
BUILD_CV = BUILD.model_copy(
    update={"adam": BUILD.adam.model_copy(update={"targets": AdamTargetsConfig(min_samples=4)})}
)
"""The default check: a target is learned only where it beats the model's keypoint on held-out subjects."""
BROKEN = "subject_003"


@pytest.fixture(scope="module")
def population(tmp_path_factory) -> Path:
    """Four subjects x 2 poses; the last one's detections are all empty (its fits fail)."""
    out = tmp_path_factory.mktemp("population")
    path = simulate_dataset(
        out, subjects=4, poses=2, held_out=0, seed=3, base=TINY, scheduler="synchronous", progress=False
    )
    for f in (out / BROKEN / "openpose").rglob("*.json"):
        f.write_text(json.dumps({"version": 1.3, "people": []}))
    return path


@pytest.fixture(scope="module")
def built(population, tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    result = run_pipeline(population, str(work), BUILD, "synchronous", until="adam_targets", progress=False)
    return work, result


@pytest.fixture(scope="module")
def shaped(built, population):
    work, _ = built
    return run_pipeline(population, str(work), BUILD, "synchronous", until="adam_shape", progress=False)


def _targets(result):
    (pi,) = result.plan.instances_of("adam_targets")
    return result.instances[("adam_targets", None)], pi


def test_adam_targets_is_off_by_default(population):
    contexts = load_sequences(population, "")
    plan = G.plan(STAGES, PipelineConfig(), contexts)
    assert "adam_targets" in plan.inactive and "adam_targets" not in plan.stage_names
    plan = G.plan(STAGES, BUILD, contexts, until="adam_targets")
    (pi,) = plan.instances_of("adam_targets")
    assert pi.sequence is None  # one instance for the whole dataset
    assert "fit_icp_2" in plan.stage_names and "flow_1" not in plan.stage_names


def test_regressor_is_sparse_non_negative_and_sums_to_one(built):
    _, result = built
    inst, _ = _targets(result)
    assert inst.status()[0] == DONE
    index, weight = inst.read_reduction("vertex_index"), inst.read_reduction("weight")
    learned = inst.read_reduction("learned").astype(bool)
    n_verts = read_output(result.instances[("fit_icp_2", "subject_000")], "vertices", 0).shape[1]
    assert index.shape == weight.shape == (len(TOTAL_137), 32)
    assert learned.sum() > 90  # body, hands and most of the face from 6 frames
    assert not learned[FACE_CONTOUR].any()  # the jaw line keeps the model's landmarks (adam.targets.learn_contour)
    assert np.all(learned[TOTAL_137.group == GROUP_BODY][:8])
    assert np.all(weight >= 0) and np.all((index >= 0) == (weight > 0))
    assert index.max() < n_verts
    np.testing.assert_allclose(weight[learned].sum(axis=1), 1.0, atol=1e-9)
    assert np.all(weight[~learned] == 0)
    support = (index >= 0).sum(axis=1)
    assert support[learned].min() >= 1 and support.max() <= 32
    assert len(np.unique(index[learned][index[learned] >= 0])) > 3 * learned.sum()  # rows are local, not shared


def test_targets_are_kept_only_where_they_beat_the_model_on_held_out_subjects(built, population):
    """With the default `cv_folds`, the learned set is the unchecked one where the target learned without a
    subject predicts that subject's detections better than the fit's own keypoints; only adam_targets reruns."""
    work, unchecked = built
    checked = run_pipeline(population, str(work), BUILD_CV, "synchronous", until="adam_targets", progress=False)
    assert {r.stage for r in checked.summary.records if r.status == DONE} == {"adam_targets"}  # fits reused
    before, _ = _targets(unchecked)
    inst, _ = _targets(checked)
    all_learned = before.read_reduction("learned").astype(bool)
    learned = inst.read_reduction("learned").astype(bool)
    cv_learned, cv_model = inst.read_reduction("cv_rms_learned"), inst.read_reduction("cv_rms_model")
    assert np.isfinite(cv_learned[all_learned]).mean() > 0.9 and np.isfinite(cv_model[all_learned]).mean() > 0.9
    np.testing.assert_array_equal(learned, all_learned & (cv_learned < cv_model))
    # this simulation's detections are the model's own keypoints plus noise: some targets win, most do not
    assert 0 < learned.sum() < all_learned.sum()
    np.testing.assert_allclose(inst.read_reduction("weight")[learned].sum(axis=1), 1.0, atol=1e-9)
    assert np.all(inst.read_reduction("weight")[~learned] == 0)
    assert np.all(np.isnan(before.read_reduction("cv_rms_learned")))  # cv_folds = 0: not checked


def test_the_jaw_line_is_learned_only_when_asked(built, population):
    """`learn_contour: true` learns the jaw line too (only adam_targets reruns); by default it is left out."""
    work, _ = built
    cfg = BUILD.model_copy(
        update={
            "adam": BUILD.adam.model_copy(
                update={"targets": BUILD.adam.targets.model_copy(update={"learn_contour": True})}
            )
        }
    )
    result = run_pipeline(population, str(work), cfg, "synchronous", until="adam_targets", progress=False)
    assert {r.stage for r in result.summary.records if r.status == DONE} == {"adam_targets"}
    inst, _ = _targets(result)
    assert inst.read_reduction("learned").astype(bool)[FACE_CONTOUR].sum() >= 10


def test_cross_validation_keeps_the_better_of_a_learned_and_a_model_keypoint():
    """Known answer: keypoint 0 is a mesh vertex the model's keypoint misses by 1 cm (the learned one wins),
    keypoint 1 is exactly the model's keypoint (the learned one cannot beat it)."""
    import functools

    from totalcapture.pipeline.stages.adam import _cross_validated_rms, _learn_rows

    rng = np.random.default_rng(0)
    verts = rng.uniform(-0.05, 0.05, (12, 40, 3))  # 4 subjects x 3 frames
    sequence = np.repeat(np.arange(4), 3)
    kp = np.stack([verts[:, 3], verts[:, 7]], axis=1)  # (12, 2, 3)
    fit_kp = kp + np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    valid = np.ones((12, 2), bool)
    cfg = AdamTargetsConfig(radius=0.2, max_support=4, max_candidates=40, min_samples=3, cv_folds=4)
    learner = functools.partial(_learn_rows, cfg)
    cv_learned, cv_model = _cross_validated_rms(
        learner, cfg, verts, verts, kp, kp, fit_kp, valid, sequence, np.array([True, True])
    )
    np.testing.assert_allclose(cv_model, [0.01, 0.0], atol=1e-12)
    assert cv_learned[0] < 1e-6 and not cv_learned[1] < cv_model[1]
    # one subject only: no held-out subject, nothing checked
    one = _cross_validated_rms(
        learner, cfg, verts, verts, kp, kp, fit_kp, valid, np.zeros(12, int), np.array([True, True])
    )
    assert np.isnan(one[0]).all() and np.isnan(one[1]).all()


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
        verts = np.stack([read_output(fit, "vertices", i)[0] for i in range(len(fit.frames))])
        reg = regressor_from_rows(index, weight, verts.shape[1])
        gt = np.load(population.parent / layout.gt_keypoints_file(seq))["body25"]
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
    before = len(ArtifactStore(str(work / "store.zarr"), create=False).instances("adam_targets"))
    with caplog.at_level(logging.WARNING, logger="totalcapture.pipeline.stages.adam"):
        result = run_pipeline(population, str(work), strict, "synchronous", until="adam_targets", progress=False)
    assert result.summary.count("fit_icp_2", DONE) == 0  # cached
    (record,) = [r for r in result.summary.records if r.stage == "adam_targets"]
    assert record.status == FAILED and "no sequence has a usable fit" in record.error
    assert "subject_000" in record.error and BROKEN in record.error
    assert "failed fit" in caplog.text and "subject_001" in caplog.text
    store = ArtifactStore(str(work / "store.zarr"), create=False)
    assert len(store.instances("adam_targets")) == before + 1  # one per config


def test_delta_brings_the_fit_onto_the_clothed_ground_truth(shaped, population):
    """Area-weighted surface distance (both directions) to the rendered, clothed ground-truth mesh: the
    Δ-fitted surface is closer than the Frankenstein ICP fit it starts from; face and hands stay on the model."""
    model, keep = adam_base_model("frankenstein")
    before, after = [], []
    for seq in ("subject_000", "subject_001", "subject_002"):
        delta, fit = shaped.instances[("adam_delta", seq)], shaped.instances[("fit_icp_2", seq)]
        assert delta.status().tolist() == [DONE, DONE]
        for i in range(2):
            gt_v, gt_f = read_mesh(population.parent / layout.gt_mesh_file(seq, i))
            for verts, out in (
                (read_output(fit, "vertices", i)[0], before),
                (delta.read_frame("vertices", i)[0], after),
            ):
                d = area_surface_distances(
                    verts.astype(np.float64),
                    model.faces,
                    np.zeros(len(verts), int),
                    gt_v,
                    gt_f,
                    np.zeros(len(gt_v), int),
                    5000,
                    seed=i,
                )
                out.append(0.5 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()))
        offsets = np.abs(delta.read_all("offsets")[:, 0])
        matched = delta.read_all("matched")[:, 0].astype(bool)
        assert np.median(offsets[:, keep]) < 0.1 * np.median(offsets[matched & ~keep])
    print(f"surface error: fit_icp_2 {np.mean(before) * 1000:.2f} mm, adam_delta {np.mean(after) * 1000:.2f} mm")
    assert np.mean(after) < 0.8 * np.mean(before)
    assert shaped.instances[("adam_delta", BROKEN)].status().tolist() != [DONE, DONE]  # no fit, no Δ


def test_shape_space_of_the_unposed_population(shaped, population):
    inst = shaped.instances[("adam_shape", None)]
    assert inst.status()[0] == DONE
    comp = inst.read_reduction("components").astype(np.float64).reshape(4, -1)
    np.testing.assert_allclose(comp @ comp.T, np.eye(4), atol=1e-4)
    std = inst.read_reduction("stddev")
    assert np.all(np.diff(std) <= 0) and std[-1] > 0
    assert inst.read_reduction("sequence_meshes").tolist() == [2, 2, 2, 0]
    assert np.all(inst.read_reduction("reconstruction_rms")[:3] < 0.002)  # 6 meshes, 4 components + the mean
    mean = inst.read_reduction("mean")
    pop = json.loads((population.parent / "population.json").read_text())["population"]
    heights = [p["measured_height_m"] for p in pop[:3]]
    stature = mean[:, 1].max() - mean[:, 1].min()  # the rest pose stands along y (model frame, y up)
    assert abs(stature - np.mean(heights)) < 0.03, (stature, heights)


def test_too_few_meshes_for_the_components_is_a_clear_error(built, shaped, population):
    work, _ = built
    many = BUILD.model_copy(update={"adam": BUILD.adam.model_copy(update={"shape": AdamShapeConfig(components=40)})})
    result = run_pipeline(population, str(work), many, "synchronous", until="adam_shape", progress=False)
    (record,) = [r for r in result.summary.records if r.stage == "adam_shape"]
    assert record.status == FAILED
    assert "6 unposed mesh(es) from 3 of 4 sequence(s), but components = 40 needs at least 41" in record.error


# ------------------------------------------------------------------------------------- the model file, fitting
@pytest.fixture(scope="module")
def adam_file(built, shaped, population, tmp_path_factory):
    """`totalcapture adam build` on the population (the build's stages are cached: only the model is assembled)."""
    from totalcapture.pipeline.cli import main

    work, _ = built
    tmp = tmp_path_factory.mktemp("adam_file")
    cfg = tmp / "build.yaml"
    cfg.write_text(BUILD.to_yaml())
    out = tmp / "adam.npz"
    rc = main(
        [
            "adam",
            "build",
            str(population),
            "--work",
            str(work),
            "--out",
            str(out),
            "--config",
            str(cfg),
            "--scheduler",
            "synchronous",
            "--no-progress",
        ]
    )
    assert rc == 0
    return out


def test_adam_build_writes_the_model_of_its_reductions(adam_file, built, shaped):
    from totalcapture.pipeline.io.model_files import load_adam

    adam = load_adam(adam_file)
    m = adam.model
    targets = shaped.instances.get(("adam_targets", None)) or built[1].instances[("adam_targets", None)]
    shape = shaped.instances[("adam_shape", None)]
    assert m.name == "adam" and m.num_identity == 4 and m.num_body_identity == 4
    assert m.metadata["keypoints_learned"] == int(targets.read_reduction("learned").sum())
    assert m.metadata["targets_key"] == targets.key and m.metadata["shape_key"] == shape.key
    assert m.metadata["subjects_used"] == 3 and m.metadata["meshes"] == 6
    source = m.metadata["targets_source"]  # the population's detections: the simulator's OpenPose files
    assert source.startswith("openpose-files (simulator v") and "keypoint_definition model" in source
    assert m.metadata["targets_sources"] == {source: 4}
    base, _ = adam_base_model("frankenstein")
    np.testing.assert_allclose(m.verts_template, shape.read_reduction("mean")[adam.source_vertex])
    assert m.num_expression == base.num_expression and m.num_joints == base.num_joints
    edges = np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert set(counts.tolist()) <= {1, 2} and (counts == 1).sum() <= 16  # the parts' own small holes only


def test_fit_stages_and_flow_track_with_the_built_adam(adam_file, built, population, tmp_path_factory):
    """A training subject fitted with `model_file: adam.npz` (eq. 12: keypoints + ICP + prior, no seam term), the
    flow pass included: every frame done, Adam's mesh, and the surface closer to the clothed ground truth than the
    Frankenstein ICP fit of the build."""
    from totalcapture.pipeline.io.model_files import load_adam
    from totalcapture.pipeline.io.models import resolve_model_parts

    work_f, build_result = built
    adam = load_adam(adam_file)
    cfg = resolve_model_parts(PipelineConfig().with_model_file(adam_file))
    assert cfg.fit_icp.model_file.sha256 is not None
    seq = population.parent / "subject_000"
    work = tmp_path_factory.mktemp("adam_fit")
    result = run_pipeline(seq, str(work), cfg, "synchronous", until="flow_1", progress=False)
    assert result.ok, runner_errors(result)
    by_stage = {stage: inst for (stage, _), inst in result.instances.items()}
    fit = by_stage["fit_icp_2"]
    assert fit.status().tolist() == [DONE, DONE]
    assert by_stage["flow_1"].status().tolist() == [DONE, DONE]
    assert fit.read_all("costs")[:, 0, 2].max() == 0.0  # no seam term
    frank = build_result.instances[("fit_icp_2", "subject_000")]
    errors = {}
    for name, inst, faces in (
        ("adam", fit, adam.model.faces),
        ("frankenstein", frank, adam_base_model("frankenstein")[0].faces),
    ):
        per = []
        for i in range(2):
            verts = read_output(inst, "vertices", i)[0].astype(np.float64)
            gt_v, gt_f = read_mesh(layout.gt_mesh_file(seq, i))
            d = area_surface_distances(
                verts, faces, np.zeros(len(verts), int), gt_v, gt_f, np.zeros(len(gt_v), int), 5000, seed=i
            )
            per.append(0.5 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()))
        errors[name] = float(np.mean(per))
    assert read_output(fit, "vertices", 0).shape[1] == adam.model.num_verts
    print(
        f"surface error on a training subject: Frankenstein ICP {errors['frankenstein'] * 1000:.2f} mm, Adam ICP "
        f"{errors['adam'] * 1000:.2f} mm"
    )
    assert errors["adam"] < errors["frankenstein"], errors


def runner_errors(result) -> str:
    return "; ".join(f"{r.stage} {r.frame}: {r.error}" for r in result.summary.records if r.error)


@pytest.fixture(scope="module")
def held_out_set(tmp_path_factory) -> Path:
    """Two subjects the build never saw (a population of its own seed), 2 poses each."""
    out = tmp_path_factory.mktemp("held_out")
    simulate_dataset(out, subjects=1, poses=2, held_out=2, seed=5, base=TINY, scheduler="synchronous", progress=False)
    return out / "held_out" / "dataset.yaml"


def test_table1_on_a_small_held_out_set(adam_file, held_out_set, tmp_path_factory):
    """The paper's ordering of silhouette IoU on held-out subjects, body-only < Frankenstein < Frankenstein ICP, with
    Adam ICP (built from 3 subjects, K = 4) level with Frankenstein ICP; the overlay figure is written."""
    from totalcapture.pipeline.io.models import resolve_model_parts
    from totalcapture.pipeline.report.table1 import ROW_ORDER, table1, write_overlay

    work = str(tmp_path_factory.mktemp("table1"))
    runs = {
        "body_only": run_pipeline(
            held_out_set,
            work,
            PipelineConfig().with_model("body_only"),
            "synchronous",
            until="fit_keypoints",
            progress=False,
        ),
        "frankenstein": run_pipeline(
            held_out_set,
            work,
            PipelineConfig().with_model("frankenstein"),
            "synchronous",
            until="fit_icp_2",
            progress=False,
        ),
        "adam": run_pipeline(
            held_out_set,
            work,
            resolve_model_parts(PipelineConfig().with_model_file(adam_file)),
            "synchronous",
            until="fit_icp_2",
            progress=False,
        ),
    }
    seqs = {n: Path(c.manifest.root) for n, c in runs["frankenstein"].plan.contexts.items()}
    assert len(seqs) == 2
    which = {
        "body_only": ("body_only", "fit_keypoints"),
        "frankenstein": ("frankenstein", "fit_keypoints"),
        "frankenstein_icp": ("frankenstein", "fit_icp_2"),
        "adam_icp": ("adam", "fit_icp_2"),
    }
    rows = {r: {n: runs[which[r][0]].instances[(which[r][1], n)] for n in seqs} for r in ROW_ORDER}
    table, panels = table1(rows, seqs, surface_samples=5000)
    for r in ROW_ORDER:
        print(r, table[r])
    iou = [table[r]["iou_true_mean"] for r in ROW_ORDER]
    assert all(
        table[r]["samples_iou"] == 4 and table[r]["failed_frames"] == 0 for r in ROW_ORDER
    )  # 2 x 2 frames, 1 view
    assert iou[0] < iou[1] < iou[2], iou
    # measured 0.785 < 0.840 < 0.8525 and Adam ICP 0.8522: level with Frankenstein ICP from 3 training subjects
    assert iou[3] >= iou[2] - 0.01, iou
    path = tmp_path_factory.mktemp("fig") / "overlay.png"
    write_overlay(panels, path)
    import cv2

    img = cv2.imread(str(path))
    assert img.shape[1] == 4 * TINY.width and (img[..., 1] & img[..., 2] == 255).any()  # yellow overlap
