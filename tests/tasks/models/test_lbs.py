"""LBS forward and analytic Jacobians vs central finite differences, on the procedural part models."""

import numpy as np
import pytest
import scipy.sparse as sp
from jacobian_checks import assert_jacobian_blocks, finite_difference, random_params
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.synthetic import make_body, make_face, make_hand

MODELS = {
    "body": lambda: make_body(),
    "hand_left": lambda: make_hand("left"),
    "hand_right": lambda: make_hand("right"),
    "face": lambda: make_face(),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_keypoint_and_vertex_jacobians_match_finite_differences(name):
    model = MODELS[name]()
    rng = np.random.default_rng(3)
    p = random_params(model, rng)
    out = lbs.forward(model, p)
    fd_kp = finite_difference(lambda q: lbs.forward(model, q).keypoints, p)
    fd_v = finite_difference(lambda q: lbs.forward(model, q).verts, p)
    assert_jacobian_blocks(model, lbs.keypoint_jacobian(model, out), fd_kp, f"{name} keypoints")
    dense_v = lbs.vertex_jacobian(model, out, sparse=False)
    assert_jacobian_blocks(model, dense_v, fd_v, f"{name} vertices (dense)")
    sparse_v = lbs.vertex_jacobian(model, out, sparse=True)
    assert sparse_v.shape == (3 * model.num_verts_out, model.num_params)
    np.testing.assert_allclose(sparse_v.toarray().reshape(dense_v.shape), dense_v, atol=1e-14)


def test_signed_map_of_vertices_and_joints_in_internal_space():
    model = make_hand("left")
    rng = np.random.default_rng(4)
    n = model.num_verts + model.num_joints
    a = sp.random_array((6, n), density=0.05, rng=rng, format="csr") - sp.random_array(
        (6, n), density=0.05, rng=rng, format="csr"
    )
    p = random_params(model, rng)

    def apply(q):
        o = lbs.forward(model, q)
        return a @ np.concatenate([o.verts, o.joints])

    jac = lbs.linear_map_jacobian(model, lbs.forward(model, p), a, space="internal")
    assert_jacobian_blocks(model, jac, finite_difference(apply, p), "signed map")


def test_tiny_angles_and_rest_pose():
    model = make_body()
    p = model.default_params()
    out = lbs.forward(model, p)
    np.testing.assert_allclose(out.verts, model.verts_template, atol=1e-14)
    np.testing.assert_allclose(out.joints, model.joints_template, atol=1e-14)
    p2 = p.copy()
    p2[model.param_slices["body_pose"]] = 1e-9
    fd = finite_difference(lambda q: lbs.forward(model, q).keypoints, p2, h=1e-7)
    jac = lbs.keypoint_jacobian(model, lbs.forward(model, p2))
    sl = model.param_slices["body_pose"]
    assert np.abs(jac[..., sl] - fd[..., sl]).max() < 1e-6


def test_joint_keypoints_are_joint_centres_and_translation_moves_everything():
    model = make_body()
    rng = np.random.default_rng(5)
    p = random_params(model, rng)
    out = lbs.forward(model, p)
    n_j = model.num_joints
    np.testing.assert_allclose(out.keypoints[:n_j], out.joints, atol=1e-14)
    np.testing.assert_allclose(out.joint_transforms[:, :3, 3], out.joints)
    p2 = p.copy()
    p2[model.param_slices["translation"]] += [1.0, 2.0, 3.0]
    np.testing.assert_allclose(
        lbs.forward(model, p2).verts - out.verts, np.broadcast_to([1.0, 2.0, 3.0], out.verts.shape)
    )


def test_pack_unpack_round_trip():
    model = make_hand("right")
    rng = np.random.default_rng(6)
    p = random_params(model, rng)
    blocks = model.unpack_params(p)
    assert blocks["hand_right_pose"].shape == (15, 3)
    np.testing.assert_array_equal(model.pack_params(**blocks), p)
    with pytest.raises(ValueError, match="block 'hand_right_pose' has 3 values, expected 45"):
        model.pack_params(hand_right_pose=np.zeros(3))
    with pytest.raises(ValueError, match="unknown block 'jaw'"):
        model.pack_params(jaw=np.zeros(3))
    with pytest.raises(ValueError, match=r"params: shape \(3,\), expected \(96,\)"):
        model.unpack_params(np.zeros(3))


def test_nonpositive_bone_scale_is_rejected():
    model = make_hand("left")
    p = model.default_params()
    p[model.param_slices["hand_left_scale"].start] = 0.0
    with pytest.raises(ValueError, match="bone scale 0, expected scales > 0"):
        lbs.forward(model, p)


def _fields(model):
    import dataclasses

    return {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda f: f.update(parents=np.r_[-1, 2, f["parents"][2:]]),
            r"parents\[1\] = 2, expected 0 <= parents\[j\] < 1",
        ),
        (lambda f: f.update(shapedirs=f["shapedirs"][:-1]), r"shapedirs: shape \(543, 3, 4\), expected \(544, 3, Ks\)"),
        (lambda f: f.update(skinning_weights=f["skinning_weights"] * 2.0), "skinning_weights: row 0 sums to 2"),
        (lambda f: f.update(faces=f["faces"] + 10_000), r"faces: indices in \[.*\], expected in \[0, 544\)"),
        (lambda f: f.update(rotation_kind=np.full(19, 1)), "joint 0 .* has kind 1 and block 0"),
        (lambda f: f.update(joint_names=np.array(["a"] * 19)), "joint_names: names must be unique"),
    ],
)
def test_body_model_validation_errors(change, message):
    f = _fields(make_body())
    change(f)
    with pytest.raises(ValueError, match=message):
        BodyModel(**f)


