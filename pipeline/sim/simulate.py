"""The multiview studio simulator: a clothed moving subject rendered into the Panoptic layout, plus ground truth.

`simulate(out_dir, config)` writes (docs/architecture.md#formats-and-units; lengths in centimetres, world y pointing
down, as real Panoptic data)::

    calibration_sim.json                         every camera (fitting + evaluation), t in cm
    sequence.yaml                                units: cm, fps, frames, fit_cameras, eval_cameras
    hdImgs/<cam>/<cam>_<frame:08d>.jpg|png       colour images
    openpose/<cam>/<cam>_<frame:08d>_keypoints.json
    ptclouds/ptcloud_<frame:08d>.ply             MVS-like point cloud with normals, cm
    hdPose3d_stage1_coco19/body3DScene_<frame:08d>.json, hdHand3d/handRecon3D_hd<frame:08d>.json,
    hdFace3d/faceRecon3D_hd<frame:08d>.json      ground-truth 3D keypoints in Panoptic JSON, cm
    gt/                                          ground truth (metres; see the README.md written there)

The motion, identity, clothing and cameras are drawn in the driver; each frame (ray casting, shading, detections,
point cloud, writing) is one dask task run through `pipeline.engine.scheduling.compute`. Every random draw comes from
a generator seeded by (seed, purpose, frame, view), so the output does not depend on the scheduler.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
from totalcapture import ASSETS_DIR, resource_path
from totalcapture.pipeline.engine import scheduling
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_point_cloud, write_mesh, write_point_cloud
from totalcapture.pipeline.io.panoptic import openpose_path, write_calibration, write_openpose
from totalcapture.schemas.camera import Camera, CameraArrays
from totalcapture.schemas.keypoints import COCO19_TO_BODY25, TOTAL_137
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.schemas.simulation import SimulationConfig, preset_config
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, vertex_normals
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.sim import detector_noise
from totalcapture.tasks.sim.clouds import clutter_points, floor_points, fuse_point_cloud
from totalcapture.tasks.sim.detections import simulate_detections, simulate_detector_detections
from totalcapture.tasks.sim.keypoints import JAW, jaw_contour
from totalcapture.tasks.sim.render import (
    background_image,
    cast_view,
    dome_cameras,
    mesh_roi,
    pixel_directions,
    shade_view,
)
from totalcapture.tasks.sim.subject import (
    SEED_CALIBRATION,
    SEED_CAMERAS,
    SEED_CLUTTER,
    SEED_DETECTOR,
    SEED_FRAME,
    build_subject,
    seeded_rng,
)

log = logging.getLogger(__name__)

UNITS = "cm"
"""Length unit of the simulated sequence on disk (Panoptic's), written to its sequence.yaml."""
CM = UNIT_TO_METRES[UNITS]
"""Metres per on-disk unit."""
GROUNDTRUTH_MODEL = resource_path(ASSETS_DIR, "anny_groundtruth.npz")
SEQUENCE_NAME = "sim"
STAGES = ("render", "detect", "pointcloud", "write")
SIMULATOR_VERSION = 2
"""Bumped when the same `SimulationConfig` gives different data (2: the shirt no longer covers the head above the
chin); written to gt/simulation.json, so cached samples are re-simulated (`simulation_is_current`)."""


def load_groundtruth_model(path: str | Path = GROUNDTRUTH_MODEL) -> BodyModel:
    """The full-resolution ground-truth model (`assets/anny_groundtruth.npz`)."""
    from totalcapture.pipeline.io.model_files import load_model

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: the ground-truth body model is missing; rebuild it with `totalcapture models build`"
        )
    model = load_model(path)
    if list(model.keypoint_names) != list(TOTAL_137.names):
        raise ValueError(f"{path}: the simulator needs keypoints in the TOTAL_137 layout, got {model.num_keypoints}")
    return model


# --------------------------------------------------------------------------------------------- file writers
def _write_image(path: Path, rgb: np.ndarray, config: SimulationConfig) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality] if path.suffix == ".jpg" else []
    if not cv2.imwrite(str(path), rgb[:, :, ::-1], params):
        raise OSError(f"{path}: cannot write image")


