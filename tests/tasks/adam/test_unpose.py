"""Unposing by inverse LBS (tasks.adam.unpose): forward then unpose returns the rest mesh on the bundled models."""

from __future__ import annotations

import numpy as np
import pytest
from jacobian_checks import random_params
from totalcapture.pipeline.io.models import body_only_model, default_frankenstein
from totalcapture.tasks.adam.unpose import pose_surface, unpose_surface, vertex_transforms
from totalcapture.tasks.models.lbs import forward


@pytest.fixture(scope="module")
def frankenstein():
    return default_frankenstein().model


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_then_unpose_is_the_rest_mesh_plus_the_rest_displacement(frankenstein, seed):
    model = frankenstein
    rng = np.random.default_rng(seed)
    params = random_params(model, rng, scale=0.5)
    out = forward(model, params)
    tr = vertex_transforms(model, out)
    rest_out = model.blend @ out.verts_rest
    # the vertex maps reproduce lbs.forward's posed mesh (computed independently there)
    np.testing.assert_allclose(pose_surface(tr, tr.verts_rest), out.verts, rtol=0, atol=1e-9)
    np.testing.assert_allclose(unpose_surface(tr, out.verts), rest_out, rtol=0, atol=1e-9)
    # a rest-space displacement, posed by the model's own skinning (template moved on the internal vertices
    # that output rows copy), comes back unchanged
    copy_rows = np.diff(model.blend.indptr) == 1
    delta_internal = rng.normal(0, 0.02, size=(model.num_verts, 3))
    moved = model.with_changes(verts_template=model.verts_template + delta_internal)
    posed = forward(moved, params).verts
    unposed = unpose_surface(tr, posed)
    expect = model.blend @ (out.verts_rest + delta_internal)
    np.testing.assert_allclose(unposed[copy_rows], expect[copy_rows], rtol=0, atol=1e-9)
    # a seam-ring row blends internal vertices skinned to different joints, so an internal displacement there is
    # no single-point LBS; its exactness is the Delta = 0 round trip above. Those rows are few.
    assert copy_rows.mean() > 0.95


@pytest.mark.parametrize("seed", [3, 4])
def test_round_trip_on_an_ordinary_lbs_model(seed):
    model = body_only_model()
    rng = np.random.default_rng(seed)
    params = random_params(model, rng, scale=0.5)
    out = forward(model, params)
    tr = vertex_transforms(model, out)
    delta = rng.normal(0, 0.03, size=(model.num_verts, 3))
    posed = forward(model.with_changes(verts_template=model.verts_template + delta), params).verts
    np.testing.assert_allclose(unpose_surface(tr, posed), out.verts_rest + delta, rtol=0, atol=1e-9)
    # and the posed-space view of it: posed = model + linear @ delta
    np.testing.assert_allclose(posed, out.verts + (tr.linear @ delta[:, :, None])[:, :, 0], rtol=0, atol=1e-9)


def test_bad_input(frankenstein):
    out = forward(frankenstein, frankenstein.default_params())
    tr = vertex_transforms(frankenstein, out)
    with pytest.raises(ValueError, match=r"verts_posed: shape \(10, 3\), expected \(12209, 3\)"):
        unpose_surface(tr, np.zeros((10, 3)))
    other = body_only_model()
    with pytest.raises(ValueError, match=r"the LbsOutput is not of model"):
        vertex_transforms(other, out)
