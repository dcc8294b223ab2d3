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


__all__ = ["adam_with_targets"]
