"""Frankenstein builder: blend matrix, seams, grafted skeleton, Γ, part consistency, Jacobians of every block."""

import numpy as np
import pytest
import scipy.sparse as sp
from jacobian_checks import assert_jacobian_blocks, finite_difference, random_params
from totalcapture.tasks.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.frankenstein import (
    PartSpec,
    align_model,
    body_only_baseline,
    build_frankenstein,
    fit_similarity,
    frankenstein_gamma,
    seam_gap,
)
from totalcapture.tasks.models.synthetic import body_region_masks, make_body, make_face, make_hand


@pytest.fixture(scope="module")
def parts():
    masks = body_region_masks()
    return {
        "body": make_body(),
        "face": make_face(),
        "hand_left": make_hand("left"),
        "hand_right": make_hand("right"),
        "masks": masks,
    }


def build(parts, **kw):
    m = parts["masks"]
    return build_frankenstein(
        parts["body"],
        PartSpec(parts["face"], m["face"], "head"),
        PartSpec(parts["hand_left"], m["hand_left"], "left_wrist"),
        PartSpec(parts["hand_right"], m["hand_right"], "right_wrist"),
        **kw,
    )


@pytest.fixture(scope="module")
def fm(parts):
    return build(parts)


def test_blend_matrix_rows_sum_to_one_and_mostly_copy(fm):
    c = fm.model.blend
    np.testing.assert_allclose(c.sum(axis=1), 1.0, atol=1e-12)
    single = np.diff(c.indptr) == 1
    assert single.mean() > 0.9
    assert np.all(c.data[np.repeat(single, np.diff(c.indptr))] == 1.0)
    seam_rows = fm.internal_to_output[fm.seam_vertex]
    assert not single[seam_rows[fm.seam_ring == 1]].any()  # ring 1 interpolates
    assert set(np.unique(fm.seam_ring)) == {0, 1}


def test_seam_gap_at_mean_identity_and_rest_pose(fm):
    out = lbs.forward(fm.model, fm.model.default_params())
    gap = seam_gap(fm, out.verts)
    assert gap.size == 3 * 8 and gap.max() <= 2e-3


def test_skeleton_grafts_parts_in_place_of_body_branches(fm):
    m = fm.model
    names = list(m.joint_names)
    assert "left_hand" not in names and "right_hand" not in names  # body hand joints removed
    assert m.parents[names.index("hand_left/wrist")] == names.index("left_wrist")
    assert m.parents[names.index("face/head")] == names.index("head")
    assert m.block_sizes["hand_left_pose"] == 45 and m.block_sizes["hand_right_scale"] == 45
    assert m.block_sizes["face_expression"] == 4 and m.block_sizes["face_identity"] == 5
    assert fm.icp_mask.sum() + fm.hand_mask.sum() + fm.face_mask.sum() == m.num_verts_out


def _body_part_params(fm, body, p):
    """The body part's parameters matching Frankenstein parameters `p` (removed joints at rest)."""
    m = fm.model
    q = body.default_params()
    for name in ("translation", "global_rotation", "body_identity"):
        q[body.param_slices[name]] = p[m.param_slices[name]]
    bp = q[body.param_slices["body_pose"]].reshape(-1, 3)
    for n, j in enumerate(body.block_joints("body_pose")):
        k = fm.body_joint_map[j]
        if k >= 0:
            bp[n] = p[m.joint_param_columns[k, :3]]
    q[body.param_slices["body_pose"]] = bp.ravel()
    return q


def test_posed_vertices_match_body_and_hand_parts(fm, parts):
    m = fm.model
    rng = np.random.default_rng(7)
    p = random_params(m, rng, 0.3)
    out = lbs.forward(m, p)
    body = parts["body"]
    # body region: equal to the body part posed with the same parameters
    body_out = lbs.forward(body, _body_part_params(fm, body, p))
    kept = ~np.any([parts["masks"][k] for k in ("face", "hand_left", "hand_right")], axis=0)
    np.testing.assert_allclose(out.verts[fm.internal_to_output[np.nonzero(kept)[0]]], body_out.verts[kept], atol=1e-12)
    # hands (outside the seam rings): the hand part driven by the body wrist transform and Γ
    for side in ("left", "right"):
        hand = parts[f"hand_{side}"]
        i = fm.part_names.index(f"hand_{side}")
        root = fm.part_joint_start[i]
        wrist = m.parents[root]
        q = hand.default_params()
        q[hand.param_slices[f"hand_{side}_pose"]] = p[m.param_slices[f"hand_{side}_pose"]]
        q[hand.param_slices[f"hand_{side}_scale"]] = p[m.param_slices[f"hand_{side}_scale"]]
        q[hand.param_slices["global_rotation"]] = rotmat_to_rotvec(out.world_linear[wrist])
        q[hand.param_slices["translation"]] = out.joints[root] - hand.joints_template[0]
        hand_out = lbs.forward(hand, q)
        inside = np.ones(hand.num_verts, dtype=bool)
        inside[fm.seam_vertex[fm.seam_part == (2 if side == "left" else 3)] - fm.part_vertex_start[i]] = False
        rows = fm.internal_to_output[fm.part_vertex_start[i] + np.nonzero(inside)[0]]
        np.testing.assert_allclose(out.verts[rows], hand_out.verts[inside], atol=1e-12)


