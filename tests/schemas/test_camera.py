import numpy as np
import pytest
from pydantic import ValidationError
from totalcapture.schemas.camera import Camera, CameraRig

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
    assert (
        arrays["K"].shape == (2, 3, 3)
        and arrays["dist"].shape == (2, 5)
        and arrays["size"].tolist() == [[960, 540]] * 2
    )
