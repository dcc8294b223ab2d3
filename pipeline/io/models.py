"""The bundled models, loaded once per process: the default Frankenstein, the body-only baseline, the ground truth."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np
from totalcapture import ASSETS_DIR, resource_path
from totalcapture.pipeline.io.digest import file_sha256
from totalcapture.pipeline.io.model_files import ModelFileError, load_flame, load_mano, load_model, load_smpl
from totalcapture.schemas.config import BUNDLED_FIT_MODELS, ModelPartFile, ModelPartsConfig, PipelineConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.geometry.mesh import point_to_surface
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.frankenstein import Frankenstein, PartSpec, body_only_baseline, build_frankenstein
from totalcapture.tasks.models.keypoint_transfer import complete_keypoints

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
    return complete_keypoints(fm, groundtruth_model(), TOTAL_137.names)


@functools.cache
def body_only_model() -> BodyModel:
    """The body part alone with rigid hands and no face expressions (the paper's "SMPL" baseline)."""
    return body_only_baseline(body_part())


ADAM_ASSET = "adam.npz"
"""The bundled Adam model's file name in assets/ (built from the project's simulated population)."""


def bundled_adam_path() -> Path:
    """Where the bundled Adam model lives (it may be missing: `totalcapture adam build` makes one)."""
    return ASSETS / ADAM_ASSET


@functools.cache
def adam_model(path: Path | None = None, sha256: str | None = None):
    """The `tasks.models.adam.Adam` of a user's file (`path`, with the sha256 `resolve_model_parts` filled in and the
    file still matching it) or, with `path` None, the bundled asset. Errors name the file."""
    from totalcapture.pipeline.io.model_files import load_adam

    if path is None:
        path = bundled_adam_path()
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: the bundled Adam model is missing; build one with `totalcapture adam build DATASET.yaml --work "
                "W --out adam.npz` and select it with `model_file: {path: adam.npz}` (or `--model-file adam.npz`)"
            )
    elif sha256 is not None:
        digest = file_sha256(path) if Path(path).is_file() else "missing"
        if digest != sha256:
            raise ModelFileError(
                f"{path}: Adam file changed since the config was resolved (sha256 {digest}, "
                f"expected {sha256}); rerun to resolve it again"
            )
    return load_adam(path)


def resolve_model_parts(config: PipelineConfig) -> PipelineConfig:
    """`config` with every custom part file's (and the Adam `model_file`'s) path made absolute and its sha256 filled
    in (the fit stages' cache keys then follow the files' content). Errors name the file."""
    adam_file = config.fit_torso.model_file
    if adam_file is not None:
        path = adam_file.path.expanduser().resolve()
        if not path.is_file():
            raise ModelFileError(f"{path}: Adam model file not found (fit stages' model_file.path)")
        digest = file_sha256(path)
        if adam_file.sha256 is not None and adam_file.sha256 != digest:
            raise ModelFileError(
                f"{path}: Adam model file changed: sha256 {digest}, the config says {adam_file.sha256}"
            )
        return config.with_model_file(path, digest)
    parts = config.fit_torso.parts
    if parts is None:
        return config
    update = {}
    for role, part in parts.files().items():
        path = part.path.expanduser().resolve()
        if not path.is_file():
            raise ModelFileError(f"{path}: {role} part file not found (fit stages' parts.{role}.path)")
        digest = file_sha256(path)
        if part.sha256 is not None and part.sha256 != digest:
            raise ModelFileError(f"{path}: {role} part file changed: sha256 {digest}, the config says {part.sha256}")
        update[role] = part.model_copy(update={"path": path, "sha256": digest})
    return config.with_parts(parts.model_copy(update=update))


