"""Per-frame total capture end to end on a short simulated sequence: accuracy, the body-only baseline, bad input.

Thresholds are the targets of the fitting issue (body <= 25 mm, hands <= 12 mm, face <= 6 mm mean keypoint error
after fit_icp; mean surface distance <= 12 mm and below fit_keypoints'). On the 60-frame demo sample the fit
reaches about 11 / 4-7 / 1.5 mm and 4.1 mm surface, so the margins cover the noise of a 3-frame sample without
being loosened to pass.
"""

import json
import shutil

import numpy as np
import pytest
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import openpose_path, read_openpose, write_openpose
from totalcapture.pipeline.report.evaluate import evaluate
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.schemas.config import PipelineConfig, PointcloudConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig

SIM = SimulationConfig(frames=3, views=16, eval_views=2, width=640, height=360, seed=5)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("capture") / "seq", SIM, scheduler="threads", workers=2, progress=False)


@pytest.fixture(scope="module")
def fitted(sim, tmp_path_factory):
    work = tmp_path_factory.mktemp("capture_work") / "work"
    franken = run_pipeline(sim, str(work), scheduler="threads", workers=2, progress=False)
    franken_eval = evaluate(str(work), sim / "gt")
    baseline = run_pipeline(
        sim, str(work), PipelineConfig().with_model("body_only"), scheduler="threads", workers=2, progress=False
    )
    baseline_eval = evaluate(str(work), sim / "gt")
    return work, franken, franken_eval, baseline, baseline_eval


def test_accuracy_targets_after_icp(fitted):
    _, run, ev, _, _ = fitted
    assert run.ok, [r.error for r in run.summary.failed]
    icp = ev["fit_icp_2"]
    assert icp["body_mm"] <= 25 and icp["hands_mm"] <= 12 and icp["face_mm"] <= 6, icp
    assert icp["surface_mean_mm"] <= 12
    assert icp["surface_mean_mm"] < ev["fit_keypoints"]["surface_mean_mm"]
    assert ev["fit_keypoints"]["body_mm"] < ev["fit_torso"]["body_mm"]


def test_frankenstein_beats_the_body_only_baseline(fitted):
    _, _, ev, baseline, base_ev = fitted
    # the baseline reuses every cached stage that does not depend on the model
    assert baseline.summary.cached["triangulate"] == 3 and baseline.summary.cached["pointcloud"] == 3
    assert baseline.summary.count("fit_torso", DONE) == 3
    assert ev["fit_icp_2"]["hands_mm"] < base_ev["fit_icp_2"]["hands_mm"]
    assert ev["fit_icp_2"]["surface_mean_mm"] < base_ev["fit_icp_2"]["surface_mean_mm"]


def test_export_and_report(fitted, sim, capsys):
    from totalcapture.pipeline.cli import main

    work = fitted[0]
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "obj", "--out", str(work / "exp")]) == 0
    meshes = sorted((work / "exp" / "meshes").glob("mesh_*.obj"))
    assert [m.name for m in meshes] == [f"mesh_{i:08d}.obj" for i in range(3)]
    kp = np.load(work / "exp" / "keypoints3d.npz")
    assert kp["hand_left"].shape == (3, 21, 3) and np.isfinite(kp["face70"]).all()
    assert main(["evaluate", str(work), "--gt", str(sim / "gt")]) == 0
    out = capsys.readouterr().out
    assert "fit_icp_2" in out and (work / "report" / "figures" / "errors_per_frame.png").exists()
    data = json.loads((work / "report" / "evaluation.json").read_text())
    assert set(data) >= {"triangulate", "fit_torso", "fit_keypoints", "fit_icp_1", "fit_icp_2"}


