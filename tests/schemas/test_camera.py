import numpy as np
import pytest
from pydantic import ValidationError
from totalcapture.schemas.camera import Camera, CameraArrays, CameraRig

K = [[1000.0, 0, 480], [0, 1000.0, 270], [0, 0, 1]]
I3 = np.eye(3).tolist()


def cam(name="00_00", **kw):
    args = dict(name=name, K=K, R=I3, t=(0.0, 0.0, 3.0), resolution=(960, 540))
    args.update(kw)
    return Camera(**args)


def test_valid_camera_arrays():
    c = cam(distortion=(0.1, 0.01, 0, 0, 0))
    assert c.K_array.shape == (3, 3)
    np.testing.assert_allclose(c.center_world, [0, 0, -3])


def test_non_rotation_R_is_rejected():
    bad = (np.eye(3) * 1.1).tolist()
    with pytest.raises(ValidationError, match="R is not a rotation"):
        cam(R=bad)
    reflection = np.diag([1.0, 1.0, -1.0]).tolist()
    with pytest.raises(ValidationError, match="det = -1"):
        cam(R=reflection)


def test_focal_lengths_must_be_positive():
    with pytest.raises(ValidationError, match="positive focal lengths"):
        cam(K=[[-1000.0, 0, 480], [0, 1000.0, 270], [0, 0, 1]])


def test_nan_is_rejected_with_field_name():
    with pytest.raises(ValidationError, match="t contains NaN"):
        cam(t=(0.0, float("nan"), 1.0))


def test_rig_unique_names_and_known_subsets():
    with pytest.raises(ValidationError, match="duplicated: \\['00_00'\\]"):
        CameraRig(cameras=(cam(), cam()), fit_cameras=("00_00",))
    with pytest.raises(ValidationError, match="lacks: \\['99_99'\\]"):
        CameraRig(cameras=(cam(), cam("00_01")), fit_cameras=("00_00", "99_99"))
    with pytest.raises(ValidationError, match="both fitting and evaluation"):
        CameraRig(cameras=(cam(), cam("00_01")), fit_cameras=("00_00", "00_01"), eval_cameras=("00_01",))
    rig = CameraRig(
        cameras=(cam(), cam("00_01"), cam("00_02")), fit_cameras=("00_00", "00_01"), eval_cameras=("00_02",)
    )
    arrays = rig.arrays(rig.fit_cameras)
    assert arrays.K.shape == (2, 3, 3) and arrays.dist.shape == (2, 5) and arrays.size.tolist() == [[960, 540]] * 2
    one = arrays.select(1)
    assert one.n_views == 1 and one.image_size() == (960, 540) and np.array_equal(one.t[0], arrays.t[1])


def test_camera_arrays_check_their_shapes():
    K3 = np.tile(np.eye(3), (2, 1, 1))
    with pytest.raises(ValueError, match=r"K: expected shape \(view, 3, 3\), got \(3, 3\)"):
        CameraArrays(np.eye(3), None, np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"t: expected shape \(view, 3\) = \(2, 3\) \(view = 2 from K\), got \(2, 1\)"):
        CameraArrays(K3, None, K3, np.zeros((2, 1)))
    with pytest.raises(ValueError, match="R: camera arrays must be finite"):
        CameraArrays(K3, None, K3 * np.nan, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"size: expected \(view, 2\) = \(2, 2\) positive pixel sizes"):
        CameraArrays(K3, None, K3, np.zeros((2, 3)), np.zeros((2, 2)))
    cams = CameraArrays(K3, None, K3, np.zeros((2, 3)))
    assert np.array_equal(cams.dist, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="no image size given"):
        _ = cams.image_width
