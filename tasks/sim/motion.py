"""Pose sequences (30 fps, smooth, within natural joint ranges) for the simulator's motion presets.

Presets: ``gesture`` (arm gestures, torso twist, head turns, a weight shift, slow drift of the root), ``static``
(standing, breathing) and ``hands`` (hands held in front of the chest: open/close, pointing, counting). Fingers and
face move in every preset: talking jaw, smiles, blinks, brows (through the model's expression basis, by facial
action name when the model lists them in ``metadata["facial_actions"]``).

The motion is written as *local rotations in the model's rest axes* for named joints (found by name patterns
that match the Anny rig and SMPL-like rigs), then converted to the model's parameterisation
(``A_j = F_j R_j F_j^T``: rotation vector of ``F^T A F`` for body joints, intrinsic XYZ Euler angles for hand
joints). Directions are taken from the rest geometry (bone directions, palm normals from the rest keypoints), so
the same code poses any rest pose (T-pose, A-pose). Model frame: +Y up, +Z forward, +X the subject's left.
All signals are sums of sinusoids or smoothstep blends of key poses, hence smooth.
"""

from __future__ import annotations

import logging
import re

import numpy as np
from totalcapture.schemas.keypoints import HAND_21, TOTAL_137
from totalcapture.tasks.geometry.rotations import rotmat_to_euler_xyz, rotmat_to_rotvec, rotvec_to_rotmat
from totalcapture.tasks.models.body_model import BLOCK_HAND_LEFT, BLOCK_HAND_RIGHT, BodyModel
from totalcapture.tasks.models.lbs import forward, rest_shape

log = logging.getLogger(__name__)

PRESETS = ("gesture", "static", "hands")

_PATTERNS = {
    "spine": r"^spine\d*$|^spine\d*\b|^chest$",
    "neck": r"^neck\d*$",
    "head": r"^head$",
    "upperarm": r"^upperarm01\.{s}$|^{side}_shoulder$",
    "forearm": r"^lowerarm01\.{s}$|^{side}_elbow$",
    "wrist": r"^wrist\.{s}$|^{side}_wrist$",
    "thigh": r"^upperleg01\.{s}$|^{side}_hip$",
    "shin": r"^lowerleg01\.{s}$|^{side}_knee$",
}
_FINGER_WORDS = {"thumb": 0, "index": 1, "middle": 2, "ring": 3, "pinky": 4, "little": 4}


def _find(model: BodyModel, pattern: str) -> list[int]:
    rx = re.compile(pattern)
    return [j for j, n in enumerate(model.joint_names) if rx.search(str(n))]


def _one(model: BodyModel, key: str, side: str | None = None) -> int | None:
    pat = _PATTERNS[key]
    if side is not None:
        pat = pat.format(s=side[0].upper(), side=side)
    hits = _find(model, pat)
    if not hits:
        log.debug("model %s: no joint for %s (%s); that part of the motion is skipped", model.name, key, side)
        return None
    return hits[0]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation about unit `axis` (3,) by `angle` (...,) radians."""
    return rotvec_to_rotmat(np.asarray(angle)[..., None] * _unit(np.asarray(axis, dtype=np.float64)))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3) minimal rotations taking directions a (..., 3) to b (..., 3)."""
    a, b = _unit(a), _unit(b)
    a, b = np.broadcast_arrays(a, b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.einsum("...i,...i->...", a, b)
    angle = np.arctan2(s, c)
    return rotvec_to_rotmat(_unit(axis) * angle[..., None])


def _wave(t: np.ndarray, rng: np.random.Generator, freqs: tuple[float, ...]) -> np.ndarray:
    """Smooth signal in [-1, 1]: normalised sum of sinusoids at `freqs` (Hz) with random phases."""
    phases = rng.uniform(0, 2 * np.pi, len(freqs))
    amps = rng.uniform(0.5, 1.0, len(freqs))
    s = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in zip(amps, freqs, phases))
    return s / amps.sum()


