"""A rendered crowd on disk (issue 25): the crowd simulator's people as images, so that the built-in detector runs on
rendered groups with ground truth.

The people are those of `simulate-crowd --bodies` (`tasks.sim.crowd_bodies`: each person the studio simulator's
clothed subject, own seed, on the crowd paths), rendered into every view the way the studio simulator renders its
one subject (`tasks.sim.render`: ray casting with lens distortion, each person's own procedural texture and
colours, the same lights, a textured background per camera, sensor noise). People occlude each other (one
ray-casting scene per frame). Optionally:

- **bystanders**: extra people standing (gesturing) outside the arena at a spot that only one or two of the cameras
  see (searched on the floor around the rig): the capture must report them, not fit them;
- **enter / leave**: person p is present in frames [enter_p, leave_p) only (its own track).

The sequence has images and no OpenPose files, so `totalcapture run` detects it (stage `detect`):

    calibration_crowd.json      Panoptic calibration, centimetres (the preset's small calibration errors)
    hdImgs/<cam>/<cam>_<frame:08d>.jpg
    sequence.yaml               units: cm, fps, fit_cameras
    ptclouds/ptcloud_<frame:08d>.ply   (with `clouds`) the scene's MVS-like cloud, bystanders left out
    gt/keypoints3d.npz          frames, body25 / hand_left / hand_right / face70 (frame, person, keypoint, 3) metres
                                of the participants (NaN where absent), present (frame, person), height_m
    gt/bystanders.npz           keypoints (frame, bystander, 137, 3) metres; views (bystander, view) bool: the
                                cameras that see them; cameras
    gt/meshes/person_<k>/...    (with `clouds`) each participant's rendered surface
    gt/simulation.json          what was simulated
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import write_calibration
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.schemas.simulation import preset_config
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, stack_meshes, vertex_normals
from totalcapture.tasks.sim.crowd_bodies import crowd_bodies, place_on_path
from totalcapture.tasks.sim.render import (
    ViewHits,
    background_image,
    cast_view,
    dome_cameras,
    look_at,
    pixel_directions,
    shade_view,
)
from totalcapture.tasks.sim.subject import build_subject, seeded_rng

UNITS = "cm"
SEQUENCE_NAME = "crowd"
DOME_RADIUS_M = (3.0, 3.4)
"""Camera distances (the people walk within `CrowdConfig.arena_radius_m` of the axis), as `simulate-crowd`."""
_BODY = np.arange(25)
_MID_HIP = BODY_25.index("MidHip")


@dataclasses.dataclass(frozen=True, eq=False)
class Look:
    """What one person looks like: the texture coordinates, regions and colours of its clothed surface."""

    verts_rest: np.ndarray
    """(vertex, 3) clothed rest vertices, metres (texture coordinates)."""
    region: np.ndarray
    """(vertex,) int8 texture region."""
    appearance: object
    """`tasks.sim.render.Appearance`."""


def arc_cameras(
    n: int,
    width: int,
    height: int,
    rng: np.random.Generator,
    arc_deg: float = 200.0,
    radius_m: tuple[float, float] = DOME_RADIUS_M,
    focal_px: tuple[float, float] = (1100.0, 1250.0),
    reference_width_px: float = 1920.0,
) -> CameraArrays:
    """A lab rig: `n` cameras on an arc of `arc_deg` around the arena (open on the other side), 1.2-2.6 m high,
    looking at the arena's centre at 0.95 m; mild distortion as `dome_cameras`."""
    az = np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, n)) + rng.uniform(-0.04, 0.04, n)
    r = rng.uniform(radius_m[0], radius_m[1], n)
    y = -rng.uniform(1.2, 2.6, n)
    centres = np.stack([r * np.sin(az), y, -r * np.cos(az)], axis=1)
    targets = np.array([0.0, -0.95, 0.0]) + rng.normal(scale=[0.05, 0.08, 0.05], size=(n, 3))
    R, t = look_at(centres, targets)
    ref, _ = dome_cameras(max(n, 2), 0, width, height, rng, radius_m, focal_px, reference_width_px)
    return CameraArrays(ref.K[:n], ref.dist[:n], R, t, ref.image_sizes()[:n])


