"""The command line: config, export, sweep, check."""

import numpy as np
import yaml
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.io import layout
from totalcapture.schemas.config import PipelineConfig


def test_config_defaults_is_the_full_default_yaml(capsys, tmp_path):
    assert main(["config", "--defaults"]) == 0
    text = capsys.readouterr().out
    assert PipelineConfig.model_validate(yaml.safe_load(text)) == PipelineConfig()
    path = tmp_path / "c.yaml"
    path.write_text(text)
    assert main(["config", "--validate", str(path)]) == 0
    path.write_text("triangulate:\n  min_views_body: 1\n")
    assert main(["config", "--validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "c.yaml: invalid config" in err and "triangulate.min_views_body" in err


def test_export_writes_design_layout(sample_seq, tmp_path, capsys):
    work = tmp_path / "work"
    assert (
        main(
            [
                "run",
                str(sample_seq),
                "--work",
                str(work),
                "--scheduler",
                "synchronous",
                "--no-progress",
                "--until",
                "triangulate",
            ]
        )
        == 0
    )
    out = tmp_path / "out"
    assert main(["export", str(work), "--stage", "triangulate", "--out", str(out)]) == 0
    data = np.load(out / "keypoints3d.npz")
    assert data["frames"].tolist() == list(range(8))
    shapes = {k: data[k].shape for k in ("body25", "hand_left", "hand_right", "face70")}
    assert shapes == {"body25": (8, 25, 3), "hand_left": (8, 21, 3), "hand_right": (8, 21, 3), "face70": (8, 70, 3)}
    gt = np.load(layout.gt_keypoints_file(sample_seq))
    err = np.linalg.norm(data["body25"] - gt["body25"], axis=-1)
    assert np.nanmean(err) < 0.005  # metres, world frame: the sample's noise gives ~2 mm
    assert main(["export", str(work), "--stage", "ingest", "--out", str(out)]) == 2
    assert "produces no 3D keypoints" in capsys.readouterr().err


def test_sweep_reuses_ingest_and_prints_metrics(sample_seq, tmp_path, capsys):
    work = tmp_path / "work"
    args = ["sweep", str(sample_seq), "--work", str(work), "--scheduler", "synchronous", "--no-progress"]
    assert main(args + ["--set", "triangulate.inlier_threshold_px=4,12,40"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:2] == ["inlier_threshold_px", "key"] and "reproj_err_px" in lines[0]
    assert [ln.split()[0] for ln in lines[1:]] == ["4", "12", "40"]
    computed = [int(ln.split()[2]) for ln in lines[1:]]
    assert computed == [16, 8, 8]  # ingest (8 frames) runs once, triangulation once per value
    header = lines[0].split()
    views = [float(ln.split()[header.index("inlier_views")]) for ln in lines[1:]]
    share = [float(ln.split()[header.index("triangulated")]) for ln in lines[1:]]
    inliers = [v * s for v, s in zip(views, share)]  # inlier detections per keypoint slot (the mean of
    assert inliers[0] <= inliers[1] <= inliers[2]  # inlier_views is over the triangulated points only)
    assert main(args + ["--set", "triangulate.nope=1"]) == 2
    assert "triangulate has no parameter 'nope'" in capsys.readouterr().err
    assert main(args + ["--set", "triangulate.min_confidence=0.1,7"]) == 2


def test_check_and_version(sample_seq, capsys):
    assert main(["check", str(sample_seq)]) == 0
    assert "8 frames (0..7), 6 fitting" in capsys.readouterr().out
