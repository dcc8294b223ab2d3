"""Small motions and stores for the export tests: a synthetic, moderately posed Frankenstein motion (fingers bent,
bone scales and expressions varying, identity varying a little as in per-frame fits) and a store holding it as a
finished fit_icp_2 instance, so the CLI path runs without fitting anything."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.params import Motion

N_FRAMES = 3


def synthetic_motion(model, n_frames: int = N_FRAMES, seed: int = 3, name: str = "frankenstein") -> Motion:
    """`n_frames` smooth frames: a standing person (y-down world, as Panoptic) turning, bending, making a fist."""
    rng = np.random.default_rng(seed)
    sl = model.param_slices
    base = model.default_params()
    ident = rng.normal(0, 0.5, model.num_identity)
    poses = {
        k: rng.normal(0, s, sl[k].stop - sl[k].start)
        for k, s in (("body_pose", 0.15), ("hand_left_pose", 0.25), ("hand_right_pose", 0.25))
    }
    params = np.tile(base, (n_frames, 1))
    for f in range(n_frames):
        a = (f + 1) / n_frames
        p = params[f]
        p[sl["translation"]] = [0.05 * f, -0.9, 2.5]
        p[sl["global_rotation"]] = [np.pi, 0.3 * a, 0.0]
        for k, v in poses.items():
            p[sl[k]] = a * v
        for k in ("hand_left_scale", "hand_right_scale"):
            p[sl[k]] = 1 + 0.02 * a * rng.standard_normal(sl[k].stop - sl[k].start)
        if model.num_expression:
            p[sl["face_expression"]] = a * rng.normal(0, 1.0, model.num_expression)
        ids = np.r_[sl["body_identity"], sl["face_identity"]]
        p[ids] = ident + 0.02 * f
    return Motion(model, np.arange(10, 10 + n_frames), params, 30.0, {"model": name})


def write_fit_store(work: Path, motion: Motion, stage: str = "fit_icp_2") -> Path:
    """A store at WORK/store.zarr with one finished `stage` instance holding `motion` (and a triangulate
    instance with its keypoints). Returns WORK."""
    from totalcapture.pipeline.engine.runner import store_location
    from totalcapture.pipeline.engine.store import ArraySpec, ArtifactStore
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.tasks.models.lbs import forward

    declared = {s.name: s.outputs for s in STAGES}
    store = ArtifactStore(store_location(str(work)))
    n_f, m = motion.num_frames, motion.model
    outs = [forward(m, p) for p in motion.params]
    kp = np.stack([o.keypoints for o in outs])[:, None]
    sizes = {
        "frame": n_f,
        "person": 1,
        "param": m.num_params,
        "vertex": m.num_verts_out,
        "keypoint": kp.shape[2],
        "term": 4,
        "xyz": 3,
        "xyzc": 4,
    }
    data = {
        stage: {
            "params": motion.params[:, None],
            "vertices": np.stack([o.verts for o in outs])[:, None],
            "keypoints": kp,
            "costs": np.zeros((n_f, 1, 4)),
            "iterations": np.ones((n_f, 1)),
            "icp_matches": np.zeros((n_f, 1)),
        },
        "triangulate": {
            "keypoints3d": np.concatenate([kp, np.ones(kp.shape[:3] + (1,))], axis=3),
            "inlier_views": np.full(kp.shape[:3], 4),
            "reprojection_error": np.zeros(kp.shape[:3]),
        },
    }
    for name, arrays in data.items():
        specs = []
        for art in arrays:
            decl = declared[name][art]
            specs.append(ArraySpec(art, decl, tuple(sizes[d] for d in decl.dims)))
        attrs = {"stage": name, "config": motion.model_config if name == stage else {}, "sequence_name": "toy"}
        inst = store.ensure_instance(name, "k" + name[:8], attrs, tuple(int(f) for f in motion.frames), specs)
        for i in range(n_f):
            inst.write_frame(i, {k: v[i] for k, v in arrays.items()})
    return work