def _bumps(t: np.ndarray, rng: np.random.Generator, every: tuple[float, float], width: float) -> np.ndarray:
    """Sum of Gaussian bumps (peak 1, sigma `width` s) at random times spaced `every` seconds apart."""
    times, x = [], rng.uniform(0.2, every[1])
    while x < t[-1] + 3 * width + every[1]:
        times.append(x)
        x += rng.uniform(*every)
    out = np.zeros_like(t)
    for tb in times:
        out += np.exp(-0.5 * ((t - tb) / width) ** 2)
    return np.clip(out, 0.0, 1.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keyframes(t: np.ndarray, keys: np.ndarray, hold: float, move: float) -> np.ndarray:
    """Cycle through key values (n_keys, D): hold each `hold` s, blend to the next over `move` s (smoothstep)."""
    period = hold + move
    k = np.floor(t / period).astype(np.int64)
    phase = (t - k * period - hold) / move
    a, b = keys[k % len(keys)], keys[(k + 1) % len(keys)]
    w = _smoothstep(phase)[:, None]
    return (1 - w) * a + w * b


# ------------------------------------------------------------------------------------------------- hands
# finger curls (thumb, index, middle, ring, little) of the hand shapes, 0 = straight, 1 = fully curled
HAND_SHAPES = {
    "open": (0.05, 0.0, 0.0, 0.0, 0.0),
    "relaxed": (0.25, 0.25, 0.3, 0.35, 0.4),
    "fist": (0.8, 1.0, 1.0, 1.0, 1.0),
    "point": (0.7, 0.0, 1.0, 1.0, 1.0),
    "one": (0.8, 0.0, 1.0, 1.0, 1.0),
    "two": (0.8, 0.0, 0.0, 1.0, 1.0),
    "three": (0.8, 0.0, 0.0, 0.0, 1.0),
    "four": (0.8, 0.0, 0.0, 0.0, 0.0),
    "five": (0.0, 0.0, 0.0, 0.0, 0.0),
}
_MAX_FLEX = np.array([[0.5, 0.6, 0.8], [1.3, 1.6, 1.1], [1.3, 1.6, 1.1], [1.3, 1.6, 1.1], [1.3, 1.6, 1.1]])
"""(finger, joint) maximal flexion, radians (MCP, PIP, DIP; thumb CMC, MCP, IP): within natural ranges."""


def _finger_of(name: str) -> tuple[int, int] | None:
    m = re.search(r"finger(\d)-(\d)", name)
    if m:
        return int(m[1]) - 1, int(m[2]) - 1
    m = re.search(r"(thumb|index|middle|ring|pinky|little)(\d)", name)
    if m:
        return _FINGER_WORDS[m[1]], int(m[2]) - 1
    return None


def _hand_geometry(keypoints_rest: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Palm normal (pointing out of the palm) and the pinky-to-index direction of one hand at rest."""
    sl = TOTAL_137.slices["hand_left" if side == "left" else "hand_right"]
    h = keypoints_rest[sl]
    f = h[HAND_21.index("Middle1")] - h[HAND_21.index("Wrist")]
    s = h[HAND_21.index("Index1")] - h[HAND_21.index("Little1")]
    sign = 1.0 if side == "left" else -1.0
    return _unit(sign * np.cross(f, s)), _unit(s)


# ------------------------------------------------------------------------------------------------- motion
def random_identity(model: BodyModel, rng: np.random.Generator, scale: float) -> dict[str, np.ndarray]:
    """Identity blocks (body_identity, face_identity) drawn from N(0, scale^2), clipped to +-2.5."""
    out = {}
    for name in ("body_identity", "face_identity"):
        n = model.block_sizes[name]
        out[name] = np.clip(rng.normal(scale=scale, size=n), -2.5, 2.5)
    return out


def make_motion(
    model: BodyModel, n_frames: int, fps: float, preset: str, rng: np.random.Generator, scale_identity: float = 0.8
) -> np.ndarray:
    """A pose sequence of `model` in its own frame (y up), standing at the model origin.

    Args:
        model: the body model (rig found by joint names, hands and face by TOTAL_137 keypoints / action names).
        n_frames: number of frames; fps: frames per second.
        preset: one of PRESETS.
        rng: random generator (identity, phases, timings).
        scale_identity: standard deviation of the identity coefficients.

    Returns:
        (frame, P) float64 packed parameters (identity fixed over the sequence).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r}, expected one of {PRESETS}")
    if n_frames < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    identity = random_identity(model, rng, scale_identity)
    p0 = model.pack_params(**identity)
    _, joints_rest = rest_shape(model, p0)
    kp_rest = forward(model, p0).keypoints if model.num_keypoints == len(TOTAL_137) else None
    t = np.arange(n_frames) / fps
    n_j = model.num_joints
    local = np.broadcast_to(np.eye(3), (n_frames, n_j, 3, 3)).copy()  # local rotations, rest model axes
    root = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    trans = np.zeros((n_frames, 3))
    ex, ey, ez = np.eye(3)

    def apply(j: int | None, rot: np.ndarray) -> None:
        if j is not None:
            local[:, j] = rot @ local[:, j]

    gesture = preset == "gesture"
    static = preset == "static"
    hands = preset == "hands"

    # ---- root: facing drift, weight shift, drift of the root
    shift = _wave(t, rng, (0.18,)) if gesture else np.zeros_like(t)
    yaw = (0.25 * _wave(t, rng, (0.04, 0.07)) if gesture else 0.03 * _wave(t, rng, (0.05,))) + 0.0
    roll = 0.035 * shift
    root = axis_angle(ey, yaw) @ axis_angle(ez, roll)
    if gesture:
        trans[:, 0] = 0.12 * _wave(t, rng, (0.03, 0.05)) + 0.04 * shift
        trans[:, 2] = 0.10 * _wave(t, rng, (0.025, 0.045))
    trans[:, 1] = -0.01 * (1 - np.cos(roll * 10))  # hips drop slightly with the shift

    # ---- legs: keep them vertical under the roll, bend the unweighted knee
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        thigh, shin = _one(model, "thigh", side), _one(model, "shin", side)
        bend = 0.12 * np.clip(sgn * shift, 0.0, None) + (0.03 if not static else 0.02)
        apply(thigh, axis_angle(ex, -0.5 * bend) @ axis_angle(ez, -roll))
        apply(shin, axis_angle(ex, bend))

    # ---- torso twist and breathing, head turns
    spine = _find(model, _PATTERNS["spine"])
    twist = 0.35 * _wave(t, rng, (0.1, 0.17)) if gesture else 0.02 * _wave(t, rng, (0.1,))
    lean = 0.05 * _wave(t, rng, (0.08,)) + 0.015 * np.sin(2 * np.pi * 0.25 * t) + (0.08 if hands else 0.0)
    for j in spine:
        apply(j, axis_angle(ey, twist / len(spine)) @ axis_angle(ex, lean / len(spine)))
    neck = _find(model, _PATTERNS["neck"])
    head = _one(model, "head")
    head_joints = neck + ([head] if head is not None else [])
    if gesture:
        h_yaw, h_pitch = 0.6 * _wave(t, rng, (0.11, 0.19)), 0.18 * _wave(t, rng, (0.15, 0.23))
    elif hands:
        h_yaw, h_pitch = 0.15 * _wave(t, rng, (0.1,)), 0.25 + 0.08 * _wave(t, rng, (0.13,))
    else:
        h_yaw, h_pitch = 0.08 * _wave(t, rng, (0.07,)), 0.04 * _wave(t, rng, (0.09,))
    for j in head_joints:
        apply(j, axis_angle(ey, (h_yaw - twist) / len(head_joints)) @ axis_angle(ex, h_pitch / len(head_joints)))

    # ---- arms
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        ua, fa, wr = _one(model, "upperarm", side), _one(model, "forearm", side), _one(model, "wrist", side)
        if ua is None or fa is None:
            continue
        d_ua = joints_rest[fa] - joints_rest[ua]
        d_fa = (joints_rest[wr] if wr is not None else joints_rest[fa] + d_ua) - joints_rest[fa]
        if gesture:
            abd = 0.3 + 0.5 * (0.5 + 0.5 * _wave(t, rng, (0.09, 0.21)))
            flex = 0.1 + 1.0 * (0.5 + 0.5 * _wave(t, rng, (0.13, 0.27))) ** 2
            elbow = 0.25 + 1.1 * (0.5 + 0.5 * _wave(t, rng, (0.17, 0.31)))
        elif hands:
            abd = 0.25 + 0.05 * _wave(t, rng, (0.1,))
            flex = 0.65 + 0.08 * _wave(t, rng, (0.12,))
            elbow = 1.2 + 0.12 * _wave(t, rng, (0.15,))
        else:
            abd = 0.28 + 0.02 * _wave(t, rng, (0.1,))
            flex = 0.08 + 0.02 * _wave(t, rng, (0.1,))
            elbow = 0.3 + 0.03 * _wave(t, rng, (0.12,))
        down = np.array([0.0, -1.0, 0.0])
        target = np.einsum("fab,b->fa", axis_angle(ex, -flex) @ axis_angle(ez, sgn * abd), down)
        apply(ua, rotation_between(d_ua, target))
        apply(fa, axis_angle(np.cross(d_fa, ez), elbow))
        if wr is not None:
            w_flex = 0.25 * _wave(t, rng, (0.2, 0.37)) if not static else 0.05 * _wave(t, rng, (0.1,))
            apply(wr, axis_angle(np.cross(d_fa, ez), w_flex))

    # ---- fingers
    curls = {}
    if kp_rest is not None:
        for side, block in (("left", BLOCK_HAND_LEFT), ("right", BLOCK_HAND_RIGHT)):
            if hands:
                names = ("open", "fist", "point", "one", "two", "three", "four", "five", "relaxed")
                keys = np.array([HAND_SHAPES[n] for n in names])
                shift_t = rng.uniform(0, 1.0)
                curl = _keyframes(t + shift_t, keys, hold=0.45, move=0.35)
            else:
                amp = 0.35 if gesture else 0.15
                base = np.array(HAND_SHAPES["relaxed"])
                common = _wave(t, rng, (0.3, 0.55))
                curl = base + amp * (0.5 + 0.5 * common)[:, None] * np.linspace(0.8, 1.2, 5)
                curl += 0.08 * np.stack([_wave(t, rng, (0.6,)) for _ in range(5)], axis=1)
            spread = 0.5 - 0.5 * curl[:, 1:].mean(axis=1)  # fingers spread when open
            curls[side] = np.clip(curl, 0.0, 1.0)
            palm_n, s_dir = _hand_geometry(kp_rest, side)
            _pose_fingers(model, joints_rest, local, block, curls[side], spread, palm_n, s_dir)

    expression = face_motion(model, t, rng)
    params = np.empty((n_frames, model.num_params))
    for f in range(n_frames):
        params[f] = _to_params(model, local[f], root[f], trans[f], identity, expression[f])
    return params


def _pose_fingers(model, joints_rest, local, block, curl, spread, palm_n, s_dir) -> None:
    """Write finger flexion (curl (frame, 5)) and spread (frame,) into the local rotations of one hand."""
    joints = np.nonzero(model.pose_block == block)[0]
    children = {j: np.nonzero(model.parents == j)[0] for j in joints}
    for j in joints:
        fk = _finger_of(str(model.joint_names[j]))
        if fk is None:  # metacarpal / palm joints: a little cupping
            fk_f, fk_k, amount = 2, 0, 0.08 * curl[:, 1:].mean(axis=1)
        else:
            fk_f, fk_k = fk
            fk_k = min(fk_k, 2)
            amount = _MAX_FLEX[fk_f, fk_k] * curl[:, fk_f]
        ch = children[j]
        bone = joints_rest[ch[0]] - joints_rest[j] if ch.size else joints_rest[j] - joints_rest[model.parents[j]]
        rot = axis_angle(np.cross(bone, palm_n), amount)
        if fk is not None and fk_k == 0 and fk_f > 0:
            rot = rot @ axis_angle(np.cross(bone, s_dir), spread * 0.12 * (2 - fk_f))
        local[:, j] = rot @ local[:, j]


def face_motion(model: BodyModel, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(frame, Ke) expression coefficients: talking jaw, smiles, blinks, brows.

    Uses ARKit-style facial action names from ``model.metadata["facial_actions"]`` when present, else smooth
    random combinations of the first components.
    """
    n_e = model.num_expression
    out = np.zeros((t.shape[0], n_e))
    if n_e == 0:
        return out
    names = list(model.metadata.get("facial_actions", []))
    talk_env = _smoothstep(1.5 * (0.5 + 0.5 * _wave(t, rng, (0.11, 0.23))) - 0.2)
    syllable = 0.5 + 0.5 * np.sin(2 * np.pi * 4.0 * t + 1.5 * np.sin(2 * np.pi * 1.1 * t + rng.uniform(0, 6)))
    smile = _bumps(t, rng, (2.0, 4.0), 0.5) * rng.uniform(0.5, 0.9)
    blink = _bumps(t, rng, (2.5, 4.5), 0.05)
    brow = _bumps(t, rng, (1.5, 3.5), 0.35) * 0.7
    frown = _bumps(t, rng, (3.0, 6.0), 0.4) * 0.4
    if len(names) == n_e:
        signals = {
            "jawOpen": 0.35 * talk_env * syllable,
            "mouthFunnel": 0.25 * talk_env * (0.5 + 0.5 * np.sin(2 * np.pi * 2.3 * t + 0.7)),
            "mouthClose": 0.1 * talk_env * (1 - syllable),
            "mouthSmileLeft": smile,
            "mouthSmileRight": smile * rng.uniform(0.85, 1.0),
            "cheekSquintLeft": 0.4 * smile,
            "cheekSquintRight": 0.4 * smile,
            "eyeBlinkLeft": blink,
            "eyeBlinkRight": blink,
            "browInnerUp": brow,
            "browOuterUpLeft": 0.8 * brow,
            "browOuterUpRight": 0.8 * brow,
            "browDownLeft": frown,
            "browDownRight": frown,
        }
        for name, sig in signals.items():
            if name in names:
                out[:, names.index(name)] = sig
        return out
    k = min(n_e, 6)
    sig = [0.35 * talk_env * syllable, smile, blink, brow, frown, 0.3 * _wave(t, rng, (0.2,))]
    for i in range(k):
        out[:, i] = sig[i]
    return out


def _to_params(model, local, root, trans, identity, expression) -> np.ndarray:
    """Packed parameters from local rotations (J, 3, 3) in rest model axes, root rotation, translation."""
    frames = model.joint_frames_rest
    a = np.einsum("jba,jbc,jcd->jad", frames, local, frames)  # F^T R F
    blocks = dict(identity)
    blocks["translation"] = trans
    blocks["global_rotation"] = rotmat_to_rotvec(root)
    body = model.block_joints("body_pose")
    if body.size:
        blocks["body_pose"] = rotmat_to_rotvec(a[body])
    for name in ("hand_left_pose", "hand_right_pose"):
        hj = model.block_joints(name)
        if hj.size:
            blocks[name] = rotmat_to_euler_xyz(a[hj])
    if model.num_expression:
        blocks["face_expression"] = expression
    return model.pack_params(**blocks)


def to_world(model: BodyModel, params: np.ndarray, rotation: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Parameters whose mesh is `rotation @ v + offset` of the mesh of `params` (rigid change of frame).

    Args:
        params: (frame, P) or (P,) packed parameters.
        rotation: (3, 3) rotation from the model frame to the world frame; offset: (3,) metres.

    The root's rotation becomes ``rotation @ R_root`` and the translation
    ``rotation @ (translation + J_0) + offset - J_0`` (J_0 the rest root joint, which depends on identity only).
    """
    params = np.array(params, dtype=np.float64, copy=True)
    flat = params.reshape(-1, params.shape[-1])
    sl_t, sl_r = model.param_slices["translation"], model.param_slices["global_rotation"]
    for p in flat:
        _, joints_rest = rest_shape(model, p)
        j0 = joints_rest[0]
        p[sl_r] = rotmat_to_rotvec(rotation @ rotvec_to_rotmat(p[sl_r]))
        p[sl_t] = rotation @ (p[sl_t] + j0) + offset - j0
    return flat.reshape(params.shape)


__all__ = ["HAND_SHAPES", "PRESETS", "face_motion", "make_motion", "random_identity", "to_world"]
