"""The report's per-camera sheets: the fitted mesh over K frames of every camera's real image (images or video), on
a sequence without gt/; the mesh falls on the person; a camera without images or with a corrupt video is skipped."""

from __future__ import annotations

import json
import logging
import shutil

import cv2
import numpy as np
import pytest
from totalcapture.pipeline.engine import runner
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.io.panoptic import discover_sequence, read_image
from totalcapture.pipeline.io.video import write_video
from totalcapture.pipeline.report.camera_sheets import spread_frames, write_camera_sheets
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.viz.contact_sheet import TITLE_BAR_PX, tile_grid
from totalcapture.tasks.viz.overlay import render_silhouette_and_shading, scaled_camera

SIM = SimulationConfig(frames=4, views=4, eval_views=1, width=320, height=180, seed=3)
VIDEO_CAM = "00_01"


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """4 frames, 4 fitting + 1 held-out camera of 320x180, fitted through fit_keypoints without gt/; camera 00_01
    as a video instead of images (seconds)."""
    root = tmp_path_factory.mktemp("sheets")
    seq = simulate(root / "seq", SIM, scheduler="synchronous", progress=False)
    frames = [read_image(seq, VIDEO_CAM, f) for f in range(SIM.frames)]
    write_video(seq / "videos" / f"{VIDEO_CAM}.mp4", frames)
    shutil.rmtree(seq / "hdImgs" / VIDEO_CAM)
    gt = root / "gt_saved"
    shutil.move(seq / "gt", gt)
    work = root / "work"
    r = runner.run_pipeline(seq, str(work), scheduler="synchronous", until="fit_keypoints", progress=False)
    assert r.ok
    return seq, gt, work


def _tiles(sheet: np.ndarray, n: int, w: int, h: int) -> list[np.ndarray]:
    """The images under the title bars of the first `n` tiles of one row."""
    return [sheet[TITLE_BAR_PX : TITLE_BAR_PX + h, k * w : (k + 1) * w] for k in range(n)]


