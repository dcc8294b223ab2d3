"""Calibration formats: the formats' own example files, round trips through every format, units, bad input."""

from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.io.calibration_formats import (
    FORMATS,
    check_units,
    convert_calibration,
    find_calibration,
    guess_units,
    read_cameras,
    write_cameras,
)
from totalcapture.schemas.camera import Camera

DATA = Path(__file__).resolve().parents[2] / "data" / "calibration"


def _cameras(n=3, seed=0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        out.append(
            Camera(
                name=f"00_{i:02d}",
                K=[[1100.0 + i, 0, 955.5], [0, 1104.0, 541.25], [0, 0, 1]],
                distortion=(-0.2, 0.05, 1e-3, -1e-3, 0.01 * i),
                R=R.tolist(),
                t=tuple(rng.normal(size=3) * 2),
                resolution=(1920, 1080),
            )
        )
    return out


def test_pose2sim_demo_file_reads_in_metres_with_rodrigues_rotations():
    cams, units = read_cameras(DATA / "pose2sim_Calib_scene.toml")
    assert units == "m" and [c.name for c in cams] == [f"int_cam0{i}_img" for i in range(1, 5)]
    c = cams[0]
    assert c.resolution == (1088, 1920)  # portrait
    assert c.distortion[:2] == (-0.05310342256182765, 0.1510044676505964) and c.distortion[4] == 0.0
    import cv2

    R = cv2.Rodrigues(np.array([1.678784562972848, 1.031972654261743, -0.3910235872501538]))[0]
    np.testing.assert_allclose(c.R_array, R, atol=1e-12)
    np.testing.assert_allclose(c.t, (0.2609476905995074, 0.9641586618892432, 2.932963441842366))
    centre = c.center_world
    assert 1.0 < np.linalg.norm(centre) < 10.0  # metres: a room-sized rig


def test_anipose_file_unit_is_found_from_the_camera_spread():
    cams, units = read_cameras(DATA / "anipose_calibration.toml")
    assert units == "mm"  # no Pose2Sim `fisheye` keys: the unit comes from the spread (2.5 m radius in mm)
    np.testing.assert_allclose(cams[0].t, (0, 0, 2.5))
    cams_m, _ = read_cameras(DATA / "anipose_calibration.toml", units="m")
    with pytest.raises(
        InputError, match=r"span 5e\+03 m when read in 'm'.*looks like it is in 'mm' \(5 m\).*units: mm"
    ):
        check_units(cams_m, "m", "anipose")
    assert guess_units(350.0) == "cm" and guess_units(3.5) == "m" and guess_units(3500.0) == "mm"


def test_easymocap_example_files():
    cams, units = read_cameras(DATA / "easymocap", image_sizes={"01": (1920, 1080)})
    assert units == "m" and [c.name for c in cams] == ["01", "02"]
    assert cams[0].resolution == (1920, 1080)
    assert cams[1].resolution == (1920, 1080)  # no H_/W_, no video: twice the principal point
    np.testing.assert_allclose(cams[1].R_array, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(cams[1].center_world, [3, 0, 0], atol=1e-12)
    assert cams[0].distortion == (-0.05, 0.01, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("units", ["m", "mm"])
def test_round_trip_every_format(tmp_path, fmt, units):
    cams = _cameras()
    dst = tmp_path / {"panoptic": "calibration_x.json", "toml": "Calib.toml"}.get(fmt, "calib")
    write_cameras(dst, cams, fmt, units)
    back, used = read_cameras(dst, fmt, units)
    assert used == units and [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(b.K_array, a.K_array, rtol=1e-12)
        np.testing.assert_allclose(b.R_array, a.R_array, atol=1e-12)
        np.testing.assert_allclose(b.t_array, a.t_array, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b.distortion, a.distortion, atol=1e-15)
        assert b.resolution == a.resolution


def test_cli_convert_chain_and_sequence_recognition(tmp_path):
    seq = tmp_path / "seq"
    (seq / "calibration").mkdir(parents=True)
    assert (
        main(["calib", "convert", str(DATA / "pose2sim_Calib_scene.toml"), str(tmp_path / "calibration_a.json")]) == 0
    )
    assert (
        main(["calib", "convert", str(tmp_path / "calibration_a.json"), str(seq / "calibration"), "--to", "easymocap"])
        == 0
    )
    assert find_calibration(seq) == (seq / "calibration", "easymocap")
    a, _ = read_cameras(DATA / "pose2sim_Calib_scene.toml")
    b, _ = read_cameras(seq / "calibration")
    for x, y in zip(a, b):
        np.testing.assert_allclose(y.t_array, x.t_array, atol=1e-12)
        assert y.resolution == x.resolution
    back = tmp_path / "back.toml"
    convert_calibration(seq / "calibration", back)
    assert back.read_text().startswith("[int_cam01_img]\nname = ")


def test_bad_inputs_are_named(tmp_path):
    bad = tmp_path / "Calib.toml"
    bad.write_text("[cam_0]\nname = 'a'\nsize = [10, 10]\n")
    with pytest.raises(InputError, match=r"Calib.toml: \[cam_0\]: missing keys \['matrix'"):
        read_cameras(bad)
    bad.write_text("[cam_0\n")
    with pytest.raises(InputError, match="not valid TOML"):
        read_cameras(bad)
    text = (DATA / "pose2sim_Calib_scene.toml").read_text().replace('name = "int_cam02_img"', 'name = "int_cam01_img"')
    bad.write_text(text)
    with pytest.raises(InputError, match=r"duplicate camera names \['int_cam01_img'\]"):
        read_cameras(bad)
    with pytest.raises(InputError, match="unknown calibration format"):
        read_cameras(tmp_path / "x.txt")
    (tmp_path / "empty").mkdir()
    assert find_calibration(tmp_path / "empty") is None
