"""Readers and writers of body-model files: the project's own .npz format and licensed SMPL / MANO / FLAME files.

The project format (``FORMAT_VERSION`` 1) is one compressed ``.npz`` holding the `tasks.body_model.BodyModel`
fields under their own names, sparse matrices as ``<name>_indptr``, ``<name>_indices``, ``<name>_data``,
``<name>_shape`` (CSR), strings as unicode arrays, and ``metadata_json`` (a JSON object as a 0-d string). A
Frankenstein model adds its extras under the prefix ``franken_`` (see `save_frankenstein`).
"""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from tasks.body_model import BodyModel

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1

_DENSE_FIELDS = (
    "verts_template",
    "faces",
    "shapedirs",
    "exprdirs",
    "parents",
    "joint_names",
    "joints_template",
    "joint_shapedirs",
    "joint_frames_rest",
    "rotation_kind",
    "pose_block",
    "keypoint_names",
    "vertex_part",
)
_SPARSE_FIELDS = ("skinning_weights", "keypoint_regressor")
_OPTIONAL_SPARSE_FIELDS = ("blend",)


class ModelFileError(ValueError):
    """A model file is missing, unreadable, or has a missing or malformed array."""


def _sparse_to_arrays(name: str, m: sp.sparray | sp.spmatrix) -> dict[str, np.ndarray]:
    c = sp.csr_array(m)
    return {
        f"{name}_indptr": c.indptr.astype(np.int64),
        f"{name}_indices": c.indices.astype(np.int32),
        f"{name}_data": c.data.astype(np.float64),
        f"{name}_shape": np.asarray(c.shape, dtype=np.int64),
    }


def model_to_arrays(model: BodyModel, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays `save_model` writes, keyed by name (with an optional key prefix)."""
    out: dict[str, np.ndarray] = {
        "format_version": np.asarray(FORMAT_VERSION),
        "name": np.asarray(model.name),
        "num_body_identity": np.asarray(model.num_body_identity, dtype=np.int64),
        "metadata_json": np.asarray(json.dumps(dict(model.metadata), sort_keys=True)),
    }
    for f in _DENSE_FIELDS:
        out[f] = np.asarray(getattr(model, f))
    for f in _SPARSE_FIELDS:
        out.update(_sparse_to_arrays(f, getattr(model, f)))
    if model.blend is not None:
        out.update(_sparse_to_arrays("blend", model.blend))
    return {prefix + k: v for k, v in out.items()}


def save_model(path: str | Path, model: BodyModel, extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write `model` (and optional `extra` arrays, whose keys must not clash) to a compressed .npz at `path`."""
    path = Path(path)
    arrays = model_to_arrays(model)
    for k, v in (extra or {}).items():
        if k in arrays:
            raise ValueError(f"extra: key {k!r} clashes with a model field")
        arrays[k] = np.asarray(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        np.savez_compressed(fh, **arrays)
    logger.info("wrote model %r (%d vertices, %d joints) to %s", model.name, model.num_verts, model.num_joints, path)
    return path


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz file (no pickles); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ModelFileError(f"{path}: not a readable .npz file ({e})") from e


def _get(arrays: dict[str, np.ndarray], key: str, source: Path) -> np.ndarray:
    if key not in arrays:
        raise ModelFileError(f"{source}: missing array {key!r}")
    return arrays[key]


def _sparse_from_arrays(arrays: dict[str, np.ndarray], name: str, source: Path) -> sp.csr_array:
    indptr = _get(arrays, f"{name}_indptr", source)
    indices = _get(arrays, f"{name}_indices", source)
    data = _get(arrays, f"{name}_data", source)
    shape = tuple(int(s) for s in np.asarray(_get(arrays, f"{name}_shape", source)).ravel())
    if len(shape) != 2:
        raise ModelFileError(f"{source}: array {name + '_shape'!r} has {len(shape)} entries, expected 2")
    if indptr.shape != (shape[0] + 1,) or indices.shape != data.shape or indices.ndim != 1:
        raise ModelFileError(
            f"{source}: sparse {name!r} is malformed: indptr {indptr.shape} (expected ({shape[0] + 1},)), "
            f"indices {indices.shape}, data {data.shape} (expected equal 1-d)"
        )
    if indptr[0] != 0 or indptr[-1] != indices.size or np.any(np.diff(indptr) < 0):
        raise ModelFileError(f"{source}: sparse {name!r} has an invalid indptr")
    if indices.size and (indices.min() < 0 or indices.max() >= shape[1]):
        raise ModelFileError(f"{source}: sparse {name!r} has column indices outside [0, {shape[1]})")
    return sp.csr_array((data.astype(np.float64), indices, indptr), shape=shape)


def model_from_arrays(arrays: dict[str, np.ndarray], source: str | Path, prefix: str = "") -> BodyModel:
    """Build a `BodyModel` from `model_to_arrays` output; `source` names the file in errors."""
    source = Path(source)
    a = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
    version = int(_get(a, "format_version", source))
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{source}: format_version {version}, expected {FORMAT_VERSION}")
    kwargs: dict[str, Any] = {f: _get(a, f, source) for f in _DENSE_FIELDS}
    for f in _SPARSE_FIELDS:
        kwargs[f] = _sparse_from_arrays(a, f, source)
    kwargs["blend"] = _sparse_from_arrays(a, "blend", source) if "blend_indptr" in a else None
    kwargs["name"] = str(_get(a, "name", source))
    kwargs["num_body_identity"] = int(_get(a, "num_body_identity", source))
    try:
        kwargs["metadata"] = json.loads(str(_get(a, "metadata_json", source)))
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{source}: array 'metadata_json' is not valid JSON ({e})") from e
    try:
        return BodyModel(**kwargs)
    except (ValueError, TypeError) as e:
        raise ModelFileError(f"{source}: {e}") from e


def load_model(path: str | Path) -> BodyModel:
    """Read a `BodyModel` written by `save_model`; sizes are validated and errors name the file and array."""
    path = Path(path)
    return model_from_arrays(read_npz(path), path)
