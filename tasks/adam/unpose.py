"""Unposing (paper §5.3): warp a posed surface back to the rest pose by inverting the model's skinning.

Each output vertex o of a model posed by `tasks.models.lbs.forward` moves by an affine map
``posed_o = linear_o @ rest_o + offset_o``:

- internal vertex i: ``T_i = sum_j w_ij [GA_j | Gt_j - GA_j J_j] + [0 | t]`` (the LBS of the model docstring);
- output vertex o = ``sum_i C_oi (internal i)`` (``BodyModel.blend``, the identity for ordinary models):
  ``linear_o = sum_i C_oi GA-blend_i`` and ``offset_o = posed_o - linear_o rest_o`` with ``posed_o``, ``rest_o``
  the blended posed / rest internal vertices. For a row that copies one internal vertex (all but a
  Frankenstein's seam rings) this is exactly ``T_i``; on a seam row it is the affine map that takes the model's
  rest vertex to its posed vertex and moves a displacement by the blended linear part.

A displaced posed surface ``posed_o + delta_o`` (delta in world axes, e.g. the clothing offsets of
`tasks.adam.clothing`) unposes to ``rest_o + linear_o^-1 delta_o``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.lbs import LbsOutput


@dataclasses.dataclass(frozen=True)
class VertexTransforms:
    """Per output vertex affine skinning maps: ``posed = linear @ rest + offset``."""

    linear: np.ndarray
    """(vertex, 3, 3) float64."""
    offset: np.ndarray
    """(vertex, 3) float64, metres."""
    verts_rest: np.ndarray
    """(vertex, 3) float64, metres: the model's rest output vertices at the state's identity / expression."""


def vertex_transforms(model: BodyModel, out: LbsOutput) -> VertexTransforms:
    """The affine skinning map of every output vertex at the state `out` (see the module docstring).

    Args:
        model: the model `out` was computed with.
        out: `lbs.forward(model, params)`.
    """
    if out.verts_rest.shape != (model.num_verts, 3) or out.verts.shape != (model.num_verts_out, 3):
        raise ValueError(
            f"out: verts_rest {out.verts_rest.shape} / verts {out.verts.shape}, expected ({model.num_verts}, 3) / "
            f"({model.num_verts_out}, 3): the LbsOutput is not of model {model.name!r}"
        )
    ga, gt, jr = out.world_linear, out.world_origin, out.joints_rest  # (J, 3, 3), (J, 3), (J, 3)
    trans = out.params[model.param_slices["translation"]]
    tj = np.empty((model.num_joints, 12))  # joint skinning transform [GA_j | Gt_j - GA_j J_j], row-major
    tj[:, :9] = ga.reshape(-1, 9)
    tj[:, 9:] = gt - (ga @ jr[:, :, None])[:, :, 0]
    blended = model.skinning_weights @ tj  # (V, J) @ (J, 12) -> (V, 12)
    lin = blended[:, :9].reshape(-1, 3, 3)  # (V, 3, 3)
    rest = out.verts_rest  # (V, 3)
    posed = (lin @ rest[:, :, None])[:, :, 0] + blended[:, 9:] + trans  # (V, 3)
    if model.blend is not None:
        c = model.blend
        lin = (c @ lin.reshape(-1, 9)).reshape(-1, 3, 3)  # (V_out, 9)
        rest = c @ rest
        posed = c @ posed
    offset = posed - (lin @ rest[:, :, None])[:, :, 0]
    return VertexTransforms(linear=lin, offset=offset, verts_rest=np.asarray(rest))


def unpose_surface(transforms: VertexTransforms, verts_posed: np.ndarray) -> np.ndarray:
    """(vertex, 3) metres: the rest-pose surface whose skinning gives `verts_posed`.

    Args:
        transforms: from `vertex_transforms` at the fitted parameters.
        verts_posed: (vertex, 3) metres, world frame: the posed surface (e.g. posed model + normal offsets).
    """
    verts_posed = np.asarray(verts_posed, dtype=np.float64)
    n_out = transforms.offset.shape[0]
    if verts_posed.shape != (n_out, 3):
        raise ValueError(f"verts_posed: shape {verts_posed.shape}, expected ({n_out}, 3)")
    return np.linalg.solve(transforms.linear, (verts_posed - transforms.offset)[:, :, None])[:, :, 0]


def pose_surface(transforms: VertexTransforms, verts_rest: np.ndarray) -> np.ndarray:
    """(vertex, 3) metres: `verts_rest` (vertex, 3) posed by the vertex maps (the inverse of `unpose_surface`)."""
    verts_rest = np.asarray(verts_rest, dtype=np.float64)
    if verts_rest.shape != transforms.offset.shape:
        raise ValueError(f"verts_rest: shape {verts_rest.shape}, expected {transforms.offset.shape}")
    return (transforms.linear @ verts_rest[:, :, None])[:, :, 0] + transforms.offset
