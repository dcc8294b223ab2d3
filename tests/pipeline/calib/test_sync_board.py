"""`calib sync` (offsets written to sequence.yaml, detections renumbered), `calib compute` running it first when
the synchronization is not declared, intrinsics from board views on disk, and the board's bad input."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
import yaml
from totalcapture.pipeline.calib.simulate import (
    camera_names,
    write_board_views,
    write_people_sequence,
    write_true_calibration,
)
from totalcapture.pipeline.io.calibration_formats import read_cameras
from totalcapture.tasks.calib.geometry import compare_rigs
from totalcapture.tasks.calib.synthetic import people_scene

OFFSETS = np.array([3, 0, 9, -5])
"""Camera c's frame f shows the moment f + OFFSETS[c]."""


def parse(argv):
    from totalcapture.pipeline.calib.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="calib_command", required=True))
    return parser.parse_args(argv)


@pytest.fixture(scope="module")
def scene_sync():
    return people_scene(n_views=4, n_frames=150, sigma_px=3.0, outlier_rate=0.05, seed=6)


def test_sync_writes_exact_offsets_and_renumbers_the_detections(tmp_path, scene_sync, capsys):
    seq = write_people_sequence(tmp_path / "seq", scene_sync, OFFSETS, declare_sync=False)
    truth = write_true_calibration(tmp_path / "truth.toml", scene_sync.cameras)
    before = (seq / "openpose" / "cam_a" / "cam_a_00000010_keypoints.json").read_text()
    a = parse(["sync", str(seq), "--intrinsics", str(truth)])
    assert a.handler(a) == 0, capsys.readouterr().err
    vo = yaml.safe_load((seq / "sequence.yaml").read_text())["video_offsets"]
    expected = OFFSETS.max() - OFFSETS  # the video frame of sequence frame 0 (the latest start is 0)
    assert [vo[n] for n in camera_names(4)] == expected.tolist()
    assert yaml.safe_load((seq / "sequence.yaml").read_text())["fps"] == 30  # other keys kept
    # cam_a's video offset is 9 - 3 = 6: its file of frame 10 is now frame 4; the originals are kept
    assert (seq / "openpose" / "cam_a" / "cam_a_00000004_keypoints.json").read_text() == before
    assert (seq / "openpose_before_sync" / "cam_a" / "cam_a_00000010_keypoints.json").read_text() == before
    rep = json.loads((seq / "calibration" / "report" / "sync.json").read_text())
    assert rep["video_offsets"] == vo and (seq / "calibration" / "report" / "sync.png").exists()
    # synchronized now: a second sync changes nothing
    a = parse(["sync", str(seq), "--intrinsics", str(truth), "--dry-run"])
    assert a.handler(a) == 0
    assert "+0 frames" in capsys.readouterr().out


def test_compute_synchronizes_first(tmp_path, scene_sync):
    seq = write_people_sequence(tmp_path / "seq", scene_sync, OFFSETS, declare_sync=False)
    truth = write_true_calibration(tmp_path / "truth.toml", scene_sync.cameras)
    a = parse(["compute", str(seq), "--intrinsics", str(truth)])
    assert a.handler(a) == 0
    s = json.loads((seq / "calibration" / "report" / "calibration.json").read_text())
    assert s["sync"]["video_offsets"] == dict(zip(camera_names(4), (OFFSETS.max() - OFFSETS).tolist()))
    cams, _ = read_cameras(seq / "calibration" / "Calib.toml")
    c = scene_sync.cameras
    cmp = compare_rigs(c.K, np.stack([x.R_array for x in cams]), np.stack([x.t_array for x in cams]), c.K, c.R, c.t)
    assert cmp.rotation_deg.max() < 1.0 and cmp.centre_mm.max() < 50.0, cmp