def test_gamma_follows_the_attach_joints_when_body_shape_changes(fm):
    m = fm.model
    phi = np.array([1.5, -1.0, 0.7, 0.3])
    p = m.pack_params(body_identity=phi)
    out = lbs.forward(m, p)
    rest = lbs.forward(m, m.default_params())
    gamma = frankenstein_gamma(fm, phi)
    for i in range(1, len(fm.part_names)):
        root, attach = fm.part_joint_start[i], fm.attach_joint[i]
        shift = out.joints[attach] - rest.joints[attach]
        assert np.linalg.norm(shift) > 1e-3
        np.testing.assert_allclose(out.joints[root] - rest.joints[root], shift, atol=1e-12)
        np.testing.assert_allclose(gamma[i, :3, 3], shift, atol=1e-12)


def test_frankenstein_jacobians_every_block(fm):
    m = fm.model
    rng = np.random.default_rng(8)
    p = random_params(m, rng, 0.3)
    out = lbs.forward(m, p)
    fd = finite_difference(lambda q: lbs.forward(m, q).keypoints, p)
    assert_jacobian_blocks(m, lbs.keypoint_jacobian(m, out), fd, "frankenstein keypoints")
    ids = rng.choice(m.num_verts_out, 300, replace=False)
    fdv = finite_difference(lambda q: lbs.forward(m, q).verts[ids], p)
    jv = lbs.vertex_jacobian(m, out, ids, sparse=True).toarray().reshape(ids.size, 3, -1)
    assert_jacobian_blocks(m, jv, fdv, "frankenstein vertices")
    seam = fm.seam_map()

    def seam_res(q):
        o = lbs.forward(m, q)
        return seam @ np.concatenate([_internal_posed(m, q), o.joints])

    fds = finite_difference(seam_res, p)
    assert_jacobian_blocks(m, lbs.linear_map_jacobian(m, out, seam, space="internal"), fds, "seam map")


def _internal_posed(model, q):
    """Posed internal vertices: the same model without the blend matrix C."""
    plain = model.with_changes(
        blend=None,
        vertex_part=np.zeros(model.num_verts),
        keypoint_regressor=sp.csr_array((0, model.num_verts + model.num_joints)),
        keypoint_names=np.zeros(0, str),
    )
    return lbs.forward(plain, q).verts


def test_body_only_baseline(parts):
    body = parts["body"]
    base = body_only_baseline(body)
    assert base.block_sizes["body_pose"] == 3 * (body.num_joints - 3)  # root, left_hand, right_hand excluded
    assert base.num_expression == 0
    rng = np.random.default_rng(9)
    p = random_params(base, rng)
    fd = finite_difference(lambda q: lbs.forward(base, q).keypoints, p)
    assert_jacobian_blocks(base, lbs.keypoint_jacobian(base, lbs.forward(base, p)), fd, "body only")


def test_fit_similarity_recovers_a_random_similarity():
    rng = np.random.default_rng(10)
    src = rng.normal(size=(20, 3))
    sim = np.eye(4)
    sim[:3, :3] = 1.3 * rotvec_to_rotmat(rng.normal(size=3))
    sim[:3, 3] = rng.normal(size=3)
    dst = src @ sim[:3, :3].T + sim[:3, 3]
    np.testing.assert_allclose(fit_similarity(src, dst), sim, atol=1e-12)
    with pytest.raises(ValueError, match="collinear"):
        fit_similarity(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.zeros((5, 3)))


def test_foreign_frame_part_with_fitted_alignment_matches_aligned_part(parts, fm):
    rng = np.random.default_rng(11)
    sim = np.eye(4)
    sim[:3, :3] = 0.9 * rotvec_to_rotmat(rng.normal(size=3))
    sim[:3, 3] = rng.normal(size=3)
    foreign = align_model(parts["hand_left"], sim)  # the hand as delivered in another frame
    alignment = fit_similarity(foreign.joints_template, parts["hand_left"].joints_template)
    m = parts["masks"]
    fm2 = build_frankenstein(
        parts["body"],
        PartSpec(parts["face"], m["face"], "head"),
        PartSpec(foreign, m["hand_left"], "left_wrist", alignment),
        PartSpec(parts["hand_right"], m["hand_right"], "right_wrist"),
    )
    p = random_params(fm.model, rng, 0.2)
    np.testing.assert_allclose(lbs.forward(fm2.model, p).verts, lbs.forward(fm.model, p).verts, atol=1e-9)


def test_builder_errors_name_the_input(parts):
    m = parts["masks"]
    with pytest.raises(ValueError, match=r"face.replaces: shape \(3,\), expected \(544,\)"):
        build_frankenstein(parts["body"], PartSpec(parts["face"], np.zeros(3, bool), "head"))
    with pytest.raises(ValueError, match="joint name 'skull' not in model"):
        build_frankenstein(parts["body"], PartSpec(parts["face"], m["face"], "skull"))
    with pytest.raises(ValueError, match="seam_body_weights"):
        build_frankenstein(parts["body"], seam_body_weights=(2.0, 0.5))
