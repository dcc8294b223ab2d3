"""The sequence identity: key-frame choice and the joint fit of one identity over several frames."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import FitModel, FitPhase, fit_frame
from totalcapture.tasks.capture.identity import choose_key_frames, fit_sequence_identity, identity_columns
from totalcapture.tasks.capture.solver import LMSettings
from totalcapture.tasks.models import lbs


@pytest.fixture(scope="module")
def fm():
    model, frank = get_model("frankenstein")
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, frank.icp_mask, frank.seam_map(), 400)


def test_key_frames_are_spread_and_well_triangulated():
    kp = np.full((12, 5, 4), np.nan)
    kp[:, :, 3] = 1.0
    kp[:, :3, :3] = 0.0  # 3 keypoints everywhere
    kp[[1, 5, 10], :, :3] = 0.0  # 5 keypoints on frames 1, 5, 10
    usable = np.ones(12, bool)
    usable[5] = False
    got = choose_key_frames(kp, usable, 3)
    assert got.tolist() == [1, 4, 10]  # run 4..7: frame 5 is unusable, the first best of the rest wins
    assert choose_key_frames(kp, np.eye(12, dtype=bool)[3], 3).tolist() == [3]


def test_joint_identity_beats_per_frame_identities(fm):
    """Five frames of one person (one identity, five poses), 8 mm keypoint noise: the per-frame fits' identities
    scatter; the joint fit over the frames lands closer to the true shape (rest-pose vertex error) than the
    per-column median of the per-frame identities it starts from."""
    model = fm.model
    rng = np.random.default_rng(2)
    ps = model.param_slices
    truth_id = model.default_params()
    truth_id[ps["body_identity"]] = rng.normal(0, 1.0, truth_id[ps["body_identity"]].size)
    cols = identity_columns(fm)
    frames, truths = [], []
    for _ in range(5):
        x = truth_id.copy()
        x[ps["global_rotation"]] = [np.pi, rng.uniform(-1, 1), 0.0]
        x[ps["body_pose"]] += rng.normal(0, 0.2, x[ps["body_pose"]].size)
        out = lbs.forward(model, x)
        tg = np.full((len(TOTAL_137), 4), np.nan)
        tg[fm.keypoint_target_index, :3] = out.keypoints + rng.normal(0, 0.008, out.keypoints.shape)
        tg[:, 3] = 0.9
        frames.append(tg)
        truths.append(x)
    phase = FitPhase(settings=LMSettings(max_iterations=30))
    per_frame = np.stack([fit_frame(fm, tg, TOTAL_137.names, x.copy(), phase).params for tg, x in zip(frames, truths)])
    res = fit_sequence_identity(fm, np.stack(frames), per_frame, phase, rounds=1)

    def rest_error(x):
        y = model.default_params()
        y[cols] = x[cols]
        return np.linalg.norm(lbs.rest_shape(model, y)[0] - lbs.rest_shape(model, truth_id)[0], axis=1).mean()

    start = per_frame[0].copy()
    start[cols] = np.median(per_frame[:, cols], axis=0)
    per_frame_errors = [rest_error(x) for x in per_frame]
    assert rest_error(res.params) < 0.9 * rest_error(start) and rest_error(res.params) < min(per_frame_errors)
    assert res.key_params.shape == per_frame.shape
    np.testing.assert_array_equal(res.key_params[:, cols], np.tile(res.params[cols], (5, 1)))  # one identity
