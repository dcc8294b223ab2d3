"""`evaluate` on a tiny store: without ground truth (jitter, bones, reprojection, coverage), with it, and with the
Butterworth pseudo-stage; the CLI without --gt; the frame rate of a sequence."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from totalcapture.pipeline.engine import runner
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.report.evaluate import butterworth_row, evaluate, format_table, sequence_fps
from totalcapture.pipeline.sim.stick_sample import write_sample


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 14-frame, 4-view stick-figure sequence without gt/, triangulated (seconds)."""
    root = tmp_path_factory.mktemp("evaluate")
    seq = write_sample(root / "seq", n_frames=14, n_views=4, width=640, height=360)
    gt = root / "gt_saved"
    shutil.move(seq / "gt", gt)
    work = root / "work"
    r = runner.run_pipeline(seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
    assert r.ok
    return seq, gt, work


def test_evaluate_without_ground_truth(tiny):
    seq, _, work = tiny
    res = evaluate(str(work))
    assert list(res) == ["triangulate"]
    r = res["triangulate"]
    assert r["frames"] == 14 and r["fps"] == 30.0
    assert "body_mm" not in r and "accel_body_mm" not in r  # nothing that needs ground truth
    assert 0 < r["jitter_body_mm"] < 1e3 and np.isfinite(r["bone_cv_limbs_pct"])
    assert r["bone_cv_max_pct"] >= r["bone_cv_limbs_pct"]
    assert 0 < r["reproj_body_px"] < 5  # triangulated from these detections: pixel-level agreement
    assert r["per_camera"]["camera"] and len(r["per_camera"]["body_median_px"]) == 4
    assert 0.9 <= r["coverage_body"] <= 1.0 and r["coverage_limbs"] <= r["coverage_body"]
    assert len(r["per_frame"]["jitter_body_mm"]) == 14 and np.isnan(r["per_frame"]["jitter_body_mm"][0])
    text = format_table(res)
    assert "stage (mm)" not in text and "jit body" in text and "rep body" in text


def test_evaluate_with_ground_truth_and_butterworth(tiny):
    _, gt, work = tiny
    res = evaluate(str(work), gt, butterworth=("triangulate",), cutoff_hz=4.0)
    row = butterworth_row("triangulate", 4.0)
    assert row == "triangulate+butterworth4Hz" and list(res) == ["triangulate", row, "gt"]
    tri, smooth, truth = res["triangulate"], res[row], res["gt"]
    assert tri["body_mm"] < 20 and np.isfinite(tri["accel_body_mm"])
    assert smooth["jitter_body_mm"] < tri["jitter_body_mm"]  # the low-pass removes frame-to-frame noise
    assert smooth["accel_body_mm"] < tri["accel_body_mm"]
    assert truth["bone_cv_limbs_pct"] < tri["bone_cv_limbs_pct"]
    assert "stage (mm)" in format_table(res)
    with pytest.raises(ValueError, match="not a keypoint stage"):
        evaluate(str(work), gt, butterworth=("ingest",))


def test_cli_evaluate_without_gt_writes_the_figures(tiny, capsys):
    from totalcapture.pipeline.cli import main

    _, _, work = tiny
    report = work / "report_nogt"
    assert main(["evaluate", str(work), "--report", str(report), "--butterworth", "triangulate", "--fps", "25"]) == 0
    out = capsys.readouterr().out
    assert "triangulate+butterworth6Hz" in out
    figures = {p.name for p in (report / "figures").glob("*.png")}
    assert figures == {"acceleration_per_frame.png", "bone_cv.png", "reprojection_per_camera.png"}
    data = json.loads((report / "evaluation.json").read_text())
    assert data["triangulate"]["fps"] == 25.0


def test_sequence_fps(tmp_path):
    (tmp_path / "hdPose3d_stage1_coco19").mkdir()
    (tmp_path / "hdPose3d_stage1_coco19" / "body3DScene_00000000.json").write_text('{"fpsType": "hd_29_97"}')
    assert sequence_fps(tmp_path) == 29.97
    (tmp_path / "gt").mkdir()
    (layout.gt_simulation_file(tmp_path)).write_text('{"config": {"fps": 24.0}}')
    assert sequence_fps(tmp_path) == 24.0
    (tmp_path / "sequence.yaml").write_text("units: cm\nfps: 60\n")
    assert sequence_fps(tmp_path) == 60.0
    assert sequence_fps(tmp_path / "missing") == 30.0


def test_each_stage_counts_the_frames_it_made_better_or_worse():
    """Known answer: per frame and group, a stage's median reprojection error against the one before it."""
    from totalcapture.pipeline.report.evaluate import _improvement, format_table

    def row(frames, body, hands=None):
        pf = {"frame": frames, "reproj_body_px": body}
        if hands is not None:
            pf["reproj_hands_px"] = hands
        return {"frames": len(frames), "reproj_body_px": float(np.nanmedian(body)), "per_frame": pf}

    nan = float("nan")
    results = {
        "triangulate": row([0, 1, 2, 3], [5.0, 5.0, 5.0, 5.0], [9.0, 9.0, nan, 9.0]),
        "fit_keypoints": row([0, 1, 2, 3], [4.0, 5.02, 6.0, nan], [8.0, 9.0, 7.0, 9.0]),
        "flow_1": row([1, 2, 3], [5.02, 6.0, 3.0]),  # frame 0 failed; an identical pass changes nothing
    }
    _improvement(results, ["triangulate", "fit_keypoints", "fit_icp_1", "flow_1"])
    assert "compared_frames" not in results["triangulate"]
    kp = results["fit_keypoints"]
    assert (kp["compared_frames"], kp["improved_body"], kp["worse_body"]) == (4, 1, 1)  # 0.02 px is no change
    assert (kp["improved_hands"], kp["worse_hands"]) == (1, 0)  # NaN frames (not found) count as neither
    fl = results["flow_1"]
    assert (fl["compared_frames"], fl["improved_body"], fl["worse_body"]) == (3, 0, 0)  # frame 3: NaN before
    assert "improved_hands" not in fl
    assert "frames better+/worse-" in format_table(results)
