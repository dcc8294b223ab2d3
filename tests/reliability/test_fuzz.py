"""Fuzzed readers: random byte mutations of valid files, and random structured values in valid files. The only
exceptions that may escape a reader are the project's own types (`InputError`, `FrameError`, `StoreError`,
`ConfigError`, `ModelFileError`), never a bare KeyError / IndexError / ValueError / TypeError traceback.

CI runs `FUZZ_EXAMPLES` examples per reader (env `TC_FUZZ_EXAMPLES`, default 40); the `slow` test runs 10x more
when `TC_FUZZ_LONG=1` (the CI suite runs slow tests too, so it is opt-in)."""

import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from totalcapture.pipeline.engine.errors import FrameError, InputError, StoreError
from totalcapture.pipeline.engine.runner import load_sequences
from totalcapture.pipeline.io.calibration_formats import read_cameras
from totalcapture.pipeline.io.model_files import ModelFileError
from totalcapture.pipeline.io.panoptic import (
    discover_sequence,
    openpose_path,
    read_image,
    read_openpose,
    read_pointcloud,
    read_sequence_yaml,
)
from totalcapture.pipeline.io.video import video_info
from totalcapture.schemas.config import ConfigError, PipelineConfig

OWN_ERRORS = (InputError, FrameError, StoreError, ConfigError, ModelFileError)
FUZZ_EXAMPLES = int(os.environ.get("TC_FUZZ_EXAMPLES", "40"))
COUNT = {"examples": 0}


def _settings(n: int):
    return settings(
        max_examples=n,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )


