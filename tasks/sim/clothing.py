"""Clothing and hair as smooth displacement fields over the rest-pose body (they move with it under LBS).

The body is segmented geometrically from its rest-pose TOTAL_137 keypoints (each vertex goes to the bone segment
it is closest to, relative to the segment's typical radius), so any model with those keypoints can be dressed.
The head above the chin is never torso: the torso's wide radius at the neck would otherwise reach the chin, mouth
and nose, and put the shirt over the lower face. A `Garments` draw (from a seeded generator) picks a shirt (hem
height, sleeve length), trousers (length) or a skirt, and a hair volume; each garment has a thickness of 1-4 cm
with wrinkle-scale variation (fractal noise at 1.5-10 cm plus folds across the limbs), and soft edges (a 1.5 cm
ramp), so the field is smooth. Displacements are along the rest-pose vertex normals, in the model frame (metres).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.geometry.mesh import vertex_normals
from totalcapture.tasks.sim.render import (
    REGION_HAIR,
    REGION_LOWER,
    REGION_SHIRT,
    REGION_SKIN,
    fractal_noise,
)

SEG_TORSO, SEG_UPPER_ARM, SEG_FOREARM, SEG_HAND, SEG_THIGH, SEG_SHIN, SEG_FOOT, SEG_NECK, SEG_HEAD = range(9)
SPARSE_BODY, SPARSE_HAND, SPARSE_FACE = 0, 1, 2
HEAD_BELOW_CHIN_M, HEAD_RADIUS_M, FACE_HALF_WIDTH_M = 0.01, 0.13, 0.09
"""Rest vertices higher than the chin (face70 Jaw8) less HEAD_BELOW_CHIN_M, and either within HEAD_RADIUS_M
(horizontally) of the ears' midpoint or in front of it within FACE_HALF_WIDTH_M of the midline, belong to the
head, never to the torso (metres)."""


def _kp(keypoints_rest: np.ndarray, part: str, name: str) -> np.ndarray:
    from totalcapture.schemas.keypoints import BODY_25, FACE_70, HAND_21

    layout = {"body25": BODY_25, "hand_left": HAND_21, "hand_right": HAND_21, "face70": FACE_70}[part]
    return keypoints_rest[TOTAL_137.slices[part].start + layout.index(name)]


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """Per-vertex body segment of a rest-pose mesh."""

    segment: np.ndarray
    """(vertex,) int8: SEG_* label."""
    along: np.ndarray
    """(vertex,) float64: position along the segment's bone, 0 at its proximal end, 1 at its distal end."""
    up: np.ndarray
    """(3,) unit up vector of the model frame (from the ankles to the neck)."""
    forward: np.ndarray
    """(3,) unit horizontal forward vector (from the ears' midpoint towards the nose, orthogonal to `up`)."""
    ears: np.ndarray
    """(3,) the ears' midpoint, metres."""


def segment_body(verts_rest: np.ndarray, keypoints_rest: np.ndarray) -> Segmentation:
    """Assign each rest vertex to its closest body segment (distance / segment radius).

    Args:
        verts_rest: (vertex, 3) rest-pose vertices, metres, model frame.
        keypoints_rest: (137, 3) rest-pose keypoints in the TOTAL_137 layout, metres.
    """
    if keypoints_rest.shape != (len(TOTAL_137), 3):
        raise ValueError(f"keypoints_rest: expected shape ({len(TOTAL_137)}, 3), got {keypoints_rest.shape}")
    b = lambda n: _kp(keypoints_rest, "body25", n)  # noqa: E731
    ears = 0.5 * (b("REar") + b("LEar"))
    ankles = 0.5 * (b("RAnkle") + b("LAnkle"))
    up = b("Neck") - ankles
    up /= np.linalg.norm(up)
    head_top = ears + 0.12 * up
    segs = [  # (start, end, radius, label)
        (b("Neck"), b("MidHip"), 0.15, SEG_TORSO),
        (b("RShoulder"), b("LShoulder"), 0.11, SEG_TORSO),
        (b("RHip"), b("LHip"), 0.12, SEG_TORSO),
        (b("Neck"), ears, 0.055, SEG_NECK),
        (ears - 0.03 * up, head_top, 0.1, SEG_HEAD),
    ]
    for side, hand in (("R", "hand_right"), ("L", "hand_left")):
        segs += [
            (b(f"{side}Shoulder"), b(f"{side}Elbow"), 0.05, SEG_UPPER_ARM),
            (b(f"{side}Elbow"), b(f"{side}Wrist"), 0.04, SEG_FOREARM),
            (_kp(keypoints_rest, hand, "Wrist"), _kp(keypoints_rest, hand, "Middle4"), 0.04, SEG_HAND),
            (b(f"{side}Hip"), b(f"{side}Knee"), 0.075, SEG_THIGH),
            (b(f"{side}Knee"), b(f"{side}Ankle"), 0.05, SEG_SHIN),
            (b(f"{side}Ankle"), b(f"{side}BigToe"), 0.045, SEG_FOOT),
        ]
    a = np.stack([s[0] for s in segs])  # (S, 3)
    e = np.stack([s[1] for s in segs])
    radius = np.array([s[2] for s in segs])
    label = np.array([s[3] for s in segs], dtype=np.int8)
    ab = e - a
    s = np.einsum("vsd,sd->vs", verts_rest[:, None, :] - a[None], ab) / np.einsum("sd,sd->s", ab, ab)  # (V, S)
    sc = np.clip(s, 0.0, 1.0)
    d = np.linalg.norm(verts_rest[:, None, :] - (a[None] + sc[..., None] * ab[None]), axis=-1)  # (V, S)
    best = np.argmin(d / radius[None], axis=1)
    rows = np.arange(verts_rest.shape[0])
    segment = label[best]
    # The torso's wide radius at the neck reaches the chin, mouth and jaw (a shirt over the lower face): the head
    # above the chin is never torso.
    chin = _kp(keypoints_rest, "face70", "Jaw8")
    forward = b("Nose") - ears
    forward -= (forward @ up) * up
    forward /= np.linalg.norm(forward)
    rel = verts_rest - ears
    rel -= np.outer(rel @ up, up)  # horizontal offset from the ears' midpoint
    fwd = rel @ forward
    lateral = np.linalg.norm(rel - np.outer(fwd, forward), axis=1)
    in_column = (np.linalg.norm(rel, axis=1) < HEAD_RADIUS_M) | ((fwd > 0) & (lateral < FACE_HALF_WIDTH_M))
    above_chin = (verts_rest - chin) @ up > -HEAD_BELOW_CHIN_M
    segment[(segment == SEG_TORSO) & above_chin & in_column] = SEG_HEAD
    return Segmentation(segment=segment, along=s[rows, best], up=up, forward=forward, ears=ears)


