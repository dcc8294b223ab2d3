"""Fitting terms and phases on the default Frankenstein: Jacobians, closed-form start, recovery of known poses."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.config import FitWeightsConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import (
    FitError,
    FitModel,
    FitPhase,
    _Problem,
    fit_frame,
    icp_correspondences,
    torso_initialisation,
)
from totalcapture.tasks.capture.solver import LMSettings
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat
from totalcapture.tasks.models import lbs


@pytest.fixture(scope="module")
def fm():
    model, frank = get_model("frankenstein")
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, frank.icp_mask, frank.seam_map(), 400)


def _random_params(model, rng, scale=1.0, identity=1.0):
    x = model.default_params()
    ps = model.param_slices
    x[ps["global_rotation"]] = [np.pi, 0.4, 0.1]  # upside-down model axes -> a y-down world, as in Panoptic data
    x[ps["translation"]] = [0.2, -1.0, 0.1]
    x[ps["body_pose"]] += rng.normal(0, 0.15 * scale, x[ps["body_pose"]].size)
    for side in ("left", "right"):
        x[ps[f"hand_{side}_pose"]] += rng.normal(0, 0.2 * scale, x[ps[f"hand_{side}_pose"]].size)
    x[ps["body_identity"]] = rng.normal(0, scale, x[ps["body_identity"]].size) * identity
    x[ps["face_expression"]] = np.abs(rng.normal(0, 0.3 * scale, x[ps["face_expression"]].size))
    return x


def _targets(fm, x, rng, noise):
    out = lbs.forward(fm.model, x)
    tg = np.full((len(TOTAL_137), 4), np.nan)
    tg[fm.keypoint_target_index, :3] = out.keypoints + rng.normal(0, noise, out.keypoints.shape)
    tg[:, 3] = 0.9
    return tg, out


@pytest.mark.parametrize("inside", [1.0, 0.3])
def test_full_residual_jacobian_matches_finite_differences(fm, inside):
    """Every term together (keypoints, ICP symmetric and asymmetric, seam, prior): analytic vs central differences
    on 40 parameters."""
    rng = np.random.default_rng(1)
    model = fm.model
    x = _random_params(model, rng, 0.5)
    tg, out = _targets(fm, _random_params(model, rng, 0.5), rng, 0.0)
    verts = out.verts[fm.icp_vertices]
    nrm = rng.normal(size=verts.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    prob = _Problem(
        fm,
        FitWeightsConfig(icp_inside_weight=inside),
        np.nan_to_num(tg[fm.keypoint_target_index, :3]),
        np.full(model.num_keypoints, 0.7) / 0.02,
    )
    prob.icp_rows = np.arange(0, verts.shape[0], 2)
    prob.icp_points, prob.icp_normals = verts[prob.icp_rows] + 0.01, nrm[prob.icp_rows]
    r, jac = prob.residuals(x, True)
    icp = prob.residuals(x, False, split=True)[1]["icp"]
    symmetric = (
        np.einsum("ma,ma->m", prob.icp_normals, prob.forward(x).verts[fm.icp_vertices[prob.icp_rows]] - prob.icp_points)
        / prob.weights.sigma_icp
    )
    assert (symmetric < 0).sum() > 10 and (symmetric > 0).sum() > 10
    np.testing.assert_allclose(icp, np.where(symmetric < 0, inside * symmetric, symmetric), rtol=1e-12)
    cols = rng.choice(model.num_params, 40, replace=False)
    h = 1e-6
    for c in cols:
        e = np.zeros_like(x)
        e[c] = h
        fd = (prob.residuals(x + e, False)[0] - prob.residuals(x - e, False)[0]) / (2 * h)
        scale = max(np.abs(fd).max(), 1.0)
        assert np.abs(jac[:, c] - fd).max() / scale < 1e-5, f"param {c}"


def test_torso_initialisation_recovers_a_rigid_motion(fm):
    model = fm.model
    x = model.default_params()
    ps = model.param_slices
    x[ps["global_rotation"]] = [0.3, -2.0, 0.5]
    x[ps["translation"]] = [1.0, -0.5, 2.0]
    tg, out = _targets(fm, x, np.random.default_rng(0), 0.0)
    x0 = torso_initialisation(fm, tg, TOTAL_137.names)
    np.testing.assert_allclose(
        rotvec_to_rotmat(x0[ps["global_rotation"]]), rotvec_to_rotmat(x[ps["global_rotation"]]), atol=1e-9
    )
    np.testing.assert_allclose(lbs.forward(model, x0).verts, out.verts, atol=1e-9)
    tg[[TOTAL_137.names.index(n) for n in ("body25.RHip", "body25.LHip")], :3] = np.nan
    with pytest.raises(FitError, match="at least 3 of the 4 torso keypoints"):
        torso_initialisation(fm, tg, TOTAL_137.names)


def test_phases_recover_a_known_pose_from_noisy_keypoints(fm):
    """3 mm keypoint noise, mean identity (so the truth has closed seams): the fitted keypoints land within about
    two noise sigmas of the truth (3 mm per axis is 4.7 mm in 3D; the priors pull the body joints a little more)."""
    rng = np.random.default_rng(0)
    x_true = _random_params(fm.model, rng, identity=0.0)
    tg, out = _targets(fm, x_true, rng, 0.003)
    truth = np.full((len(TOTAL_137), 3), np.nan)
    truth[fm.keypoint_target_index] = out.keypoints
    torso = FitPhase(
        settings=LMSettings(max_iterations=15),
        torso_only=True,
        free_blocks=("translation", "global_rotation"),
        irls_rounds=1,
    )
    r1 = fit_frame(fm, tg, TOTAL_137.names, None, torso)
    r2 = fit_frame(fm, tg, TOTAL_137.names, r1.params, FitPhase(settings=LMSettings(max_iterations=30)))
    err = np.linalg.norm(r2.keypoints - truth, axis=1) * 1000
    s = TOTAL_137.slices
    assert np.nanmean(err[s["body25"]]) < 6
    assert np.nanmean(err[s["hand_left"]]) < 5 and np.nanmean(err[s["hand_right"]]) < 5
    assert np.nanmean(err[s["face70"]]) < 3  # face keypoints have sigma 6 mm and 70 of them constrain the head
    assert r2.costs[0] < r1.costs[0] * 1e-1 + 200


def test_icp_correspondences_respect_thresholds():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (500, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (500, 1))
    verts = pts[:10] + [0, 0, 0.01]
    vn = np.tile([0.0, 0.0, 1.0], (10, 1))
    vn[3] = [1.0, 0.0, 0.0]  # normal at 90 degrees: rejected
    verts[5] += [0, 0, 1.0]  # too far: rejected
    rows, matched, mn = icp_correspondences(verts, vn, pts, nrm, max_distance=0.05, max_normal_angle_deg=45)
    assert 3 not in rows and 5 not in rows and len(rows) == 8
    np.testing.assert_allclose(matched, pts[rows])
    empty = icp_correspondences(verts, vn, np.zeros((0, 3)), np.zeros((0, 3)), 0.05, 45)
    assert empty[0].size == 0


def test_fast_paths_equal_the_reference(fm):
    """Normal equations assembled per term equal the stacked dense Jacobian's; the keypoint-only state equals a full
    forward (keypoints and their Jacobian); the rigid torso path and the fast phases reach the reference iterates."""
    from totalcapture.tasks.capture.fitting import keypoint_state

    rng = np.random.default_rng(3)
    model = fm.model
    x = _random_params(model, rng, 0.5)
    tg, out = _targets(fm, _random_params(model, rng, 0.5), rng, 0.0)
    full = lbs.forward(model, x)
    state = keypoint_state(fm, x)
    np.testing.assert_allclose(state.keypoints, full.keypoints, atol=1e-12)
    np.testing.assert_allclose(lbs.keypoint_jacobian(model, state), lbs.keypoint_jacobian(model, full), atol=1e-10)
    verts = out.verts[fm.icp_vertices]
    for with_icp in (False, True):
        prob = _Problem(
            fm,
            FitWeightsConfig(),
            np.nan_to_num(tg[fm.keypoint_target_index, :3]),
            np.full(model.num_keypoints, 0.7) / 0.02,
        )
        if with_icp:
            prob.icp_rows = np.arange(0, verts.shape[0], 3)
            prob.icp_points, prob.icp_normals = (
                verts[prob.icp_rows] + 0.01,
                np.tile([0.0, 0.6, 0.8], (len(prob.icp_rows), 1)),
            )
        r, jac = prob.residuals(x, True)
        r2, ne = prob.normal_equations(x, True)
        np.testing.assert_allclose(r2, r, atol=1e-10)
        np.testing.assert_allclose(ne.jtj, jac.T @ jac, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(ne.jtr, jac.T @ r, rtol=1e-9, atol=1e-6)
    torso = FitPhase(
        settings=LMSettings(max_iterations=15),
        torso_only=True,
        free_blocks=("translation", "global_rotation"),
        irls_rounds=2,
    )
    fast = fit_frame(fm, tg, TOTAL_137.names, None, torso)
    ref = fit_frame(fm, tg, TOTAL_137.names, None, torso, fast=False)
    assert fm.rigid_root and fast.iterations == ref.iterations
    np.testing.assert_allclose(fast.params, ref.params, atol=1e-9)
    np.testing.assert_allclose(fast.costs, ref.costs, rtol=1e-9, atol=1e-12)
    phase = FitPhase(settings=LMSettings(max_iterations=10))
    fast2 = fit_frame(fm, tg, TOTAL_137.names, fast.params, phase)
    ref2 = fit_frame(fm, tg, TOTAL_137.names, fast.params, phase, fast=False)
    np.testing.assert_allclose(fast2.params, ref2.params, atol=1e-7)
    np.testing.assert_allclose(fast2.costs, ref2.costs, rtol=1e-7, atol=1e-9)


def test_phases_are_built_from_the_stage_configs(fm):
    from totalcapture.schemas.config import FitIcpConfig, FitKeypointsConfig, FitTorsoConfig

    icp_config = FitIcpConfig(max_distance=0.03, max_normal_angle_deg=30.0, max_iterations=7)
    icp = FitPhase.icp(icp_config)
    assert icp.weights is icp_config.weights and icp.irls_rounds == 1 and icp.settings.max_iterations == 7
    assert (icp.icp_max_distance, icp.icp_max_normal_angle_deg) == (0.03, 30.0)
    torso = FitPhase.torso(FitTorsoConfig())
    assert torso.torso_only and torso.free_blocks == ("translation", "global_rotation") and torso.irls_rounds == 1
    kp = FitPhase.keypoints(FitKeypointsConfig(robust_rounds=3, ftol=1e-3))
    assert kp.irls_rounds == 3 and kp.settings.ftol == 1e-3 and kp.free_blocks is None and not kp.torso_only
    with pytest.raises(TypeError, match="phase: expected FitPhase, got FitWeightsConfig"):
        fit_frame(fm, np.zeros((len(TOTAL_137), 4)), TOTAL_137.names, None, FitWeightsConfig())


def _vertex_problem(fm, rng, x_target):
    from totalcapture.tasks.capture.fitting import VertexTargets

    model = fm.model
    ids = np.linspace(0, model.num_verts_out - 1, 150).round().astype(np.int64)
    target_verts = lbs.forward(model, x_target).verts[ids]
    cand = np.stack([target_verts + rng.normal(0, 0.002, target_verts.shape) for _ in range(3)])
    conf = rng.uniform(0.3, 1.0, (3, ids.size))
    cand[1, ::7] = np.nan  # missing candidates
    conf[2, ::5] = 0.0
    return VertexTargets(VertexTargets.plan_for(model, ids), ids, cand, conf, sigma=0.01, robust_scale=0.03)


def test_vertex_term_jacobian_and_normal_equations(fm):
    """The vertex-target term (several candidates per vertex sharing one Jacobian): analytic vs central differences,
    and its compact normal equations equal the stacked dense Jacobian's."""
    rng = np.random.default_rng(5)
    model = fm.model
    x = _random_params(model, rng, 0.5)
    vt = _vertex_problem(fm, rng, _random_params(model, rng, 0.5))
    ok = np.isfinite(vt.targets).all(axis=2) & (vt.confidence > 0)
    prob = _Problem(fm, FitWeightsConfig(), np.zeros((model.num_keypoints, 3)), np.zeros(model.num_keypoints))
    prob.vertex_ids, prob.vertex_plan = vt.vertex_ids, vt.plan
    prob.vertex_targets = np.where(ok[:, :, None], vt.targets, 0.0)
    prob.vertex_scale = np.where(ok, np.sqrt(vt.confidence) / vt.sigma, 0.0)
    r, jac = prob.residuals(x, True)
    assert r.size >= 3 * 3 * 150
    for c in rng.choice(model.num_params, 30, replace=False):
        e = np.zeros_like(x)
        e[c] = 1e-6
        fd = (prob.residuals(x + e, False)[0] - prob.residuals(x - e, False)[0]) / 2e-6
        assert np.abs(jac[:, c] - fd).max() / max(np.abs(fd).max(), 1.0) < 1e-5, f"param {c}"
    r2, ne = prob.normal_equations(x, True)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(ne.jtj, jac.T @ jac, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(ne.jtr, jac.T @ r, rtol=1e-9, atol=1e-6)


def test_vertex_targets_pull_the_fit_and_fixed_blocks_stay(fm):
    """Vertex targets alone (no keypoints) bring a perturbed pose back onto the target mesh; blocks held fixed by
    the phase keep their start values exactly."""
    from totalcapture.tasks.capture.fitting import IDENTITY_BLOCKS

    rng = np.random.default_rng(6)
    model = fm.model
    x_true = _random_params(model, rng, 0.5, identity=0.0)
    vt = _vertex_problem(fm, rng, x_true)
    x0 = x_true.copy()
    ps = model.param_slices
    x0[ps["body_pose"]] += rng.normal(0, 0.05, x0[ps["body_pose"]].size)
    x0[ps["translation"]] += [0.03, -0.02, 0.01]
    x0[ps["body_identity"]] = 0.3
    no_keypoints = np.full((len(TOTAL_137), 4), np.nan)
    phase = FitPhase(settings=LMSettings(max_iterations=30)).with_fixed(IDENTITY_BLOCKS)
    res = fit_frame(fm, no_keypoints, TOTAL_137.names, x0, phase, vertex_targets=vt)
    for b in IDENTITY_BLOCKS:
        np.testing.assert_array_equal(res.params[ps[b]], x0[ps[b]])
    before = np.linalg.norm(
        lbs.forward(model, x0).verts[vt.vertex_ids] - lbs.forward(model, x_true).verts[vt.vertex_ids], axis=1
    )
    after = np.linalg.norm(res.verts[vt.vertex_ids] - lbs.forward(model, x_true).verts[vt.vertex_ids], axis=1)
    assert after.mean() < 0.4 * before.mean()
    assert res.costs[4] > 0 and res.costs[0] == 0  # the vertex term is reported; no keypoint term


def test_face_contour_sigma_weights_only_the_jaw_line(fm):
    """`sigma_face_contour` replaces `sigma_face` on the 17 jaw-line keypoints only."""
    from totalcapture.schemas.keypoints import FACE_CONTOUR_NAMES
    from totalcapture.tasks.capture.fitting import _keypoint_scale

    names = np.asarray([str(n) for n in fm.model.keypoint_names])
    assert fm.keypoint_contour.sum() == 17 and set(names[fm.keypoint_contour]) == set(FACE_CONTOUR_NAMES)
    targets, conf = np.zeros((len(names), 3)), np.full(len(names), 0.81)
    base = _keypoint_scale(fm, targets, conf, FitWeightsConfig())
    loose = _keypoint_scale(fm, targets, conf, FitWeightsConfig(sigma_face_contour=0.03))
    np.testing.assert_allclose(loose[fm.keypoint_contour], 0.9 / 0.03)
    np.testing.assert_array_equal(loose[~fm.keypoint_contour], base[~fm.keypoint_contour])
    np.testing.assert_allclose(base[fm.keypoint_contour], 0.9 / 0.006)


def test_a_loose_face_contour_keeps_a_biased_jaw_line_from_pulling_the_face(fm):
    """Jaw-line targets 15 mm off the jaw (as a triangulated silhouette contour is): with the contour's sigma
    loosened the rest of the face lands closer to the truth than with the face's own sigma."""
    rng = np.random.default_rng(3)
    x_true = _random_params(fm.model, rng, identity=0.0)
    tg, out = _targets(fm, x_true, rng, 0.001)
    rows = fm.keypoint_target_index[fm.keypoint_contour]
    face = out.keypoints[fm.keypoint_group == 2]
    centre = face.mean(axis=0)
    outward = tg[rows, :3] - centre
    tg[rows, :3] += 0.015 * outward / np.linalg.norm(outward, axis=1, keepdims=True)
    inner = (fm.keypoint_group == 2) & ~fm.keypoint_contour
    errors = []
    for sigma in (0.006, 0.06):
        phase = FitPhase(settings=LMSettings(max_iterations=30), weights=FitWeightsConfig(sigma_face_contour=sigma))
        fit = fit_frame(fm, tg, TOTAL_137.names, x_true, phase)
        errors.append(np.linalg.norm(fit.keypoints[inner] - out.keypoints[inner], axis=1).mean() * 1000)
    assert errors[1] < 0.7 * errors[0], errors


@pytest.mark.parametrize("fixed_identity", [False, True])
def test_structured_normal_equations_equal_the_term_by_term_ones(fm, fixed_identity):
    """J^T J and J^T r summed per group of rows sharing their columns (`structured`), on the kept columns only, equal
    the term-by-term assembly (keypoints, asymmetric ICP, vertex targets with several candidates, seam, prior) to
    round-off on the block the solver reads; the residuals are the same bits."""
    from totalcapture.tasks.capture.fitting import IDENTITY_BLOCKS

    rng = np.random.default_rng(9)
    model = fm.model
    x = _random_params(model, rng, 0.5)
    tg, out = _targets(fm, _random_params(model, rng, 0.5), rng, 0.0)
    vt = _vertex_problem(fm, rng, _random_params(model, rng, 0.5))
    ok = np.isfinite(vt.targets).all(axis=2) & (vt.confidence > 0)
    verts = out.verts[fm.icp_vertices]
    keep = np.ones(model.num_params, bool)
    if fixed_identity:
        for b in IDENTITY_BLOCKS:
            keep[model.param_slices[b]] = False
    scale = np.where(rng.random(model.num_keypoints) < 0.8, 35.0, 0.0)  # some keypoints unused
    icp_rows = np.arange(0, verts.shape[0], 2)
    icp_points = verts[icp_rows] + rng.normal(0, 0.01, (icp_rows.size, 3))
    nrm = rng.normal(size=(icp_rows.size, 3))
    problems = []
    for structured in (False, True):
        prob = _Problem(
            fm,
            FitWeightsConfig(icp_inside_weight=0.3),
            np.nan_to_num(tg[fm.keypoint_target_index, :3]),
            scale,
            structured=structured,
            keep=keep if fixed_identity else None,
        )
        prob.icp_rows, prob.icp_points = icp_rows, icp_points
        prob.icp_normals = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        prob.vertex_ids, prob.vertex_plan = vt.vertex_ids, vt.plan
        prob.vertex_targets = np.where(ok[:, :, None], vt.targets, 0.0)
        prob.vertex_scale = np.where(ok, np.sqrt(vt.confidence) / vt.sigma, 0.0)
        problems.append(prob)
    (r_ref, ne_ref), (r, ne) = (p.normal_equations(x, True) for p in problems)
    np.testing.assert_array_equal(r, r_ref)
    block = np.ix_(keep, keep)
    scale_jtj = np.abs(ne_ref.jtj).max()
    np.testing.assert_allclose(ne.jtj[block], ne_ref.jtj[block], rtol=1e-12, atol=1e-12 * scale_jtj)
    np.testing.assert_allclose(ne.jtr[keep], ne_ref.jtr[keep], rtol=1e-12, atol=1e-12 * np.abs(ne_ref.jtr).max())
    np.testing.assert_array_equal(ne.jtj, ne.jtj.T)  # exactly symmetric: each block is B^T B
    np.testing.assert_array_equal(problems[1].normal_equations(x, False)[0], r)


def test_fit_frame_with_structured_normal_equations_reaches_the_reference_iterates(fm):
    """An ICP phase with vertex targets under a held identity: the structured assembly (fit_frame's default) and
    the stacked dense Jacobian reach the same solution in the same number of iterations."""
    from totalcapture.tasks.capture.fitting import IDENTITY_BLOCKS

    rng = np.random.default_rng(12)
    model = fm.model
    x_true = _random_params(model, rng, 0.5)
    tg, out = _targets(fm, x_true, rng, 0.002)
    vt = _vertex_problem(fm, rng, x_true)
    cloud = (out.verts[fm.icp_vertices] + 0.003, lbs_normals(out.verts, model.faces)[fm.icp_vertices])
    x0 = x_true.copy()
    x0[model.param_slices["body_pose"]] += rng.normal(0, 0.03, 72)
    phase = FitPhase(settings=LMSettings(max_iterations=8)).with_fixed(IDENTITY_BLOCKS)
    fast = fit_frame(fm, tg, TOTAL_137.names, x0, phase, cloud=cloud, vertex_targets=vt)
    ref = fit_frame(fm, tg, TOTAL_137.names, x0, phase, cloud=cloud, vertex_targets=vt, fast=False)
    assert fast.iterations == ref.iterations and fast.icp_matches == ref.icp_matches > 0
    np.testing.assert_allclose(fast.params, ref.params, atol=1e-9)
    np.testing.assert_allclose(fast.costs, ref.costs, rtol=1e-9, atol=1e-12)


def lbs_normals(verts, faces):
    from totalcapture.tasks.geometry.mesh import vertex_normals

    return vertex_normals(verts, faces)
