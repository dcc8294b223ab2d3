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


def detector_rows(names, rows: str = "body") -> np.ndarray:
    """(K,) bool: the keypoints whose detection targets `with_detector_targets` takes, by `rows`: "body" the BODY_25
    keypoints off the head (`HEAD_KEYPOINTS`: a build's head targets come from faces its triangulation saw in
    profile too), "all" every keypoint."""
    names = [str(n) for n in names]
    if rows == "all":
        return np.ones(len(names), bool)
    if rows == "body":
        return np.array([n.startswith("body25.") and n not in HEAD_KEYPOINTS for n in names])
    raise ValueError(f"rows: {rows!r}; expected 'body' or 'all'")


def with_detector_targets(adam: Adam, targets: sp.csr_array, take: np.ndarray, metadata: dict | None = None) -> Adam:
    """`adam` carrying detection targets for the built-in detector (`Adam.detector_regressor`): the rows `take`
    (K,) bool of `targets` (K, V + J) (another build's keypoint regressor on the same mesh, learned from that
    detector's detections), the model's own keypoints elsewhere. The model's own keypoint regressor, which the fits
    report, is unchanged; `metadata` is added to the model's."""
    own = sp.csr_array(adam.model.keypoint_regressor)
    targets = sp.csr_array(targets)
    if targets.shape != own.shape:
        raise ValueError(f"targets: shape {targets.shape}, expected the model's keypoint regressor's {own.shape}")
    take = np.asarray(take, bool)
    if take.shape != (own.shape[0],):
        raise ValueError(f"take: shape {take.shape}, expected ({own.shape[0]},)")
    keep = sp.diags_array(take.astype(float))
    detector = sp.csr_array(keep @ targets + sp.diags_array((~take).astype(float)) @ own)
    detector.eliminate_zeros()
    meta = {**adam.model.metadata, **(metadata or {})}
    return dataclasses.replace(adam, model=dataclasses.replace(adam.model, metadata=meta), detector_regressor=detector)


__all__ = ["HEAD_KEYPOINTS", "adam_with_targets", "detector_rows", "with_detector_targets"]
