"""The generic linear-blend-skinning body model: a frozen dataclass of arrays and its parameter layout.

Conventions (stated once, used by `tasks.models.lbs`, `tasks.models.frankenstein` and `pipeline.io.model_files`):

- Units: metres, radians; column vectors; right-handed model frame (any axes; +Y up for the Anny parts).
- Vertex sets. A model has ``V`` *internal* vertices (the ones that are skinned) and ``V_out`` *output*
  vertices (the mesh the user sees). For an ordinary model they are the same (``blend is None``). For a
  Frankenstein model the internal vertices are the stacked part vertices ``[body; face; hand_left; hand_right]``
  and the output mesh is ``verts_out = blend @ verts_internal`` (the paper's matrix C).
- Joints. ``parents[0] = -1`` and ``parents[j] < j`` (tree order). A joint's world transform is
  ``G_j = G_parent(j) @ [[A_j, J_j - J_parent(j)], [0, 1]]`` (``G_root = [[A_0, J_0], [0, 1]]``), with the rest
  joints ``J = joints_template + joint_shapedirs @ identity`` and the local linear part
  ``A_j = F_j @ R_j @ F_j^T`` where ``F_j = joint_frames_rest[j]`` (so pose rotations are expressed in the joint's
  rest frame) and ``R_j`` is, by ``rotation_kind[j]``:
  ``ROT_AXIS_ANGLE`` (0): ``rotvec_to_rotmat(theta_j)``;
  ``ROT_EULER_SCALE`` (1): ``euler_xyz_to_rotmat(theta_j) @ diag(scale_j)`` (paper §3.4, hand joints);
  ``ROT_FIXED`` (2): identity (the joint follows its parent rigidly).
  The root's rotation is ``global_rotation`` in model axes (``F_0`` is not applied to the root).
- Skinning: ``v_i = translation + sum_j w_ij G_j [v_rest_i - J_j; 1]`` with
  ``v_rest = verts_template + shapedirs @ identity + exprdirs @ expression``.
- Keypoints: ``keypoints = keypoint_regressor @ [verts_out; joints_world]``; the regressor is a sparse
  ``(K, V_out + J)`` map whose first ``V_out`` columns weight posed output vertices and whose last ``J`` columns
  weight posed joint centres. A keypoint that is a joint centre is a single 1 in column ``V_out + j`` (exact,
  no approximation); a surface keypoint is a barycentric row over vertices.

Parameter blocks (`BLOCK_NAMES`, packed in this order into one float64 vector; a block a model lacks has size 0):
  translation (3) metres; global_rotation (3) rotation vector of the root, radians;
  body_pose (3 * n_body) rotation vectors of the ``pose_block == BLOCK_BODY`` joints in joint order;
  hand_left_pose / hand_right_pose (3 * n_hand) Euler XYZ angles of the hand joints in joint order;
  hand_left_scale / hand_right_scale (3 * n_hand) per-axis bone scales of the same joints, 1 = rest;
  body_identity (num_body_identity) and face_identity (Ks - num_body_identity) coefficients of the columns of
  ``shapedirs``; face_expression (Ke) coefficients of ``exprdirs``.
"""

from __future__ import annotations

import dataclasses
import logging
from functools import cached_property
from types import MappingProxyType
from typing import Any

import numpy as np
import scipy.sparse as sp

logger = logging.getLogger(__name__)

ROT_AXIS_ANGLE = 0
ROT_EULER_SCALE = 1
ROT_FIXED = 2

BLOCK_FIXED = -1
BLOCK_GLOBAL = 0
BLOCK_BODY = 1
BLOCK_HAND_LEFT = 2
BLOCK_HAND_RIGHT = 3

PART_BODY = 0
PART_FACE = 1
PART_HAND_LEFT = 2
PART_HAND_RIGHT = 3
PART_NAMES = ("body", "face", "hand_left", "hand_right")

BLOCK_NAMES = (
    "translation",
    "global_rotation",
    "body_pose",
    "hand_left_pose",
    "hand_right_pose",
    "hand_left_scale",
    "hand_right_scale",
    "body_identity",
    "face_identity",
    "face_expression",
)