def test_point_groups_cover_the_sparse_jacobian_and_columns_skip_blocks():
    """`point_groups` place every structural entry of a sparse map Jacobian exactly once (restricted to the kept
    columns), the rest of a group's block pointing at the appended zero, as `point_group` does for any rows and
    columns; `columns` leaves the identity blocks with no kept column at zero and every other entry the same bits."""
    from totalcapture.pipeline.io.models import get_model

    model, _ = get_model("frankenstein")
    rng = np.random.default_rng(4)
    x = model.default_params()
    x[model.param_slices["body_pose"]] = rng.normal(0, 0.2, 72)
    ident = model.param_slices["body_identity"]
    x[ident] = rng.normal(0, 1, ident.stop - ident.start)
    out = lbs.forward(model, x)
    ids = np.linspace(0, model.num_verts_out - 1, 400).round().astype(np.int64)
    a = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, model.num_verts_out))
    plan = lbs.make_map_plan(model, a, "output")
    jac = lbs.map_jacobian(model, out, plan, sparse=True)
    keep = np.ones(model.num_params, bool)
    keep[model.param_slices["body_identity"].start : model.param_slices["face_identity"].stop] = False
    for k in (None, keep):
        groups = lbs.point_groups(model, plan, k)
        assert lbs.point_groups(model, plan, k) is groups  # cached in the plan
        kk = np.ones(model.num_params, bool) if k is None else k
        pos = np.concatenate([g.pos.ravel() for g in groups])
        real = pos[pos < jac.data.size]
        expected = np.flatnonzero(kk[jac.indices])
        assert np.array_equal(np.sort(real), expected)  # each kept entry once
        dense = jac.toarray()
        data = np.append(jac.data, 0.0)
        for g in groups:
            rows = 3 * g.points[:, None] + np.arange(3)
            np.testing.assert_array_equal(data[g.pos], dense[rows[:, :, None], g.cols])
            assert kk[g.cols].all()
        assert sorted(np.concatenate([g.points for g in groups]).tolist()) == list(range(ids.size))
    coarse = lbs.point_group(model, plan, np.arange(0, ids.size, 7), np.arange(model.num_params))  # all columns
    rows = 3 * coarse.points[:, None] + np.arange(3)
    np.testing.assert_array_equal(np.append(jac.data, 0.0)[coarse.pos], jac.toarray()[rows])
    skipped = lbs.map_jacobian(model, out, plan, sparse=True, columns=keep)
    held = ~keep[jac.indices]
    assert held.any() and (skipped.data[held] == 0).all()
    np.testing.assert_array_equal(skipped.data[~held], jac.data[~held])
    with pytest.raises(ValueError, match="needs `sparse=True`"):
        lbs.map_jacobian(model, out, plan, columns=keep)