def views_seeing(
    keypoints: np.ndarray, cameras: CameraArrays, min_keypoints: int = 6, margin: float = 0.0
) -> np.ndarray:
    """(view,) number of frames in which at least `min_keypoints` body keypoints of `keypoints` (frame, 137, 3)
    project in front of each camera and inside its image (grown by `margin` of its size on every side)."""
    proj = project_points(keypoints[:, _BODY], cameras.K, cameras.dist, cameras.R, cameras.t)
    size = cameras.image_sizes().astype(np.float64)[:, None, None, :]
    lo, hi = -margin * size, (1.0 + margin) * size - 1
    inside = np.all((proj.uv >= lo) & (proj.uv <= hi), axis=-1) & (proj.depth > 0.3)  # (view, frame, 25)
    return (inside.sum(axis=-1) >= min_keypoints).sum(axis=-1)


def place_bystander(
    keypoints: np.ndarray,
    cameras: CameraArrays,
    rng: np.random.Generator,
    arena_m: float,
    max_views: int = 2,
    taken: list[np.ndarray] = (),
) -> tuple[np.ndarray, float, np.ndarray]:
    """A floor spot (x, z) and facing outside the arena whose whole body (22 of the 25 body keypoints) 1..`max_views`
    cameras see in every frame and no other camera sees at all (no keypoint within 5 % of its image): of 3000 random
    spots, the one with the most such views, then the largest in their images. keypoints: (frame, 137, 3) the
    bystander as built. Returns (spot (2,), heading, views (view,) bool); raises ValueError when no spot of the
    search works (a rig that sees everything around it)."""
    pelvis = keypoints[:, TOTAL_137.slices["body25"].start + _MID_HIP]
    n_f = keypoints.shape[0]
    best, best_key = None, None
    for _ in range(3000):
        r = rng.uniform(arena_m + 0.8, arena_m + 6.0)
        a = rng.uniform(-np.pi, np.pi)
        spot = np.array([r * np.sin(a), -r * np.cos(a)])
        if any(np.linalg.norm(spot - s) < 1.0 for s in taken):
            continue
        heading = float(rng.uniform(-np.pi, np.pi))
        moved = place_on_path(keypoints, pelvis, 0.0, np.tile(spot, (n_f, 1)), np.full(n_f, heading))
        seen = views_seeing(moved, cameras, 1, margin=0.05)  # any keypoint near the image
        whole = views_seeing(moved, cameras, 22)  # (nearly) the whole body in the image
        full = whole == n_f  # the bystander's views: the whole body in every frame
        if (seen[~full] > 0).any() or not full.any() or full.sum() > max_views:
            continue
        uv = project_points(moved[:, _BODY], cameras.K, cameras.dist, cameras.R, cameras.t).uv[full]
        height = float(np.median(np.nanmax(uv[..., 1], axis=-1) - np.nanmin(uv[..., 1], axis=-1)))
        key = (int(full.sum()), height)  # most views, then the largest in the image
        if best_key is None or key > best_key:
            best, best_key = (spot, heading, full), key
    if best is None:
        raise ValueError(f"no floor spot outside the arena is seen by 1..{max_views} cameras only")
    return best


def _front_roi(verts: np.ndarray, cameras: CameraArrays, margin: int = 3) -> np.ndarray:
    """`tasks.sim.render.mesh_roi` of the vertices in front of each camera (a bystander may stand behind one)."""
    proj = project_points(verts, cameras.K, cameras.dist, cameras.R, cameras.t)
    size = cameras.image_sizes()
    rois = np.zeros((cameras.n_views, 4), np.int64)
    for v in range(cameras.n_views):
        uv = proj.uv[v][(proj.depth[v] > 0.05) & np.all(np.isfinite(proj.uv[v]), axis=-1)]
        if not uv.size:
            continue
        lo = np.clip(np.floor(np.clip(uv.min(axis=0), -1e6, 1e6)).astype(np.int64) - margin, 0, size[v])
        hi = np.clip(np.ceil(np.clip(uv.max(axis=0), -1e6, 1e6)).astype(np.int64) + margin + 1, 0, size[v])
        rois[v] = [lo[0], lo[1], max(hi[0], lo[0]), max(hi[1], lo[1])]
    return rois