def _write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise OSError(f"{path}: cannot write mask")


def write_panoptic3d(root: Path, frame: int, keypoints_world: np.ndarray, unit_scale: float = CM) -> None:
    """Ground-truth keypoints (137, 3) metres as Panoptic hdPose3d (coco19) / hdHand3d / hdFace3d JSON."""
    kp = keypoints_world / unit_scale
    s = TOTAL_137.slices
    body = kp[s["body25"]][list(COCO19_TO_BODY25)]
    joints19 = np.concatenate([body, np.ones((19, 1))], axis=1)
    names = layout.panoptic3d_files(root, frame)
    files = {
        names["body"]: {
            "version": 0.7,
            "univTime": frame / 30.0,
            "fpsType": "hd_29_97",
            "bodies": [{"id": 0, "joints19": [round(float(v), 4) for v in joints19.ravel()]}],
        },
        names["hands"]: {
            "version": 0.5,
            "people": [
                {
                    "id": 0,
                    **{
                        side: {
                            "landmarks": [round(float(v), 4) for v in kp[s[part]].ravel()],
                            "averageScore": [1.0] * 21,
                            "validity": True,
                        }
                        for side, part in (("left_hand", "hand_left"), ("right_hand", "hand_right"))
                    },
                }
            ],
        },
        names["face"]: {
            "version": 0.5,
            "people": [
                {
                    "id": 0,
                    "face70": {
                        "landmarks": [round(float(v), 4) for v in kp[s["face70"]].ravel()],
                        "averageScore": [1.0] * 70,
                        "validity": True,
                    },
                }
            ],
        },
    }
    for path, obj in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))


def make_rig(config: SimulationConfig) -> tuple[list[Camera], list[str], list[str]]:
    """The camera dome: all cameras (metres), the fitting and the evaluation camera names."""
    cams, is_eval = dome_cameras(
        config.views,
        config.eval_views,
        config.width,
        config.height,
        seeded_rng(config.seed, SEED_CAMERAS),
        radius_m=config.dome_radius_m,
        focal_px=config.focal_px,
        reference_width_px=config.reference_width_px,
        max_k1=config.max_distortion_k1,
    )
    cameras, fit, ev = [], [], []
    for i in range(cams.n_views):
        name = f"00_{i:02d}"
        cameras.append(
            Camera(
                name=name,
                K=cams.K[i].tolist(),
                distortion=tuple(float(x) for x in cams.dist[i]),
                R=cams.R[i].tolist(),
                t=tuple(float(x) for x in cams.t[i]),
                resolution=(config.width, config.height),
            )
        )
        (ev if is_eval[i] else fit).append(name)
    return cameras, fit, ev


def perturb_calibration(cameras: list[Camera], config: SimulationConfig) -> list[Camera]:
    """The calibration as written (the images are rendered with `cameras`): every camera's rotation perturbed by
    N(0, calibration_rotation_deg) about each axis, its centre by N(0, calibration_translation_m) per axis and its
    focal lengths by the factor 1 + N(0, calibration_focal_frac); unchanged when all three are 0."""
    if not (config.calibration_rotation_deg or config.calibration_translation_m or config.calibration_focal_frac):
        return list(cameras)

    rng = seeded_rng(config.seed, SEED_CALIBRATION)
    out = []
    for cam in cameras:
        rot = rng.normal(scale=np.deg2rad(config.calibration_rotation_deg), size=3)
        dc = rng.normal(scale=config.calibration_translation_m, size=3)
        df = 1.0 + rng.normal(scale=config.calibration_focal_frac)
        R = rotvec_to_rotmat(rot) @ cam.R_array
        centre = -cam.R_array.T @ cam.t_array + dc
        K = cam.K_array.copy()
        K[0, 0] *= df
        K[1, 1] *= df
        out.append(cam.model_copy(update={"K": K.tolist(), "R": R.tolist(), "t": tuple(float(x) for x in -R @ centre)}))
    return out