def sparse_region(verts_rest: np.ndarray, keypoints_rest: np.ndarray, seg: Segmentation | None = None) -> np.ndarray:
    """(vertex,) int8 SPARSE_BODY / SPARSE_HAND / SPARSE_FACE: where multiview stereo is sparser."""
    seg = segment_body(verts_rest, keypoints_rest) if seg is None else seg
    out = np.full(verts_rest.shape[0], SPARSE_BODY, dtype=np.int8)
    out[seg.segment == SEG_HAND] = SPARSE_HAND
    front = (verts_rest - seg.ears) @ seg.forward > 0.02
    out[(seg.segment == SEG_HEAD) & front] = SPARSE_FACE
    return out


@dataclasses.dataclass(frozen=True)
class Garments:
    """A random outfit; lengths are fractions along the segments, heights in metres relative to MidHip."""

    shirt_hem: float
    sleeve: float
    """Sleeve end: 0..1 along the upper arm, 1..2 along the forearm (long sleeves)."""
    skirt: bool
    leg_end: float
    """Trouser / skirt end: 0..1 along the thigh, 1..2 along the shin."""
    waist: float
    hair_back: float
    """How far the hair reaches down the back of the head below the ears, metres."""
    thickness: np.ndarray
    """(3,) base thickness of shirt, trousers/skirt, hair, metres."""
    wrinkle: np.ndarray
    """(3,) wrinkle amplitude of shirt, trousers/skirt, hair, metres."""
    seed: int


def random_garments(rng: np.random.Generator, thickness_range: tuple[float, float] = (0.01, 0.04)) -> Garments:
    """Draw an outfit from `rng` (different seeds give different clothing)."""
    lo, hi = thickness_range
    skirt = bool(rng.random() < 0.3)
    return Garments(
        shirt_hem=float(rng.uniform(-0.06, 0.06)),
        sleeve=float(rng.uniform(0.3, 1.0) if rng.random() < 0.55 else rng.uniform(1.4, 1.95)),
        skirt=skirt,
        leg_end=float(rng.uniform(0.6, 1.4) if skirt else rng.uniform(0.55, 1.97)),
        waist=float(rng.uniform(0.06, 0.12)),
        hair_back=float(rng.uniform(0.0, 0.08)),
        thickness=rng.uniform(lo + 0.002, lo + 0.4 * (hi - lo), 3),
        wrinkle=rng.uniform(0.15, 0.35, 3) * (hi - lo),
        seed=int(rng.integers(0, 2**31 - 1)),
    )


