"""Readers: round trips of the Panoptic / OpenPose formats and every bad-input message."""

import json

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.io.panoptic import (
    discover_sequence,
    openpose_path,
    read_calibration,
    read_frame_detections,
    read_openpose,
    write_calibration,
    write_openpose,
)
from totalcapture.schemas.camera import Camera
from totalcapture.schemas.keypoints import TOTAL_137


def _camera(name, rng):
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return Camera(
        name=name,
        K=[[1100.0, 0, 960], [0, 1105.0, 540], [0, 0, 1]],
        distortion=(-0.2, 0.05, 1e-3, -1e-3, 0.0),
        R=R.tolist(),
        t=tuple(rng.normal(size=3)),
        resolution=(1920, 1080),
    )


def test_calibration_round_trip_converts_cm_to_m(tmp_path):
    rng = np.random.default_rng(0)
    cams = [_camera(f"00_{i:02d}", rng) for i in range(3)]
    path = tmp_path / "calibration_x.json"
    write_calibration(path, cams, unit_scale=0.01)
    raw = json.loads(path.read_text())
    np.testing.assert_allclose(np.ravel(raw["cameras"][0]["t"]), np.asarray(cams[0].t) * 100)
    back = read_calibration(path, unit_scale=0.01)
    for a, b in zip(cams, back):
        assert a.name == b.name
        np.testing.assert_allclose(a.t_array, b.t_array, rtol=1e-12)
        np.testing.assert_allclose(a.R_array, b.R_array)
        assert a.distortion == b.distortion and a.resolution == b.resolution


def test_openpose_round_trip_and_missing_entries(tmp_path):
    rng = np.random.default_rng(1)
    kp = np.concatenate([rng.uniform(10, 900, (137, 2)), rng.uniform(0.2, 1.0, (137, 1))], axis=1)
    kp[5] = (np.nan, np.nan, 0.0)
    kp[70] = (np.nan, np.nan, 0.0)
    weak = kp.copy()
    weak[:, 2] *= 0.3
    path = tmp_path / "00_00_00000000_keypoints.json"
    write_openpose(path, [weak, kp])
    back, people = read_openpose(path)
    assert people == 2
    assert back.dtype == np.float32 and back.shape == (137, 3)
    ok = np.isfinite(kp[:, 0])
    np.testing.assert_allclose(back[ok], kp[ok], atol=1e-3)  # the most confident person is kept
    assert np.isnan(back[5, :2]).all() and back[5, 2] == 0
    data = json.loads(path.read_text())
    assert data["people"][1]["pose_keypoints_2d"][15:18] == [0, 0, 0]


def _openpose_file(tmp_path, content: str):
    p = tmp_path / "00_00_00000000_keypoints.json"
    p.write_text(content)
    return p


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"people": [{"pose_keypoints_2d": [1, 2', "truncated JSON"),
        ('{"people": [}', "malformed JSON"),
        ('{"persons": []}', "expected an object with a 'people' list"),
        ('{"people": [{"pose_keypoints_2d": [1, 2, 3]}]}', r"pose_keypoints_2d has 3 values, expected 75"),
        ('{"people": [{"face_keypoints_2d": [NaN' + ", 1" * 209 + "]}]}", "face_keypoints_2d contains NaN"),
        ('{"people": [{"pose_keypoints_2d": "abc"}]}', "not a list of numbers"),
    ],
)
def test_openpose_bad_input_names_file(tmp_path, content, message):
    path = _openpose_file(tmp_path, content)
    with pytest.raises((FrameError, InputError), match=message) as info:
        read_openpose(path)
    assert str(path) in str(info.value)


def test_discover_sample(sample_seq):
    m = discover_sequence(sample_seq)
    assert m.frames == tuple(range(8)) and len(m.rig.fit_cameras) == 6 and m.units == "cm"
    assert m.modalities.gt and not m.modalities.images
    det, people = read_frame_detections(m, 3, m.rig.fit_cameras)
    assert det.shape == (6, len(TOTAL_137), 3) and (people == 1).all()


def test_unknown_camera_in_detections(sample_seq):
    src = sample_seq / "openpose" / "00_00"
    dst = sample_seq / "openpose" / "07_13"
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name.replace("00_00", "07_13")).write_text(f.read_text())
    with pytest.raises(
        InputError, match=r"openpose: detections for cameras the calibration calibration_sample.json lacks: \['07_13'\]"
    ):
        discover_sequence(sample_seq)


