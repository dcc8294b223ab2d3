"""The bundled models, loaded once per process: the default Frankenstein, the body-only baseline, the ground truth."""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from totalcapture import ASSETS_DIR, resource_path
from totalcapture.pipeline.io.model_files import load_model
from totalcapture.schemas.config import BUNDLED_FIT_MODELS
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.frankenstein import (
    Frankenstein,
    PartSpec,
    body_only_baseline,
    build_frankenstein,
    closest_points_barycentric,
)

log = logging.getLogger(__name__)
ASSETS = resource_path(ASSETS_DIR)
MODEL_NAMES = (*BUNDLED_FIT_MODELS, "groundtruth")
"""Every bundled model: the fittable ones, then the simulator's ground truth."""


def _asset(name: str) -> Path:
    path = ASSETS / name
    if not path.exists():
        raise FileNotFoundError(f"{path}: bundled model missing (rebuild with `totalcapture models build`)")
    return path


@functools.cache
def groundtruth_model() -> BodyModel:
    """The full-resolution Anny model the simulator poses (13,718 vertices, full rig)."""
    return load_model(_asset("anny_groundtruth.npz"))


@functools.cache
def body_part() -> BodyModel:
    return load_model(_asset("anny_body.npz"))


@functools.cache
def default_frankenstein() -> Frankenstein:
    """Anny body + Anny face + two Anny hands, stitched (parts are already in the body's rest frame).

    Keypoints of TOTAL_137 that no part defines (BODY_25 nose, eyes and ears fall in the replaced head region) are
    transferred from the ground-truth model: their rest position is attached by barycentric coordinates to the
    closest point of the stitched rest surface, so the same keypoint means the same place on both models.
    """
    regions = np.load(_asset("anny_regions.npz"))
    fm = build_frankenstein(
        body_part(),
        PartSpec(load_model(_asset("anny_face.npz")), regions["body_head"], "head"),
        PartSpec(load_model(_asset("anny_hand_left.npz")), regions["body_hand_left"], "left_wrist"),
        PartSpec(load_model(_asset("anny_hand_right.npz")), regions["body_hand_right"], "right_wrist"),
    )
    return _complete_keypoints(fm, groundtruth_model())


def _complete_keypoints(fm: Frankenstein, reference: BodyModel) -> Frankenstein:
    model = fm.model
    have = {str(n): i for i, n in enumerate(model.keypoint_names)}
    ref_names = [str(n) for n in reference.keypoint_names]
    missing = [n for n in TOTAL_137.names if n not in have and n in ref_names]
    if not missing:
        return fm
    ref_out = lbs.forward(reference, reference.default_params())
    target = ref_out.keypoints[[ref_names.index(n) for n in missing]]  # (k, 3) rest positions
    rest = lbs.forward(model, model.default_params())
    tri, bary, pts = closest_points_barycentric(rest.verts, model.faces.astype(np.int64), target)
    far = np.linalg.norm(pts - target, axis=1)
    if far.max() > 0.02:
        log.warning("transferred keypoints up to %.1f mm from the stitched surface", 1000 * far.max())
    n_ext = model.num_verts_out + model.num_joints
    extra = sp.csr_array(
        (bary.ravel(), (np.repeat(np.arange(len(missing)), 3), model.faces[tri].astype(np.int64).ravel())),
        shape=(len(missing), n_ext),
    )
    order = [n for n in TOTAL_137.names if n in have or n in missing]
    stacked = sp.vstack([model.keypoint_regressor, extra]).tocsr()
    index = {**have, **{n: len(have) + i for i, n in enumerate(missing)}}
    reg = sp.csr_array(stacked[[index[n] for n in order]])
    new_model = model.with_changes(keypoint_names=np.asarray(order), keypoint_regressor=reg)
    return dataclasses.replace(fm, model=new_model)


@functools.cache
def body_only_model() -> BodyModel:
    """The body part alone with rigid hands and no face expressions (the paper's "SMPL" baseline)."""
    return body_only_baseline(body_part())


def get_model(name: str) -> tuple[BodyModel, Frankenstein | None]:
    """(model, its Frankenstein extras or None) for a name in MODEL_NAMES."""
    if name == "frankenstein":
        fm = default_frankenstein()
        return fm.model, fm
    if name == "body_only":
        return body_only_model(), None
    if name == "groundtruth":
        return groundtruth_model(), None
    raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