@st.composite
def mutations(draw, data: bytes) -> bytes:
    """A valid file's bytes after 1-4 random edits: flip, overwrite, delete a range, insert bytes, truncate."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "byte", "delete", "insert", "truncate", "dup"]))
        pos = draw(st.integers(0, max(0, len(out) - 1)))
        if op == "flip" and out:
            out[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and out:
            out[pos] = draw(st.sampled_from(b"\x00\xff\"'{}[],:-#\n\t 0123456789.eE+naNIf\xef\xbb\xbf\xe9"))
        elif op == "delete":
            del out[pos : pos + draw(st.integers(1, 64))]
        elif op == "insert":
            out[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "truncate":
            del out[pos:]
        elif op == "dup":
            out[pos:pos] = out[pos : pos + draw(st.integers(1, 200))]
    return bytes(out)


# reader name -> (file to mutate relative to the valid root, reader(root) -> anything)
READERS = {
    "calibration-json": ("seq/calibration_sample.json", lambda r: read_cameras(r / "seq/calibration_sample.json")),
    "sequence-discovery": ("seq/calibration_sample.json", lambda r: discover_sequence(r / "seq")),
    "openpose": (
        "seq/openpose/00_00/00_00_00000001_keypoints.json",
        lambda r: read_openpose(openpose_path(r / "seq", "00_00", 1)),
    ),
    "toml": ("formats/toml/Calib.toml", lambda r: read_cameras(r / "formats/toml/Calib.toml")),
    "easymocap-intri": ("formats/easymocap/intri.yml", lambda r: read_cameras(r / "formats/easymocap")),
    "easymocap-extri": ("formats/easymocap/extri.yml", lambda r: read_cameras(r / "formats/easymocap")),
    "opencv-yml": ("formats/opencv/00_01.yml", lambda r: read_cameras(r / "formats/opencv")),
    "sequence-yaml": ("seq/sequence.yaml", lambda r: read_sequence_yaml(r / "seq/sequence.yaml")),
    "pointcloud": (
        "seq/ptclouds/ptcloud_00000000.ply",
        lambda r: read_pointcloud(r / "seq/ptclouds/ptcloud_00000000.ply", 0.01),
    ),
    "image": ("seq/hdImgs/00_00/00_00_00000000.png", lambda r: read_image(r / "seq", "00_00", 0)),
    "video": ("video.mp4", lambda r: video_info(r / "video.mp4")),
    "dataset": ("dataset.yaml", lambda r: load_sequences(r / "dataset.yaml", "x")),
    "config": ("config.yaml", lambda r: PipelineConfig.from_yaml(r / "config.yaml")),
}


def _only_own_errors(reader, root: Path) -> None:
    COUNT["examples"] += 1
    try:
        reader(root)
    except OWN_ERRORS as exc:
        assert str(exc).strip(), "an error without a message"


@pytest.fixture
def fuzz_root(valid_master, tmp_path) -> Path:
    root = tmp_path / "fuzz"
    shutil.copytree(valid_master, root, symlinks=True)
    (root / "dataset.yaml").write_text(json.dumps({"sequences": [str(root / "seq")]}))
    return root


def _fuzz_bytes(name: str, examples: int, root: Path) -> None:
    rel, reader = READERS[name]
    target = root / rel
    original = target.read_bytes()

    @_settings(examples)
    @given(data=mutations(original))
    def run(data):
        target.write_bytes(data)
        _only_own_errors(reader, root)

    try:
        run()
    finally:
        target.write_bytes(original)


@pytest.mark.parametrize("name", sorted(READERS))
def test_mutated_files_raise_only_our_errors(name, fuzz_root):
    _fuzz_bytes(name, FUZZ_EXAMPLES, fuzz_root)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("TC_FUZZ_LONG"), reason="long fuzzing: set TC_FUZZ_LONG=1 (about 2.5 min)")
@pytest.mark.parametrize("name", sorted(READERS))
def test_mutated_files_raise_only_our_errors_long(name, fuzz_root):
    _fuzz_bytes(name, FUZZ_EXAMPLES * 10, fuzz_root)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**30), 10**30) | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=8) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=30,
)
CAMERA_FIELDS = ["name", "K", "R", "t", "distCoef", "resolution", "type"]
OPENPOSE_FIELDS = ["pose_keypoints_2d", "hand_left_keypoints_2d", "face_keypoints_2d", "person_id"]
NUMBERS = st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**400), 10**400), max_size=80)


@_settings(FUZZ_EXAMPLES * 2)
@given(field=st.sampled_from(CAMERA_FIELDS), value=JSON_VALUES | NUMBERS, camera=st.integers(0, 2))
def test_random_calibration_values_raise_only_our_errors(fuzz_root, field, value, camera):
    path = fuzz_root / "seq/calibration_sample.json"
    data = json.loads(path.read_text())
    data["cameras"][camera][field] = value
    path.write_text(json.dumps(data))
    _only_own_errors(lambda r: read_cameras(path), fuzz_root)


@_settings(FUZZ_EXAMPLES * 2)
@given(field=st.sampled_from(OPENPOSE_FIELDS), value=JSON_VALUES | NUMBERS, people=JSON_VALUES)
def test_random_openpose_values_raise_only_our_errors(fuzz_root, field, value, people):
    path = openpose_path(fuzz_root / "seq", "00_00", 1)
    data = json.loads(openpose_path(fuzz_root / "seq", "00_00", 0).read_text())  # frame 0 stays valid
    data["people"][0][field] = value
    path.write_text(json.dumps(data))
    _only_own_errors(lambda r: read_openpose(path), fuzz_root)
    path.write_text(json.dumps({"people": people}))
    _only_own_errors(lambda r: read_openpose(path), fuzz_root)


@_settings(FUZZ_EXAMPLES * 2)
@given(
    value=st.dictionaries(
        st.sampled_from(
            [
                "units",
                "fps",
                "frames",
                "fit_cameras",
                "eval_cameras",
                "y_down",
                "video_offsets",
                "on_bad_video",
                3,
                "zzz",
            ]
        ),
        JSON_VALUES,
        max_size=4,
    )
)
def test_random_sequence_yaml_values_raise_only_our_errors(fuzz_root, value):
    (fuzz_root / "seq/sequence.yaml").write_text(json.dumps(value))
    _only_own_errors(lambda r: discover_sequence(r / "seq"), fuzz_root)


def test_fuzz_ran_examples():
    """Runs last in this module: every fuzz test above executed its examples (printed for the closing note)."""
    print(f"fuzz examples run in this session: {COUNT['examples']}")
    assert COUNT["examples"] >= FUZZ_EXAMPLES, COUNT