@functools.cache
def custom_frankenstein(parts: ModelPartsConfig) -> Frankenstein:
    """A Frankenstein from the user's part files (`schemas.config.ModelPartsConfig`), keypoints transferred from the
    ground-truth model. Every file must carry the sha256 `resolve_model_parts` fills in, and still match it."""
    for role, part in parts.files().items():
        if part.sha256 is None:
            raise ModelFileError(
                f"{part.path}: {role} part file has no sha256 in the config (load the config through "
                "`resolve_model_parts`, as `totalcapture run` does, so the cache key follows the file)"
            )
        digest = file_sha256(part.path) if part.path.is_file() else "missing"
        if digest != part.sha256:
            raise ModelFileError(
                f"{part.path}: {role} part file changed since the config was resolved (sha256 "
                f"{digest}, expected {part.sha256}); rerun to resolve it again"
            )
    body = load_smpl(parts.body.path, num_betas=parts.body_identity)
    loaded = {}
    if parts.face is not None:
        loaded["face"] = (load_flame(parts.face.path, parts.face_identity, parts.face_expression), parts.face_attach)
    for side in ("left", "right"):
        part = getattr(parts, f"hand_{side}")
        if part is not None:
            loaded[f"hand_{side}"] = (load_mano(part.path, side), getattr(parts, f"hand_{side}_attach"))
    specs = {}
    for role, (model, attach) in loaded.items():
        replaces = point_to_surface(body.verts_template, model.verts_template, model.faces) < parts.replace_distance
        if not replaces.any():
            raise ModelFileError(
                f"{getattr(parts, role).path}: the {role} part is nowhere within replace_distance = "
                f"{parts.replace_distance} m of the body's rest surface; give the parts in the body's rest frame"
            )
        specs[role] = PartSpec(model, replaces, attach)
    fm = build_frankenstein(body, specs.get("face"), specs.get("hand_left"), specs.get("hand_right"), name="custom")
    return complete_keypoints(fm, groundtruth_model(), TOTAL_137.names)


def get_model(
    name: str, parts: ModelPartsConfig | ModelPartFile | None = None
) -> tuple[BodyModel, Frankenstein | None]:
    """(model, its Frankenstein extras or None) for a name in MODEL_NAMES, "custom" with its `parts`, or "adam" with
    its `model_file` (`parts` here; None = the bundled Adam)."""
    if name == "adam":
        if parts is not None and not isinstance(parts, ModelPartFile):
            raise ValueError("model 'adam' takes an Adam file (`model_file`), not part files")
        adam = adam_model(None if parts is None else parts.path, None if parts is None else parts.sha256)
        return adam.model, None
    if name == "custom":
        if parts is None:
            raise ValueError("model 'custom' needs its part files (the fit stages' `parts`)")
        fm = custom_frankenstein(parts)
        return fm.model, fm
    if name == "frankenstein":
        fm = default_frankenstein()
        return fm.model, fm
    if name == "body_only":
        return body_only_model(), None
    if name == "groundtruth":
        return groundtruth_model(), None
    raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}, custom")


def detector_model_of_config(config: dict) -> BodyModel | None:
    """The model a fit stage instance matched to the built-in detector's detections, from its stored config: its
    Adam with the file's detection targets as keypoint regressor (`Adam.fitting_model`); None where that model has
    none (a Frankenstein, a custom model, an Adam file without detection targets)."""
    if config.get("model") != "adam":
        return None
    model_file = config.get("model_file")
    part = None if model_file is None else ModelPartFile.model_validate(model_file)
    return _detector_model(None if part is None else part.path, None if part is None else part.sha256)


@functools.cache
def _detector_model(path: Path | None, sha256: str | None) -> BodyModel | None:
    adam = adam_model(path, sha256)
    return None if adam.detector_regressor is None else adam.fitting_model(True)


def model_of_config(config: dict) -> tuple[BodyModel, Frankenstein | None]:
    """The model a fit stage instance fitted, from its stored config (`model`, and `parts` for "custom" or
    `model_file` for "adam")."""
    parts, model_file = config.get("parts"), config.get("model_file")
    if model_file is not None:
        return get_model(config["model"], ModelPartFile.model_validate(model_file))
    return get_model(config["model"], None if parts is None else ModelPartsConfig.model_validate(parts))
