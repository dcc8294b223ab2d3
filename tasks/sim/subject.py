"""The simulated subject: motion, identity, clothing and appearance of a whole sequence, posed in the world.

World frame of the simulator (Panoptic's): y points down, the floor is the plane y = 0, metres. Every random draw
comes from a generator seeded by (seed, purpose, ...) (`seeded_rng`), so the result depends on the config only.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.models.lbs import forward, rest_shape
from totalcapture.tasks.sim.clothing import dress, random_garments, segment_body, sparse_region
from totalcapture.tasks.sim.keypoints import SimKeypoints, define_keypoints, posed_keypoints
from totalcapture.tasks.sim.motion import make_motion, to_world
from totalcapture.tasks.sim.render import REGION_SKIN, Appearance, random_appearance

SEED_MOTION, SEED_CLOTHING, SEED_APPEARANCE, SEED_CAMERAS, SEED_FRAME, SEED_BACKGROUND = range(6)
SEED_KEYPOINTS, SEED_POPULATION, SEED_DETECTOR, SEED_CALIBRATION, SEED_CLUTTER = range(6, 11)
"""Seed purposes: the first entry after the seed of each generator's SeedSequence."""


def seeded_rng(seed: int, *purpose: int) -> np.random.Generator:
    """The generator of one purpose (and e.g. frame, view) of a simulation seed."""
    return np.random.default_rng(np.random.SeedSequence([seed, *purpose]))


@dataclasses.dataclass(frozen=True, eq=False)
class Subject:
    """A simulated subject over the whole sequence (F frames, V vertices of the ground-truth model)."""

    params_world: np.ndarray
    """(F, P) packed parameters of the unclothed body in the world frame."""
    verts_world: np.ndarray
    """(F, V, 3) clothed posed vertices, metres, world."""
    keypoints_world: np.ndarray
    """(F, 137, 3) TOTAL_137 keypoints of the body (under the clothing), metres, world."""
    displacement: np.ndarray
    """(V, 3) clothing displacement added to the rest vertices, metres, model frame."""
    region: np.ndarray
    """(V,) int8 texture region (REGION_SKIN, ...)."""
    sparse_region: np.ndarray
    """(V,) int8 0 body, 1 hand, 2 face (point-cloud thinning)."""
    verts_rest_clothed: np.ndarray
    """(V, 3) clothed rest vertices, metres, model frame (texture coordinates)."""
    appearance: Appearance
    facing: float
    """Rotation of the subject about the vertical, radians."""
    offset: np.ndarray
    """(3,) world translation putting the feet on the floor at frame 0, metres."""
    model_to_world: np.ndarray
    """(3, 3) rotation from the model frame (y up, z forward) to the world (y down)."""
    keypoint_defs: SimKeypoints | None = None
    """The simulator's own keypoint definition (config.keypoint_definition = "simulator"), else None."""
    height_m: float = float("nan")
    """Stature of the unclothed rest body, metres."""


