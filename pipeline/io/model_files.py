"""Readers and writers of body-model files: the project's own .npz format and licensed SMPL / MANO / FLAME files.

The project format (``FORMAT_VERSION`` 1) is one compressed ``.npz`` holding the `tasks.models.body_model.BodyModel`
fields under their own names, sparse matrices as ``<name>_indptr``, ``<name>_indices``, ``<name>_data``,
``<name>_shape`` (CSR), strings as unicode arrays, and ``metadata_json`` (a JSON object as a 0-d string). A
Frankenstein model adds its extras under the prefix ``franken_`` (see `save_frankenstein`), an Adam model under
``adam_`` with its own ``adam_format_version`` (see `save_adam`).
"""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.models.body_model import BodyModel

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
    except ValueError as e:
        if zipfile.is_zipfile(path) and "allow_pickle" in str(e):
            raise ModelFileError(
                f"{path}: holds pickled objects; convert it to plain arrays (e.g. the chumpy-free .npz release)"
            ) from e
        raise ModelFileError(f"{path}: not a readable .npz file ({e})") from e
    except (zipfile.BadZipFile, OSError, EOFError) as e:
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


# ------------------------------------------------------------------------------------------------ Frankenstein

_FRANKEN_ARRAYS = (
    "part_vertex_start",
    "part_joint_start",
    "body_joint_map",
    "attach_joint",
    "alignment",
    "seam_vertex",
    "seam_ring",
    "seam_part",
    "seam_body_verts",
    "seam_body_bary",
    "internal_to_output",
)


def save_frankenstein(path: str | Path, fm) -> Path:
    """Write a `tasks.models.frankenstein.Frankenstein` (model + extras under ``franken_*`` keys) to a compressed .npz."""
    extra = {f"franken_{k}": np.asarray(getattr(fm, k)) for k in _FRANKEN_ARRAYS}
    extra["franken_part_names"] = np.asarray(fm.part_names)
    return save_model(path, fm.model, extra)


def load_frankenstein(path: str | Path):
    """Read a Frankenstein model written by `save_frankenstein`."""
    from totalcapture.tasks.models.frankenstein import Frankenstein

    path = Path(path)
    arrays = read_npz(path)
    model = model_from_arrays(arrays, path)
    kw = {k: _get(arrays, f"franken_{k}", path) for k in _FRANKEN_ARRAYS}
    kw["part_names"] = tuple(str(n) for n in _get(arrays, "franken_part_names", path))
    return Frankenstein(model=model, **kw)


# ----------------------------------------------------------------------------------------------------- Adam

_ADAM_ARRAYS = ("source_vertex", "shape_stddev", "explained_variance_ratio")


def save_adam(path: str | Path, adam) -> Path:
    """Write a `tasks.models.adam.Adam` (model + extras under ``adam_*`` keys, with ``adam_format_version``)."""
    from totalcapture.tasks.models.adam import ADAM_FORMAT_VERSION

    extra = {f"adam_{k}": np.asarray(getattr(adam, k)) for k in _ADAM_ARRAYS}
    extra["adam_format_version"] = np.asarray(ADAM_FORMAT_VERSION)
    extra["adam_open_loops"] = np.asarray(adam.open_loops, dtype=np.int64)
    if adam.detector_regressor is not None:
        extra.update(_sparse_to_arrays("adam_detector_regressor", adam.detector_regressor))
    return save_model(path, adam.model, extra)