def render_frame(
    verts: np.ndarray,
    faces: np.ndarray,
    looks: list[Look],
    present: np.ndarray,
    cameras: CameraArrays,
    backgrounds: list[np.ndarray],
    rngs: list[np.random.Generator],
    sensor_noise: float = 2.0,
    gains: np.ndarray | None = None,
    directions=None,
    nthreads: int = 0,
) -> list[np.ndarray]:
    """The images (height, width, 3) uint8 RGB of one frame in every view: the present people (person, vertex, 3)
    metres in one ray-casting scene (they occlude each other), each shaded with its own `Look`."""
    all_v, all_f, _ = stack_meshes(verts, faces, present)
    who = np.flatnonzero(present)
    n_t = faces.shape[0]
    out = []
    if who.size:
        scene = raycasting_scene(all_v, all_f)
        normals = vertex_normals(all_v, all_f)
        rois = _front_roi(all_v, cameras)
    for v in range(cameras.n_views):
        bg = backgrounds[v]
        if not who.size:
            img = np.clip(bg * 255.0 + rngs[v].standard_normal(bg.shape) * sensor_noise + 0.5, 0, 255)
            out.append(img.astype(np.uint8))
            continue
        xy = None if directions is None else directions[v]
        hits = cast_view(scene, cameras.select(v), rois[v], nthreads, xy)
        img = bg.astype(np.float32) * np.float32(255.0)
        gain = 1.0 if gains is None else float(gains[v])
        for k, p in enumerate(who):
            mine = (hits.triangle >= k * n_t) & (hits.triangle < (k + 1) * n_t)
            if not mine.any():
                continue
            local = ViewHits(hits.depth, np.where(mine, hits.triangle - k * n_t, -1), hits.bary)
            n_k = normals[k * verts.shape[1] : (k + 1) * verts.shape[1]]
            shaded = shade_view(
                local, faces, n_k, looks[p].verts_rest, looks[p].region, looks[p].appearance, bg, rngs[v], 0.0, gain
            )
            img[mine] = shaded[mine]
        img += rngs[v].standard_normal(img.shape, dtype=np.float32) * np.float32(sensor_noise)
        out.append(np.clip(img + 0.5, 0, 255).astype(np.uint8))
    return out


