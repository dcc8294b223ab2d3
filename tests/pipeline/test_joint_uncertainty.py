"""The joint_uncertainty stage end to end on a short simulated sequence with realistic detections: through the graph,
its coverage of the ground truth (loose: 3 frames), evaluate's figures, and the exports read back (keypoints3d.npz's
`<group>_std`, the TRC companion, the glTF scene extras)."""

import numpy as np
import pytest
from totalcapture.pipeline.engine.runner import export_stage, run_pipeline
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io.export_mocap import marker_names, read_trc
from totalcapture.pipeline.report.evaluate import evaluate, write_report
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import preset_config

SIM = preset_config("realistic", frames=3, views=16, eval_views=0, width=640, height=360, seed=11)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    seq = simulate(tmp_path_factory.mktemp("ju") / "seq", SIM, scheduler="threads", workers=2, progress=False)
    work = tmp_path_factory.mktemp("ju_work") / "work"
    result = run_pipeline(seq, str(work), scheduler="threads", workers=2, until="joint_uncertainty", progress=False)
    return seq, work, result


def test_the_stage_runs_and_covers_the_truth(run, tmp_path):
    seq, work, result = run
    assert result.ok, [r.error for r in result.summary.failed]
    assert result.summary.count("joint_uncertainty", DONE) == 3
    ev = evaluate(str(work), seq / "gt")
    flow = ev["flow_3"]
    for g in ("body", "hands", "face"):
        assert 0 < flow[f"std_{g}_mm"] < 60, (g, flow[f"std_{g}_mm"])
        # calibrated to 0.95 on the dev seeds; 3 frames of one subject: a loose band
        assert 0.8 <= flow[f"cover95_{g}"] <= 1.0, (g, flow[f"cover95_{g}"])
    assert flow["std_body_mm"] > flow["std_face_mm"]  # 25 noisy body targets, 70 tight face ones
    assert "std_body_mm" not in ev["triangulate"]  # only the fit it was computed from
    written = write_report(ev, tmp_path / "report")
    assert tmp_path / "report" / "figures" / "joint_uncertainty.png" in written


def test_exports_carry_the_std(run, tmp_path):
    seq, work, _ = run
    out = tmp_path / "out"
    files = export_stage(str(work), "flow_3", out, mesh_format="ply,trc,glb")
    assert {"keypoints", "trc", "trc_std", "glb"} <= set(files)
    npz = np.load(files["keypoints"])
    for name, sl in TOTAL_137.slices.items():
        std = npz[f"{name}_std"]
        assert std.shape == npz[name].shape == (3, sl.stop - sl.start, 3)
        assert np.isfinite(std).all() and (std > 0).all()
    world_std = np.concatenate([npz[f"{name}_std"] for name in TOTAL_137.slices], axis=1)  # (F, 137, 3)
    names, times, values, header = read_trc(files["trc_std"])
    assert names == marker_names() and header["Units"] == "m" and values.shape == (3, 137, 3)
    np.testing.assert_allclose(values, world_std, atol=1e-6)  # y-up flips signs only: the stds are the same
    _, times_kp, _, _ = read_trc(files["trc"])
    np.testing.assert_array_equal(times, times_kp)
    import pygltflib

    extras = pygltflib.GLTF2().load(str(files["glb"])).extras
    ks = extras["keypointStd"]
    assert ks["unit"] == "m" and ks["markers"] == marker_names()
    np.testing.assert_allclose(np.asarray(ks["values"], float), world_std, atol=1e-5)
    # another stage has no joint uncertainty: its export has no std
    plain = export_stage(str(work), "fit_icp_2", tmp_path / "plain", mesh_format="ply,trc")
    assert "trc_std" not in plain and "body25_std" not in np.load(plain["keypoints"]).files
