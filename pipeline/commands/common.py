"""What the command modules share: the exit codes, the run options and the config they load."""

from __future__ import annotations

import argparse
from pathlib import Path

from totalcapture.schemas.config import BUNDLED_FIT_MODELS

EXIT_OK, EXIT_FAILED_FRAMES, EXIT_BAD_INPUT = 0, 1, 2


def load_config(path: str | None, model=None):
    """The pipeline config of a run: the file (or the defaults), `model` (a bundled name from --model, or the
    `ModelPartsConfig` of --model-parts, whose files replace those of the config's `parts`) applied to every fit
    stage, custom part files resolved (absolute paths, sha256), the detector offsets file made absolute."""
    from totalcapture.pipeline.io.detector_offsets import resolve_detector_offsets_file
    from totalcapture.pipeline.io.models import resolve_model_parts
    from totalcapture.schemas.config import ModelPartsConfig, PipelineConfig

    config = PipelineConfig.from_yaml(path) if path else PipelineConfig()
    if isinstance(model, ModelPartsConfig):  # the files from the command line, the other options from the config
        base = config.fit_torso.parts
        files = {role: getattr(model, role) for role in ("body", "face", "hand_left", "hand_right")}
        config = config.with_parts(model if base is None else base.model_copy(update=files))
    elif isinstance(model, Path):
        config = config.with_model_file(model)
    elif model:
        config = config.with_model(model)
    return resolve_detector_offsets_file(resolve_model_parts(config))


def model_parts(spec: str):
    """--model-parts ROLE=PATH,...: a `ModelPartsConfig` (argparse type; bad specs name what is wrong)."""
    from pydantic import ValidationError
    from totalcapture.schemas.config import PART_ROLES, ModelPartsConfig, format_validation_error

    files = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        role, sep, path = item.partition("=")
        if not sep or role not in PART_ROLES or not path:
            raise argparse.ArgumentTypeError(f"{item!r}: expected ROLE=PATH with ROLE one of {', '.join(PART_ROLES)}")
        files[role] = {"path": path}
    try:
        return ModelPartsConfig.model_validate(files)
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(f"{spec!r}:\n{format_validation_error(exc)}") from exc


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of a pipeline run (`run`, `sweep`, `demo`): config, scheduler, workers, frames, model."""
    p.add_argument("--config", help="pipeline config YAML (see `totalcapture config --defaults`)")
    p.add_argument(
        "--scheduler",
        default="local",
        help="synchronous | threads | local (a dask LocalCluster, default) | tcp://HOST:PORT (an existing cluster)",
    )
    p.add_argument("--workers", type=int, default=None, help="workers for threads/local (default: number of cores)")
    p.add_argument("--frames", help="frame numbers A:B to compute (B exclusive; default: all)")
    m = p.add_mutually_exclusive_group()
    m.add_argument(
        "--model",
        choices=(*BUNDLED_FIT_MODELS, "adam"),
        help="model for every fit stage (overrides the config; adam: the bundled Adam)",
    )
    m.add_argument(
        "--model-file",
        dest="model",
        type=Path,
        metavar="ADAM.npz",
        help="fit the Adam model of this file (a build of `totalcapture adam build`)",
    )
    m.add_argument(
        "--model-parts",
        dest="model",
        type=model_parts,
        metavar="body=SMPL.npz[,face=FLAME.npz,hand_left=MANO_L.npz,hand_right=MANO_R.npz]",
        help="fit a Frankenstein stitched from licensed part files (SMPL / SMPL+H, FLAME, MANO .npz)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED_FRAMES", "EXIT_OK", "add_run_options", "load_config", "model_parts"]