def test_non_rotation_in_calibration(sample_seq):
    path = sample_seq / "calibration_sample.json"
    data = json.loads(path.read_text())
    data["cameras"][2]["R"][0][0] *= 2
    path.write_text(json.dumps(data))
    with pytest.raises(
        InputError, match=r"calibration_sample.json: cameras\[2\] \(name '00_02'\).*R is not a rotation"
    ):
        discover_sequence(sample_seq)


def test_calibration_nan_and_wrong_lengths(sample_seq):
    path = sample_seq / "calibration_sample.json"
    data = json.loads(path.read_text())
    data["cameras"][1]["t"] = [[1.0], [2.0]]
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"cameras\[1\].*t has shape \(2,\), expected \(3,\)"):
        discover_sequence(sample_seq)
    data["cameras"][1]["t"] = [[1.0], [float("nan")], [3.0]]
    path.write_text(json.dumps(data).replace("NaN", "NaN"))
    with pytest.raises(InputError, match=r"cameras\[1\].*NaN or infinite"):
        discover_sequence(sample_seq)
    data["cameras"][1]["t"] = [[1.0], [2.0], [3.0]]
    data["cameras"][1]["distCoef"] = [0.1, 0.2]
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"distCoef has 2 values, expected 5"):
        discover_sequence(sample_seq)


def test_truncated_calibration(sample_seq):
    path = sample_seq / "calibration_sample.json"
    path.write_text(path.read_text()[:200])
    with pytest.raises(InputError, match=r"calibration_sample.json: truncated JSON"):
        discover_sequence(sample_seq)


def test_empty_and_missing_sequences(tmp_path, sample_seq):
    with pytest.raises(InputError, match="sequence directory not found"):
        discover_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no calibration_<seq>.json"):
        discover_sequence(tmp_path / "empty")
    import shutil

    shutil.rmtree(sample_seq / "openpose")
    with pytest.raises(InputError, match="empty sequence: no OpenPose files"):
        discover_sequence(sample_seq)


def test_sequence_yaml_overrides_and_errors(sample_seq, caplog):
    y = sample_seq / "sequence.yaml"
    y.write_text(
        "units: cm\nframes: [1, 2, 3]\nfit_cameras: ['00_00', '00_01', '00_02']\neval_cameras: ['00_05']\nbogus: 1\n"
    )
    m = discover_sequence(sample_seq)
    assert (
        m.frames == (1, 2, 3) and m.rig.fit_cameras == ("00_00", "00_01", "00_02") and m.rig.eval_cameras == ("00_05",)
    )
    assert "unknown key 'bogus' ignored" in caplog.text
    y.write_text("units: furlongs\n")
    with pytest.raises(InputError, match=r"sequence.yaml: units"):
        discover_sequence(sample_seq)
    y.write_text("fit_cameras: ['00_00', 'zz']\n")
    with pytest.raises(InputError, match=r"sequence.yaml: .*lacks: \['zz'\]"):
        discover_sequence(sample_seq)
    y.write_text("frames: [0, 500]\n")
    with pytest.raises(InputError, match=r"frames \[500\] have no OpenPose file"):
        discover_sequence(sample_seq)


def test_missing_frame_file_is_per_frame(sample_seq):
    openpose_path(sample_seq, "00_03", 4).unlink()
    m = discover_sequence(sample_seq)
    assert m.missing_detection_files == 1
    det, people = read_frame_detections(m, 4, m.rig.fit_cameras)
    assert people[3] == -1 and np.isnan(det[3, :, 0]).all()
    with pytest.raises(
        FrameError, match=r"00_03_00000004_keypoints.json: missing OpenPose file \(camera 00_03, frame 4\)"
    ):
        read_frame_detections(m, 4, m.rig.fit_cameras, require_all_views=True)
