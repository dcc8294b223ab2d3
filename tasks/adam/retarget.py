"""An assembled Adam with another build's detection targets (paper §5.1): the shape space, mesh and skeleton of one
build, the learned keypoint regressors of another.

A build's targets (`adam_targets`) are sparse regressors on the base model's output vertices (learned from its
Frankenstein fits and the triangulated detections), so they do not depend on the shape space: the targets learned
from one detector on a small population can go onto the shape space of a large one. The keypoints the targets do
not learn go back to the base model's hand-made keypoints, as in `tasks.models.adam.build_adam`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.models.adam import Adam, _remap_columns
from totalcapture.tasks.models.body_model import BodyModel


def adam_with_targets(
    adam: Adam,
    base: BodyModel,
    targets: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    metadata: dict | None = None,
) -> Adam:
    """`adam` with its keypoint regressor rebuilt from `targets` (None: the base's hand-made keypoints).

    Args:
        adam: an assembled Adam built on `base` (its `source_vertex` indexes `base`'s output vertices).
        base: the model the builds fitted (the Frankenstein).
        targets: (vertex_index (keypoint, support) int, -1 unused; weight (keypoint, support); learned (keypoint,)
            bool) in the base's keypoint order, as `adam_targets` writes them.
        metadata: entries added to (or replacing) the model's metadata; `keypoints_learned` is set here.
    """
    model = adam.model
    n_out, n_j, n_v = base.num_verts_out, base.num_joints, model.num_verts
    vmap = -np.ones(n_out, dtype=np.int64)  # base output vertex -> Adam vertex, -1 = dropped
    vmap[adam.source_vertex] = np.arange(n_v)
    kreg = _remap_columns(sp.csr_array(base.keypoint_regressor), vmap, n_v, n_j)  # (keypoint, V + J)
    n_learned = 0
    if targets is not None:
        index, weight, learned = (np.asarray(t) for t in targets)
        if index.shape != weight.shape or index.shape[0] != base.num_keypoints or learned.shape != (index.shape[0],):
            raise ValueError(
                f"targets: vertex_index {index.shape}, weight {weight.shape}, learned {learned.shape}; "
                f"expected ({base.num_keypoints}, support) twice and ({base.num_keypoints},)"
            )
        learned = learned.astype(bool)
        k, s = np.nonzero((index >= 0) & learned[:, None])
        rows = sp.csr_array((weight[k, s], (k, index[k, s])), shape=(base.num_keypoints, n_out + n_j))
        kreg = sp.csr_array(sp.diags_array((~learned).astype(float)) @ kreg + _remap_columns(rows, vmap, n_v, n_j))
        n_learned = int(learned.sum())
    meta = {**model.metadata, **(metadata or {}), "keypoints_learned": n_learned}
    return dataclasses.replace(adam, model=dataclasses.replace(model, keypoint_regressor=kreg, metadata=meta))


HEAD_KEYPOINTS = ("body25.Nose", "body25.REye", "body25.LEye", "body25.REar", "body25.LEar")
"""The body keypoints on the head: `detector_rows` leaves them to the model's own keypoints by default."""


ROW_GROUPS = ("body", "hands", "head", "face", "all")
"""The row groups `detector_rows` takes (comma-separated)."""


def detector_rows(names, rows: str = "body") -> np.ndarray:
    """(K,) bool: the keypoints whose detection targets `with_detector_targets` takes, by `rows`, comma-separated
    groups of `ROW_GROUPS`: "body" the BODY_25 keypoints off the head (`HEAD_KEYPOINTS`: a build's head targets come
    from faces its triangulation saw in profile too), "hands" both hands' 21, "head" the BODY_25 keypoints on the
    head, "face" the 70 face keypoints, "all" every keypoint."""
    names = [str(n) for n in names]
    groups = [g.strip() for g in str(rows).split(",") if g.strip()]
    unknown = [g for g in groups if g not in ROW_GROUPS]
    if unknown or not groups:
        raise ValueError(f"rows: {rows!r}; expected comma-separated groups of {', '.join(ROW_GROUPS)}")
    take = np.zeros(len(names), bool)
    for g in groups:
        if g == "all":
            take[:] = True
        elif g == "body":
            take |= [n.startswith("body25.") and n not in HEAD_KEYPOINTS for n in names]
        elif g == "head":
            take |= [n in HEAD_KEYPOINTS for n in names]
        elif g == "hands":
            take |= [n.startswith(("hand_left.", "hand_right.")) for n in names]
        else:
            take |= [n.startswith("face70.") for n in names]
    return take


def with_detector_targets(adam: Adam, targets: sp.csr_array, take: np.ndarray, metadata: dict | None = None) -> Adam:
    """`adam` carrying detection targets for the built-in detector (`Adam.detector_regressor`): the rows `take`
    (K,) bool of `targets` (K, V + J) (another build's keypoint regressor on the same mesh, learned from that
    detector's detections); elsewhere the detection targets `adam` already has, or its own keypoints. The model's
    own keypoint regressor, which the fits report, is unchanged; `metadata` is added to the model's."""
    own = sp.csr_array(adam.model.keypoint_regressor)
    before = own if adam.detector_regressor is None else sp.csr_array(adam.detector_regressor)
    targets = sp.csr_array(targets)
    if targets.shape != own.shape:
        raise ValueError(f"targets: shape {targets.shape}, expected the model's keypoint regressor's {own.shape}")
    take = np.asarray(take, bool)
    if take.shape != (own.shape[0],):
        raise ValueError(f"take: shape {take.shape}, expected ({own.shape[0]},)")
    keep = sp.diags_array(take.astype(float))
    detector = sp.csr_array(keep @ targets + sp.diags_array((~take).astype(float)) @ before)
    detector.eliminate_zeros()
    meta = {**adam.model.metadata, **(metadata or {})}
    return dataclasses.replace(adam, model=dataclasses.replace(adam.model, metadata=meta), detector_regressor=detector)


__all__ = ["HEAD_KEYPOINTS", "ROW_GROUPS", "adam_with_targets", "detector_rows", "with_detector_targets"]