# Blocks whose natural shape is (n_joints, 3).
_PER_JOINT_BLOCKS = {
    "body_pose": BLOCK_BODY,
    "hand_left_pose": BLOCK_HAND_LEFT,
    "hand_right_pose": BLOCK_HAND_RIGHT,
    "hand_left_scale": BLOCK_HAND_LEFT,
    "hand_right_scale": BLOCK_HAND_RIGHT,
}


def _as_csr(name: str, value: Any, shape: tuple[int, int]) -> sp.csr_array:
    if not sp.issparse(value):
        raise TypeError(f"{name}: expected a scipy.sparse matrix of shape {shape}, got {type(value).__name__}")
    m = sp.csr_array(value, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{name}: shape {m.shape}, expected {shape}")
    m.sum_duplicates()
    m.sort_indices()
    return m


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class BodyModel:
    """A linear-blend-skinning model (body, part, Frankenstein or ground truth); see the module docstring.

    Sizes: V internal vertices, V_out output vertices, T triangles, J joints, Ks identity and Ke expression
    components, K keypoints.
    """

    name: str
    """Short model name, e.g. "frankenstein", "anny_body", "smpl"."""
    verts_template: np.ndarray
    """(V, 3) float64, metres: internal vertices at mean identity, neutral expression, rest pose."""
    faces: np.ndarray
    """(T, 3) int32: triangles indexing the *output* vertices, counter-clockwise seen from outside."""
    shapedirs: np.ndarray
    """(V, 3, Ks) float64, metres per unit coefficient: identity basis; columns [0, num_body_identity) are the
    body identity, the rest the face identity."""
    num_body_identity: int
    """Number of leading `shapedirs` columns that form the body_identity block."""
    exprdirs: np.ndarray
    """(V, 3, Ke) float64, metres per unit coefficient: facial expression basis (Ke may be 0)."""
    parents: np.ndarray
    """(J,) int32: parent joint, parents[0] = -1, parents[j] < j."""
    joint_names: np.ndarray
    """(J,) str: unique joint names."""
    joints_template: np.ndarray
    """(J, 3) float64, metres: rest joint centres at mean identity."""
    joint_shapedirs: np.ndarray
    """(J, 3, Ks) float64: rest joint centres are joints_template + joint_shapedirs @ identity."""
    skinning_weights: sp.csr_array
    """(V, J) CSR float64: LBS weights of internal vertices, rows sum to 1."""
    joint_frames_rest: np.ndarray
    """(J, 3, 3) float64: rotation whose columns are the joint's local axes in the model frame at rest
    (identity for world-aligned SMPL-like joints)."""
    rotation_kind: np.ndarray
    """(J,) int8: ROT_AXIS_ANGLE (0), ROT_EULER_SCALE (1) or ROT_FIXED (2)."""
    pose_block: np.ndarray
    """(J,) int8: which parameter block drives the joint: BLOCK_GLOBAL (0, root only), BLOCK_BODY (1),
    BLOCK_HAND_LEFT (2), BLOCK_HAND_RIGHT (3), BLOCK_FIXED (-1). Axis-angle joints are global/body, Euler joints
    are hand joints, fixed joints have no block."""
    keypoint_names: np.ndarray
    """(K,) str: keypoint names (e.g. "body25/nose", "hand_left/4")."""
    keypoint_regressor: sp.csr_array
    """(K, V_out + J) CSR float64: keypoints = regressor @ [verts_out; joints_world] (see module docstring)."""
    vertex_part: np.ndarray
    """(V_out,) int8: part label of each output vertex, PART_BODY/FACE/HAND_LEFT/HAND_RIGHT."""
    blend: sp.csr_array | None = None
    """(V_out, V) CSR float64 or None: output vertices = blend @ internal vertices (rows sum to 1); None means
    the identity (V_out = V)."""
    metadata: MappingProxyType = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    """Free-form JSON-serialisable information (source, version, license, notes)."""

    def __post_init__(self) -> None:
        f = self._fix
        verts = np.asarray(self.verts_template, dtype=np.float64)
        if verts.ndim != 2 or verts.shape[1] != 3 or verts.shape[0] == 0:
            raise ValueError(f"verts_template: shape {verts.shape}, expected (V, 3) with V > 0")
        n_v = verts.shape[0]
        f("verts_template", verts)
        parents = np.asarray(self.parents)
        if parents.ndim != 1 or parents.shape[0] == 0:
            raise ValueError(f"parents: shape {parents.shape}, expected (J,) with J > 0")
        n_j = parents.shape[0]
        parents = parents.astype(np.int32)
        if parents[0] != -1:
            raise ValueError(f"parents: parents[0] = {parents[0]}, expected -1 (the root)")
        bad = np.nonzero((parents[1:] < 0) | (parents[1:] >= np.arange(1, n_j)))[0]
        if bad.size:
            j = int(bad[0]) + 1
            raise ValueError(f"parents: parents[{j}] = {parents[j]}, expected 0 <= parents[j] < {j} (tree order)")
        f("parents", parents)
        shapedirs = np.asarray(self.shapedirs, dtype=np.float64)
        if shapedirs.ndim != 3 or shapedirs.shape[:2] != (n_v, 3):
            raise ValueError(f"shapedirs: shape {shapedirs.shape}, expected ({n_v}, 3, Ks)")
        n_s = shapedirs.shape[2]
        f("shapedirs", shapedirs)
        nb = int(self.num_body_identity)
        if not 0 <= nb <= n_s:
            raise ValueError(f"num_body_identity: {nb}, expected 0 <= value <= Ks = {n_s}")
        object.__setattr__(self, "num_body_identity", nb)
        exprdirs = np.asarray(self.exprdirs, dtype=np.float64)
        if exprdirs.ndim != 3 or exprdirs.shape[:2] != (n_v, 3):
            raise ValueError(f"exprdirs: shape {exprdirs.shape}, expected ({n_v}, 3, Ke)")
        f("exprdirs", exprdirs)
        names = np.asarray(self.joint_names).astype(str)
        if names.shape != (n_j,):
            raise ValueError(f"joint_names: shape {names.shape}, expected ({n_j},)")
        if len(set(names.tolist())) != n_j:
            raise ValueError("joint_names: names must be unique")
        f("joint_names", names)
        jt = np.asarray(self.joints_template, dtype=np.float64)
        if jt.shape != (n_j, 3):
            raise ValueError(f"joints_template: shape {jt.shape}, expected ({n_j}, 3)")
        f("joints_template", jt)
        jsd = np.asarray(self.joint_shapedirs, dtype=np.float64)
        if jsd.shape != (n_j, 3, n_s):
            raise ValueError(f"joint_shapedirs: shape {jsd.shape}, expected ({n_j}, 3, {n_s})")
        f("joint_shapedirs", jsd)
        w = _as_csr("skinning_weights", self.skinning_weights, (n_v, n_j))
        row_sums = np.asarray(w.sum(axis=1)).ravel()
        worst = int(np.argmax(np.abs(row_sums - 1.0)))
        if abs(row_sums[worst] - 1.0) > 1e-6:
            raise ValueError(
                f"skinning_weights: row {worst} sums to {row_sums[worst]:.6g}, expected every row to sum to 1"
            )
        if w.nnz and w.data.min() < 0:
            raise ValueError(f"skinning_weights: negative weight {w.data.min():.3g}, expected weights >= 0")
        object.__setattr__(self, "skinning_weights", w)
        frames = np.asarray(self.joint_frames_rest, dtype=np.float64)
        if frames.shape != (n_j, 3, 3):
            raise ValueError(f"joint_frames_rest: shape {frames.shape}, expected ({n_j}, 3, 3)")
        ortho = np.abs(np.einsum("jab,jac->jbc", frames, frames) - np.eye(3)).max(axis=(1, 2))
        if ortho.max() > 1e-6 or np.any(np.linalg.det(frames) < 0):
            j = int(np.argmax(ortho))
            raise ValueError(f"joint_frames_rest: frame of joint {j} is not a rotation matrix")
        f("joint_frames_rest", frames)
        kind = np.asarray(self.rotation_kind).astype(np.int8)
        block = np.asarray(self.pose_block).astype(np.int8)
        if kind.shape != (n_j,) or block.shape != (n_j,):
            raise ValueError(f"rotation_kind / pose_block: shapes {kind.shape} / {block.shape}, expected ({n_j},) each")
        allowed = {
            ROT_AXIS_ANGLE: (BLOCK_GLOBAL, BLOCK_BODY),
            ROT_EULER_SCALE: (BLOCK_HAND_LEFT, BLOCK_HAND_RIGHT),
            ROT_FIXED: (BLOCK_FIXED,),
        }
        for j in range(n_j):
            k, b = int(kind[j]), int(block[j])
            if k not in allowed or b not in allowed[k]:
                raise ValueError(
                    f"rotation_kind / pose_block: joint {j} ({names[j]}) has kind {k} and block {b}; expected "
                    "axis-angle (0) with block 0/1, Euler (1) with block 2/3, or fixed (2) with block -1"
                )
            if (b == BLOCK_GLOBAL) != (j == 0):
                raise ValueError(
                    f"pose_block: joint {j} ({names[j]}) has block {b}; the root and only the root uses "
                    "BLOCK_GLOBAL (0)"
                )
        f("rotation_kind", kind)
        f("pose_block", block)
        if self.blend is None:
            n_out = n_v
        else:
            if not sp.issparse(self.blend):
                raise TypeError(f"blend: expected a scipy.sparse matrix or None, got {type(self.blend).__name__}")
            n_out = self.blend.shape[0]
            c = _as_csr("blend", self.blend, (n_out, n_v))
            rs = np.asarray(c.sum(axis=1)).ravel()
            worst = int(np.argmax(np.abs(rs - 1.0))) if n_out else 0
            if n_out and abs(rs[worst] - 1.0) > 1e-9:
                raise ValueError(f"blend: row {worst} sums to {rs[worst]:.9g}, expected every row to sum to 1")
            object.__setattr__(self, "blend", c)
        faces = np.asarray(self.faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces: shape {faces.shape}, expected (T, 3)")
        faces = faces.astype(np.int32)
        if faces.size and (faces.min() < 0 or faces.max() >= n_out):
            raise ValueError(f"faces: indices in [{faces.min()}, {faces.max()}], expected in [0, {n_out})")
        f("faces", faces)
        kp_names = np.asarray(self.keypoint_names).astype(str).reshape(-1)
        f("keypoint_names", kp_names)
        reg = _as_csr("keypoint_regressor", self.keypoint_regressor, (kp_names.shape[0], n_out + n_j))
        object.__setattr__(self, "keypoint_regressor", reg)
        part = np.asarray(self.vertex_part).astype(np.int8)
        if part.shape != (n_out,):
            raise ValueError(f"vertex_part: shape {part.shape}, expected ({n_out},)")
        if part.size and (part.min() < 0 or part.max() >= len(PART_NAMES)):
            raise ValueError(f"vertex_part: labels in [{part.min()}, {part.max()}], expected 0..{len(PART_NAMES) - 1}")
        f("vertex_part", part)
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    def _fix(self, name: str, value: np.ndarray) -> None:
        object.__setattr__(self, name, _frozen(value))

    # ----------------------------------------------------------------------------------------------- sizes
    @property
    def num_verts(self) -> int:
        """V, the number of internal (skinned) vertices."""
        return self.verts_template.shape[0]

    @property
    def num_verts_out(self) -> int:
        """V_out, the number of output vertices."""
        return self.num_verts if self.blend is None else self.blend.shape[0]

    @property
    def num_joints(self) -> int:
        return self.parents.shape[0]

    @property
    def num_identity(self) -> int:
        """Ks, all identity components (body then face)."""
        return self.shapedirs.shape[2]

    @property
    def num_expression(self) -> int:
        return self.exprdirs.shape[2]

    @property
    def num_keypoints(self) -> int:
        return self.keypoint_names.shape[0]

    def joint_index(self, name: str) -> int:
        """Index of the joint called `name`."""
        hits = np.nonzero(self.joint_names == name)[0]
        if hits.size == 0:
            raise ValueError(f"joint name {name!r} not in model {self.name!r}; joints: {list(self.joint_names)}")
        return int(hits[0])

    # -------------------------------------------------------------------------------------- parameter layout
    def block_joints(self, block: str) -> np.ndarray:
        """Joint indices (in joint order) driven by a per-joint block such as "body_pose"."""
        if block not in _PER_JOINT_BLOCKS:
            raise ValueError(f"block: {block!r}, expected one of {sorted(_PER_JOINT_BLOCKS)}")
        return np.nonzero(self.pose_block == _PER_JOINT_BLOCKS[block])[0]

    @cached_property
    def block_sizes(self) -> MappingProxyType:
        """Block name -> number of scalar parameters, in packing order."""
        n_body = int(np.count_nonzero(self.pose_block == BLOCK_BODY))
        n_left = int(np.count_nonzero(self.pose_block == BLOCK_HAND_LEFT))
        n_right = int(np.count_nonzero(self.pose_block == BLOCK_HAND_RIGHT))
        sizes = {
            "translation": 3,
            "global_rotation": 3,
            "body_pose": 3 * n_body,
            "hand_left_pose": 3 * n_left,
            "hand_right_pose": 3 * n_right,
            "hand_left_scale": 3 * n_left,
            "hand_right_scale": 3 * n_right,
            "body_identity": self.num_body_identity,
            "face_identity": self.num_identity - self.num_body_identity,
            "face_expression": self.num_expression,
        }
        return MappingProxyType(sizes)

    @cached_property
    def param_slices(self) -> MappingProxyType:
        """Block name -> slice into the packed parameter vector."""
        out, start = {}, 0
        for name in BLOCK_NAMES:
            out[name] = slice(start, start + self.block_sizes[name])
            start += self.block_sizes[name]
        return MappingProxyType(out)

    @property
    def num_params(self) -> int:
        """P, the length of the packed parameter vector."""
        return sum(self.block_sizes.values())

    def default_params(self) -> np.ndarray:
        """(P,) float64: rest pose, unit bone scales, mean identity, neutral expression, zero translation."""
        p = np.zeros(self.num_params)
        p[self.param_slices["hand_left_scale"]] = 1.0
        p[self.param_slices["hand_right_scale"]] = 1.0
        return p

    def pack_params(self, **blocks: np.ndarray) -> np.ndarray:
        """(P,) float64 from named blocks (any shape with the right number of entries); missing -> default."""
        p = self.default_params()
        for name, value in blocks.items():
            if name not in self.param_slices:
                raise ValueError(f"pack_params: unknown block {name!r}, expected one of {BLOCK_NAMES}")
            v = np.asarray(value, dtype=np.float64).ravel()
            if v.size != self.block_sizes[name]:
                raise ValueError(f"pack_params: block {name!r} has {v.size} values, expected {self.block_sizes[name]}")
            p[self.param_slices[name]] = v
        return p

    def unpack_params(self, params: np.ndarray) -> dict[str, np.ndarray]:
        """Named blocks (views) of a packed (P,) vector; per-joint blocks are shaped (n_joints, 3)."""
        params = np.asarray(params, dtype=np.float64)
        if params.shape != (self.num_params,):
            raise ValueError(f"params: shape {params.shape}, expected ({self.num_params},) for model {self.name!r}")
        out = {}
        for name in BLOCK_NAMES:
            v = params[self.param_slices[name]]
            out[name] = v.reshape(-1, 3) if name in _PER_JOINT_BLOCKS else v
        return out

    # ------------------------------------------------------------------------------------- derived structure
    @cached_property
    def joint_param_columns(self) -> np.ndarray:
        """(J, 6) int64: packed-vector columns of each joint's 3 rotation and 3 scale parameters, -1 if none."""
        cols = -np.ones((self.num_joints, 6), dtype=np.int64)
        cols[0, :3] = self.param_slices["global_rotation"].start + np.arange(3)
        for pose_name, scale_name in (
            ("body_pose", None),
            ("hand_left_pose", "hand_left_scale"),
            ("hand_right_pose", "hand_right_scale"),
        ):
            joints = self.block_joints(pose_name)
            base = self.param_slices[pose_name].start
            cols[joints, :3] = base + 3 * np.arange(joints.size)[:, None] + np.arange(3)
            if scale_name is not None:
                base = self.param_slices[scale_name].start
                cols[joints, 3:] = base + 3 * np.arange(joints.size)[:, None] + np.arange(3)
        return cols

    def with_changes(self, **changes: Any) -> BodyModel:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)
