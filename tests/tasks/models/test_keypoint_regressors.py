"""Keypoint regressors of the committed Anny models: mirror symmetry, FACE_70 contour order, cross-model agreement.

Runs on the committed assets only (no anny / torch); skipped when they are absent.
"""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture import ASSETS_DIR, resource_path
from totalcapture.pipeline.io.model_files import load_model
from totalcapture.schemas.keypoints import FACE_70, TOTAL_137
from totalcapture.tasks.models import lbs

ASSETS = resource_path(ASSETS_DIR)
NAMES = ("anny_groundtruth", "anny_body", "anny_face", "anny_hand_left", "anny_hand_right")
if not all((ASSETS / f"{n}.npz").is_file() for n in NAMES):
    pytest.skip("Anny assets not built (totalcapture models build)", allow_module_level=True)

MIRROR = np.diag([-1.0, 1.0, 1.0])  # model frame: x is the subject's left


@pytest.fixture(scope="module")
def models():
    return {n: load_model(ASSETS / f"{n}.npz") for n in NAMES}


def rest_keypoints(model):
    return lbs.forward(model, model.default_params()).keypoints


def test_keypoint_names_follow_layouts(models):
    assert list(models["anny_groundtruth"].keypoint_names) == list(TOTAL_137.names)
    assert list(models["anny_body"].keypoint_names) == list(TOTAL_137.names)
    assert list(models["anny_face"].keypoint_names) == list(TOTAL_137.names[TOTAL_137.slices["face70"]])
    assert list(models["anny_hand_left"].keypoint_names) == list(TOTAL_137.names[TOTAL_137.slices["hand_left"]])


@pytest.mark.parametrize("name", ["anny_groundtruth", "anny_body"])
def test_left_right_pairs_mirror_within_3mm(models, name):
    kp = rest_keypoints(models[name])
    err = np.linalg.norm(kp[TOTAL_137.mirror] @ MIRROR - kp, axis=1)
    worst = int(np.argmax(err))
    assert err.max() <= 3e-3, f"{TOTAL_137.names[worst]}: mirror error {err.max() * 1e3:.2f} mm"


def test_hand_parts_mirror_each_other(models):
    left, right = rest_keypoints(models["anny_hand_left"]), rest_keypoints(models["anny_hand_right"])
    assert np.linalg.norm(left @ MIRROR - right, axis=1).max() <= 3e-3


def test_face70_contours_ordered_as_ibug(models):
    f = rest_keypoints(models["anny_face"])
    x, y = f[:, 0], f[:, 1]
    # subject's right is -x: iBUG runs from the subject's right to the left
    assert np.all(np.diff(x[0:17]) > 0), "jaw 0..16 not right-to-left"
    assert np.all(np.diff(y[0:9]) < 0) and np.all(np.diff(y[8:17]) > 0), "jaw not descending to the chin (8)"
    assert np.all(np.diff(x[17:22]) > 0) and np.all(np.diff(x[22:27]) > 0), "brows"
    assert np.all(np.diff(y[27:31]) < 0), "nose bridge 27..30 not top-down"
    assert np.all(np.diff(x[31:36]) > 0), "nostrils 31..35"
    assert x[36] < x[39] < x[42] < x[45], "eye corners"
    assert y[37] > y[41] and y[38] > y[40] and y[43] > y[47] and y[44] > y[46], "eyelids: upper above lower"
    assert np.all(np.diff(x[48:55]) > 0) and np.all(np.diff(x[54:60]) < 0), "outer lip"
    assert np.all(np.diff(x[60:65]) > 0) and np.all(np.diff(x[64:68]) < 0), "inner lip"
    assert y[51] > y[62] >= y[66] > y[57], "lips: outer upper > inner upper >= inner lower > outer lower"
    assert y[30] > y[33] > y[51], "nose tip above subnasale above the upper lip"
    assert abs(x[68] + x[69]) < 3e-3 and x[68] < 0 < x[69], "pupils"
    mid = [8, 27, 28, 29, 30, 33, 51, 57, 62, 66]
    assert np.abs(x[mid]).max() < 1.5e-3, "midline points off the midline"
    mir = np.asarray(FACE_70.mirror)
    assert np.array_equal(mir[mir], np.arange(70))


def test_face_part_keypoints_equal_groundtruth_face(models):
    """The face part is a vertex subset of the full mesh at the same reference identity: the same points."""
    gt = rest_keypoints(models["anny_groundtruth"])[TOTAL_137.slices["face70"]]
    face = rest_keypoints(models["anny_face"])
    assert np.linalg.norm(gt - face, axis=1).max() <= 1e-5


@pytest.mark.parametrize("side", ["left", "right"])
def test_hand_part_keypoints_equal_groundtruth_hand(models, side):
    gt = rest_keypoints(models["anny_groundtruth"])[TOTAL_137.slices[f"hand_{side}"]]
    hand = rest_keypoints(models[f"anny_hand_{side}"])
    assert np.linalg.norm(gt - hand, axis=1).max() <= 1e-5


def _gt_pose_from_body(gt, body, body_rotvec):
    """Ground-truth packed params with the body joints' rotations on the first Anny bone of each body joint."""
    meta = dict(body.metadata)["joint_bones"]
    gt_pose = np.zeros((gt.num_joints, 3))
    for j, name in enumerate(body.joint_names):
        if j == 0 or name.endswith(("_foot", "_hand")):
            continue
        gt_pose[gt.joint_index(meta[name][0])] = body_rotvec[j]
    blocks = gt.block_joints("body_pose")
    return gt.pack_params(global_rotation=body_rotvec[0], body_pose=gt_pose[blocks])


def test_groundtruth_and_body_keypoints_agree(models):
    """Same identity (zero coefficients: both at the shared reference identity) and pose: keypoints within 5 mm."""
    gt, body = models["anny_groundtruth"], models["anny_body"]
    rng = np.random.default_rng(0)
    # surface keypoints whose position depends on merged body bones (fingers, toes) only compare at rest
    body_kp = [i for i, n in enumerate(TOTAL_137.names) if n.startswith(("body25.", "face70."))]
    for trial in range(4):
        rv = np.zeros((body.num_joints, 3)) if trial == 0 else rng.normal(scale=0.3, size=(body.num_joints, 3))
        for j, name in enumerate(body.joint_names):
            if name.endswith(("_foot", "_hand")):
                rv[j] = 0.0
        pb = body.pack_params(global_rotation=rv[0], body_pose=rv[body.block_joints("body_pose")])
        pg = _gt_pose_from_body(gt, body, rv)
        kb, kg = lbs.forward(body, pb).keypoints, lbs.forward(gt, pg).keypoints
        # finger joint centres are absent from the body part (approximated from the surface): not compared
        at_rest = [i for i, n in enumerate(TOTAL_137.names) if not (n.startswith("hand_") and n[-1] in "123")]
        sel = np.asarray(at_rest) if trial == 0 else np.asarray(body_kp)
        err = np.linalg.norm(kb[sel] - kg[sel], axis=1)
        worst = int(sel[np.argmax(err)])
        print(f"trial {trial}: max {err.max() * 1e3:.2f} mm ({TOTAL_137.names[worst]}), mean {err.mean() * 1e3:.2f} mm")
        assert err.max() <= 5e-3, f"trial {trial}: {TOTAL_137.names[worst]} differs by {err.max() * 1e3:.2f} mm"
