"""The detector offsets file (pipeline.io.detector_offsets), the bundled one, and the triangulate stage taking
them off the built-in detector's hands and face only."""

import dataclasses
import json

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.io.detector_offsets import (
    bundled_detector_offsets,
    bundled_detector_offsets_path,
    load_detector_offsets,
    save_detector_offsets,
)
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.detector_offsets import DetectorOffsets, remove_offsets


def test_round_trip_and_bad_files_are_named(tmp_path):
    rng = np.random.default_rng(0)
    off = DetectorOffsets(rng.normal(size=(21, 3)), rng.normal(size=(70, 3)), np.arange(21), np.arange(70))
    path = tmp_path / "offsets.npz"
    save_detector_offsets(path, off, {"detector": "test", "image_height_px": 1080})
    back, meta = load_detector_offsets(path)
    np.testing.assert_array_equal(back.hand, off.hand)
    np.testing.assert_array_equal(back.face_samples, off.face_samples)
    assert meta == {"detector": "test", "image_height_px": 1080}
    with pytest.raises(InputError, match="missing.npz: detector offsets file not found"):
        load_detector_offsets(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", hand=np.zeros((21, 3)))
    with pytest.raises(InputError, match=r"other.npz: not a detector offsets file \(missing face"):
        load_detector_offsets(tmp_path / "other.npz")
    np.savez(
        tmp_path / "short.npz",
        hand=np.zeros((20, 3)),
        face=np.zeros((70, 3)),
        hand_samples=np.zeros(21),
        face_samples=np.zeros(70),
        metadata=np.array(json.dumps({})),
    )
    with pytest.raises(InputError, match=r"short.npz: unreadable .*hand: shape \(20, 3\)"):
        load_detector_offsets(tmp_path / "short.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(InputError, match="junk.npz: unreadable"):
        load_detector_offsets(tmp_path / "junk.npz")


def test_the_bundled_offsets_are_learned_from_the_detector():
    off, meta = load_detector_offsets(bundled_detector_offsets_path())
    assert "mediapipe" in meta["detector"] and meta["image_height_px"] == 1080 and meta["samples"] > 0
    assert (off.hand_samples > 0).all() and (off.face_samples > 0).all()
    # millimetres to centimetres: a convention, not a different keypoint
    assert 0.001 < np.linalg.norm(off.hand, axis=1).mean() < 0.03
    assert 0.001 < np.linalg.norm(off.face, axis=1).mean() < 0.03


def test_triangulate_takes_the_offsets_off_the_detectors_hands_and_face_only(sample_seq):
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.report.evaluate_people import load_gt_people
    from totalcapture.pipeline.stages.triangulate import triangulate_frame
    from totalcapture.schemas.triangulation import TriangulateConfig
    from totalcapture.tasks.geometry.camera import project_points

    man = discover_sequence(sample_seq)
    cams = man.rig.arrays(man.rig.fit_cameras)
    _, gt = load_gt_people(sample_seq / "gt")
    uv = project_points(gt[0], cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 0, 2, 3)  # (person, view, 137, 2)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    config = TriangulateConfig()
    assert config.detector_offsets == ("hands",)
    counts = np.ones((1, len(cams.K)), np.int16)
    files = triangulate_frame(det, cams, config, 0)["keypoints3d"]  # OpenPose files: as triangulated
    built_in = triangulate_frame(det, cams, config, 0, detected=counts)["keypoints3d"]
    off = triangulate_frame(det, cams, config.model_copy(update={"detector_offsets": ()}), 0, detected=counts)
    np.testing.assert_array_equal(off["keypoints3d"], files)
    both = triangulate_frame(
        det, cams, config.model_copy(update={"detector_offsets": ("hands", "face")}), 0, detected=counts
    )
    offsets = bundled_detector_offsets()
    xyz = files[..., :3].astype(np.float64)
    np.testing.assert_allclose(built_in[..., :3], remove_offsets(xyz, offsets, ("hands",)), atol=1e-6)
    np.testing.assert_allclose(both["keypoints3d"][..., :3], remove_offsets(xyz, offsets, ("hands", "face")), atol=1e-6)
    moved = np.linalg.norm(built_in[..., :3] - files[..., :3], axis=-1)[0]  # (137,)
    moved_both = np.linalg.norm(both["keypoints3d"][..., :3] - files[..., :3], axis=-1)[0]
    hands = np.r_[np.arange(137)[TOTAL_137.slices["hand_left"]], np.arange(137)[TOTAL_137.slices["hand_right"]]]
    face = np.arange(137)[TOTAL_137.slices["face70"]]
    assert np.nanmax(moved[TOTAL_137.slices["body25"]]) == 0.0 and np.nanmax(moved[face]) == 0.0
    assert np.nanmean(moved[hands]) > 1e-3 and np.nanmean(moved_both[face]) > 1e-3  # millimetres or more
    np.testing.assert_array_equal(built_in[..., 3], files[..., 3])  # confidences as triangulated


def test_a_learned_file_is_taken_off_and_keys_the_triangulation(sample_seq, tmp_path, monkeypatch):
    """`triangulate.detector_offsets_file`: the stage takes that file's offsets off; the triangulation's cache key
    follows the file's content (learned anew at the same path, it triangulates again) and does not mention it with
    the offsets off; a missing file is named when the config is loaded and when planning."""
    from totalcapture.pipeline.commands.common import load_config
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine.runner import load_sequences
    from totalcapture.pipeline.io.detector_offsets import detector_offsets_key
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.pipeline.stages.triangulate import triangulate_frame
    from totalcapture.schemas.config import PipelineConfig
    from totalcapture.tasks.geometry.camera import project_points

    rng = np.random.default_rng(1)
    learned = DetectorOffsets(rng.normal(0, 0.01, (21, 3)), np.zeros((70, 3)), np.ones(21), np.ones(70))
    save_detector_offsets(tmp_path / "mine.npz", learned, {"detector": "test", "image_height_px": 720})
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.yaml").write_text("triangulate: {detector_offsets_file: mine.npz}\n")
    config = load_config(str(tmp_path / "c.yaml"))
    assert config.triangulate.detector_offsets_file == tmp_path / "mine.npz"  # absolute: the workers read it too

    man = discover_sequence(sample_seq)
    cams = man.rig.arrays(man.rig.fit_cameras)
    from totalcapture.pipeline.report.evaluate_people import load_gt_people

    _, gt = load_gt_people(sample_seq / "gt")
    uv = project_points(gt[0], cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 0, 2, 3)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    counts = np.ones((1, len(cams.K)), np.int16)
    files = triangulate_frame(det, cams, config.triangulate, 0)["keypoints3d"]
    mine = triangulate_frame(det, cams, config.triangulate, 0, detected=counts)["keypoints3d"]
    expected = remove_offsets(files[..., :3].astype(np.float64), learned, ("hands",))
    np.testing.assert_allclose(mine[..., :3], expected, atol=1e-6)
    assert not np.allclose(
        mine[..., :3],
        remove_offsets(files[..., :3].astype(np.float64), bundled_detector_offsets(), ("hands",)),
        atol=1e-4,
        equal_nan=True,
    )

    def key(cfg):
        plan = G.plan(STAGES, cfg, load_sequences(str(sample_seq), ""), until="triangulate")
        return plan.instances_of("triangulate")[0].key

    before = key(config)
    assert before != key(PipelineConfig())  # the bundled file's digest, not this one's
    save_detector_offsets(
        tmp_path / "mine.npz", dataclasses.replace(learned, hand=learned.hand * 2), {"detector": "test"}
    )
    assert key(config) != before
    np.testing.assert_allclose(  # the stage reads the new content, not the first one it loaded
        triangulate_frame(det, cams, config.triangulate, 0, detected=counts)["keypoints3d"][..., :3],
        remove_offsets(
            files[..., :3].astype(np.float64), dataclasses.replace(learned, hand=learned.hand * 2), ("hands",)
        ),
        atol=1e-6,
    )
    off = config.triangulate.model_copy(update={"detector_offsets": ()})
    assert detector_offsets_key(off) == ""
    (tmp_path / "mine.npz").unlink()
    with pytest.raises(
        InputError, match=r"mine.npz: detector offsets file not found \(triangulate.detector_offsets_file"
    ):
        key(config)
    with pytest.raises(InputError, match="mine.npz: detector offsets file not found"):
        load_config(str(tmp_path / "c.yaml"))
