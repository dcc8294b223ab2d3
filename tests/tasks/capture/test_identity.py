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


def test_the_block_arrow_system_solves_as_the_dense_one():
    """`_ArrowNormal` (the joint J^T J as identity, coupling and pose blocks): its diagonal, products and damped
    solve (Schur complement of the pose blocks) are the dense matrix's to round-off; an indefinite block is
    refused (None), as dposv's info would refuse the dense system."""
    from totalcapture.tasks.capture.identity import _ArrowNormal
    from totalcapture.tasks.capture.solver import NormalEquations

    rng = np.random.default_rng(0)
    n_id, n_pose, n_k = 7, 11, 4
    id_cols, pose_cols = np.arange(3, 10), np.r_[0:3, 10:18]
    blocks = []
    for _ in range(n_k):
        j = rng.normal(size=(40, n_id + n_pose))
        blocks.append(NormalEquations(j.T @ j, rng.normal(size=n_id + n_pose)))
    arrow = _ArrowNormal.of(blocks, id_cols, pose_cols)
    dense = np.zeros((n_id + n_k * n_pose,) * 2)
    for k, ne in enumerate(blocks):  # the scatter the identity fit used to do
        idx = np.empty(n_id + n_pose, np.int64)
        idx[id_cols], idx[pose_cols] = np.arange(n_id), n_id + k * n_pose + np.arange(n_pose)
        dense[np.ix_(idx, idx)] += ne.jtj
    np.testing.assert_allclose(arrow.dense(), dense, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(arrow.diagonal(), np.diag(dense), rtol=1e-14)
    x, b, damping = rng.normal(size=(3, dense.shape[0]))
    np.testing.assert_allclose(arrow.matvec(x), dense @ x, rtol=1e-10, atol=1e-10)
    damping = 0.1 * np.abs(damping)
    np.testing.assert_allclose(
        arrow.solve_damped(damping, b), np.linalg.solve(dense + np.diag(damping), b), rtol=1e-8, atol=1e-10
    )
    assert arrow.solve_damped(np.full(dense.shape[0], -1e6), b) is None


def test_the_identity_fit_with_the_schur_solve_follows_the_dense_solve(fm, monkeypatch):
    """The joint identity fit on its block-arrow normal equations against the same fit with the joint system made
    dense (the solver's dense Cholesky path): the same iterations and the same solution to round-off."""
    from totalcapture.tasks.capture import identity as I
    from totalcapture.tasks.capture.solver import NormalEquations, levenberg_marquardt

    model = fm.model
    rng = np.random.default_rng(5)
    ps = model.param_slices
    frames, starts = [], []
    for _ in range(3):
        x = model.default_params()
        x[ps["global_rotation"]] = [np.pi, rng.uniform(-1, 1), 0.0]
        x[ps["body_pose"]] += rng.normal(0, 0.2, x[ps["body_pose"]].size)
        out = lbs.forward(model, x)
        tg = np.full((len(TOTAL_137), 4), np.nan)
        tg[fm.keypoint_target_index, :3] = out.keypoints + rng.normal(0, 0.008, out.keypoints.shape)
        tg[:, 3] = 0.9
        frames.append(tg)
        starts.append(x + rng.normal(0, 0.01, x.size))
    phase = FitPhase(settings=LMSettings(max_iterations=8))
    schur = fit_sequence_identity(fm, np.stack(frames), np.stack(starts), phase, rounds=1)

    def dense_solver(fn, x0, settings, free=None):
        def dense_fn(x, want):
            r, ne = fn(x, want)
            return r, (NormalEquations(ne.jtj.dense(), ne.jtr) if want else None)

        return levenberg_marquardt(dense_fn, x0, settings, free)

    monkeypatch.setattr(I, "levenberg_marquardt", dense_solver)
    dense = fit_sequence_identity(fm, np.stack(frames), np.stack(starts), phase, rounds=1)
    assert schur.iterations == dense.iterations
    np.testing.assert_allclose(schur.key_params, dense.key_params, rtol=0, atol=1e-7)
    assert abs(schur.cost - dense.cost) <= 1e-9 * dense.cost