def test_cli_evaluate_without_gt_writes_a_sheet_per_camera_with_the_mesh_on_the_person(fitted, tmp_path):
    from totalcapture.pipeline.cli import main

    seq, gt, work = fitted
    report = tmp_path / "report"
    assert main(["evaluate", str(work), "--report", str(report), "--overlay-frames", "3"]) == 0
    listing = json.loads((report / "camera_sheets.json").read_text())
    rig = discover_sequence(seq).rig
    assert listing["stage"] == "fit_keypoints" and listing["frames"] == [0, 2, 3] and not listing["skipped"]
    assert {s["camera"]: s["role"] for s in listing["sheets"]} == {
        **{c: "fit" for c in rig.fit_cameras},
        **{c: "eval" for c in rig.eval_cameras},
    }
    index = (report / "index.html").read_text()
    _, faces = read_mesh(gt / "meshes" / "mesh_00000000.ply")
    for s in listing["sheets"]:
        assert s["path"] in index and s["frames"] == [0, 2, 3]
        w, h = s["tile_size"]
        assert (w, h) == (320, 180)  # narrower than the tile width: not enlarged
        sheet = cv2.imread(str(report / s["path"]))[:, :, ::-1]
        assert sheet.shape == (TITLE_BAR_PX + h, 3 * w, 3)  # one row of 3 tiles
        camera = rig.arrays([s["camera"]])  # the tile is the full image: the calibrated camera itself
        for f, tile in zip(s["frames"], _tiles(sheet, 3, w, h)):
            plain = cv2.resize(read_image(seq, s["camera"], f), (w, h), interpolation=cv2.INTER_AREA)
            mesh = np.abs(tile.astype(int) - plain).sum(axis=-1) > 12  # tinted pixels
            verts, _ = read_mesh(gt / "meshes" / f"mesh_{f:08d}.ply")
            person = render_silhouette_and_shading(verts.astype(np.float64), faces, camera)[0]
            near = cv2.dilate(person.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            assert mesh.sum() > 0.5 * person.sum(), (s["camera"], f)
            assert (mesh & near).sum() > 0.9 * mesh.sum(), (s["camera"], f)  # the fitted mesh lies on the person
            assert (mesh & person).sum() / (mesh | person).sum() > 0.6


def test_missing_images_and_a_corrupt_video_skip_their_cameras(fitted, tmp_path, caplog):
    seq, _, work = fitted
    broken = tmp_path / "seq"
    shutil.copytree(seq, broken)
    (broken / "sequence.yaml").write_text((seq / "sequence.yaml").read_text() + "on_bad_video: skip\n")
    gone = "00_02"
    shutil.rmtree(broken / "hdImgs" / gone)
    (broken / "videos" / f"{VIDEO_CAM}.mp4").write_bytes(b"not a video" * 100)
    with caplog.at_level(logging.WARNING):
        listing = write_camera_sheets(
            str(work), broken, "fit_keypoints", tmp_path / "report", frames_per_camera=2, tile_width=160
        )
    assert set(listing["skipped"]) == {gone, VIDEO_CAM}
    assert "cannot open the video" in listing["skipped"][VIDEO_CAM]
    shown = {s["camera"] for s in listing["sheets"]}
    rig = discover_sequence(broken).rig
    assert shown == (set(rig.fit_cameras) | set(rig.eval_cameras)) - {gone, VIDEO_CAM}
    assert all(s["frames"] == [0, 3] and s["tile_size"] == [160, 90] for s in listing["sheets"])  # half size
    sheet = cv2.imread(str(tmp_path / "report" / listing["sheets"][0]["path"]))
    assert sheet.shape == (TITLE_BAR_PX + 90, 2 * 160, 3)
    assert f"camera {gone}: no image" in caplog.text and "camera skipped in the report" in caplog.text
    assert not (tmp_path / "report" / "figures" / "cameras" / f"fit_keypoints_{gone}.png").exists()


def test_scaled_camera_projects_to_the_scaled_pixels(fitted):
    from totalcapture.tasks.geometry.camera import project_points

    seq, _, _ = fitted
    cam = discover_sequence(seq).rig.arrays(["00_00"])
    cam = type(cam)(K=cam.K, dist=np.array([[-0.2, 0.05, 0.001, -0.002, 0.0]]), R=cam.R, t=cam.t, size=cam.size)
    half = scaled_camera(cam, 0.5)
    assert half.image_size() == (160, 90)
    pts = np.random.default_rng(0).normal([0, -1, 0], 0.3, (50, 3))
    uv = project_points(pts, cam.K, cam.dist, cam.R, cam.t).uv[0]
    uv_half = project_points(pts, half.K, half.dist, half.R, half.t).uv[0]
    np.testing.assert_allclose(uv_half, 0.5 * (uv + 0.5) - 0.5, atol=1e-9)
    with pytest.raises(ValueError, match="scale"):
        scaled_camera(cam, 0.0)


def test_cropped_rendering_is_the_full_rendering(fitted):
    from totalcapture.tasks.viz.overlay import render_people

    seq, gt, _ = fitted
    verts, faces = read_mesh(gt / "meshes" / "mesh_00000001.ply")
    two = np.stack([verts, verts + [0.4, 0.0, 0.0]]).astype(np.float64)  # (person, vertex, 3)
    for cam in ("00_00", "00_02"):
        camera = discover_sequence(seq).rig.arrays([cam])
        full, cropped = render_people(two, faces, camera), render_people(two, faces, camera, crop=True)
        assert (full[0] >= 0).sum() > 500 and set(np.unique(full[0])) == {-1, 0, 1}
        np.testing.assert_array_equal(cropped[0], full[0])
        np.testing.assert_array_equal(cropped[1], full[1])
    behind = two.copy()
    behind[0] -= 50.0 * camera.R[0][2]  # far behind the camera: no crop, nothing wrong drawn
    np.testing.assert_array_equal(
        render_people(behind, faces, camera, crop=True)[0], render_people(behind, faces, camera)[0]
    )


def test_spread_frames_and_tile_grid():
    assert spread_frames(np.arange(10, 70), 3).tolist() == [10, 40, 69]
    assert spread_frames(np.array([4, 5]), 3).tolist() == [4, 5] and spread_frames(np.arange(5), 0).size == 0
    tiles = [np.full((2, 3, 3), k, np.uint8) for k in range(5)]
    grid = tile_grid(tiles, 2, gap=1)
    assert grid.shape == (3 * 2 + 2, 2 * 3 + 1, 3)
    assert (grid[3:5, 4:7] == 3).all() and (grid[6:8, 4:7] == 255).all()  # tile 3 at row 1, column 1; padding
    with pytest.raises(ValueError, match="one size"):
        tile_grid([tiles[0], np.zeros((3, 3, 3), np.uint8)], 2)
