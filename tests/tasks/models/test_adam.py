"""The Adam model (paper §5): stitched one-piece mesh, joints and shape from a build, learned keypoints, Jacobians."""

import numpy as np
import pytest
import scipy.sparse as sp
from adam_toys import synthetic_frankenstein
from jacobian_checks import assert_jacobian_blocks, finite_difference, random_params
from totalcapture.tasks.adam.shape_space import fit_shape_space
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.adam import build_adam, seam_loops_of, stitch_loops
from totalcapture.tasks.models.body_model import PART_BODY
from totalcapture.tasks.models.frankenstein import boundary_loops


def _edge_counts(faces):
    """(undirected edge -> faces using it, directed half-edges used more than once)."""
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und, counts = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    _, dcounts = np.unique(he, axis=0, return_counts=True)
    return dict(zip(map(tuple, und.tolist()), counts.tolist())), int((dcounts > 1).sum())


def _tube(n_around, z0, z1, rings, phase, flip=False):
    """An open tube (rings x n_around vertices) along z, counter-clockwise seen from outside (or reversed)."""
    t = phase + 2 * np.pi * np.arange(n_around) / n_around
    z = np.linspace(z0, z1, rings)
    verts = np.stack(
        [
            np.repeat(np.cos(t)[None], rings, 0),
            np.repeat(np.sin(t)[None], rings, 0),
            np.repeat(z[:, None], n_around, 1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    faces = []
    for r in range(rings - 1):
        for i in range(n_around):
            a, b = r * n_around + i, r * n_around + (i + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [(a, b, d), (a, d, c)]
    faces = np.asarray(faces)
    return verts, faces[:, ::-1] if flip else faces


@pytest.mark.parametrize(("n_a", "n_b", "phase"), [(12, 12, 0.0), (12, 7, 0.3), (5, 16, 2.0), (9, 9, np.pi / 9)])
def test_stitch_closes_the_gap_between_two_tubes(n_a, n_b, phase):
    va, fa = _tube(n_a, 0.0, 1.0, 3, 0.0)
    vb, fb = _tube(n_b, 1.05, 2.0, 3, phase)
    verts = np.concatenate([va, vb])
    faces = np.concatenate([fa, fb + len(va)])
    loops = boundary_loops(faces, len(verts))
    top = next(lp for lp in loops if np.allclose(verts[lp, 2], 1.0))
    bottom = next(lp for lp in loops if np.allclose(verts[lp, 2], 1.05))
    strip = stitch_loops(verts, faces, top, bottom)
    assert strip.shape == (n_a + n_b, 3)
    stitched = np.concatenate([faces, strip])
    counts, repeated = _edge_counts(stitched)
    assert repeated == 0  # one orientation throughout
    open_edges = {e for e, c in counts.items() if c == 1}
    ends = {tuple(sorted(e)) for lp in boundary_loops(stitched, len(verts)) for e in counts if set(e) <= set(lp)}
    assert len(boundary_loops(stitched, len(verts))) == 2 and open_edges == ends  # only the tube's two ends
    assert set(counts.values()) <= {1, 2}
    # the strip's normals point out of the tube, like its neighbours'
    a, b, c = (verts[strip[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    centre = (a + b + c) / 3
    radial = centre * np.array([1.0, 1.0, 0.0])
    assert np.all(np.einsum("ij,ij->i", n, radial) > 0)


def test_stitch_rejects_loops_it_cannot_zip():
    va, fa = _tube(8, 0.0, 1.0, 3, 0.0)
    loops = boundary_loops(fa, len(va))
    with pytest.raises(ValueError, match="boundary loop of 16 vertices splits into several cycles"):
        stitch_loops(va, fa, loops[0], np.concatenate(loops))
    vb, fb = _tube(8, 1.05, 2.0, 3, 0.0)
    verts = np.concatenate([va, vb + [3.0, 0.0, 0.0]])  # side by side: neither end winds around their common axis
    faces = np.concatenate([fa, fb + len(va)])
    loops = boundary_loops(faces, len(verts))
    with pytest.raises(ValueError, match="does not wind once around the seam's axis"):
        stitch_loops(verts, faces, loops[1], loops[2])


# --------------------------------------------------------------------------------------------- real model


@pytest.fixture(scope="module")
def franken():
    from totalcapture.pipeline.io.models import default_frankenstein

    return default_frankenstein()


def _population(model, n, rng, scale=1.0, columns=("body_identity",)):
    cols = np.concatenate([np.arange(model.param_slices[c].start, model.param_slices[c].stop) for c in columns])
    verts, joints, keypoints = [], [], []
    for _ in range(n):
        p = model.default_params()
        p[cols] = rng.standard_normal(cols.size) * scale
        out = lbs.forward(model, p)
        verts.append(out.verts.copy()), joints.append(out.joints.copy()), keypoints.append(out.keypoints.copy())
    return np.stack(verts), np.stack(joints), np.stack(keypoints)


@pytest.fixture(scope="module")
def adam_in_span(franken):
    """An Adam built from a population of the Frankenstein's own body shapes (K = its 10 body components)."""
    m = franken.model
    verts, _, _ = _population(m, 30, np.random.default_rng(0))
    space = fit_shape_space(verts, 10)
    adam = build_adam(
        m, seam_loops_of(franken), space.mean, space.components, space.stddev, space.explained_variance_ratio
    )
    return adam, space


def test_adam_mesh_is_one_closed_piece_stitched_at_every_seam(adam_in_span, franken):
    adam, _ = adam_in_span
    a = adam.model
    assert a.blend is None and a.name == "adam"
    counts, repeated = _edge_counts(a.faces)
    assert repeated == 0  # consistently oriented
    # every edge is shared by two faces except the parts' own holes (none on the main surface, after the stitches)
    open_edges = [e for e, c in counts.items() if c == 1]
    assert set(counts.values()) <= {1, 2}
    loops = boundary_loops(a.faces, a.num_verts)
    assert adam.open_loops == len(loops)
    part_holes = [
        lp
        for lp in boundary_loops(franken.model.faces, franken.model.num_verts_out)
        if np.all(franken.model.vertex_part[lp] != PART_BODY)
    ]
    for lp in loops:  # what stays open is a part's own small hole (not a seam), never the body's
        src = adam.source_vertex[lp]
        assert np.all(a.vertex_part[lp] != PART_BODY)
        assert any(set(src.tolist()) == set(h.tolist()) for h in part_holes)
    assert len(open_edges) == sum(len(lp) for lp in loops)
    # body, hands and the face's skin form one connected piece
    from scipy.sparse.csgraph import connected_components

    n = a.num_verts
    adj = sp.coo_array((np.ones(a.faces.size), (np.repeat(a.faces[:, 0], 3), a.faces.ravel())), shape=(n, n))
    _, label = connected_components(adj, directed=False)
    main = np.argmax(np.bincount(label))
    assert np.all(label[a.vertex_part == PART_BODY] == main)
    assert np.all(label[a.vertex_part == 2] == main) and np.all(label[a.vertex_part == 3] == main)
    assert [s[0] for s in a.metadata["seams"]] == [1, 2, 3]  # face, both hands


def test_adam_reproduces_shapes_of_its_span_with_regressed_joints(adam_in_span, franken):
    adam, space = adam_in_span
    a, m = adam.model, franken.model
    verts, joints, keypoints = _population(m, 4, np.random.default_rng(1), scale=0.5)
    coeffs = space.project(verts)
    for v, j, k, c in zip(verts, joints, keypoints, coeffs):
        out = lbs.forward(a, a.pack_params(body_identity=c))
        np.testing.assert_allclose(out.verts, v[adam.source_vertex], atol=1e-7)
        err = np.linalg.norm(out.joints - j, axis=1)
        print(
            f"joints: median {np.median(err) * 1000:.2f} mm, max {err.max() * 1000:.1f} mm "
            f"({a.joint_names[np.argmax(err)]})"
        )
        assert np.median(err) < 0.002 and err.max() < 0.04, err.max()  # knees, spine: ridge-regularised
        assert np.median(np.linalg.norm(out.keypoints - k, axis=1)) < 0.002
    # skinning and pose: a posed Adam follows the posed Frankenstein on the same joints
    rng = np.random.default_rng(2)
    p_m = random_params(m, rng, 0.2)
    p_m[m.param_slices["body_identity"]] = 0.0
    p_m[m.param_slices["face_identity"]] = 0.0
    c0 = space.project(lbs.forward(m, m.pack_params()).verts[None])[0]
    blocks = m.unpack_params(p_m)
    p_a = a.pack_params(
        **{k: v for k, v in blocks.items() if k not in ("body_identity", "face_identity")}, body_identity=c0
    )
    err = np.linalg.norm(lbs.forward(a, p_a).verts - lbs.forward(m, p_m).verts[adam.source_vertex], axis=1)
    assert np.median(err) < 0.002 and np.percentile(err, 99) < 0.01, (np.median(err), err.max())


def test_learned_targets_replace_the_keypoint_rows(franken):
    m = franken.model
    verts, _, _ = _population(m, 12, np.random.default_rng(3))
    space = fit_shape_space(verts, 6)
    index = -np.ones((m.num_keypoints, 4), np.int64)
    weight = np.zeros((m.num_keypoints, 4))
    learned = np.zeros(m.num_keypoints, bool)
    index[0, :2], weight[0, :2], learned[0] = (100, 200), (0.25, 0.75), True
    adam = build_adam(
        m, seam_loops_of(franken), space.mean, space.components, space.stddev, targets=(index, weight, learned)
    )
    a = adam.model
    new = {int(np.flatnonzero(adam.source_vertex == v)[0]) for v in (100, 200)}
    row = a.keypoint_regressor[[0]].tocoo()
    assert set(row.col.tolist()) == new and np.isclose(row.data.sum(), 1.0)
    assert a.metadata["keypoints_learned"] == 1
    out_a = lbs.forward(a, a.default_params())
    np.testing.assert_allclose(out_a.keypoints[0], 0.25 * space.mean[100] + 0.75 * space.mean[200], atol=1e-12)
    # rows that are not learned keep the Frankenstein's keypoint rows (on the same vertices and joints)
    base_rows = m.keypoint_regressor @ np.concatenate([space.mean, out_a.joints])
    np.testing.assert_allclose(out_a.keypoints[1:], base_rows[1:], atol=1e-9)


def test_adam_keypoint_jacobian_matches_finite_differences(adam_in_span):
    a = adam_in_span[0].model
    rng = np.random.default_rng(4)
    p = random_params(a, rng, 0.3)
    out = lbs.forward(a, p)
    fd = finite_difference(lambda q: lbs.forward(a, q).keypoints, p)
    assert_jacobian_blocks(a, lbs.keypoint_jacobian(a, out), fd, "adam keypoints")


# ---------------------------------------------------------------------------------------- synthetic parts


@pytest.fixture(scope="module")
def small_adam():
    fm = synthetic_frankenstein()
    m = fm.model
    verts, _, _ = _population(m, 16, np.random.default_rng(5), columns=("body_identity", "face_identity"))
    space = fit_shape_space(verts, 5)
    return build_adam(m, seam_loops_of(fm), space.mean, space.components, space.stddev, joint_samples=16)


def test_adam_jacobians_of_every_block_on_a_small_model(small_adam):
    a = small_adam.model
    assert a.num_expression > 0 and a.block_sizes["face_identity"] == 0 and a.num_body_identity == 5
    rng = np.random.default_rng(6)
    p = random_params(a, rng, 0.3)
    out = lbs.forward(a, p)
    fd = finite_difference(lambda q: lbs.forward(a, q).verts, p)
    jv = lbs.vertex_jacobian(a, out, sparse=True).toarray().reshape(a.num_verts, 3, -1)
    assert_jacobian_blocks(a, jv, fd, "small adam vertices")
    fdk = finite_difference(lambda q: lbs.forward(a, q).keypoints, p)
    assert_jacobian_blocks(a, lbs.keypoint_jacobian(a, out), fdk, "small adam keypoints")


def test_build_errors_name_the_input(franken):
    m = franken.model
    mean = np.zeros((m.num_verts_out, 3))
    with pytest.raises(ValueError, match=r"mean: shape \(5, 3\), expected \(12209, 3\)"):
        build_adam(m, {}, mean[:5], np.zeros((1, 5, 3)), np.ones(1))
    with pytest.raises(ValueError, match=r"components: shape \(2, 12209, 3\), expected \(1, 12209, 3\)"):
        build_adam(m, {}, mean, np.zeros((2, m.num_verts_out, 3)), np.ones(1))
    with pytest.raises(ValueError, match="stddev > 0"):
        build_adam(m, {}, mean, np.zeros((1, m.num_verts_out, 3)), np.zeros(1))
