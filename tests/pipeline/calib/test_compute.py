"""`calib compute` on sequences on disk: known answers (the true intrinsics reused, the poses forgotten and
recovered), the report, never overwriting without --force, and bad input."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from totalcapture.pipeline.calib.simulate import camera_names, write_people_sequence, write_true_calibration
from totalcapture.pipeline.io.calibration_formats import find_calibration, read_cameras
from totalcapture.schemas.calibration import WorldConfig
from totalcapture.tasks.calib.geometry import compare_rigs
from totalcapture.tasks.calib.synthetic import EYE_HEIGHT_M

HEIGHT = EYE_HEIGHT_M / WorldConfig().eye_height_ratio
NAMES = camera_names(4)


def parse(argv: list[str]):
    """The calib group's parser with this package's commands, as the CLI wires them."""
    from totalcapture.pipeline.calib.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="calib_command", required=True))
    return parser.parse_args(argv)


@pytest.fixture(scope="module")
def computed(tmp_path_factory, scene4):
    root = tmp_path_factory.mktemp("calib_seq")
    seq = write_people_sequence(root / "seq", scene4)
    truth = write_true_calibration(root / "truth.toml", scene4.cameras)
    args = parse(["compute", str(seq), "--intrinsics", str(truth), "--person-height-m", f"{HEIGHT:.4f}"])
    assert args.handler(args) == 0
    return seq, truth, args


def test_the_calibration_written_meets_the_targets(computed, scene4):
    seq, _, _ = computed
    path, fmt = find_calibration(seq)
    assert path == seq / "calibration" / "Calib.toml" and fmt == "toml"
    cams, units = read_cameras(path)
    assert units == "m" and [c.name for c in cams] == NAMES
    K = np.stack([c.K_array for c in cams])
    R = np.stack([c.R_array for c in cams])
    t = np.stack([c.t_array for c in cams])
    c = scene4.cameras
    cmp = compare_rigs(K, R, t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 1.0 and cmp.centre_mm.max() < 50.0 and cmp.focal_pct.max() < 1e-9, cmp
    assert abs(cmp.scale - 1) < 0.02
    assert cmp.centre_rigid_mm.max() < 80.0  # in metres already: the height set the scale


def test_the_report(computed):
    seq, _, _ = computed
    rep = seq / "calibration" / "report"
    s = json.loads((rep / "calibration.json").read_text())
    assert s["world"]["scale_source"] == "person_height"
    for n in NAMES:
        e = s["cameras"][n]
        assert e["reprojection_median_px"] < 3.0 and e["observations_used"] > 1000 and e["frames_used"] > 80
        assert e["intrinsics_from"].endswith("truth.toml")
        assert (rep / f"coverage_{n}.png").stat().st_size > 1000
    assert (rep / "rig_top.png").stat().st_size > 1000
    assert "sync" not in s  # sequence.yaml declares the synchronization
    assert s["warnings"] == []
    assert s["seconds"]["total"] < 120


def test_never_overwrites_without_force(computed, capsys):
    seq, truth, args = computed
    before = (seq / "calibration" / "Calib.toml").read_text()
    assert args.handler(args) == 2
    assert "exists: pass --force" in capsys.readouterr().err
    assert (seq / "calibration" / "Calib.toml").read_text() == before
    forced = parse(["compute", str(seq), "--intrinsics", str(truth), "--force"])
    assert forced.handler(forced) == 0
    kept = list((seq / "calibration").glob("Calib.toml.previous-*"))
    assert len(kept) == 1 and kept[0].read_text() == before
    assert find_calibration(seq)[0].name == "Calib.toml"  # still one calibration in the sequence
    s = json.loads((seq / "calibration" / "report" / "calibration.json").read_text())
    assert s["world"]["scale_source"] == "bone_prior" and "population prior" in s["world"]["note"]


def test_bad_input(tmp_path, scene4, capsys):
    seq = tmp_path / "seq"
    (seq / "openpose" / "cam_a").mkdir(parents=True)
    a = parse(["compute", str(seq)])
    assert a.handler(a) == 2 and "at least two cameras" in capsys.readouterr().err
    write_people_sequence(seq, scene4)
    a = parse(["compute", str(seq)])
    assert a.handler(a) == 2
    err = capsys.readouterr().err
    assert "no intrinsics for cameras cam_a, cam_b, cam_c, cam_d" in err and "--intrinsics" in err


def test_compute_detects_an_uncalibrated_rig_first(tmp_path, capsys):
    """`totalcapture detect` needs a calibration; calib compute runs the detector with stand-in cameras. Blank
    videos: the detector finds nobody, so the calibration then stops with the too-few-frames message."""
    from optional import need

    need("mediapipe")
    from totalcapture.pipeline.calib.detect import uncalibrated_manifest
    from totalcapture.pipeline.io.video import write_video

    seq = tmp_path / "seq"
    for c in ("left", "right"):
        write_video(seq / "videos" / f"{c}.mp4", [np.full((120, 160, 3), 90, np.uint8) for _ in range(3)])
    m = uncalibrated_manifest(seq)
    assert m.frames == (0, 1, 2) and sorted(m.videos) == ["left", "right"]
    a = parse(["compute", str(seq), "--intrinsics", str(tmp_path / "none.toml")])
    assert a.handler(a) == 2
    assert (seq / "openpose" / "left" / "left_00000002_keypoints.json").exists()
    assert "none.toml" in capsys.readouterr().err  # it got past detection, to the intrinsics
