"""The keypoint fit's closed-form limb start: known poses recovered joint by joint, held joints and missing targets
left alone, and the fit from it reaching the same keypoints in fewer iterations."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import FitModel, FitPhase, fit_frame
from totalcapture.tasks.capture.limb_start import limb_plan, limb_start
from totalcapture.tasks.capture.solver import LMSettings
from totalcapture.tasks.models import lbs


@pytest.fixture(scope="module")
def fm():
    model, frank = get_model("frankenstein")
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, frank.icp_mask, frank.seam_map(), 400)


def _pose(model, rng, body=0.5):
    """A posed model (limbs turned by up to ~body rad per axis), its root placed, hands at rest."""
    x = model.default_params()
    ps = model.param_slices
    x[ps["global_rotation"]] = [np.pi, 0.4, 0.1]
    x[ps["translation"]] = [0.2, -1.0, 0.1]
    x[ps["body_pose"]] += rng.uniform(-body, body, x[ps["body_pose"]].size)
    return x


def _names(model, joints):
    return {str(model.joint_names[j]) for j in joints}


def test_the_plan_turns_hips_knees_shoulders_elbows_and_wrists(fm):
    model = fm.model
    plan = limb_plan(model)
    turned = _names(model, [jt.joint for level in plan for jt in level])
    for side in ("left", "right"):
        assert {f"{side}_hip", f"{side}_knee", f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist"} <= turned
    wrist = next(jt for level in plan for jt in level if str(model.joint_names[jt.joint]) == "left_wrist")
    assert len(wrist.anchors) == 5  # the five finger bases set the whole hand's rotation
    depth = [max(len(_chain(model, jt.joint)) for jt in level) for level in plan]
    assert depth == sorted(depth)  # root side first


def _chain(model, j):
    out = []
    while j > 0:
        out.append(j)
        j = model.parents[j]
    return out


def test_known_limb_directions_are_recovered(fm):
    """Targets from a posed model, start from it with the turned joints at rest: every turned joint's anchors land
    on their targets (the bones' lengths are the model's own, so directions right means positions right)."""
    model = fm.model
    rng = np.random.default_rng(3)
    truth = _pose(model, rng)
    out = lbs.forward(model, truth)
    targets = np.column_stack([out.keypoints, np.ones(len(out.keypoints))])
    turned = [jt.joint for level in limb_plan(model) for jt in level]
    start = truth.copy()
    start[model.joint_param_columns[turned, :3].ravel()] = 0.0  # the turned joints at rest, the rest as posed
    before = lbs.forward(model, start)
    got = lbs.forward(model, limb_start(model, start, targets))
    anchors = np.unique(np.concatenate([jt.anchor_keypoints for level in limb_plan(model) for jt in level]))
    err_before = np.linalg.norm(before.keypoints[anchors] - out.keypoints[anchors], axis=1)
    err_after = np.linalg.norm(got.keypoints[anchors] - out.keypoints[anchors], axis=1)
    assert err_before.max() > 0.05
    assert err_after.max() < 1e-9


def test_held_joints_and_missing_targets_keep_their_rotation(fm):
    model = fm.model
    rng = np.random.default_rng(4)
    truth = _pose(model, rng)
    out = lbs.forward(model, truth)
    targets = np.column_stack([out.keypoints, np.ones(len(out.keypoints))])
    start = model.default_params()
    start[model.param_slices["global_rotation"]] = truth[model.param_slices["global_rotation"]]
    cols = model.joint_param_columns
    names = [str(n) for n in model.joint_names]
    left_elbow, right_knee = names.index("left_elbow"), names.index("right_knee")
    wrist_kp = next(jt.anchor_keypoints for level in limb_plan(model) for jt in level if jt.joint == left_elbow)
    missing = targets.copy()
    missing[wrist_kp, 3] = 0.0  # the left wrist not detected: the elbow has nothing to point at
    free = np.ones(model.num_params, bool)
    free[cols[right_knee, :3]] = False
    x = limb_start(model, start, missing, free)
    np.testing.assert_array_equal(x[cols[left_elbow, :3]], start[cols[left_elbow, :3]])
    np.testing.assert_array_equal(x[cols[right_knee, :3]], start[cols[right_knee, :3]])
    assert np.abs(x[cols[names.index("left_shoulder"), :3]] - start[cols[names.index("left_shoulder"), :3]]).max() > 0
    nan = targets.copy()
    nan[:, :3] = np.nan
    np.testing.assert_array_equal(limb_start(model, start, nan), start)


def test_the_fit_from_the_limb_start_needs_fewer_iterations_for_the_same_answer(fm):
    model = fm.model
    rng = np.random.default_rng(5)
    truth = _pose(model, rng, 0.2)
    turned = [jt.joint for level in limb_plan(model) for jt in level]
    cols = model.joint_param_columns[turned, :3].ravel()
    truth[cols] = rng.uniform(-1.2, 1.2, cols.size)  # arms and legs far from rest, as in a gesture
    out = lbs.forward(model, truth)
    tg = np.full((len(TOTAL_137), 4), np.nan)
    tg[fm.keypoint_target_index, :3] = out.keypoints + rng.normal(0, 0.005, out.keypoints.shape)
    tg[:, 3] = 0.9
    start = model.default_params()
    start[model.param_slices["global_rotation"]] = truth[model.param_slices["global_rotation"]]
    start[model.param_slices["translation"]] = truth[model.param_slices["translation"]]
    base = FitPhase(settings=LMSettings(max_iterations=60, ftol=1e-3), irls_rounds=2)
    plain = fit_frame(fm, tg, TOTAL_137.names, start, base)
    turned = fit_frame(fm, tg, TOTAL_137.names, start, FitPhase(**{**base.__dict__, "limb_start": True}))
    assert turned.iterations < plain.iterations
    body = TOTAL_137.group == 0
    e_plain = np.linalg.norm(plain.keypoints[body] - tg[body, :3], axis=1).mean()
    e_turned = np.linalg.norm(turned.keypoints[body] - tg[body, :3], axis=1).mean()
    assert e_turned < e_plain * 1.05 + 1e-4