def load_adam(path: str | Path):
    """Read an Adam model written by `save_adam`. A file that does not match what this code expects (not an Adam
    file, another format version, arrays of the wrong size) raises `ModelFileError` naming the file and the problem."""
    from totalcapture.tasks.models.adam import ADAM_FORMAT_VERSION, Adam

    path = Path(path)
    arrays = read_npz(path)
    if "adam_format_version" not in arrays:
        kind = "a Frankenstein model file" if "franken_part_names" in arrays else "a plain model file"
        raise ModelFileError(
            f"{path}: not an Adam model file (no 'adam_format_version'; looks like {kind}); "
            "build one with `totalcapture adam build`"
        )
    version = int(arrays["adam_format_version"])
    if version != ADAM_FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: Adam format version {version}, this code reads version {ADAM_FORMAT_VERSION}; "
            "rebuild the model with `totalcapture adam build`"
        )
    model = model_from_arrays(arrays, path)
    if model.blend is not None:
        raise ModelFileError(f"{path}: an Adam model has one mesh, but the file holds a blend matrix")
    kw = {k: np.asarray(_get(arrays, f"adam_{k}", path)) for k in _ADAM_ARRAYS}
    if kw["source_vertex"].shape != (model.num_verts,):
        raise ModelFileError(
            f"{path}: array 'adam_source_vertex' has shape {kw['source_vertex'].shape}, expected "
            f"({model.num_verts},) (one per vertex)"
        )
    for k in ("shape_stddev", "explained_variance_ratio"):
        if kw[k].shape != (model.num_identity,):
            raise ModelFileError(
                f"{path}: array 'adam_{k}' has shape {kw[k].shape}, expected "
                f"({model.num_identity},) (one per shape component)"
            )
    detector = None
    if "adam_detector_regressor_indptr" in arrays:
        detector = _sparse_from_arrays(arrays, "adam_detector_regressor", path)
        if detector.shape != model.keypoint_regressor.shape:
            raise ModelFileError(
                f"{path}: array 'adam_detector_regressor' has shape {detector.shape}, expected "
                f"{model.keypoint_regressor.shape} (the keypoint regressor's)"
            )
    return Adam(
        model=model,
        detector_regressor=detector,
        source_vertex=kw["source_vertex"].astype(np.int64),
        shape_stddev=kw["shape_stddev"].astype(np.float64),
        explained_variance_ratio=kw["explained_variance_ratio"].astype(np.float64),
        open_loops=int(arrays.get("adam_open_loops", 0)),
    )


# ------------------------------------------------------------------------------------- licensed part models

SMPL_JOINT_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
_SMPLH_FINGERS = tuple(f"{f}{k}" for f in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3))
SMPLH_JOINT_NAMES = (
    SMPL_JOINT_NAMES[:22] + tuple(f"left_{n}" for n in _SMPLH_FINGERS) + tuple(f"right_{n}" for n in _SMPLH_FINGERS)
)
MANO_JOINT_NAMES = ("wrist",) + _SMPLH_FINGERS
FLAME_JOINT_NAMES = ("global", "neck", "jaw", "left_eye", "right_eye")


def _array(arrays, key, source, shape, dtype=np.float64):
    """Fetch `key` and check its shape against `shape` (None = any size on that axis)."""
    a = np.asarray(_get(arrays, key, source))
    if sp.issparse(a):
        a = a.toarray()
    if a.dtype == object:
        raise ModelFileError(f"{source}: array {key!r} holds Python objects, expected numbers")
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ModelFileError(f"{source}: array {key!r} has shape {a.shape}, expected {want}")
    return a.astype(dtype)


def _lbs_core(arrays, source, num_shape=None, shape_offset=0):
    """Template, faces, shape basis, J_regressor-derived joints, weights, parents of an SMPL-family file."""
    v = _array(arrays, "v_template", source, (None, 3))
    n_v = v.shape[0]
    faces = _array(arrays, "f", source, (None, 3), np.int64)
    shapedirs = _array(arrays, "shapedirs", source, (n_v, 3, None))
    jreg = _array(arrays, "J_regressor", source, (None, n_v))
    n_j = jreg.shape[0]
    weights = _array(arrays, "weights", source, (n_v, n_j))
    kin = _array(arrays, "kintree_table", source, (2, n_j), np.int64)
    parents = kin[0].copy()
    parents[0] = -1
    if np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n_j)):
        raise ModelFileError(f"{source}: array 'kintree_table' is not in tree order (parents[j] < j)")
    if faces.size and (faces.min() < 0 or faces.max() >= n_v):
        raise ModelFileError(f"{source}: array 'f' indexes vertices outside [0, {n_v})")
    if "posedirs" in arrays:
        logger.info("%s: pose-corrective blendshapes (posedirs) are ignored (paper §3.2)", source)
    stop = shapedirs.shape[2] if num_shape is None else min(shape_offset + num_shape, shapedirs.shape[2])
    sd = shapedirs[:, :, shape_offset:stop]
    joints = jreg @ v  # (J, V) @ (V, 3)
    jsd = np.einsum("jv,vak->jak", jreg, sd)  # rest joints linear in identity
    w = sp.csr_array(np.clip(weights, 0.0, None))
    w = sp.csr_array(w.multiply(1.0 / np.asarray(w.sum(axis=1)).reshape(-1, 1)))
    return v, faces, shapedirs, sd, joints, jsd, w, parents