def _ramp(x: np.ndarray, width: float) -> np.ndarray:
    """Smooth 0 -> 1 as x goes from -width/2 to +width/2."""
    s = np.clip(x / width + 0.5, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclasses.dataclass(frozen=True)
class Clothing:
    """Displacement of a dressed subject at rest, and the texture region of each vertex."""

    displacement: np.ndarray
    """(vertex, 3) float64 metres, model frame: added to the rest-pose vertices before skinning."""
    region: np.ndarray
    """(vertex,) int8 REGION_SKIN / REGION_SHIRT / REGION_LOWER / REGION_HAIR."""
    thickness: np.ndarray
    """(vertex,) float64 metres: |displacement|."""


def dress(
    verts_rest: np.ndarray,
    faces: np.ndarray,
    keypoints_rest: np.ndarray,
    garments: Garments,
    thickness_range: tuple[float, float] = (0.01, 0.04),
    seg: Segmentation | None = None,
) -> Clothing:
    """Displacement field of `garments` over a rest-pose body.

    Args:
        verts_rest: (vertex, 3) rest-pose vertices (identity applied), metres, model frame.
        faces: (triangle, 3) triangles.
        keypoints_rest: (137, 3) rest-pose keypoints in the TOTAL_137 layout.
        garments: the outfit (`random_garments`).
        thickness_range: clamp of the covered thickness, metres.
    """
    seg = segment_body(verts_rest, keypoints_rest) if seg is None else seg
    up = seg.up
    hip_h = _kp(keypoints_rest, "body25", "MidHip") @ up
    h = verts_rest @ up - hip_h  # height above MidHip, metres
    g, a = seg.segment, seg.along
    ramp = 0.015

    # coverage of each garment in [0, 1] (soft edges)
    shirt = np.zeros(len(g))
    torso = g == SEG_TORSO
    shirt[torso] = _ramp(h[torso] - garments.shirt_hem, ramp)
    arm_len = 0.28
    sleeve_pos = np.where(g == SEG_UPPER_ARM, a, np.where(g == SEG_FOREARM, 1.0 + a, np.inf))
    sleeve = np.isfinite(sleeve_pos)
    shirt[sleeve] = _ramp((garments.sleeve - sleeve_pos[sleeve]) * arm_len, ramp)
    lower = np.zeros(len(g))
    lower[torso] = _ramp(garments.waist - h[torso], ramp)
    leg_len = 0.42
    leg_pos = np.where(g == SEG_THIGH, a, np.where(g == SEG_SHIN, 1.0 + a, np.inf))
    leg = np.isfinite(leg_pos)
    lower[leg] = _ramp((garments.leg_end - leg_pos[leg]) * leg_len, ramp)
    hair = np.zeros(len(g))
    head = g == SEG_HEAD
    ears, forward = seg.ears, seg.forward
    brow = 0.5 * (_kp(keypoints_rest, "face70", "RBrow2") + _kp(keypoints_rest, "face70", "LBrow2"))
    rel = verts_rest - ears
    hr, fr = rel @ up, rel @ forward
    brow_h = (brow - ears) @ up
    centre = ears + 0.03 * up
    normals = vertex_normals(verts_rest, faces)
    outer = np.einsum("vd,vd->v", normals, verts_rest - centre) > 0
    outer &= np.linalg.norm(verts_rest - centre, axis=1) > 0.06
    top = _ramp(hr - (brow_h + 0.015), ramp)  # above the brows
    back = _ramp(-fr - 0.02, ramp) * _ramp(hr + garments.hair_back, ramp)  # behind the ears, down the nape
    hair[head & outer] = np.maximum(top, back)[head & outer]
    hair[g == SEG_NECK] = (back * _ramp(-fr - 0.03, ramp))[g == SEG_NECK]

    # thickness with wrinkles: fractal noise plus folds across the limbs
    rs = garments.seed
    noise = fractal_noise(verts_rest, (0.015, 0.04, 0.1), rs)  # ~[-0.5, 0.5]
    folds = np.sin(2 * np.pi * (a * np.where(leg | sleeve, 8.0, 3.0) + fractal_noise(verts_rest, (0.08,), rs + 1)))
    base = garments.thickness
    wr = garments.wrinkle
    t_shirt = base[0] + wr[0] * (noise + 0.35 * folds * sleeve)
    flare = np.where(garments.skirt, 0.6 * (hi := thickness_range[1]) * np.clip(leg_pos, 0, 1.2), 0.0)
    t_lower = base[1] + wr[1] * (noise + 0.35 * folds * leg) + np.where(leg, flare, 0.0)
    crown = np.clip(hr / 0.12, 0.0, 1.0)
    t_hair = base[2] + 0.5 * (hi - base[2]) * crown + wr[2] * fractal_noise(verts_rest, (0.01, 0.03), rs + 2)
    lo = thickness_range[0]
    t_shirt, t_lower, t_hair = (np.clip(x, lo, hi) for x in (t_shirt, t_lower, t_hair))

    stacked = np.stack([shirt * t_shirt, lower * t_lower, hair * t_hair], axis=1)  # (V, 3)
    thickness = stacked.max(axis=1)
    region = np.full(len(g), REGION_SKIN, dtype=np.int8)
    cover = np.stack([shirt, lower, hair], axis=1)
    which = np.argmax(stacked, axis=1)
    covered = cover[np.arange(len(g)), which] > 0.5
    region[covered] = np.array([REGION_SHIRT, REGION_LOWER, REGION_HAIR], dtype=np.int8)[which[covered]]
    return Clothing(displacement=normals * thickness[:, None], region=region, thickness=thickness)
