"""A fitted motion as data: per-frame model parameters read from a fit stage, the `params.npz` file, its loader.

`params.npz` layout (one file per stage export and person; F frames, P packed parameters):

- ``frames`` (F,) int64: frame numbers of the sequence.
- ``fps`` () float64: frames per second.
- ``params`` (F, P) float64: the packed parameter vector of `tasks.models.body_model` (block order `BLOCK_NAMES`).
- one array per parameter block, (F, size) float64, e.g. ``translation`` (F, 3) metres, world frame;
  ``global_rotation`` (F, 3) rotation vector, radians; ``body_pose`` (F, 3 * n_body) rotation vectors;
  ``hand_left_pose`` / ``hand_right_pose`` Euler XYZ radians; ``hand_*_scale`` bone scales;
  ``body_identity`` / ``face_identity`` / ``face_expression`` coefficients (the same names as `BLOCK_NAMES`).
- ``block_names`` (B,) str and ``block_slices`` (B, 2) int64: where each block sits in ``params`` (start, stop).
- ``model_config`` () str: JSON of the fit stage's config (``model`` and, for "custom", ``parts``), from which
  `load_params` rebuilds the model.
- ``world_frame`` () str: the frame of the vertices the parameters produce ("capture world, metres").

`load_params(path).repose(i)` returns the posed mesh, joints and keypoints of the i-th frame.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from totalcapture.tasks.models.body_model import BLOCK_NAMES, BodyModel

WORLD_TO_YUP = np.diag([1.0, -1.0, -1.0])
"""Rotation taking the capture world frame (Panoptic axes: x right, y down, z forward, metres) to a y-up frame
(x right, y up, z towards the viewer), as glTF, BVH viewers and OpenSim expect: 180 degrees about x,
``(x, y, z) -> (x, -y, -z)``; a proper rotation, so handedness is kept."""

DEFAULT_FPS = 30.0


class ExportError(ValueError):
    """An export that cannot be written as asked (no meshes, empty frame range, existing file, ...)."""


def check_writable(path: str | Path, force: bool) -> Path:
    """`path`, after checking that it does not exist unless `force` (then it is replaced)."""
    path = Path(path)
    if path.exists() and not force:
        raise ExportError(f"{path}: exists; pass --force to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


@dataclasses.dataclass(frozen=True)
class Motion:
    """Per-frame parameters of one person, with the model that turns them into meshes.

    frames: (F,) int64 frame numbers; params: (F, P) float64 packed parameters; fps: frames per second;
    model_config: the fit stage's config dict (`model`, optional `parts`).
    """

    model: BodyModel
    frames: np.ndarray
    params: np.ndarray
    fps: float
    model_config: dict

    def __post_init__(self) -> None:
        params = np.asarray(self.params, dtype=np.float64)
        frames = np.asarray(self.frames, dtype=np.int64)
        if params.ndim != 2 or params.shape[1] != self.model.num_params:
            raise ExportError(f"params: shape {params.shape}, expected (frame, {self.model.num_params})")
        if params.shape[0] == 0:
            raise ExportError("params: the frame range is empty; nothing to export")
        if frames.shape != (params.shape[0],):
            raise ExportError(f"frames: shape {frames.shape}, expected ({params.shape[0]},)")
        if not np.isfinite(params).all():
            raise ExportError("params: non-finite values; export only finished frames")
        if not self.fps > 0:
            raise ExportError(f"fps: {self.fps}, expected > 0")
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "frames", frames)

    @property
    def num_frames(self) -> int:
        return self.params.shape[0]

    def block(self, name: str) -> np.ndarray:
        """(F, size) float64: one parameter block over all frames."""
        return self.params[:, self.model.param_slices[name]]

    def identity_params(self) -> np.ndarray:
        """(P,) the default parameters with this motion's identity (mean over frames; constant after the
        identity stage) and neutral expression, rest pose."""
        p = self.model.default_params()
        for name in ("body_identity", "face_identity"):
            sl = self.model.param_slices[name]
            p[sl] = self.params[:, sl].mean(axis=0)
        return p

    def identity_spread(self) -> float:
        """Largest deviation of any frame's identity coefficients from their mean (0 after the identity stage)."""
        cols = np.r_[self.model.param_slices["body_identity"], self.model.param_slices["face_identity"]]
        if cols.size == 0:
            return 0.0
        x = self.params[:, cols]
        return float(np.abs(x - x.mean(axis=0)).max())

    def repose(self, index: int):
        """`tasks.models.lbs.LbsOutput` of frame `index` (0-based within `frames`): world frame, metres."""
        from totalcapture.tasks.models.lbs import forward

        return forward(self.model, self.params[index])


def motion_of_instance(inst, fps: float | None = None, person: int = 0) -> Motion:
    """The finished frames of a fit stage instance (`pipeline.engine.store.Instance`) of slot `person`; with
    several slots, only the frames where that slot holds a person (finite parameters)."""
    from totalcapture.pipeline.engine.store import DONE
    from totalcapture.pipeline.io.models import model_of_config

    if "params" not in inst.array_names():
        raise ExportError(
            f"{inst.path}: stage {inst.stage!r} has no model parameters or meshes; export a fit stage "
            "(fit_torso, fit_keypoints, fit_icp, ...) in this format"
        )
    done = np.flatnonzero(inst.status() == DONE)
    if done.size == 0:
        raise ExportError(f"{inst.path}: no finished frame to export")
    config = inst.attrs["config"]
    model, _ = model_of_config(config)
    all_params = inst.read_all("params")[done]
    params = all_params[:, person]
    frames = np.asarray(inst.frames)[done]
    if all_params.shape[1] > 1:  # several people: a slot is empty (NaN) where nobody holds it
        held = np.isfinite(params).all(axis=1)
        if not held.any():
            raise ExportError(f"{inst.path}: person slot {person} holds nobody in any finished frame")
        params, frames = params[held], frames[held]
    return Motion(model, frames, params, float(fps or inst.attrs.get("fps") or DEFAULT_FPS), dict(config))


def write_params_npz(path: str | Path, motion: Motion, force: bool = False) -> Path:
    """Write `motion` as `params.npz` (layout in the module docstring)."""
    path = check_writable(path, force)
    names = [n for n in BLOCK_NAMES if n in motion.model.param_slices]
    slices = np.array([[motion.model.param_slices[n].start, motion.model.param_slices[n].stop] for n in names])
    arrays = {n: motion.block(n) for n in names}
    with path.open("wb") as fh:
        np.savez_compressed(
            fh,
            frames=motion.frames,
            fps=np.float64(motion.fps),
            params=motion.params,
            block_names=np.array(names),
            block_slices=slices.astype(np.int64),
            model_config=np.array(json.dumps(motion.model_config, sort_keys=True)),
            world_frame=np.array("capture world, metres"),
            **arrays,
        )
    return path


def load_params(path: str | Path) -> Motion:
    """Read a `params.npz` and rebuild its model; `.repose(i)` then gives the mesh of frame i."""
    from totalcapture.pipeline.io.models import model_of_config

    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: not a readable .npz file ({exc})") from exc
    missing = {"frames", "fps", "params", "model_config"} - set(data.files)
    if missing:
        raise ExportError(f"{path}: missing arrays {sorted(missing)}; not a totalcapture params.npz")
    config = json.loads(str(data["model_config"]))
    model, _ = model_of_config(config)
    return Motion(model, data["frames"], data["params"], float(data["fps"]), config)