def _joint_keypoints(prefix, names, n_v):
    n_j = len(names)
    reg = sp.csr_array((np.ones(n_j), (np.arange(n_j), n_v + np.arange(n_j))), shape=(n_j, n_v + n_j))
    return np.array([f"{prefix}/{n}" for n in names]), reg


def _make(name, v, faces, sd, ed, parents, names, joints, jsd, w, kind, block, part, nb, source, kp_prefix):
    from totalcapture.tasks.models.body_model import BodyModel

    kp_names, kp_reg = _joint_keypoints(kp_prefix, names, v.shape[0])
    try:
        return BodyModel(
            name=name,
            verts_template=v,
            faces=faces,
            shapedirs=sd,
            num_body_identity=nb,
            exprdirs=ed,
            parents=parents,
            joint_names=np.array(names),
            joints_template=joints,
            joint_shapedirs=jsd,
            skinning_weights=w,
            joint_frames_rest=np.broadcast_to(np.eye(3), (len(names), 3, 3)),
            rotation_kind=kind,
            pose_block=block,
            keypoint_names=kp_names,
            keypoint_regressor=kp_reg,
            vertex_part=np.full(v.shape[0], part),
            metadata={"source": str(source)},
        )
    except (ValueError, TypeError) as e:
        raise ModelFileError(f"{source}: {e}") from e


def _names(default, n_j):
    return list(default) if len(default) == n_j else [f"joint_{j}" for j in range(n_j)]


def load_smpl(path: str | Path, num_betas: int = 10, rigid_hands: bool = True) -> BodyModel:
    """A body part from an SMPL / SMPL+H .npz (keys v_template, shapedirs, J_regressor, weights,
    kintree_table, f). With `rigid_hands`, joints below the wrists (SMPL hand joints, SMPL+H fingers) are fixed
    (the Frankenstein grafts hand parts there anyway)."""
    from totalcapture.tasks.models.body_model import (
        BLOCK_BODY,
        BLOCK_FIXED,
        BLOCK_GLOBAL,
        PART_BODY,
        ROT_AXIS_ANGLE,
        ROT_FIXED,
    )

    path = Path(path)
    a = read_npz(path)
    v, faces, _, sd, joints, jsd, w, parents = _lbs_core(a, path, num_betas)
    n_j = parents.size
    names = _names(SMPLH_JOINT_NAMES if n_j == 52 else SMPL_JOINT_NAMES, n_j)
    kind = np.full(n_j, ROT_AXIS_ANGLE)
    block = np.full(n_j, BLOCK_BODY)
    block[0] = BLOCK_GLOBAL
    if rigid_hands and "left_wrist" in names:
        below = np.zeros(n_j, dtype=bool)
        for wrist in ("left_wrist", "right_wrist"):
            inside = np.zeros(n_j, dtype=bool)
            inside[names.index(wrist)] = True
            for j in range(1, n_j):
                inside[j] |= inside[parents[j]]
            inside[names.index(wrist)] = False
            below |= inside
        kind[below], block[below] = ROT_FIXED, BLOCK_FIXED
    ed = np.zeros((v.shape[0], 3, 0))
    return _make(
        "smplh" if n_j == 52 else "smpl",
        v,
        faces,
        sd,
        ed,
        parents,
        names,
        joints,
        jsd,
        w,
        kind,
        block,
        PART_BODY,
        sd.shape[2],
        path,
        "smpl",
    )


