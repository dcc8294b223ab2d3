"""BVH export: re-read and forward kinematics reproduce the model's joints (fingers included) within 1 mm."""

import numpy as np
import pytest
from export_fixtures import synthetic_motion
from totalcapture.pipeline.io.export_bvh import bvh_joint_positions, read_bvh, write_bvh
from totalcapture.pipeline.io.models import default_frankenstein
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError
from totalcapture.tasks.models.lbs import forward


@pytest.fixture(scope="module")
def motion():
    return synthetic_motion(default_frankenstein().model)


def test_bvh_round_trip_reproduces_joint_positions(motion, tmp_path):
    path = write_bvh(tmp_path / "m.bvh", motion)
    bvh = read_bvh(path)
    names = [str(n) for n in motion.model.joint_names]
    assert sorted(bvh.names) == sorted(names)
    order = [bvh.names.index(n) for n in names]  # the file lists joints depth first
    assert bvh.frame_time == pytest.approx(1 / 30)
    assert bvh.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    positions = bvh_joint_positions(bvh)[:, order]
    expected = np.stack([forward(motion.model, p).joints for p in motion.params]) @ WORLD_TO_YUP.T
    err = np.linalg.norm(positions - expected, axis=2)
    assert err.max() < 1e-3, err.max()
    fingers = [i for i, n in enumerate(names) if "index" in n.lower() or "thumb" in n.lower()]
    assert len(fingers) >= 6 and err[:, fingers].max() < 1e-3


def test_bvh_of_a_rigid_rig_has_rotation_channels_only(motion, tmp_path):
    """No bone scales and one identity: every joint but the root has 3 rotation channels and its OFFSET."""
    from totalcapture.pipeline.io.params import Motion

    params = motion.params.copy()
    sl = motion.model.param_slices
    for k in ("hand_left_scale", "hand_right_scale"):
        params[:, sl[k]] = 1.0
    for k in ("body_identity", "face_identity"):
        params[:, sl[k]] = params[0, sl[k]]
    rigid = Motion(motion.model, motion.frames, params, motion.fps, motion.model_config)
    bvh = read_bvh(write_bvh(tmp_path / "r.bvh", rigid))
    assert all(len(c) == 3 for c in bvh.channels[1:])
    order = [bvh.names.index(str(n)) for n in motion.model.joint_names]
    expected = np.stack([forward(motion.model, p).joints for p in params]) @ WORLD_TO_YUP.T
    assert np.abs(bvh_joint_positions(bvh)[:, order] - expected).max() < 1e-3


def test_bvh_reader_names_a_broken_file(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text(
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n}\nMOTION\n"
        "Frames: 2\nFrame Time: 0.1\n0 0 0\n"
    )
    with pytest.raises(ExportError, match="bad.bvh: MOTION has 3 values, expected 2 frames x 3 channels"):
        read_bvh(bad)