def time_offsets(config: SimulationConfig, is_eval: np.ndarray) -> np.ndarray:
    """(view,) sub-frame time offset of each camera, frames (0 for held-out views; the rendered images, clouds
    and, with the detector noise, the detections of a fitting view show the subject at frame + offset)."""
    if config.time_offset_frames == 0:
        return np.zeros(len(is_eval))
    d = seeded_rng(config.seed, SEED_CAMERAS, 2).uniform(
        -config.time_offset_frames, config.time_offset_frames, len(is_eval)
    )
    return np.where(is_eval, 0.0, d)


def _at_offset(series: np.ndarray, f: int, offset: float) -> np.ndarray:
    """series (F, ...) linearly interpolated at frame f + offset (clamped to the sequence)."""
    x = float(np.clip(f + offset, 0, len(series) - 1))
    lo = int(np.floor(x))
    hi = min(lo + 1, len(series) - 1)
    w = x - lo
    return (1.0 - w) * series[lo] + w * series[hi]


def _detector_inputs(config: SimulationConfig, arrays: CameraArrays, kp: np.ndarray):
    """The sequence's detector draws (`tasks.sim.detector_noise.draw_series`, back views from the nose-to-ears
    facing) and the image motion (F, view, 137) of every keypoint, pixels per frame at the reference width."""
    centres = -np.einsum("vba,vb->va", arrays.R, arrays.t)
    s = TOTAL_137.slices
    nose = kp[:, s["body25"]][:, 0]
    ears = 0.5 * (kp[:, s["body25"]][:, 17] + kp[:, s["body25"]][:, 18])
    fwd = nose - ears
    fwd[:, 1] = 0.0  # horizontal facing (world y is vertical)
    to_cam = centres[None, :, :] - ears[:, None, :]
    back = np.einsum("fd,fvd->fv", fwd, to_cam) < 0
    series = detector_noise.draw_series(seeded_rng(config.seed, SEED_DETECTOR), back)
    uv = project_points(kp, arrays.K, arrays.dist, arrays.R, arrays.t).uv  # (view, F, 137, 2)
    if kp.shape[0] > 1:
        vel = np.gradient(uv, axis=1)
    else:
        vel = np.zeros_like(uv)
    speed = np.linalg.norm(vel, axis=-1) * (config.reference_width_px / config.width)
    return series, np.moveaxis(speed, 0, 1)


# --------------------------------------------------------------------------------------------- per frame
@functools.lru_cache(maxsize=64)
def _pixel_directions(camera_key: bytes, width: int, height: int) -> np.ndarray:
    """Undistorted pixel directions of a camera (K and dist as bytes), cached per worker process across frames."""
    arr = np.frombuffer(camera_key, dtype=np.float64)
    return pixel_directions(arr[:9].reshape(3, 3), arr[9:14], width, height).astype(np.float32)