def write_crowd_images(
    out: str | Path,
    people: int = 2,
    frames: int = 30,
    views: int = 8,
    width: int = 1280,
    height: int = 720,
    seed: int = 0,
    preset: str = "realistic",
    bystanders: int = 0,
    rig: str = "dome",
    enter: tuple[int, ...] | None = None,
    leave: tuple[int, ...] | None = None,
    clouds: bool = False,
    jpeg_quality: int = 92,
    **crowd,
) -> Path:
    """Simulate and render a crowd into `out` (module docstring); returns the sequence directory.

    Args:
        people: participants (walking the crowd paths); bystanders: extra people outside the arena, each seen by one
            or two cameras only. rig: "dome" (the crowd simulator's cameras all around) or "arc" (a lab's cameras
            on 200 degrees of a circle). enter, leave: per participant its first and one-past-last frame.
        clouds: also the scene's point clouds and each participant's gt meshes (the full pipeline's ICP needs them).
        crowd: further `CrowdConfig` fields (arena, speeds, separation).
    """
    from totalcapture.pipeline.sim.simulate import _write_image, load_groundtruth_model, perturb_calibration

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cam_rng = np.random.default_rng([seed, 0])
    if rig == "dome":
        cams, _ = dome_cameras(views, 0, width, height, cam_rng, radius_m=DOME_RADIUS_M)
    elif rig == "arc":
        cams = arc_cameras(views, width, height, cam_rng)
    else:
        raise ValueError(f"rig {rig!r}: expected 'dome' or 'arc'")
    config = CrowdConfig(people=people, frames=frames, **crowd)
    base = {"frames": frames, "fps": config.fps, "views": max(views, 2), "eval_views": 0}
    seeds = np.random.default_rng([seed, 3]).integers(0, 2**31, people + bystanders)
    subject_cfgs = [preset_config(preset, seed=int(s), **base) for s in seeds]
    model = load_groundtruth_model()
    body = crowd_bodies(
        model,
        config,
        subject_cfgs[:people],
        np.random.default_rng([seed, 2]),
        None if enter is None else np.asarray(enter),
        None if leave is None else np.asarray(leave),
    )
    subjects = [build_subject(model, sc) for sc in subject_cfgs]
    looks = [Look(s.verts_rest_clothed, s.region, s.appearance) for s in subjects]
    faces = np.asarray(model.faces, np.int64)

    # bystanders: placed where 1-2 cameras see them
    by_verts, by_kp, by_views, taken = [], [], [], []
    rng_by = np.random.default_rng([seed, 6])
    for b in range(bystanders):
        sub = subjects[people + b]
        spot, heading, seen = place_bystander(sub.keypoints_world, cams, rng_by, config.arena_radius_m, taken=taken)
        taken.append(spot)
        pelvis = sub.keypoints_world[:, TOTAL_137.slices["body25"].start + _MID_HIP]
        both = np.concatenate([sub.verts_world, sub.keypoints_world], axis=1)
        moved = place_on_path(both, pelvis, sub.facing, np.tile(spot, (frames, 1)), np.full(frames, heading))
        n_v = sub.verts_world.shape[1]
        by_verts.append(moved[:, :n_v])
        by_kp.append(moved[:, n_v:])
        by_views.append(seen)

    names = [f"00_{i:02d}" for i in range(views)]
    cameras = cams.to_cameras(names)
    sim_config = preset_config(preset, seed=seed, **base)
    write_calibration(
        out / f"calibration_{SEQUENCE_NAME}.json",
        perturb_calibration(cameras, sim_config.model_copy(update={"seed": seed})),
        UNIT_TO_METRES[UNITS],
        source="totalcapture crowd_render",
    )
    verts_all = body.verts_world
    present_all = body.present
    if bystanders:
        verts_all = np.concatenate([verts_all, np.stack(by_verts, axis=1)], axis=1)
        present_all = np.concatenate([present_all, np.ones((frames, bystanders), bool)], axis=1)
    backgrounds = [background_image(width, height, seed * 1000 + v) for v in range(views)]
    directions = [pixel_directions(cams.K[v], cams.dist[v], width, height).astype(np.float32) for v in range(views)]
    gains = seeded_rng(seed, 3, 1).uniform(0.93, 1.07, views)
    image_config = sim_config.model_copy(update={"jpeg_quality": jpeg_quality, "image_format": "jpg"})
    for f in range(frames):
        rngs = [seeded_rng(seed, 4, f, 1, v) for v in range(views)]
        images = render_frame(
            np.nan_to_num(verts_all[f]),
            faces,
            looks,
            present_all[f],
            cams,
            backgrounds,
            rngs,
            sim_config.sensor_noise,
            gains,
            directions,
        )
        for v, name in enumerate(names):
            _write_image(layout.image_file(out, name, f), images[v], image_config)
    seq = {"units": UNITS, "fps": config.fps, "frames": list(range(frames)), "fit_cameras": names, "eval_cameras": []}
    (out / "sequence.yaml").write_text(yaml.safe_dump(seq, sort_keys=False))
    gt = out / "gt"
    gt.mkdir(exist_ok=True)
    arrays = {"frames": np.arange(frames), "present": body.present, "height_m": body.height_m}
    for part, sl in TOTAL_137.slices.items():
        arrays[part] = body.keypoints_world[:, :, sl]
    np.savez_compressed(gt / "keypoints3d.npz", **arrays)
    by_kp_arr = np.stack(by_kp, axis=1) if bystanders else np.zeros((frames, 0, len(TOTAL_137), 3))
    by_views_arr = np.stack(by_views) if bystanders else np.zeros((0, views), bool)
    np.savez_compressed(gt / "bystanders.npz", keypoints=by_kp_arr, views=by_views_arr, cameras=np.array(names))
    info = {
        "people": people,
        "bystanders": bystanders,
        "bystander_views": by_views_arr.sum(axis=1).tolist(),
        "frames": frames,
        "views": views,
        "width": width,
        "height": height,
        "seed": seed,
        "preset": preset,
        "rig": rig,
        "enter": None if enter is None else list(enter),
        "leave": None if leave is None else list(leave),
        "person_seeds": seeds.tolist(),
        "crowd": config.model_dump(mode="json"),
    }
    if clouds:
        from totalcapture.pipeline.sim.crowd_sample import _write_bodies

        info["points_per_frame"] = _write_bodies(out, body, cams, sim_config, seed, 960, config.arena_radius_m)
    (gt / "simulation.json").write_text(json.dumps(info, indent=1))
    return out