def build_subject(model: BodyModel, config: SimulationConfig) -> Subject:
    """Motion (world parameters), clothing, appearance and posed meshes of the whole sequence.

    Args:
        model: the ground-truth model (TOTAL_137 keypoints). config: the simulation (seed, frames, motion, clothing).
    """
    rng_motion = seeded_rng(config.seed, SEED_MOTION)
    params_model = make_motion(
        model, config.frames, config.fps, config.motion, rng_motion, scale_identity=config.identity_scale
    )
    facing = float(rng_motion.uniform(-np.pi, np.pi))
    if config.population == "wide":
        params_model = _wide_population(model, params_model, config, seeded_rng(config.seed, SEED_POPULATION))
    p0 = params_model[0]
    verts_rest, _ = rest_shape(model, _rest_params(model, p0))
    rest_out = forward(model, _rest_params(model, p0))
    kp_rest = rest_out.keypoints
    defs = None
    if config.keypoint_definition == "simulator":
        defs = define_keypoints(model, rest_out, seeded_rng(config.seed, SEED_KEYPOINTS))
    if config.clothing:
        garments = random_garments(seeded_rng(config.seed, SEED_CLOTHING), config.clothing_thickness_m)
        seg = segment_body(verts_rest, kp_rest)
        clothing = dress(verts_rest, model.faces, kp_rest, garments, config.clothing_thickness_m, seg)
        displacement, region = clothing.displacement, clothing.region
    else:
        seg = segment_body(verts_rest, kp_rest)
        displacement = np.zeros_like(verts_rest)
        region = np.full(verts_rest.shape[0], REGION_SKIN, dtype=np.int8)
    sparse = sparse_region(verts_rest, kp_rest, seg)
    clothed = model.with_changes(verts_template=model.verts_template + displacement)

    # model frame (y up, z forward) -> world (y down): a rotation by pi about x, then a random facing about y
    c, s = np.cos(facing), np.sin(facing)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ np.diag([1.0, -1.0, -1.0])
    lowest = forward(model, p0).verts @ rot.T
    offset = np.array([0.0, -lowest[:, 1].max(), 0.0])  # feet on the floor y = 0 at frame 0
    params_world = to_world(model, params_model, rot, offset)
    n_f = config.frames
    verts_world = np.empty((n_f, clothed.num_verts_out, 3))
    keypoints_world = np.empty((n_f, len(TOTAL_137), 3))
    for f in range(n_f):
        verts_world[f] = forward(clothed, params_world[f]).verts
        out = forward(model, params_world[f])
        keypoints_world[f] = out.keypoints if defs is None else posed_keypoints(defs, model, out)
    verts_rest_clothed = verts_rest + displacement
    return Subject(
        params_world=params_world,
        verts_world=verts_world,
        keypoints_world=keypoints_world,
        displacement=displacement,
        region=region,
        sparse_region=sparse,
        verts_rest_clothed=verts_rest_clothed,
        appearance=random_appearance(seeded_rng(config.seed, SEED_APPEARANCE)),
        facing=facing,
        offset=offset,
        model_to_world=rot,
        keypoint_defs=defs,
        height_m=float(verts_rest[:, 1].max() - verts_rest[:, 1].min()),
    )


def _wide_population(model: BodyModel, params: np.ndarray, config: SimulationConfig, rng: np.random.Generator):
    """`params` (F, P) with the body identity widened (x1.5, clipped to +-3.5) and moved along the stature
    gradient so that the rest body is a height drawn uniformly in `config.height_range_m` (4 Newton steps on the
    piecewise-linear stature; the identity basis is linear)."""
    ib = model.param_slices["body_identity"]
    nb = ib.stop - ib.start
    beta = np.clip(params[0, ib] * 1.5, -3.5, 3.5)
    target = float(rng.uniform(*config.height_range_m))
    p = params[0].copy()
    for _ in range(4):
        p[ib] = beta
        v = rest_shape(model, _rest_params(model, p))[0]
        top, bottom = int(np.argmax(v[:, 1])), int(np.argmin(v[:, 1]))
        grad = model.shapedirs[top, 1, :nb] - model.shapedirs[bottom, 1, :nb]
        beta = beta + (target - (v[top, 1] - v[bottom, 1])) * grad / max(float(grad @ grad), 1e-12)
    out = params.copy()
    out[:, ib] = beta
    return out


def _identity_mask(model: BodyModel) -> np.ndarray:
    """(P,) 1 on the identity blocks, 0 elsewhere (rest shape of the identity, neutral expression)."""
    m = np.zeros(model.num_params)
    for name in ("body_identity", "face_identity"):
        m[model.param_slices[name]] = 1.0
    return m


def _rest_params(model: BodyModel, params: np.ndarray) -> np.ndarray:
    p = model.default_params()
    mask = _identity_mask(model).astype(bool)
    p[mask] = params[mask]
    return p