def simulate_frame(
    out_dir: str,
    frame: int,
    verts_world: np.ndarray,
    keypoints_world: np.ndarray,
    static: dict,
    backgrounds: list[np.ndarray],
    extra: dict | None = None,
) -> dict:
    """Render, detect, fuse and write one frame. Returns visibility (view, 137) bool, timings and counts.

    `extra` (realism options, else None): "offsets" (view,) time offsets with "verts_near" (3, V, 3) and
    "keypoints_near" (3, 137, 3) the subject at frames f-1, f, f+1; "series" this frame's detector draws,
    "motion" (view, 137) image motion at the reference width."""
    cfg: SimulationConfig = static["config"]
    root = Path(out_dir)
    nthreads = static["nthreads"]
    cam = static["cameras"]
    names, is_eval = static["names"], static["is_eval"]
    w, h = cfg.width, cfg.height
    timings = dict.fromkeys(STAGES, 0.0)

    t0 = time.perf_counter()
    faces = static["faces"]
    scene = raycasting_scene(verts_world, faces)
    normals = vertex_normals(verts_world, faces)
    rois = mesh_roi(verts_world, cam)
    images, fit_hits, masks = [], [], {}
    extra = extra or {}
    offsets = extra.get("offsets")
    for v in range(len(names)):
        xy = _pixel_directions(cam.K[v].tobytes() + cam.dist[v].tobytes(), w, h)
        if offsets is not None and offsets[v] != 0:
            verts_v = _at_offset(extra["verts_near"], 1, offsets[v])
            roi = mesh_roi(verts_v, cam.select(v))[0]
            hits = cast_view(raycasting_scene(verts_v, faces), cam.select(v), roi, nthreads, xy)
        else:
            hits = cast_view(scene, cam.select(v), rois[v], nthreads, xy)
        rng_v = seeded_rng(cfg.seed, SEED_FRAME, frame, 1, v)
        gain = float(static["gains"][v])
        images.append(
            shade_view(
                hits,
                faces,
                normals,
                static["verts_rest"],
                static["region"],
                static["appearance"],
                backgrounds[v],
                rng_v,
                cfg.sensor_noise,
                gain,
            )
        )
        if is_eval[v]:
            masks[names[v]] = hits.mask
        else:
            fit_hits.append(hits)
    timings["render"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    rng_det = seeded_rng(cfg.seed, SEED_FRAME, frame, 2)
    if cfg.detector_noise == "detector":
        kp_views = np.repeat(np.asarray(keypoints_world, dtype=np.float64)[None], len(names), axis=0)
        if offsets is not None:
            kp_views = np.stack([_at_offset(extra["keypoints_near"], 1, d) for d in offsets])
        if static.get("keypoint_defs") is not None:  # the jaw line each camera sees is a contour
            centres = -np.einsum("vba,vb->va", cam.R, cam.t)
            kp_views[:, JAW] = jaw_contour(static["keypoint_defs"], verts_world, normals, centres)
        det = simulate_detector_detections(
            kp_views, scene, cam, cfg, extra["series"], extra["motion"], rng_det, nthreads
        )
    else:
        det = simulate_detections(keypoints_world, scene, cam, cfg, rng_det, nthreads)
    timings["detect"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    fit = ~is_eval
    cloud = fuse_point_cloud(
        fit_hits,
        cam.select(fit),
        faces,
        normals,
        static["sparse_region"],
        seeded_rng(cfg.seed, SEED_FRAME, frame, 3),
        stride=cfg.point_stride_px,
        voxel_size=cfg.voxel_size_m,
        min_views=cfg.point_min_views,
        sigma=cfg.point_sigma_m,
        outlier_rate=cfg.point_outlier_rate,
        keep_hands=cfg.point_keep_hands,
        keep_face=cfg.point_keep_face,
        normal_noise=cfg.normal_noise_rad,
        normals=cfg.cloud_normals,
        static_points=static.get("static_points"),
    )
    timings["pointcloud"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    ext = cfg.image_format
    fit_index = np.cumsum(~is_eval) - 1  # view -> index among the fitting views
    for v, name in enumerate(names):
        _write_image(layout.image_file(root, name, frame, ext), images[v], cfg)
        dropped = not is_eval[v] and cfg.detections_dropped(int(fit_index[v]), frame)
        write_openpose(openpose_path(root, name, frame), [] if dropped else [det.keypoints[v]])
    for name, mask in masks.items():
        _write_mask(layout.gt_mask_file(root, name, frame), mask)
    write_point_cloud(layout.pointcloud_file(root, frame), cloud.points / CM, cloud.normals)  # float32
    write_mesh(layout.gt_mesh_file(root, frame), verts_world.astype(np.float32), faces)
    write_panoptic3d(root, frame, keypoints_world)
    timings["write"] += time.perf_counter() - t0
    return {
        "frame": frame,
        "visible": det.visible,
        "occluded": det.occluded,
        "timings": timings,
        "points": int(cloud.points.shape[0]),
    }


# --------------------------------------------------------------------------------------------- driver
_README = """# Ground truth of a simulated capture

Written by `totalcapture simulate` (seed {seed}, motion `{motion}`, clothing {clothing}, noise scale {noise}).

Axes: the calibration's world frame (`../calibration_{name}.json`): **y points down**, the floor is the plane
y = 0, the subject stands near the origin. The sequence itself (calibration, point clouds, Panoptic 3D JSON) is in
**centimetres** (`units: cm` in `../sequence.yaml`); everything in this folder is in **metres**, same axes.

- `meshes/mesh_<frame:08d>.ply`: the rendered (clothed) surface, metres; same topology every frame.
- `keypoints3d.npz`: `frames` (F,), `body25` (F,25,3), `hand_left` (F,21,3), `hand_right` (F,21,3),
  `face70` (F,70,3), metres (the body's keypoints, under the clothing); NaN = missing (none here).
- `params.npz`: `frames`, `params` (F,P) packed parameters of the ground-truth model `{model}`
  (`assets/anny_groundtruth.npz`, blocks in `tasks.body_model.BLOCK_NAMES` order) giving the *unclothed* body in
  this world frame (metres), `block_names`, `block_sizes`; `clothing_displacement` (V,3) metres, model frame,
  added to the rest-pose vertices before skinning gives the rendered mesh; `vertex_region` (V,) 0 skin,
  1 shirt, 2 trousers/skirt, 3 hair.
- `visibility.npz`: `cameras` (view,), `visible` / `occluded` (F, view, 137) bool: the keypoint projects into the
  image and is / is not hidden by the mesh (TOTAL_137 order).
- `masks/<cam>/<cam>_<frame:08d>.png`: silhouettes (0 / 255) of the evaluation cameras {eval_cams}.
"""


def simulate(
    out_dir: str | Path,
    config: SimulationConfig | None = None,
    scheduler: str = "local",
    workers: int | None = None,
    progress: bool = True,
    model: BodyModel | None = None,
) -> Path:
    """Simulate a capture into `out_dir` (module docstring); returns the directory.

    Args:
        out_dir: sequence directory (created; existing files of the same names are overwritten).
        config: the simulation; default `SimulationConfig()`.
        scheduler: synchronous | threads | local | tcp://HOST:PORT (frames are independent tasks).
        workers: number of workers (default: all cores).
        model: the ground-truth model (default: `assets/anny_groundtruth.npz`).
    """
    config = SimulationConfig() if config is None else config
    if not isinstance(config, SimulationConfig):
        raise TypeError(f"config: expected SimulationConfig, got {type(config).__name__}")
    scheduling.validate_scheduler(scheduler)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    model = load_groundtruth_model() if model is None else model

    t0 = time.perf_counter()
    subject = build_subject(model, config)
    cameras, fit, ev = make_rig(config)
    t_subject = time.perf_counter() - t0
    names = [c.name for c in cameras]
    is_eval = np.array([n in ev for n in names])
    arrays = CameraArrays.from_cameras(cameras)
    write_calibration(
        out / f"calibration_{SEQUENCE_NAME}.json",
        perturb_calibration(cameras, config),
        CM,
        source="totalcapture simulate",
    )
    n_workers = workers or os.cpu_count() or 1
    static = {
        "config": config,
        "cameras": arrays,
        "names": names,
        "is_eval": is_eval,
        "faces": np.asarray(model.faces),
        "verts_rest": subject.verts_rest_clothed,
        "region": subject.region,
        "sparse_region": subject.sparse_region,
        "appearance": subject.appearance,
        "gains": seeded_rng(config.seed, SEED_CAMERAS, 1).uniform(0.93, 1.07, len(names)),
        "nthreads": 1 if (n_workers > 1 or scheduler not in ("synchronous",)) else 0,
        "keypoint_defs": subject.keypoint_defs,
        "static_points": _static_points(config, subject),
    }
    offsets = time_offsets(config, is_eval)
    series = motion = None
    if config.detector_noise == "detector":
        series, motion = _detector_inputs(config, arrays, subject.keypoints_world)
    graph: dict = {"static": static}
    for v in range(len(names)):
        graph[("background", v)] = (background_image, config.width, config.height, config.seed * 1000 + v)
    bg_keys = [("background", v) for v in range(len(names))]
    keys = []
    for f in range(config.frames):
        key = ("frame", f)
        extra = None
        if series is not None or offsets.any():
            extra = {
                "series": None if series is None else series.frame(f),
                "motion": None if motion is None else motion[f],
            }
            if offsets.any():  # the neighbouring frames; each view's subject is interpolated in the task
                lo, hi = max(f - 1, 0), min(f + 1, config.frames - 1)
                extra["offsets"] = offsets
                extra["verts_near"] = subject.verts_world[[lo, f, hi]]
                extra["keypoints_near"] = subject.keypoints_world[[lo, f, hi]]
        graph[key] = (
            simulate_frame,
            str(out),
            f,
            subject.verts_world[f],
            subject.keypoints_world[f],
            "static",
            bg_keys,
            extra,
        )
        keys.append(key)
    empty_views = is_eval | config.background_fit_views
    for v in np.flatnonzero(empty_views).tolist() if config.background_frames else ():
        graph[("empty", v)] = (write_empty_studio, str(out), names[v], ("background", v), config)
        keys.append(("empty", v))
    t0 = time.perf_counter()
    results = scheduling.compute(graph, keys, scheduler, workers, progress=progress)
    results = [r for r in results if r is not None]
    t_frames = time.perf_counter() - t0

    t0 = time.perf_counter()
    _write_groundtruth(out, model, config, subject, results, names, ev)
    seq = {
        "units": UNITS,
        "fps": config.fps,
        "frames": list(range(config.frames)),
        "fit_cameras": fit,
        "eval_cameras": ev,
    }
    import yaml

    (out / "sequence.yaml").write_text(yaml.safe_dump(seq, sort_keys=False))
    t_gt = time.perf_counter() - t0
    totals = {s: float(sum(r["timings"][s] for r in results)) for s in STAGES}
    totals["write"] += t_gt
    summary = {
        "seconds_total": time.perf_counter() - t_start,
        "seconds_subject": t_subject,
        "seconds_frames_wall": t_frames,
        "seconds_by_stage_cpu": totals,
        "points_per_frame": float(np.mean([r["points"] for r in results])),
    }
    (layout.gt_simulation_file(out)).write_text(
        json.dumps(
            {"config": config.model_dump(mode="json"), "simulator_version": SIMULATOR_VERSION, "timing": summary},
            indent=1,
            sort_keys=True,
        )
    )
    log.info(
        "simulated %d frames x %d views into %s in %.1f s", config.frames, len(names), out, summary["seconds_total"]
    )
    return out


def simulation_is_current(seq: str | Path, config: SimulationConfig) -> bool:
    """True when SEQ holds a simulation of `config` by this simulator version (gt/simulation.json).

    Configs are compared as models, so a sample written before a new option existed (at its default) stays
    current; an unreadable stamp counts as stale."""
    stamp = layout.gt_simulation_file(Path(seq))
    try:
        info = json.loads(stamp.read_text())
        same = SimulationConfig.model_validate(info.get("config")) == config
    except (OSError, ValueError, AttributeError):
        return False
    return same and info.get("simulator_version") == SIMULATOR_VERSION


def _static_points(config: SimulationConfig, subject) -> tuple[np.ndarray, np.ndarray] | None:
    """Floor and clutter points (and normals) of the studio, world metres, or None."""
    if not config.cloud_floor and not config.cloud_clutter_objects:
        return None
    centre = subject.verts_world[0][:, [0, 2]].mean(axis=0)
    parts = []
    spacing = 2.0 * config.voxel_size_m
    if config.cloud_floor:
        parts.append(floor_points(centre, 1.2, spacing))
    if config.cloud_clutter_objects:
        parts.append(
            clutter_points(seeded_rng(config.seed, SEED_CLUTTER), centre, config.cloud_clutter_objects, spacing)
        )
    return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])


def write_empty_studio(out_dir: str, cam: str, background: np.ndarray, config: SimulationConfig) -> None:
    """`config.background_frames` images of the empty studio seen by `cam`: its background with fresh sensor
    noise, written as the colour images are (format, JPEG quality)."""
    rng = seeded_rng(config.seed, SEED_CAMERAS, 3, int(cam.split("_")[-1]))
    for k in range(config.background_frames):
        img = background.astype(np.float32) * np.float32(255.0)
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(config.sensor_noise) + np.float32(0.5)
        _write_image(
            layout.empty_studio_file(out_dir, cam, k, config.image_format),
            np.clip(img, 0, 255).astype(np.uint8),
            config,
        )


def _write_groundtruth(out: Path, model, config, subject, results, names, ev) -> None:
    gt = out / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    frames = np.arange(config.frames)
    kp = subject.keypoints_world
    arrays = {"frames": frames}
    for part, sl in TOTAL_137.slices.items():
        arrays[part] = kp[:, sl].astype(np.float64)
    np.savez_compressed(gt / "keypoints3d.npz", **arrays)
    np.savez_compressed(
        gt / "params.npz",
        frames=frames,
        params=subject.params_world,
        block_names=np.array(list(model.param_slices)),
        block_sizes=np.array([model.block_sizes[b] for b in model.param_slices]),
        clothing_displacement=subject.displacement,
        vertex_region=subject.region,
        model_to_world=subject.model_to_world,
        floor_offset=subject.offset,
    )
    results = sorted(results, key=lambda r: r["frame"])
    np.savez_compressed(
        gt / "visibility.npz",
        cameras=np.array(names),
        visible=np.stack([r["visible"] for r in results]),
        occluded=np.stack([r["occluded"] for r in results]),
    )
    np.savez_compressed(gt / "regions.npz", surface_region=subject.sparse_region, height_m=subject.height_m)
    (gt / "README.md").write_text(
        _README.format(
            seed=config.seed,
            motion=config.motion,
            clothing="on" if config.clothing else "off",
            noise=config.noise_scale,
            name=SEQUENCE_NAME,
            model=model.name,
            eval_cams=", ".join(ev) or "(none)",
        )
    )


def write_preview(seq_dir: str | Path, out_png: str | Path, frame: int | None = None, n_views: int = 5) -> Path:
    """Contact sheet of a simulated sequence: several views with their detections drawn, and the point cloud.

    Args:
        seq_dir: a sequence written by `simulate`. out_png: the PNG to write.
        frame: frame to show (default: the middle one). n_views: number of camera views in the sheet.
    """
    import cv2
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_calibration, read_frame_detections, read_image
    from totalcapture.schemas.keypoints import BODY_25, FACE_70, HAND_21

    man = discover_sequence(seq_dir)
    frame = man.frames[len(man.frames) // 2] if frame is None else frame
    cams = list(man.rig.fit_cameras) + list(man.rig.eval_cameras)
    pick = [cams[i] for i in np.unique(np.linspace(0, len(cams) - 1, n_views).round().astype(int))]
    det, _ = read_frame_detections(man, frame, tuple(pick))
    tiles = []
    s = TOTAL_137.slices
    colours = {"body25": (0, 220, 255), "hand_left": (255, 120, 0), "hand_right": (0, 90, 255), "face70": (0, 255, 0)}
    layouts = {"body25": BODY_25, "hand_left": HAND_21, "hand_right": HAND_21, "face70": FACE_70}
    for v, name in enumerate(pick):
        img = read_image(seq_dir, name, frame)[:, :, ::-1].copy()  # BGR for cv2
        thick = max(1, img.shape[1] // 480)
        for part, sl in s.items():
            kp = det[v, sl]
            for a, b in layouts[part].edges:
                if kp[a, 2] > 0 and kp[b, 2] > 0:
                    pa, pb = tuple(int(x) for x in kp[a, :2]), tuple(int(x) for x in kp[b, :2])
                    cv2.line(img, pa, pb, colours[part], thick, cv2.LINE_AA)
            for x, y, c in kp:
                if c > 0:
                    radius = thick + (1 if part == "body25" else 0)
                    cv2.circle(img, (int(x), int(y)), radius, colours[part], -1, cv2.LINE_AA)
        role = "eval" if name in man.rig.eval_cameras else "fit"
        cv2.putText(img, f"{name} ({role}) frame {frame}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        tiles.append(img)
    # the point cloud, splatted into the first camera, coloured by normal
    try:
        cloud_points, cloud_normals = read_point_cloud(layout.pointcloud_file(Path(seq_dir), frame))
    except ValueError:  # the simulator writes an empty cloud where no fitting view saw enough of the body
        cloud_points = cloud_normals = np.zeros((0, 3))
    cam = {c.name: c for c in read_calibration(man.calibration_file, man.unit_scale)}[pick[0]]
    from totalcapture.tasks.geometry.camera import project_points

    h, w = tiles[0].shape[:2]
    pts = cloud_points * man.unit_scale
    proj = project_points(
        pts, cam.K_array[None], np.asarray(cam.distortion)[None], cam.R_array[None], cam.t_array[None]
    )
    uv, depth = proj.uv[0], proj.depth[0]
    order = np.argsort(-depth)
    ok = order[np.all(np.isfinite(uv[order]), axis=1)]
    sheet = np.full((h, w, 3), 30, dtype=np.uint8)
    col = ((cloud_normals[ok] * 0.5 + 0.5) * 255).astype(np.uint8)
    u = np.clip(uv[ok, 0].round().astype(int), 0, w - 1)
    vv = np.clip(uv[ok, 1].round().astype(int), 0, h - 1)
    for du in (0, 1):
        for dv in (0, 1):
            sheet[np.clip(vv + dv, 0, h - 1), np.clip(u + du, 0, w - 1)] = col[:, ::-1]
    cv2.putText(
        sheet,
        f"point cloud ({len(pts)} points) from {pick[0]}",
        (8, 24),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.6,
        (255, 255, 255),
        2,
    )
    tiles.append(sheet)
    cols = 3
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + cols], axis=1) for i in range(0, len(tiles), cols)]
    grid = np.concatenate(rows, axis=0)
    scale = min(1.0, 1440.0 / grid.shape[1])
    if scale < 1.0:
        grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), grid):
        raise OSError(f"{out_png}: cannot write the preview")
    return out_png


