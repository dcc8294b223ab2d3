"""Videos: lazy per-frame decoding, offsets, a short video, a corrupt one, size checks, sequence recognition."""

import json
import logging

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.io.calibration_formats import write_cameras
from totalcapture.pipeline.io.panoptic import discover_sequence, read_image
from totalcapture.pipeline.io.video import (
    check_video_size,
    find_videos,
    iter_video_frames,
    read_video_frame,
    video_info,
    write_video,
)
from totalcapture.schemas.camera import Camera


def _frames(n, w=64, h=48):
    # frame i has a uniform grey level 20 * i: recognisable after lossy coding
    return [np.full((h, w, 3), 20 * i, np.uint8) for i in range(n)]


def _level(img):
    return int(round(img.mean() / 20))


def _rig(names, size=(64, 48)):
    out = []
    for i, n in enumerate(names):
        a = 2 * np.pi * i / len(names)
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        out.append(
            Camera(
                name=n, K=[[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], R=R.tolist(), t=(0.0, 0.0, 3.0), resolution=size
            )
        )
    return out


def test_decode_frames_lazily_and_past_the_end(tmp_path):
    path = write_video(tmp_path / "videos" / "a.mp4", _frames(5))
    info = video_info(path)
    assert (info.frames, info.width, info.height) == (5, 64, 48)
    assert _level(read_video_frame(path, 3)) == 3
    got = [(i, None if img is None else _level(img)) for i, img in iter_video_frames(path, 3, 7)]
    assert got == [(3, 3), (4, 4), (5, None), (6, None)]
    with pytest.raises(FrameError, match="no frame 9"):
        read_video_frame(path, 9)


def test_sequence_from_videos_and_toml_with_offsets_and_a_short_video(tmp_path, caplog):
    seq = tmp_path / "seq"
    write_cameras(seq / "calibration" / "Calib.toml", _rig(["a", "b", "c"]), "toml")
    write_video(seq / "videos" / "a.mp4", _frames(6))
    write_video(seq / "videos" / "b.mp4", _frames(8))
    write_video(seq / "videos" / "c.mp4", _frames(4))  # shorter: its last frames are missing
    (seq / "sequence.yaml").write_text("video_offsets: {b: 2}\n")
    assert sorted(find_videos(seq)) == ["a", "b", "c"]
    with caplog.at_level(logging.WARNING):
        man = discover_sequence(seq)
    assert man.calibration_format == "toml" and man.units == "m" and not man.modalities.openpose
    assert man.modalities.videos and man.frames == tuple(range(6))
    assert man.video_offsets == {"a": 0, "b": 2, "c": 0}
    assert "shorter than the sequence: 2 frames missing for camera c" in caplog.text
    assert _level(read_image(seq, "b", 1)) == 3  # sequence frame 1 of b = its video frame 3


def test_bad_videos(tmp_path, caplog):
    seq = tmp_path / "seq"
    write_cameras(seq / "calibration" / "Calib.toml", _rig(["a", "b", "c"]), "toml")
    write_video(seq / "videos" / "a.mp4", _frames(3))
    write_video(seq / "videos" / "b.mp4", _frames(3))
    (seq / "videos" / "c.mp4").write_bytes(b"not a video")
    with pytest.raises(InputError, match=r"c.mp4: cannot open the video .*camera c; set `on_bad_video: skip`"):
        discover_sequence(seq)
    (seq / "sequence.yaml").write_text("on_bad_video: skip\n")
    with caplog.at_level(logging.WARNING):
        man = discover_sequence(seq)
    assert sorted(man.videos) == ["a", "b"] and "camera c skipped" in caplog.text
    info = video_info(seq / "videos" / "a.mp4")
    check_video_size("a", (64, 44), info)  # a few pixels (encoder padding): a warning
    assert "encoder padding" in caplog.text
    with pytest.raises(InputError, match=r"camera 'a': the calibration says 128x48 px, its video .* is 64x48"):
        check_video_size("a", (128, 48), info)


def test_nothing_recognised_lists_the_folder(tmp_path):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match=r"no calibration found: .* the folder holds: \['notes.txt', 'stuff/'\]"):
        discover_sequence(tmp_path)
    write_cameras(tmp_path / "calibration_x.json", _rig(["a", "b"]), "panoptic")
    with pytest.raises(InputError, match=r"empty sequence: no OpenPose files .* no videos .* no images"):
        discover_sequence(tmp_path)


def test_calibration_in_another_unit_is_named(tmp_path):
    cams = _rig(["a", "b", "c"])
    write_cameras(tmp_path / "calibration_x.json", cams, "panoptic", units="m")  # written in m, read as cm
    (tmp_path / "openpose" / "a").mkdir(parents=True)
    (tmp_path / "openpose" / "a" / "a_00000000_keypoints.json").write_text(json.dumps({"people": []}))
    with pytest.raises(InputError, match=r"span 0.052 m when read in 'cm'.*looks like it is in 'm'.*units: m"):
        discover_sequence(tmp_path)


def test_read_video_frame_keeps_the_video_open_and_sees_a_rewritten_file(tmp_path):
    """In order, out of order and again: the frames a fresh reader decodes; a file rewritten at the same path is
    opened again (its new frames, not the old reader's)."""
    from totalcapture.pipeline.io.video import VideoReader

    path = write_video(tmp_path / "a.mp4", _frames(8))
    with VideoReader(path) as fresh:
        want = [fresh.read(i) for i in range(8)]
    for i in [0, 1, 2, 6, 3, 3, 7, 0]:
        np.testing.assert_array_equal(read_video_frame(path, i), want[i])
    with pytest.raises(FrameError, match="no frame 8"):
        read_video_frame(path, 8)
    np.testing.assert_array_equal(read_video_frame(path, 5), want[5])  # the reader survives reading past the end
    import os

    brighter = [np.clip(f.astype(int) + 60, 0, 255).astype(np.uint8) for f in _frames(9)]
    write_video(tmp_path / "b.mp4", brighter)
    os.replace(tmp_path / "b.mp4", path)
    assert _level(read_video_frame(path, 1)) == _level(want[1]) + 3  # 60 grey levels brighter
    np.testing.assert_array_equal(read_video_frame(path, 8), VideoReader(path).read(8))