@pytest.fixture(scope="module")
def board_seq(tmp_path_factory):
    """3 cameras at 960 x 540, a person walking, 8 checkerboard (4 x 7) views per camera."""
    scene = people_scene(n_views=3, n_frames=80, width=960, height=540, sigma_px=2.0, outlier_rate=0.03, seed=9)
    root = tmp_path_factory.mktemp("board")
    seq = write_people_sequence(root / "seq", scene)
    write_board_views(seq, scene.cameras, 8, corners=(4, 7), distance_m=(0.7, 1.4), seed=3)
    return scene, seq


def test_intrinsics_from_the_board_and_poses_from_the_person(board_seq):
    scene, seq = board_seq
    a = parse(["compute", str(seq), "--board", "checkerboard", "--corners", "4x7", "--square-mm", "60"])
    assert a.handler(a) == 0
    cams, _ = read_cameras(seq / "calibration" / "Calib.toml")
    K = np.stack([x.K_array for x in cams])
    c = scene.cameras
    cmp = compare_rigs(K, np.stack([x.R_array for x in cams]), np.stack([x.t_array for x in cams]), c.K, c.R, c.t)
    assert cmp.focal_pct.max() < 2.0 and cmp.rotation_deg.max() < 1.0 and cmp.centre_mm.max() < 50.0, cmp
    s = json.loads((seq / "calibration" / "report" / "calibration.json").read_text())
    for n in camera_names(3):
        assert s["cameras"][n]["intrinsics_from"] == "board"
        assert s["cameras"][n]["board"]["used"] >= 6 and s["cameras"][n]["board"]["rms_px"] < 0.5


def test_board_bad_input(board_seq, tmp_path, capsys):
    _, seq = board_seq
    a = parse(["compute", str(seq), "--corners", "5x8", "--force"])
    assert a.handler(a) == 2
    err = capsys.readouterr().err
    assert "the 5x8 checkerboard was found in none of the 8 images" in err and "4x7 inner corners" in err
    # too few views: keep 3 of cam_b's images
    import shutil

    seq2 = tmp_path / "seq2"
    shutil.copytree(seq, seq2)
    for p in sorted((seq2 / "calibration" / "intrinsics" / "cam_b").glob("*.png"))[3:]:
        p.unlink()
    a = parse(["compute", str(seq2), "--force"])
    assert a.handler(a) == 2
    err = capsys.readouterr().err
    assert "camera cam_b: 3 usable views" in err and "at least 6 needed" in err
    # mixed image sizes
    img = cv2.imread(str(next((seq2 / "calibration" / "intrinsics" / "cam_a").glob("*.png"))))
    cv2.imwrite(str(seq2 / "calibration" / "intrinsics" / "cam_a" / "small.png"), img[::2, ::2])
    a = parse(["compute", str(seq2), "--force"])
    assert a.handler(a) == 2
    assert "camera cam_a: board images of different sizes" in capsys.readouterr().err
    # an unreadable video
    folder = seq2 / "calibration" / "intrinsics" / "cam_a"
    shutil.rmtree(folder)
    folder.mkdir()
    (folder / "board.mp4").write_bytes(b"not a video")
    a = parse(["compute", str(seq2), "--force"])
    assert a.handler(a) == 2
    assert "board.mp4: cannot open the video" in capsys.readouterr().err


def test_non_square_pixels_are_refused(tmp_path):
    from totalcapture.pipeline.calib.inputs import board_intrinsics
    from totalcapture.pipeline.engine.errors import InputError
    from totalcapture.schemas.calibration import BoardConfig
    from totalcapture.schemas.camera import CameraArrays

    K = np.array([[[600.0, 0, 480], [0, 640.0, 270], [0, 0, 1]]])  # fy = 1.067 fx
    cams = CameraArrays(K, np.zeros((1, 5)), np.eye(3)[None], np.zeros((1, 3)), np.array([[960, 540]]))
    write_board_views(tmp_path, cams, 8, distance_m=(0.7, 1.4), seed=2)
    with pytest.raises(InputError, match=r"camera cam_a: fx / fy = 0\.9[0-9]+ from the board: non-square pixels"):
        board_intrinsics(tmp_path, "cam_a", BoardConfig())