def people_errors(detected: np.ndarray, gt_uv: np.ndarray, gt_inside: np.ndarray, gate_px: float) -> dict:
    """Match per view and frame the detected people to the true ones (Hungarian on the median body distance,
    gated) and measure.

    Args:
        detected: (frame, view, detection, 137, 3) pixels + confidence (NaN, NaN, 0 missing).
        gt_uv: (frame, view, person, 137, 2) the true keypoints projected; gt_inside (frame, view, person) bool: the
            person is in the image (enough body keypoints inside).
        gate_px: a detection matches a true person when its median body distance is below this.
    Returns:
        recall (true people in view found), precision, per-group median errors (px) of matched people, and
        "matched" (frame, view, person) int: the detection matched to each true person (-1 none).
    """
    from scipy.optimize import linear_sum_assignment

    n_f, n_v, n_d = detected.shape[:3]
    n_p = gt_uv.shape[2]
    matched = np.full((n_f, n_v, n_p), -1, np.int64)
    n_found = n_real = 0
    for f in range(n_f):
        for v in range(n_v):
            det = detected[f, v]
            real = np.flatnonzero(np.any(det[..., 2] > 0, axis=-1))
            n_real += real.size
            truth = np.flatnonzero(gt_inside[f, v])
            if not real.size or not truth.size:
                continue
            d = np.linalg.norm(det[real][:, None, _BODY, :2] - gt_uv[f, v, truth][None, :, _BODY], axis=-1)
            with np.errstate(all="ignore"):
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    cost = np.nanmedian(d, axis=-1)
            cost = np.where(np.isfinite(cost), cost, 1e9)
            r, c = linear_sum_assignment(cost)
            ok = cost[r, c] < gate_px
            matched[f, v, truth[c[ok]]] = real[r[ok]]
            n_found += int(ok.sum())
    errs = {}
    f_i, v_i, p_i = np.nonzero(matched >= 0)
    det_m = detected[f_i, v_i, matched[f_i, v_i, p_i]]  # (m, 137, 3)
    gt_m = gt_uv[f_i, v_i, p_i]
    e = np.linalg.norm(det_m[..., :2] - gt_m, axis=-1)  # (m, 137)
    for g, sl in TOTAL_137.slices.items():
        eg = e[:, sl]
        eg = eg[np.isfinite(eg)]
        errs[g] = {
            "median_px": float(np.median(eg)) if eg.size else float("nan"),
            "detected": float(np.isfinite(e[:, sl]).mean()) if e.size else 0.0,
        }
    n_truth = int(gt_inside.sum())
    return {
        "recall": n_found / max(n_truth, 1),
        "precision": n_found / max(n_real, 1),
        "groups": errs,
        "true_people_in_views": n_truth,
        "detections": n_real,
        "matched": matched,
    }
