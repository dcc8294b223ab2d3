"""`calib compute` with views of a board in SEQ/calibration/extrinsics/<camera>/: the poses from the board alone
(world on the board, metres), refined with the people when their detections exist (floor from the people, scale
from the board), and the bad input (a camera that never sees the board with another one, an ambiguous board,
cameras with detections but no board views)."""

from __future__ import annotations

import argparse
import json
import re
import shutil

import numpy as np
import pytest
from totalcapture.pipeline.calib.simulate import (
    camera_names,
    write_board_rig_views,
    write_people_sequence,
    write_true_calibration,
)
from totalcapture.pipeline.io.calibration_formats import read_cameras
from totalcapture.tasks.calib.geometry import centres, compare_rigs, rotation_angle_deg
from totalcapture.tasks.calib.synthetic import board_rig_scene, people_scene
from totalcapture.tasks.calib.world import board_world_frame

NAMES = camera_names(4)


def parse(argv):
    from totalcapture.pipeline.calib.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="calib_command", required=True))
    return parser.parse_args(argv)


def _rig(seq):
    cams, _ = read_cameras(seq / "calibration" / "Calib.toml")
    assert [c.name for c in cams] == NAMES
    return np.stack([c.R_array for c in cams]), np.stack([c.t_array for c in cams])


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    people = people_scene(n_views=4, n_frames=60, width=960, height=540, sigma_px=2.0, outlier_rate=0.03, seed=3)
    board = board_rig_scene(people.cameras, 20, corners=(4, 7), square_m=0.1, seed=4)
    root = tmp_path_factory.mktemp("board_ext")
    truth = write_true_calibration(root / "truth.toml", people.cameras)
    only = root / "board_only"
    write_board_rig_views(only, board)
    return people, board, truth, only, root


def test_poses_from_the_board_alone(scenes, capsys):
    people, board, truth, seq, _ = scenes
    a = parse(["compute", str(seq), "--intrinsics", str(truth), "--square-mm", "100"])
    assert a.handler(a) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "camera poses from board" in out and "no detections of people" in out
    R, t = _rig(seq)
    c = people.cameras
    s = json.loads((seq / "calibration" / "report" / "calibration.json").read_text())
    assert s["extrinsics_from"] == "board" and s["world"]["scale_source"] == "board"
    # the world is the board of the reference moment: compare with the true cameras in that board's frame
    m = int(s["world"]["reference_moment"])
    Rt, tt = board_world_frame(board.Q[m], board.d[m]).apply_to_cameras(c.R, c.t)
    assert rotation_angle_deg(R, Rt).max() < 0.5
    assert 1000 * np.linalg.norm(centres(R, t) - centres(Rt, tt), axis=1).max() < 40.0
    cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 0.3 and cmp.centre_mm.max() < 15.0 and abs(cmp.scale - 1) < 0.005, cmp
    for n in NAMES:
        e = s["cameras"][n]
        assert e["board_views_used"] >= 2 and e["reprojection_median_px"] < 0.5
        assert (seq / "calibration" / "report" / f"coverage_{n}.png").exists()
    assert s["board"]["moments_seen_by_two_or_more"] >= 10 and len(s["graph"]["tree"]) == 3
    assert (seq / "calibration" / "report" / "rig_top.png").exists()


def test_refined_with_the_people(scenes, capsys):
    people, board, truth, _, root = scenes
    seq = write_people_sequence(root / "both", people)
    write_board_rig_views(seq, board)
    a = parse(["compute", str(seq), "--intrinsics", str(truth), "--square-mm", "100", "--person-height-m", "1.78"])
    assert a.handler(a) == 0, capsys.readouterr().err
    R, t = _rig(seq)
    c = people.cameras
    cmp = compare_rigs(c.K, R, t, c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 0.1 and cmp.centre_mm.max() < 5.0, cmp
    # metric from the board, on the people's floor: the rig lands on the true world up to a turn about y
    assert cmp.centre_rigid_mm.max() < 10.0
    s = json.loads((seq / "calibration" / "report" / "calibration.json").read_text())
    assert s["extrinsics_from"] == "board+people" and s["world"]["scale_source"] == "board"
    assert s["world"]["floor_from"] == "foot_plane" and "the board sets the scale" in s["world"]["note"]
    assert s["board"]["weight_against_keypoints"] > 1.0
    e = s["cameras"]["cam_a"]
    assert e["frames_used"] > 30 and e["board_reprojection_median_px_after_people"] < 0.5
    Cw = centres(R, t)
    Ct = centres(c.R, c.t)
    np.testing.assert_allclose(Cw[:, 1], Ct[:, 1], atol=0.03)  # camera heights above the floor (y down)


def test_bad_board_input(scenes, tmp_path, capsys):
    people, _, truth, only, root = scenes
    # a camera whose views match no other camera's moments
    seq = tmp_path / "lonely"
    shutil.copytree(only, seq)
    folder = seq / "calibration" / "extrinsics" / "cam_c"
    n = 0
    for p in sorted(folder.glob("*.png")):
        p.rename(folder / f"cam_c_only_{p.stem}_x.png")
        n += 1
    a = parse(["compute", str(seq), "--intrinsics", str(truth), "--square-mm", "100", "--force"])
    assert a.handler(a) == 2
    err = capsys.readouterr().err
    assert f"camera cam_c sees the board in {n} views ({n} found), none at the same moment as another camera" in err
    # a board whose 180 degree turn looks the same
    a = parse(["compute", str(only), "--intrinsics", str(truth), "--corners", "5x7", "--force"])
    assert a.handler(a) == 2
    assert "the 5x7 checkerboard looks the same turned by 180 degrees" in capsys.readouterr().err
    # the wrong board size: found in none of a camera's images
    a = parse(["compute", str(only), "--intrinsics", str(truth), "--corners", "3x8", "--force"])
    assert a.handler(a) == 2
    err = capsys.readouterr().err
    assert re.search(r"camera cam_.: the 3x8 checkerboard was found in none of the \d+ extrinsic board images", err)
    assert "the images show a board of 4x7 inner corners: pass --corners 4x7" in err
    # a camera with detections but no board views
    seq2 = write_people_sequence(tmp_path / "partial", people)
    write_board_rig_views(seq2, board_rig_scene(people.cameras, 4, seed=1, render=False))
    shutil.rmtree(seq2 / "calibration" / "extrinsics" / "cam_d")
    a = parse(["compute", str(seq2), "--intrinsics", str(truth), "--no-detect"])
    assert a.handler(a) == 2
    assert "cameras cam_d have detections but no views in calibration/extrinsics/" in capsys.readouterr().err
