"""The bad-input catalogue: one malformed input per row, each read by the reader a run uses, each giving one clear
line that names the file (and camera / frame / field) and the kind of problem. Per-frame problems are `FrameError`s
(that frame fails, the run goes on: see `test_a_per_frame_problem_fails_only_that_frame`); whole-sequence problems
are `InputError`s raised before any compute; configs raise `ConfigError`. docs/guarantees.md lists these rows."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore
from totalcapture.pipeline.io.calibration_formats import read_cameras
from totalcapture.pipeline.io.panoptic import (
    discover_sequence,
    openpose_path,
    read_frame_detections,
    read_image,
    read_pointcloud,
)
from totalcapture.schemas.config import ConfigError, PipelineConfig

CAM = "00_00"  # the sample's first camera


def _calib(root: Path) -> Path:
    return root / "seq" / "calibration_sample.json"


def _edit_calib(root: Path, edit) -> None:
    data = json.loads(_calib(root).read_text())
    edit(data["cameras"])
    _calib(root).write_text(json.dumps(data))


def _times_hundred(cameras) -> None:
    """Translations in 0.1 mm where centimetres are expected."""
    for c in cameras:
        c["t"] = [[100 * v[0]] for v in c["t"]]


def _discover(root: Path):
    return discover_sequence(root / "seq")


def _detections(root: Path, frame: int = 1):
    m = discover_sequence(root / "seq")
    return read_frame_detections(m, frame, m.rig.fit_cameras)


def _op(root: Path, frame: int = 1, cam: str = CAM) -> Path:
    return openpose_path(root / "seq", cam, frame)


def _set_pose(root: Path, value) -> None:
    data = json.loads(_op(root).read_text())
    data["people"][0]["pose_keypoints_2d"] = value
    _op(root).write_text(json.dumps(data))


def _yaml(root: Path, text: str) -> None:
    (root / "seq" / "sequence.yaml").write_text(text)


def _permission_denied(path: Path, monkeypatch) -> None:
    """chmod 000; as root (which ignores permission bits) reading `path` raises EACCES as the kernel would."""
    path.chmod(0)
    if os.geteuid() == 0:
        real = Path.read_bytes

        def read_bytes(self):
            if Path(self) == path:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self)

        monkeypatch.setattr(Path, "read_bytes", read_bytes)


def _pc(root: Path) -> Path:
    return root / "seq" / "ptclouds" / "ptcloud_00000000.ply"


def _toml(root: Path) -> Path:
    return root / "formats" / "toml" / "Calib.toml"


# Each row: id, set-up (root, monkeypatch) -> None, reader (root) -> anything, expected type, message pattern.
CATALOGUE = [
    # --- Panoptic calibration JSON (whole sequence)
    (
        "calib-truncated",
        lambda r, m: _calib(r).write_text(_calib(r).read_text()[:200]),
        _discover,
        InputError,
        r"calibration_sample.json: truncated JSON at line \d+",
    ),
    (
        "calib-empty",
        lambda r, m: _calib(r).write_text(""),
        _discover,
        InputError,
        r"calibration_sample.json: truncated JSON",
    ),
    (
        "calib-not-object",
        lambda r, m: _calib(r).write_text("[1, 2]"),
        _discover,
        InputError,
        r"calibration_sample.json: expected an object with a 'cameras' list",
    ),
    (
        "calib-K-wrong-type",
        lambda r, m: _edit_calib(r, lambda c: c[1].update(K="abc")),
        _discover,
        InputError,
        r"cameras\[1\] \(name '00_01'\): non-numeric calibration values",
    ),
    (
        "calib-K-wrong-length",
        lambda r, m: _edit_calib(r, lambda c: c[0].update(K=[[1, 0], [0, 1]])),
        _discover,
        InputError,
        r"cameras\[0\] \(name '00_00'\): K has shape \(2, 2\), expected \(3, 3\)",
    ),
    (
        "calib-t-nan",
        lambda r, m: _edit_calib(r, lambda c: c[2].update(t=[[float("nan")], [0], [0]])),
        _discover,
        InputError,
        r"cameras\[2\] \(name '00_02'\): t: .*NaN or infinite",
    ),
    (
        "calib-R-not-rotation",
        lambda r, m: _edit_calib(r, lambda c: c[0].update(R=(2 * np.eye(3)).tolist())),
        _discover,
        InputError,
        r"cameras\[0\] \(name '00_00'\): .*R is not a rotation",
    ),
    (
        "calib-negative-focal",
        lambda r, m: _edit_calib(r, lambda c: c[1]["K"][0].__setitem__(0, -500.0)),
        _discover,
        InputError,
        r"cameras\[1\] \(name '00_01'\): .*positive focal lengths, got fx=-500",
    ),
    (
        "calib-distortion-length",
        lambda r, m: _edit_calib(r, lambda c: c[0].update(distCoef=[0.1, 0.2, 0.3])),
        _discover,
        InputError,
        r"cameras\[0\].*distCoef has 3 values, expected 5",
    ),
    (
        "calib-duplicate-camera",
        lambda r, m: _edit_calib(r, lambda c: c[2].update(name="00_00")),
        _discover,
        InputError,
        r"calibration_sample.json: duplicate camera names \['00_00'\]",
    ),
    (
        "calib-wrong-units",
        lambda r, m: (_yaml(r, "fps: 30\n"), _edit_calib(r, _times_hundred)),
        _discover,
        InputError,
        r"calibration_sample.json: the camera centres span .* m when read in 'cm'.* looks like it is in 'mm'",
    ),
    (
        "calib-utf16",
        lambda r, m: _calib(r).write_bytes(_calib(r).read_text().encode("utf-16")),
        _discover,
        InputError,
        r"calibration_sample.json: file is not UTF-8 text: byte 0xff at offset 0 \(it looks like UTF-16\)",
    ),
    (
        "calib-symlink-loop",
        lambda r, m: (_calib(r).unlink(), _calib(r).symlink_to(_calib(r).name)),
        _discover,
        InputError,
        r"calibration_sample.json: cannot read file \(Too many levels of symbolic links\)",
    ),
    (
        "calib-permission-denied",
        lambda r, m: _permission_denied(_calib(r), m),
        _discover,
        InputError,
        r"calibration_sample.json: cannot read file \(Permission denied\)",
    ),
    # --- other calibration formats
    (
        "toml-truncated",
        lambda r, m: _toml(r).write_text(_toml(r).read_text()[:100]),
        lambda r: read_cameras(_toml(r)),
        InputError,
        r"Calib.toml: not valid TOML",
    ),
    (
        "toml-missing-keys",
        lambda r, m: _toml(r).write_text('[cam_a]\nname = "a"\nsize = [64, 48]\n'),
        lambda r: read_cameras(_toml(r)),
        InputError,
        r"Calib.toml: \[cam_a\]: missing keys \['matrix', 'distortions'",
    ),
    (
        "toml-rotation-length",
        lambda r, m: _toml(r).write_text(_toml(r).read_text().replace("rotation = [ ", "rotation = [ 1.0, ", 1)),
        lambda r: read_cameras(_toml(r)),
        InputError,
        r"Calib.toml: camera '00_00': rotation has shape \(4,\)",
    ),
    (
        "toml-latin1",
        lambda r, m: _toml(r).write_bytes(
            _toml(r).read_bytes().replace(b'name = "00_00"', 'name = "caméra"'.encode("latin-1"))
        ),
        lambda r: read_cameras(_toml(r)),
        InputError,
        r"Calib.toml: calibration is not UTF-8 text: byte 0xe9",
    ),
    (
        "easymocap-no-names",
        lambda r, m: (r / "formats/easymocap/intri.yml").write_text("%YAML:1.0\n---\nK_a: 1\n"),
        lambda r: read_cameras(r / "formats/easymocap"),
        InputError,
        r"intri.yml: missing the `names` list",
    ),
    (
        "easymocap-names-differ",
        lambda r, m: (r / "formats/easymocap/extri.yml").write_text(
            (r / "formats/easymocap/extri.yml").read_text().replace('"00_02"', '"09_09"', 1)
        ),
        lambda r: read_cameras(r / "formats/easymocap"),
        InputError,
        r"extri.yml: names .*'09_09'.* differ from",
    ),
    (
        "opencv-missing-matrix",
        lambda r, m: (r / "formats/opencv/00_01.yml").write_text("%YAML:1.0\n---\nimage_width: 64\n"),
        lambda r: read_cameras(r / "formats/opencv"),
        InputError,
        r"00_01.yml: missing camera_matrix",
    ),
    # OpenCV's own parser corrupted memory on a matrix like this one (found by fuzzing): PyYAML reads it now
    (
        "opencv-matrix-size",
        lambda r, m: (r / "formats/opencv/00_01.yml").write_text(
            "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1, 0, 2]\n"
        ),
        lambda r: read_cameras(r / "formats/opencv"),
        InputError,
        r"00_01.yml: camera_matrix: 3 values for a 3x3 matrix",
    ),
    # --- sequence.yaml
    (
        "seqyaml-invalid",
        lambda r, m: _yaml(r, "fps: [30\n"),
        _discover,
        InputError,
        r"sequence.yaml: not valid YAML at line 2 column 1: expected ',' or ']'",
    ),
    (
        "seqyaml-wrong-type",
        lambda r, m: _yaml(r, "fps: fast\n"),
        _discover,
        InputError,
        r"sequence.yaml: fps: Input should be a valid number",
    ),
    (
        "seqyaml-negative-fps",
        lambda r, m: _yaml(r, "fps: -30\n"),
        _discover,
        InputError,
        r"sequence.yaml: fps: Input should be greater than 0",
    ),
    (
        "seqyaml-not-mapping",
        lambda r, m: _yaml(r, "- 1\n- 2\n"),
        _discover,
        InputError,
        r"sequence.yaml: expected a mapping, got list",
    ),
    (
        "seqyaml-unknown-camera",
        lambda r, m: _yaml(r, "fit_cameras: ['00_00', '42_42']\n"),
        _discover,
        InputError,
        r"sequence.yaml: .*fit_cameras names cameras the calibration lacks: \['42_42'\]",
    ),
    (
        "seqyaml-missing-frames",
        lambda r, m: _yaml(r, "frames: [0, 1, 77]\n"),
        _discover,
        InputError,
        r"sequence.yaml: frames \[77\] have no OpenPose file in any fitting camera",
    ),
    (
        "seqyaml-bad-encoding",
        lambda r, m: (r / "seq/sequence.yaml").write_bytes(b"units: cm\nfps: 30 \xff\n"),
        _discover,
        InputError,
        r"sequence.yaml: file is not UTF-8 text: byte 0xff at offset 18",
    ),
    # --- OpenPose JSON (per frame)
    (
        "openpose-truncated",
        lambda r, m: _op(r).write_text(_op(r).read_text()[:50]),
        _detections,
        FrameError,
        r"camera 00_00, frame 1: .*00_00_00000001_keypoints.json: truncated JSON",
    ),
    (
        "openpose-empty",
        lambda r, m: _op(r).write_text(""),
        _detections,
        FrameError,
        r"camera 00_00, frame 1: .*00_00_00000001_keypoints.json: truncated JSON",
    ),
    (
        "openpose-wrong-type",
        lambda r, m: _set_pose(r, "abc"),
        _detections,
        FrameError,
        r"00_00_00000001_keypoints.json: people\[0\].pose_keypoints_2d is not a list of numbers",
    ),
    (
        "openpose-wrong-length",
        lambda r, m: _set_pose(r, [1.0] * 74),
        _detections,
        FrameError,
        r"00_00_00000001_keypoints.json: people\[0\].pose_keypoints_2d has 74 values, expected 75",
    ),
    (
        "openpose-inf",
        lambda r, m: _set_pose(r, [1e400] * 75),
        _detections,
        FrameError,
        r"people\[0\].pose_keypoints_2d contains NaN or infinite values",
    ),
    (
        "openpose-people-not-list",
        lambda r, m: _op(r).write_text('{"people": {"a": 1}}'),
        _detections,
        FrameError,
        r"00_00_00000001_keypoints.json: expected an object with a 'people' list",
    ),
    (
        "openpose-odd-encoding",
        lambda r, m: _op(r).write_bytes(b'{"people": [], "\xe9": 1}'),
        _detections,
        FrameError,
        r"camera 00_00, frame 1: .*keypoints.json: file is not UTF-8 text: byte 0xe9",
    ),
    (
        "openpose-unknown-camera",
        lambda r, m: (_op(r, cam="77_77").parent.mkdir(parents=True), _op(r, cam="77_77").write_text('{"people": []}')),
        _discover,
        InputError,
        r"openpose: detections for cameras the calibration calibration_sample.json lacks: \['77_77'\]",
    ),
    # --- point clouds (per frame)
    (
        "ptcloud-truncated",
        lambda r, m: _pc(r).write_bytes(_pc(r).read_bytes()[:150]),
        lambda r: read_pointcloud(_pc(r), 0.01),
        FrameError,
        r"ptcloud_00000000.ply: empty or unreadable point cloud",
    ),
    (
        "ptcloud-garbage",
        lambda r, m: _pc(r).write_bytes(b"\x00\x01garbage" * 10),
        lambda r: read_pointcloud(_pc(r), 0.01),
        FrameError,
        r"ptcloud_00000000.ply: empty or unreadable point cloud",
    ),
    # --- images and videos
    (
        "image-undecodable",
        lambda r, m: next((r / "seq/hdImgs/00_00").iterdir()).write_bytes(b"\x89PNG garbage"),
        lambda r: read_image(r / "seq", CAM, 0),
        FrameError,
        r"00_00_00000000.png: cannot decode image",
    ),
    (
        "image-missing",
        lambda r, m: None,
        lambda r: read_image(r / "seq", CAM, 2),
        FrameError,
        r"hdImgs/00_00: no image for frame 2 \(.jpg or .png\) and no video",
    ),
    (
        "video-corrupt",
        lambda r, m: (
            (r / "seq/videos").mkdir(),
            (r / "seq/videos/00_01.mp4").write_bytes((r / "video.mp4").read_bytes()[:300]),
        ),
        _discover,
        InputError,
        r"videos/00_01.mp4: (cannot open the video|the video has no decodable frame).*\(camera 00_01; set `on_bad_video",
    ),
    (
        "video-size-mismatch",
        lambda r, m: (
            (r / "seq/videos").mkdir(),
            (r / "video.mp4").rename(r / "seq/videos/00_01.mp4"),
            _edit_calib(r, lambda c: c[1].update(resolution=[640, 480])),
        ),
        _discover,
        InputError,
        r"camera '00_01': the calibration says 640x480 px, its video .*00_01.mp4 is 64x48 px",
    ),
    # --- dataset files
    (
        "dataset-invalid",
        lambda r, m: (r / "dataset.yaml").write_text("sequences: [a, {path: }]\n"),
        lambda r: load_sequences(r / "dataset.yaml", "x"),
        InputError,
        r"dataset.yaml: invalid dataset file: sequences.1.path",
    ),
    (
        "dataset-duplicate-names",
        lambda r, m: (r / "dataset.yaml").write_text(f"sequences: [{r}/seq, {r}/other/seq]\n"),
        lambda r: load_sequences(r / "dataset.yaml", "x"),
        InputError,
        r"dataset.yaml: .*are both named 'seq'",
    ),
    (
        "dataset-missing-sequence",
        lambda r, m: (r / "dataset.yaml").write_text("sequences: [nowhere]\n"),
        lambda r: load_sequences(r / "dataset.yaml", "x"),
        InputError,
        r"dataset.yaml: sequence 'nowhere': .*nowhere: sequence directory not found",
    ),
    # --- configs
    (
        "config-unknown-field",
        lambda r, m: (r / "config.yaml").write_text("triangulate:\n  inlier_treshold_px: 3\n"),
        lambda r: PipelineConfig.from_yaml(r / "config.yaml"),
        ConfigError,
        r"config.yaml: invalid config:\n  triangulate.inlier_treshold_px: Extra inputs are not permitted",
    ),
    (
        "config-wrong-type",
        lambda r, m: (r / "config.yaml").write_text("triangulate:\n  inlier_threshold_px: wide\n"),
        lambda r: PipelineConfig.from_yaml(r / "config.yaml"),
        ConfigError,
        r"config.yaml: invalid config:\n  triangulate.inlier_threshold_px: Input should be a valid number",
    ),
    (
        "config-latin1",
        lambda r, m: (r / "config.yaml").write_bytes("# réglages\n".encode("latin-1")),
        lambda r: PipelineConfig.from_yaml(r / "config.yaml"),
        ConfigError,
        r"config.yaml: config file is not UTF-8 text",
    ),
]


@pytest.mark.parametrize(
    ("setup", "reader", "error", "pattern"), [c[1:] for c in CATALOGUE], ids=[c[0] for c in CATALOGUE]
)
def test_malformed_input_gives_one_clear_line(valid, monkeypatch, setup, reader, error, pattern):
    setup(valid, monkeypatch)
    with pytest.raises(error, match=pattern) as info:
        reader(valid)
    message = str(info.value)
    assert "Traceback" not in message and len(message.splitlines()[0]) < 400
    if error is not ConfigError:  # config errors list one field per line under the file's line
        assert "\n" not in message


def test_catalogue_is_large_and_covers_every_reader():
    assert len(CATALOGUE) >= 25 and len({c[0] for c in CATALOGUE}) == len(CATALOGUE)
    kinds = {c[0].split("-")[0] for c in CATALOGUE}
    assert {
        "calib",
        "toml",
        "easymocap",
        "opencv",
        "seqyaml",
        "openpose",
        "ptcloud",
        "image",
        "video",
        "dataset",
        "config",
    } <= kinds


def test_byte_order_marks_are_tolerated(valid):
    """A UTF-8 BOM (Windows editors) is not an error: the files read exactly as without it."""
    before = discover_sequence(valid / "seq")
    det_before = _detections(valid)
    for p in (_calib(valid), _op(valid), valid / "seq" / "sequence.yaml", _toml(valid), valid / "config.yaml"):
        p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert discover_sequence(valid / "seq").rig == before.rig
    np.testing.assert_array_equal(_detections(valid)[0], det_before[0])
    assert read_cameras(_toml(valid))[0] == read_cameras(valid / "formats" / "toml" / "Calib.toml")[0]
    assert PipelineConfig.from_yaml(valid / "config.yaml").triangulate.inlier_threshold_px == 20.0


def test_a_per_frame_problem_fails_only_that_frame(valid, tmp_path):
    _set_pose(valid, [1.0] * 74)  # frame 1 of camera 00_00
    work = str(tmp_path / "work")
    r = run_pipeline(valid / "seq", work, scheduler="synchronous", until="triangulate", progress=False)
    failed = [(x.stage, x.frame) for x in r.summary.failed]
    assert failed == [("ingest", 1), ("triangulate", 1)]
    assert "pose_keypoints_2d has 74 values" in r.summary.failed[0].error
    (tri,) = ArtifactStore(work + "/store.zarr", create=False).instances("triangulate")
    (ing,) = ArtifactStore(work + "/store.zarr", create=False).instances("ingest")
    assert tri.status().tolist() == [DONE, 0, DONE] and ing.status().tolist() == [DONE, FAILED, DONE]
