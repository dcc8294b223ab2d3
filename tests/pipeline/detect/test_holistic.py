"""The built-in detector on a rendered person (needs the [detect] extra; skipped without mediapipe)."""

import numpy as np
import pytest
from optional import need
from totalcapture.pipeline.detect import holistic as H


def test_missing_extra_names_the_install_command(monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("mediapipe"):
            raise ImportError("No module named 'mediapipe'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(H.DetectorMissingError, match=r"pip install 'totalcapture\[detect\]'.*--no-deps mediapipe"):
        H.require_mediapipe()


def test_unbundled_model_is_refused():
    need("mediapipe")
    with pytest.raises(ValueError, match="only 1 .* bundled"):
        H.HolisticDetector(H.DetectorSettings(model_complexity=2))


def test_detect_from_videos_writes_openpose_and_records_a_short_video(tmp_path):
    """The whole path: videos -> Holistic (tracking per camera) -> OpenPose JSON; blank images: no person."""
    need("mediapipe")
    import json

    from totalcapture.pipeline.io.calibration_formats import write_cameras
    from totalcapture.pipeline.io.panoptic import discover_sequence, openpose_path
    from totalcapture.pipeline.io.video import write_video
    from totalcapture.schemas.camera import Camera

    seq = tmp_path / "seq"
    cams = [
        Camera(
            name=n,
            K=[[80.0, 0, 64], [0, 80.0, 48], [0, 0, 1]],
            R=np.eye(3).tolist(),
            t=(x, 0.0, 3.0),
            resolution=(128, 96),
        )
        for n, x in (("a", 0.0), ("b", 1.0))
    ]
    write_cameras(seq / "calibration" / "Calib.toml", cams, "toml")
    write_video(seq / "videos" / "a.mp4", [np.full((96, 128, 3), 90, np.uint8)] * 3)
    write_video(seq / "videos" / "b.mp4", [np.full((96, 128, 3), 90, np.uint8)] * 2)
    report = H.detect_sequence(discover_sequence(seq), progress=False)
    assert report.written == 5 and report.missing == [("b", 2)] and not report.failures
    assert json.loads(openpose_path(seq, "a", 2).read_text())["people"] == []
    man = discover_sequence(seq)
    assert man.modalities.openpose and man.detection_files == 5 and man.missing_detection_files == 1
