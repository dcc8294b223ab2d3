"""TRC / C3D / EasyMocap / params.npz exports, the xarray view of stage groups, and `totalcapture export` on a
store (formats, bad input, --force)."""

import json

import numpy as np
import pytest
from export_fixtures import synthetic_motion, write_fit_store
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.io.export_mocap import read_trc, write_c3d, write_easymocap, write_trc
from totalcapture.pipeline.io.models import default_frankenstein
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError, load_params, write_params_npz
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.models.lbs import forward


@pytest.fixture(scope="module")
def motion():
    return synthetic_motion(default_frankenstein().model)


@pytest.fixture(scope="module")
def keypoints(motion):
    kp = np.stack([forward(motion.model, p).keypoints for p in motion.params])
    kp[1, 5] = np.nan  # a missing keypoint
    return kp


def test_trc_round_trip_with_rate_units_and_missing_markers(keypoints, motion, tmp_path):
    path = write_trc(tmp_path / "k.trc", keypoints, motion.frames, 30.0)
    names, times, xyz, header = read_trc(path)
    assert names[0] == "body25_Nose" and len(names) == len(TOTAL_137)
    assert header["DataRate"] == "30" and header["Units"] == "m" and header["NumFrames"] == "3"
    np.testing.assert_allclose(times, [0, 1 / 30, 2 / 30], atol=1e-6)
    np.testing.assert_allclose(xyz, keypoints @ WORLD_TO_YUP.T, atol=1e-6)  # NaN where missing, y-up
    assert np.isnan(xyz[1, 5]).all()


def test_c3d_has_rate_units_labels_and_points(keypoints, motion, tmp_path):
    import ezc3d

    path = write_c3d(tmp_path / "k.c3d", keypoints, motion.frames, 30.0)
    c = ezc3d.c3d(str(path))
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == 30
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c["parameters"]["POINT"]["LABELS"]["value"][67] == "face70_Jaw0"
    pts = np.transpose(c["data"]["points"][:3], (2, 1, 0)) / 1000  # (F, M, 3) metres
    ok = np.isfinite(keypoints).all(axis=2)
    np.testing.assert_allclose(pts[ok], (keypoints @ WORLD_TO_YUP.T)[ok], atol=1e-5)
    resid = c["data"]["meta_points"]["residuals"][0].T  # (F, M)
    assert resid[1, 5] < 0 and resid[0, 0] == 0


def test_easymocap_layout(keypoints, motion, tmp_path):
    written = write_easymocap(tmp_path / "em", keypoints, motion.frames, None, motion)
    kp = json.loads((written["easymocap_keypoints3d"] / "000010.json").read_text())
    assert kp[0]["id"] == 0 and np.asarray(kp[0]["keypoints3d"]).shape == (137, 4)
    par = json.loads((written["easymocap_params"] / "000012.json").read_text())[0]
    assert set(par) >= {"Rh", "Th", "poses", "shapes", "expression", "handl", "handr"}
    # v = R(Rh) v_local + Th with v_local the model at zero global rotation and translation
    from scipy.spatial.transform import Rotation

    p = motion.params[2].copy()
    sl = motion.model.param_slices
    p[sl["global_rotation"]] = 0
    p[sl["translation"]] = 0
    local = forward(motion.model, p).verts
    rebuilt = Rotation.from_rotvec(par["Rh"][0]).apply(local) + np.asarray(par["Th"][0])
    np.testing.assert_allclose(rebuilt, forward(motion.model, motion.params[2]).verts, atol=1e-6)
    with pytest.raises(ExportError, match="exists .*pass --force"):
        write_easymocap(tmp_path / "em", keypoints, motion.frames, None, motion)


def test_params_npz_reloads_and_reposes(motion, tmp_path):
    path = write_params_npz(tmp_path / "params.npz", motion)
    data = np.load(path)
    assert data["body_pose"].shape == (
        3,
        motion.model.param_slices["body_pose"].stop - motion.model.param_slices["body_pose"].start,
    )
    loaded = load_params(path)
    np.testing.assert_array_equal(loaded.frames, motion.frames)
    np.testing.assert_allclose(loaded.repose(1).verts, forward(motion.model, motion.params[1]).verts, atol=1e-9)


@pytest.fixture(scope="module")
def work(motion, tmp_path_factory):
    return write_fit_store(tmp_path_factory.mktemp("export_store") / "work", motion)


def test_export_cli_every_format(work, capsys):
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "bvh,trc,c3d,easymocap,params"]) == 0
    out = work / "results" / "fit_icp_2"
    for name in ("fit_icp_2.bvh", "keypoints3d.trc", "keypoints3d.c3d", "params.npz", "easymocap/params/000010.json"):
        assert (out / name).is_file(), name
    assert "wrote bvh" in capsys.readouterr().out
    # never overwritten without --force
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "trc"]) == 2
    assert "keypoints3d.trc: exists; pass --force" in capsys.readouterr().err
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "trc", "--force", "--frames", "11:"]) == 0
    assert read_trc(out / "keypoints3d.trc")[2].shape[0] == 2


def test_export_cli_bad_input(work, capsys):
    assert main(["export", str(work), "--stage", "triangulate", "--format", "glb"]) == 2
    assert "has no meshes or model parameters; --format glb needs a fit stage" in capsys.readouterr().err
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "glb", "--frames", "50:60"]) == 2
    assert "selects no frame" in capsys.readouterr().err
    assert main(["export", str(work), "--stage", "fit_icp", "--format", "fbx"]) == 2
    assert "unknown ['fbx']" in capsys.readouterr().err
    # triangulated keypoints export as markers
    assert main(["export", str(work), "--stage", "triangulate", "--format", "trc,c3d"]) == 0


def test_stage_groups_as_xarray(work):
    from totalcapture.pipeline.io.xarray_view import stage_dataset

    ds = stage_dataset(str(work), "fit_icp")
    assert ds.sizes["frame"] == 3 and list(ds.frame.values) == [10, 11, 12]
    assert ds.keypoints.dims == ("frame", "person", "keypoint", "xyz")
    nose = ds.keypoints.sel(keypoint="body25.Nose", xyz="y", frame=11).values
    assert nose.shape == (1,) and np.isfinite(nose).all()
    assert ds.status.values.tolist() == [1, 1, 1]
    tri = stage_dataset(str(work), "triangulate")
    assert list(tri.xyzc.values) == ["x", "y", "z", "c"]
