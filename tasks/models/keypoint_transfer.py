"""Keypoint transfer between models: a keypoint of a reference model becomes a surface point of another one.

A transferred keypoint is the closest point of the target's rest surface to the reference's rest keypoint, held by
barycentric weights of that triangle's output vertices, so the same name means the same place on both models
(both rest poses in one frame, metres).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.geometry.mesh import closest_points_barycentric
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.frankenstein import Frankenstein

log = logging.getLogger(__name__)


def complete_keypoints(
    fm: Frankenstein, reference: BodyModel, names: tuple[str, ...], warn_distance: float = 0.02
) -> Frankenstein:
    """`fm` with every keypoint of `names` it lacks and `reference` has, transferred (module docstring).

    The keypoints end up in the order of `names` (those neither model defines are left out).

    Args:
        names: the target layout (e.g. TOTAL_137.names). warn_distance: log a warning when a transferred
            keypoint lies farther than this (metres) from the stitched rest surface.
    """
    model = fm.model
    have = {str(n): i for i, n in enumerate(model.keypoint_names)}
    ref_names = [str(n) for n in reference.keypoint_names]
    missing = [n for n in names if n not in have and n in ref_names]
    if not missing:
        return fm
    ref_out = lbs.forward(reference, reference.default_params())
    target = ref_out.keypoints[[ref_names.index(n) for n in missing]]  # (k, 3) rest positions
    rest = lbs.forward(model, model.default_params())
    tri, bary, pts = closest_points_barycentric(rest.verts, model.faces.astype(np.int64), target)
    far = np.linalg.norm(pts - target, axis=1)
    if far.max() > warn_distance:
        log.warning("transferred keypoints up to %.1f mm from the stitched surface", 1000 * far.max())
    n_ext = model.num_verts_out + model.num_joints
    extra = sp.csr_array(
        (bary.ravel(), (np.repeat(np.arange(len(missing)), 3), model.faces[tri].astype(np.int64).ravel())),
        shape=(len(missing), n_ext),
    )
    order = [n for n in names if n in have or n in missing]
    stacked = sp.vstack([model.keypoint_regressor, extra]).tocsr()
    index = {**have, **{n: len(have) + i for i, n in enumerate(missing)}}
    reg = sp.csr_array(stacked[[index[n] for n in order]])
    new_model = model.with_changes(keypoint_names=np.asarray(order), keypoint_regressor=reg)
    return dataclasses.replace(fm, model=new_model)