def load_mano(path: str | Path, side: str, betas: np.ndarray | None = None) -> BodyModel:
    """A hand part from a MANO .npz (keys v_template, shapedirs, J_regressor, weights, kintree_table, f):
    the shape is fixed at `betas` (default the mean; hands use bone scales), finger joints become Euler XYZ +
    bone-scale joints of the `side` ("left" / "right") hand block; the pose PCA (hands_components) is ignored."""
    from totalcapture.tasks.models.body_model import (
        BLOCK_GLOBAL,
        BLOCK_HAND_LEFT,
        BLOCK_HAND_RIGHT,
        PART_HAND_LEFT,
        PART_HAND_RIGHT,
        ROT_AXIS_ANGLE,
        ROT_EULER_SCALE,
    )

    if side not in ("left", "right"):
        raise ValueError(f"side: {side!r}, expected 'left' or 'right'")
    path = Path(path)
    a = read_npz(path)
    v, faces, shapedirs, _, _, _, w, parents = _lbs_core(a, path, 0)
    jreg = _array(a, "J_regressor", path, (None, v.shape[0]))
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).ravel()
        if b.size > shapedirs.shape[2]:
            raise ValueError(f"betas: {b.size} values, the file has {shapedirs.shape[2]} shape components")
        v = v + shapedirs[:, :, : b.size] @ b
    joints = jreg @ v
    n_j = parents.size
    names = _names(MANO_JOINT_NAMES, n_j)
    kind = np.full(n_j, ROT_EULER_SCALE)
    kind[0] = ROT_AXIS_ANGLE
    block = np.full(n_j, BLOCK_HAND_LEFT if side == "left" else BLOCK_HAND_RIGHT)
    block[0] = BLOCK_GLOBAL
    n_v = v.shape[0]
    part = PART_HAND_LEFT if side == "left" else PART_HAND_RIGHT
    return _make(
        f"mano_{side}",
        v,
        faces,
        np.zeros((n_v, 3, 0)),
        np.zeros((n_v, 3, 0)),
        parents,
        names,
        joints,
        np.zeros((n_j, 3, 0)),
        w,
        kind,
        block,
        part,
        0,
        path,
        f"mano_{side}",
    )


def load_flame(path: str | Path, num_shape: int = 300, num_expression: int = 100) -> BodyModel:
    """A face part from a FLAME .npz (keys v_template, shapedirs [shape then expression columns], J_regressor,
    weights, kintree_table, f): face identity = the first `num_shape` columns, expression = the next
    `num_expression`; the neck, jaw and eye joints are axis-angle joints."""
    from totalcapture.tasks.models.body_model import BLOCK_BODY, BLOCK_GLOBAL, PART_FACE, ROT_AXIS_ANGLE

    path = Path(path)
    a = read_npz(path)
    v, faces, shapedirs, sd, joints, jsd, w, parents = _lbs_core(a, path, num_shape)
    if shapedirs.shape[2] < num_shape + num_expression:
        raise ModelFileError(
            f"{path}: array 'shapedirs' has {shapedirs.shape[2]} components, expected at least "
            f"num_shape + num_expression = {num_shape + num_expression}"
        )
    ed = shapedirs[:, :, num_shape : num_shape + num_expression]
    if "expressiondirs" in a:
        logger.info("%s: ignoring 'expressiondirs'; expressions are read from shapedirs", path)
    n_j = parents.size
    names = _names(FLAME_JOINT_NAMES, n_j)
    kind = np.full(n_j, ROT_AXIS_ANGLE)
    block = np.full(n_j, BLOCK_BODY)
    block[0] = BLOCK_GLOBAL
    return _make("flame", v, faces, sd, ed, parents, names, joints, jsd, w, kind, block, PART_FACE, 0, path, "flame")