def _ints(text: str | None, n: int, usage: str) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(":"))
    except ValueError:
        values = ()
    if len(values) != n:
        raise SystemExit(f"simulate: expected {usage}, got {text!r}")
    return values


def simulate_main(args) -> int:
    """`totalcapture simulate`: arguments left at None take the `SimulationConfig` defaults."""
    fields = {
        "frames": args.frames,
        "views": args.views,
        "eval_views": args.eval_views,
        "width": args.width,
        "height": args.height,
        "seed": args.seed,
        "motion": args.motion,
        "clothing": args.clothing,
        "noise_scale": args.noise_scale,
        "drop_frames": _ints(getattr(args, "drop_frames", None), 2, "--drop-frames FIRST:COUNT"),
        "drop_camera": _ints(getattr(args, "drop_camera", None), 3, "--drop-camera VIEW:FIRST:COUNT"),
    }
    config = preset_config(
        getattr(args, "preset", None) or "legacy", **{k: v for k, v in fields.items() if v is not None}
    )
    out = simulate(args.out, config, scheduler=args.scheduler, workers=args.workers)
    if getattr(args, "preview", None):
        write_preview(out, args.preview)
    s = json.loads((layout.gt_simulation_file(out)).read_text())["timing"]
    print(
        f"simulated {config.frames} frames x {config.views}+{config.eval_views} views "
        f"({config.width}x{config.height}) into {out} in {s['seconds_total']:.1f} s"
    )
    return 0


__all__ = [
    "load_groundtruth_model",
    "perturb_calibration",
    "simulate",
    "simulate_main",
    "simulation_is_current",
    "write_panoptic3d",
    "write_preview",
]