@pytest.fixture
def sim_copy(sim, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(sim, dst, ignore=shutil.ignore_patterns("hdImgs", "masks", "meshes"))
    return dst


def test_bad_frames_are_reported_and_the_run_goes_on(sim_copy, tmp_path, caplog):
    seq = sim_copy
    # frame 0: shoulders and hips missing in every view -> the torso phase cannot start
    torso = [TOTAL_137.names.index(f"body25.{n}") for n in ("RShoulder", "LShoulder", "RHip", "LHip")]
    for cam_dir in (seq / "openpose").iterdir():
        path = openpose_path(seq, cam_dir.name, 0)
        kp, _ = read_openpose(path)
        kp[torso] = (np.nan, np.nan, 0.0)
        write_openpose(path, [kp])
    # frame 1: the point cloud is in millimetres instead of centimetres (an order of magnitude off)
    from totalcapture.pipeline.io.panoptic import read_pointcloud, write_pointcloud

    pts, nrm = read_pointcloud(layout.pointcloud_file(seq, 1), 0.01)
    write_pointcloud(layout.pointcloud_file(seq, 1), pts, nrm, 0.001)
    # frame 2: no point cloud at all
    layout.pointcloud_file(seq, 2).unlink()
    work = tmp_path / "work"
    r = run_pipeline(seq, str(work), scheduler="synchronous", progress=False)
    failed = {(x.stage, x.frame): x.error for x in r.summary.records if x.status == FAILED}
    assert list(failed) == [("fit_torso", 0)]
    assert "torso phase needs at least 3 of the 4 torso keypoints" in failed[("fit_torso", 0)]
    assert r.summary.count("fit_icp_2", DONE) == 2  # frames 1 and 2 fitted, without the ICP term
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    icp = store.instances("fit_icp_2")[0]
    assert icp.read_all("icp_matches")[1:, 0].tolist() == [0, 0]
    assert "centimetres read as metres" in caplog.text and "point cloud file not found" in caplog.text
    # with on_bad_cloud: fail, the same frames fail at the pointcloud stage instead
    cfg = PipelineConfig(pointcloud=PointcloudConfig(on_bad_cloud="fail"))
    r2 = run_pipeline(seq, str(work), cfg, scheduler="synchronous", until="pointcloud", progress=False)
    errs = {x.frame: x.error for x in r2.summary.records if x.status == FAILED}
    assert (
        sorted(errs) == [1, 2] and "spans" in errs[1] and "ptcloud_00000002.ply: point cloud file not found" in errs[2]
    )


def test_nan_detections_fail_the_frame_with_the_file_named(sim_copy, tmp_path):
    path = openpose_path(sim_copy, "00_00", 1)
    data = json.loads(path.read_text())
    data["people"][0]["pose_keypoints_2d"][3] = float("nan")
    path.write_text(json.dumps(data))  # json writes NaN, as some exporters do
    r = run_pipeline(sim_copy, str(tmp_path / "w"), scheduler="synchronous", until="triangulate", progress=False)
    errs = [x.error for x in r.summary.records if x.status == FAILED]
    assert len(errs) == 1 and "00_00_00000001_keypoints.json" in errs[0] and "NaN" in errs[0]
    assert r.summary.count("triangulate", DONE) == 2


def test_derived_outputs_are_not_stored_and_derive_bit_identically(fitted, sim, tmp_path):
    """Fit vertices and point clouds are recomputed when read (issue 16): a run that stores them (`engine.store_derived`)
    holds exactly what the derivation gives; the default run stores neither, and an edited cloud file is named."""
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine.runner import has_output, read_output
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.stages import STAGES

    store = ArtifactStore(str(fitted[0]) + "/store.zarr", create=False)
    for name, derived in (("fit_icp_2", "vertices"), ("pointcloud", "points"), ("flow_3", "vertices")):
        inst = store.instances(name)[0]
        assert derived not in inst.array_names() and has_output(inst, derived)
    config = PipelineConfig.model_validate({"engine": {"store_derived": ["pointcloud", "fit_torso", "fit_keypoints"]}})
    work = tmp_path / "work"
    for until in ("pointcloud", "fit_keypoints"):
        r = run_pipeline(sim, str(work), config, scheduler="threads", workers=2, until=until, progress=False)
        assert r.ok
    ctx = G.RunContext(discover_sequence(sim), str(work / "store.zarr"))
    stored = ArtifactStore(str(work / "store.zarr"), create=False)
    for stage in (s for s in STAGES if s.name in config.engine.store_derived):
        inst = stored.instances(stage.name)[0]
        cfg = type(getattr(config, stage.config_section)).model_validate(inst.attrs["config"])
        for i in range(3):
            again = G.derive_frame(stage, inst, i, ctx, cfg, lambda n, i=i, inst=inst: inst.read_frame(n, i))
            for name in stage.derived:
                np.testing.assert_array_equal(again[name], inst.read_frame(name, i), err_msg=f"{stage.name}.{name}")
    # the default run's derived vertices equal the stored ones of the run that kept them (same fit, same params)
    franken = store.instance("fit_keypoints", fitted[1].summary.keys["fit_keypoints"])
    np.testing.assert_array_equal(
        read_output(franken, "vertices", 1), stored.instances("fit_keypoints")[0].read_frame("vertices", 1)
    )
    cloud = layout.pointcloud_file(sim, 2)
    original = cloud.read_bytes()
    try:
        cloud.write_bytes(original[:-12] + b"\0" * 12)  # same size, new contents (and time)
        with pytest.raises(Exception, match="ptcloud_00000002.ply changed since stage 'pointcloud' read"):
            read_output(store.instances("pointcloud")[0], "points", 2)
    finally:
        cloud.write_bytes(original)
