"""BVH motion files of a fitted motion (the model's whole skeleton: body, both hands with every finger joint, the
face joints), and a reader with forward kinematics for checking them.

Conventions of the written file:
- Axes y-up, metres (`WORLD_TO_YUP` of the capture world, baked into the root): BVH has no unit field; importers
  such as Blender read the numbers as metres at scale 1.
- OFFSETs are the rest skeleton at the captured identity (model rest frame, which is y-up), the root's is 0.
- Rotation channels of every joint: ``Zrotation Xrotation Yrotation`` in degrees, i.e. the local rotation is
  ``Rz(z) @ Rx(x) @ Ry(y)`` (intrinsic ZXY, column vectors), relative to the parent, in the rest frame's axes.
  The root adds ``Xposition Yposition Zposition`` first: the world position of the root joint.
- Hand joints carry a per-axis bone scale in the model (paper §3.4), and per-frame fits may vary the identity
  (bone lengths), neither of which BVH can express with OFFSETs. A joint whose offset in its parent's frame
  moves over the frames gets position channels too (``Xposition Yposition Zposition`` before its rotations): its
  offset at that frame, which replaces OFFSET (OFFSET holds the value at the mean identity). Joint positions are
  then exact; rotations are the scale-free rotations.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError, Motion, check_writable
from totalcapture.tasks.geometry.rotations import euler_to_rotmat, rotmat_to_euler

EULER_ORDER = "ZXY"
"""Intrinsic order of the rotation channels (scipy's uppercase convention): R = Rz @ Rx @ Ry."""
_ROT_CHANNELS = [f"{a}rotation" for a in EULER_ORDER]
_POS_CHANNELS = ["Xposition", "Yposition", "Zposition"]


@dataclasses.dataclass(frozen=True)
class Bvh:
    """A parsed BVH file. names (J,), parents (J,) (-1 root), offsets (J, 3), channels: tuple of per-joint channel
    name tuples, motion (F, C) channel values in file order, frame_time seconds."""

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray
    frame_time: float


def _local_rotations(motion: Motion, rigid: bool) -> np.ndarray:
    """(F, J, 3, 3) local linear parts A_j per frame; with `rigid`, hand bone scales set to 1."""
    from totalcapture.tasks.models.lbs import local_linear_parts

    params = motion.params.copy()
    if rigid:
        for name in ("hand_left_scale", "hand_right_scale"):
            params[:, motion.model.param_slices[name]] = 1.0
    return np.stack([local_linear_parts(motion.model, p)[0] for p in params])


def bvh_tracks(motion: Motion):
    """(offsets (J, 3), root positions (F, 3), local rotations (F, J, 3, 3), per-joint positions (F, J, 3) with NaN
    where a joint needs no position channel) of the motion, y-up.

    A joint gets position channels when its offset in the parent's (scale-free) frame moves by more than 1 um over
    the frames: under a parent with a bone scale, or when the identity (hence the bone lengths) varies per frame."""
    from totalcapture.tasks.models.lbs import forward, kinematic_chain, rest_shape

    model = motion.model
    par = model.parents
    _, jr = rest_shape(model, motion.identity_params())
    offsets = np.zeros_like(jr)
    offsets[1:] = jr[1:] - jr[par[1:]]
    rot = _local_rotations(motion, rigid=True)
    rot[:, 0] = WORLD_TO_YUP @ rot[:, 0]
    n_f, n_j = motion.num_frames, model.num_joints
    joints = np.stack([forward(model, p).joints for p in motion.params]) @ WORLD_TO_YUP.T  # (F, J, 3) exact, y-up
    positions = np.zeros((n_f, n_j, 3))
    for f in range(n_f):
        q, _ = kinematic_chain(model, rot[f], jr)  # scale-free world rotations (root already y-up)
        rel = joints[f, 1:] - joints[f, par[1:]]  # (J-1, 3)
        positions[f, 1:] = np.einsum("jba,jb->ja", q[par[1:]], rel)  # in the parent's frame
    moves = np.abs(positions - offsets[None]).max(axis=(0, 2)) > 1e-6
    moves[0] = False
    positions[:, ~moves] = np.nan
    return offsets, joints[:, 0], rot, positions


def _sanitize(name: str) -> str:
    return re.sub(r"\s+", "_", name) or "joint"


def write_bvh(path: str | Path, motion: Motion, force: bool = False) -> Path:
    """Write `motion` as BVH (conventions in the module docstring)."""

    path = check_writable(path, force)
    model = motion.model
    offsets, root, rot, positions = bvh_tracks(motion)
    n_f, n_j = motion.num_frames, model.num_joints
    names = [_sanitize(str(n)) for n in model.joint_names]
    if len(set(names)) != n_j:
        raise ExportError(f"model {model.name!r}: joint names are not unique once spaces are replaced")
    euler = rotmat_to_euler(rot, EULER_ORDER, degrees=True)  # (F, J, 3)
    has_pos = ~np.isnan(positions[0, :, 0])
    children: list[list[int]] = [[] for _ in range(n_j)]
    for j in range(1, n_j):
        children[int(model.parents[j])].append(j)
    lines = ["HIERARCHY"]
    columns: list[np.ndarray] = []

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offsets[j, 0]:.6f} {offsets[j, 1]:.6f} {offsets[j, 2]:.6f}")
        chans = list(_ROT_CHANNELS)
        if j == 0:
            chans = _POS_CHANNELS + chans
            columns.append(root)
        elif has_pos[j]:
            chans = _POS_CHANNELS + chans
            columns.append(positions[:, j])
        columns.append(euler[:, j])
        lines.append(f"{pad}  CHANNELS {len(chans)} {' '.join(chans)}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            end = 0.5 * offsets[j]
            lines.extend(
                [
                    f"{pad}  End Site",
                    f"{pad}  {{",
                    f"{pad}    OFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}",
                    f"{pad}  }}",
                ]
            )
        lines.append(f"{pad}}}")

    emit(0, 0)
    data = np.concatenate(columns, axis=1)  # (F, C)
    lines += ["MOTION", f"Frames: {n_f}", f"Frame Time: {1.0 / motion.fps:.8f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in data]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file (any channel order and set). Errors name the file and the line."""
    path = Path(path)
    tokens = path.read_text().split()
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i = 0

    def fail(msg: str):
        raise ExportError(f"{path}: {msg} (token {i})")

    if not tokens or tokens[0] != "HIERARCHY":
        fail("not a BVH file: expected HIERARCHY first")
    i = 1
    pending_end = False
    while i < len(tokens) and tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            i += 2
        elif t == "End":
            pending_end = True
            i += 2
        elif t == "{":
            stack.append(-2 if pending_end else len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            pending_end = False
            i += 1
        elif t == "OFFSET":
            if not pending_end:
                offsets[-1] = [float(v) for v in tokens[i + 1 : i + 4]]
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            channels[-1] = tuple(tokens[i + 2 : i + 2 + n])
            i += 2 + n
        else:
            fail(f"unexpected {t!r} in HIERARCHY")
    if i >= len(tokens):
        fail("no MOTION section")
    n_f = int(tokens[i + 2])
    frame_time = float(tokens[i + 5])
    values = np.asarray(tokens[i + 6 :], dtype=np.float64)
    n_c = sum(len(c) for c in channels)
    if values.size != n_f * n_c:
        fail(f"MOTION has {values.size} values, expected {n_f} frames x {n_c} channels")
    return Bvh(
        tuple(names),
        np.asarray(parents),
        np.asarray(offsets, dtype=np.float64),
        tuple(channels),
        values.reshape(n_f, n_c),
        frame_time,
    )


def bvh_joint_positions(bvh: Bvh) -> np.ndarray:
    """(F, J, 3) world joint positions by forward kinematics: p_j = p_p + Q_p t_j, Q_j = Q_p R_j, where t_j is the
    joint's position channels if it has them, else its OFFSET (the root: OFFSET + its channels), and R_j the product of its rotation channels in
    file order."""

    n_f, n_j = bvh.motion.shape[0], len(bvh.names)
    q = np.zeros((n_f, n_j, 3, 3))
    p = np.zeros((n_f, n_j, 3))
    col = 0
    for j in range(n_j):
        chans = bvh.channels[j]
        vals = bvh.motion[:, col : col + len(chans)]
        col += len(chans)
        t = np.broadcast_to(bvh.offsets[j], (n_f, 3)).copy()
        pos = [k for k, c in enumerate(chans) if c.endswith("position")]
        if pos:
            given = np.zeros((n_f, 3))
            for k in pos:
                given[:, "XYZ".index(chans[k][0])] = vals[:, k]
            t = t + given if bvh.parents[j] < 0 else given  # the root's channels add to OFFSET, others replace it
        rots = [(c[0], vals[:, k]) for k, c in enumerate(chans) if c.endswith("rotation")]
        r = np.broadcast_to(np.eye(3), (n_f, 3, 3)).copy()
        if rots:
            order = "".join(a for a, _ in rots)
            r = euler_to_rotmat(np.stack([v for _, v in rots], axis=1), order, degrees=True)
        parent = bvh.parents[j]
        if parent < 0:
            p[:, j], q[:, j] = t, r
        else:
            p[:, j] = p[:, parent] + np.einsum("fab,fb->fa", q[:, parent], t)
            q[:, j] = q[:, parent] @ r
    return p
