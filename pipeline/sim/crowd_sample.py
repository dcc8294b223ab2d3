"""A simulated multi-person sequence on disk (issue 15): `tasks.sim.crowd` written in the Panoptic layout.

    calibration_crowd.json      Panoptic calibration, centimetres (a 1920x1080 dome by default)
    openpose/<cam>/<cam>_<frame:08d>_keypoints.json   every reported person of the view (true people, ghosts),
                                in the simulator's shuffled order
    sequence.yaml               units: cm, fps
    gt/keypoints3d.npz          frames, body25 / hand_left / hand_right / face70: (frame, person, keypoint, 3) metres
                                (the single-person simulator's layout with a person axis), present (frame, person),
                                height_m (person,)
    gt/detections.npz           per file entry: person (frame, view, entry) true person (-1 = ghost or padding),
                                false_detection, hand_from (frame, view, entry, 2)
    gt/README.md

With `bodies=True` (`simulate-crowd --bodies`) every person is a clothed, posed ground-truth model mesh
(`tasks.sim.crowd_bodies`: the studio simulator's subject, one seed and identity per person, on the crowd paths);
the detections are those of the same crowd detector model for these people's keypoints, and the sequence also has

    ptclouds/ptcloud_<frame:08d>.ply                 the MVS-like cloud of the whole scene (all people), cm, with
                                                     normals, as the studio simulator writes it
    gt/meshes/person_<k>/mesh_<frame:08d>.ply        person k's rendered (clothed) surface, metres (none where absent)
    gt/regions.npz                                   surface_region (person, vertex) 0 body, 1 hand, 2 face; height_m

and with the `realistic` preset (the default) a calibration written with the preset's small errors.

Run it with `totalcapture run SEQ --work W --config C` where C sets `ingest: {max_people: N}` (written next to the
sequence as `crowd_config.yaml`). No images.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import write_mesh, write_point_cloud
from totalcapture.pipeline.io.panoptic import openpose_path, write_calibration, write_openpose
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.schemas.simulation import SimulationConfig, preset_config
from totalcapture.tasks.sim.crowd import CrowdSequence, simulate_crowd
from totalcapture.tasks.sim.render import dome_cameras

UNITS = "cm"
SEQUENCE_NAME = "crowd"
DOME_RADIUS_M = (3.0, 3.4)
"""Camera distances of the dome (the people walk within 1.2 m of its axis), metres."""

_README = """\
Ground truth of a simulated crowd ({people} people, {frames} frames, {views} views, seed {seed}).

keypoints3d.npz: frames (frame,), body25 / hand_left / hand_right / face70 (frame, person, keypoint, 3) in metres,
in the calibration's world frame (y points down, floor at y = 0), NaN where the person is absent; present
(frame, person) bool; height_m (person,). The sequence on disk is in centimetres (`units: cm`).

detections.npz: for entry e of openpose/<cam>/<cam>_<frame>_keypoints.json (cam = cameras[view]):
person[frame, view, e] is the true person (-1: a ghost detection, or no such entry), false_detection[frame, view,
e] marks ghosts, hand_from[frame, view, e, 0/1] whose left / right hand the entry holds (-1 none; differs from
person for a hand mix-up).
"""
_README_BODIES = """
With bodies (preset `{preset}`, person seeds {seeds}): meshes/person_<k>/mesh_<frame:08d>.ply person k's clothed
rendered surface in metres (the ground-truth model's topology; no file where the person is absent); regions.npz:
surface_region (person, vertex) 0 body, 1 hand, 2 face, height_m (person,) rest statures. The keypoints are the
people's own (the preset's keypoint definition, under the clothing). ../ptclouds/ holds the cloud of the whole
scene (all people), in centimetres.
"""


def write_crowd(
    out: str | Path,
    people: int = 3,
    frames: int = 60,
    views: int = 16,
    width: int = 1920,
    height: int = 1080,
    seed: int = 0,
    bodies: bool = False,
    preset: str = "realistic",
    cloud_width: int = 960,
    only: tuple[int, ...] | None = None,
    **crowd,
) -> tuple[Path, CrowdSequence]:
    """Simulate a crowd (`crowd`: further `CrowdConfig` fields) and write it under `out` (module docstring).

    With `bodies`: meshes, clouds and gt meshes too; `preset`: the studio simulator's preset of the people
    (identity, clothing, keypoint definition) and of the cloud and calibration errors; `cloud_width`: the
    image width the cloud is cast at (the fused density of the studio simulator's 960-pixel images by default);
    `only`: keep only these people of the crowd (the same people on the same paths, alone), e.g. `(0,)` for a
    single-person reference of person 0 (the detections are drawn again for the people kept).

    Returns the sequence directory and the simulated `CrowdSequence` (detections in the order written).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cams, _ = dome_cameras(views, 0, width, height, np.random.default_rng([seed, 0]), radius_m=DOME_RADIUS_M)
    config = CrowdConfig(people=people, frames=frames, **crowd)
    if only is not None and not bodies:
        raise ValueError("only: selecting people needs bodies=True (the keypoint-only crowd draws its people anew)")
    body = None
    if bodies:
        body, sim_config = _crowd_bodies(config, seed, preset, views)
        if only is not None:
            body = _select_people(body, only)
            config = config.model_copy(update={"people": len(only)})
        seq = simulate_crowd(cams, config, np.random.default_rng([seed, 1]), keypoints_world=body.keypoints_world)
    else:
        seq = simulate_crowd(cams, config, np.random.default_rng([seed, 1]))
    people = config.people
    names = [f"00_{i:02d}" for i in range(views)]
    cameras = cams.to_cameras(names)
    written = cameras
    if body is not None:
        from totalcapture.pipeline.sim.simulate import perturb_calibration

        written = perturb_calibration(cameras, sim_config.model_copy(update={"seed": seed}))
    write_calibration(
        out / f"calibration_{SEQUENCE_NAME}.json", written, UNIT_TO_METRES[UNITS], source="totalcapture simulate-crowd"
    )
    det = seq.detections
    real = np.any(det[..., 2] > 0, axis=-1)  # (frame, view, detection): not padding
    n_e = max(1, int(real.sum(axis=-1).max()))
    person = np.full(real.shape[:2] + (n_e,), -1, np.int64)
    false_det = np.zeros(person.shape, bool)
    hand_from = np.full(person.shape + (2,), -1, np.int64)
    for f in range(frames):
        for v, cam in enumerate(names):
            keep = np.flatnonzero(real[f, v])
            write_openpose(openpose_path(out, cam, f), list(det[f, v, keep]))
            person[f, v, : keep.size] = seq.person[f, v, keep]
            false_det[f, v, : keep.size] = seq.false_detection[f, v, keep]
            hand_from[f, v, : keep.size] = seq.hand_from[f, v, keep]
    (out / "sequence.yaml").write_text(yaml.safe_dump({"units": UNITS, "fps": config.fps}, sort_keys=False))
    (out / "crowd_config.yaml").write_text(yaml.safe_dump({"ingest": {"max_people": people}}, sort_keys=False))
    gt = out / "gt"
    gt.mkdir(exist_ok=True)
    heights = seq.height_m if body is None else body.height_m
    arrays = {"frames": np.arange(frames), "present": seq.present, "height_m": heights}
    for part, sl in TOTAL_137.slices.items():
        arrays[part] = seq.keypoints_world[:, :, sl]
    np.savez_compressed(gt / "keypoints3d.npz", **arrays)
    np.savez_compressed(
        gt / "detections.npz", cameras=np.array(names), person=person, false_detection=false_det, hand_from=hand_from
    )
    readme = _README.format(people=people, frames=frames, views=views, seed=seed)
    info = {
        "people": people,
        "frames": frames,
        "views": views,
        "width": width,
        "height": height,
        "seed": seed,
        "crowd": config.model_dump(mode="json"),
    }
    if body is not None:
        points = _write_bodies(out, body, cams, sim_config, seed, cloud_width, config.arena_radius_m)
        readme += _README_BODIES.format(preset=preset, seeds=body.seeds.tolist())
        info["bodies"] = {
            "preset": preset,
            "person_seeds": body.seeds.tolist(),
            "only": None if only is None else list(only),
            "cloud_width": cloud_width,
            "points_per_frame": points,
        }
    (gt / "README.md").write_text(readme)
    (gt / "simulation.json").write_text(json.dumps(info, indent=1))
    return out, seq


def _crowd_bodies(config: CrowdConfig, seed: int, preset: str, views: int):
    """The crowd's people as meshes (`tasks.sim.crowd_bodies`) and the studio config of its cloud."""
    from totalcapture.pipeline.sim.simulate import load_groundtruth_model
    from totalcapture.tasks.sim.crowd_bodies import crowd_bodies

    seeds = np.random.default_rng([seed, 3]).integers(0, 2**31, config.people)
    base = {"frames": config.frames, "fps": config.fps, "views": max(views, 2), "eval_views": 0}
    subjects = [preset_config(preset, seed=int(s), **base) for s in seeds]
    body = crowd_bodies(load_groundtruth_model(), config, subjects, np.random.default_rng([seed, 2]))
    return body, preset_config(preset, seed=seed, **base)


def _select_people(body, only: tuple[int, ...]):
    import dataclasses

    idx = np.asarray(only, np.int64)
    if idx.size == 0 or np.any(idx < 0) or np.any(idx >= body.present.shape[1]) or len(set(only)) != idx.size:
        raise ValueError(f"only: expected distinct people in 0..{body.present.shape[1] - 1}, got {only}")
    return dataclasses.replace(
        body,
        verts_world=body.verts_world[:, idx],
        keypoints_world=body.keypoints_world[:, idx],
        present=body.present[:, idx],
        sparse_region=body.sparse_region[idx],
        height_m=body.height_m[idx],
        seeds=body.seeds[idx],
    )


def _write_bodies(
    out: Path, body, cams, config: SimulationConfig, seed: int, cloud_width: int, arena_m: float
) -> float:
    """Per frame the scene's cloud and each present person's gt mesh; gt/regions.npz. Returns points per frame.

    The floor (when `config.cloud_floor`) covers the arena (`arena_m` radius) and 0.5 m more; clutter objects
    stand 0.6-1.2 m outside it."""
    from totalcapture.tasks.sim.clouds import clutter_points, floor_points
    from totalcapture.tasks.sim.crowd_bodies import crowd_cloud, scale_cameras
    from totalcapture.tasks.sim.render import pixel_directions

    cm = UNIT_TO_METRES[UNITS]
    cloud_cams = scale_cameras(cams, cloud_width)
    sizes = cloud_cams.image_sizes()
    directions = [
        pixel_directions(cloud_cams.K[v], cloud_cams.dist[v], int(sizes[v, 0]), int(sizes[v, 1])).astype(np.float32)
        for v in range(cloud_cams.n_views)
    ]
    static = None
    spacing = 2.0 * config.voxel_size_m
    parts = []
    if config.cloud_floor:
        parts.append(floor_points(np.zeros(2), arena_m + 0.5, spacing))
    if config.cloud_clutter_objects:
        parts.append(
            clutter_points(
                np.random.default_rng([seed, 5]),
                np.zeros(2),
                config.cloud_clutter_objects,
                spacing,
                distance=(arena_m + 0.6, arena_m + 1.2),
            )
        )
    if parts:
        static = (np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts]))
    n_points = []
    for f in range(body.present.shape[0]):
        cloud = crowd_cloud(
            body.verts_world[f],
            body.faces,
            body.sparse_region,
            body.present[f],
            cloud_cams,
            config,
            np.random.default_rng([seed, 4, f]),
            static,
            nthreads=1,
            directions=directions,
        )
        write_point_cloud(layout.pointcloud_file(out, f), cloud.points / cm, cloud.normals)
        n_points.append(cloud.points.shape[0])
        for k in np.flatnonzero(body.present[f]):
            write_mesh(layout.gt_mesh_file(out, f, person=k), body.verts_world[f, k].astype(np.float32), body.faces)
    np.savez_compressed(layout.gt_regions_file(out), surface_region=body.sparse_region, height_m=body.height_m)
    return float(np.mean(n_points))


def simulate_crowd_main(args) -> int:
    """`totalcapture simulate-crowd OUT --people --frames --views ...`."""
    bodies = getattr(args, "bodies", False)
    out, seq = write_crowd(
        args.out,
        args.people,
        args.frames,
        args.views,
        args.width,
        args.height,
        args.seed,
        bodies=bodies,
        preset=getattr(args, "preset", "realistic"),
        cloud_width=getattr(args, "cloud_width", 960),
        noise_scale=args.noise_scale,
    )
    found = seq.views_detected >= 3
    print(
        f"wrote {out}: {args.people} people, {args.frames} frames, {args.views} views; "
        f"{int(seq.false_detection.sum())} false detections, person-frames seen in >= 3 views: "
        f"{int(found.sum())} of {int(seq.present.sum())}"
    )
    if bodies:
        info = json.loads((layout.gt_simulation_file(out)).read_text())["bodies"]
        print(
            f"bodies: point clouds in {out / 'ptclouds'} ({info['points_per_frame']:.0f} points per frame), "
            f"meshes per person in {out / 'gt' / 'meshes'}"
        )
    print(f"run it: totalcapture run {out} --work WORK --config {out / 'crowd_config.yaml'}")
    return 0
