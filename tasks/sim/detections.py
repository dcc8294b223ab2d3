"""OpenPose-like 2D detections of ground-truth keypoints: projection, occlusion, noise, outliers, confidences.

The model of a detector (per view, per keypoint of the TOTAL_137 layout):

- the keypoint is projected with the full camera model (`tasks.geometry.camera.project_points`); behind the camera or
  outside the image it is missing;
- it is *occluded* when the ray from the camera centre towards it hits the mesh more than
  `depth_below_surface + margin` in front of it (joint centres lie inside the body, so their own depth below the
  surface is allowed); occluded keypoints are dropped with `occluded_drop_rate`, otherwise reported with 3x the
  pixel noise and a confidence of at most `occluded_max_confidence`; a hand or the face that is mostly occluded
  is dropped as a whole half of the time (OpenPose's hand and face detectors fail as a whole);
- visible keypoints get Gaussian pixel noise of sigma (body / hand / face) scaled by `width / reference_width`
  and `noise_scale`, and a confidence `base * exp(-|noise|^2 / (2 (2 sigma)^2))` jittered, in (0, 1];
- a fraction `outlier_rate` of the reported keypoints are outliers: a left/right swap (reported at the mirrored
  keypoint's position, with a normal confidence) or a large random offset.

`simulate_detector_detections` is the detector-like alternative (`config.detector_noise = "detector"`; the
error model is `tasks.sim.detector_noise`): same projection and occlusion, but heavy-tailed, limb- and
time-correlated errors, whole-limb swaps, size- and blur-dependent misses of hands and face, and confidences
that are not computed from the drawn error.

Missing entries are NaN, NaN, 0 (the project's convention; `pipeline.io.panoptic.write_openpose` writes 0, 0, 0).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import open3d as o3d
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND, TOTAL_137
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.geometry.camera import CameraArrays, project_points
from totalcapture.tasks.geometry.mesh import cast_rays
from totalcapture.tasks.sim import detector_noise as dn

_BASE_CONFIDENCE = np.array([0.9, 0.8, 0.85])  # indexed by GROUP_BODY, GROUP_HAND, GROUP_FACE


@dataclasses.dataclass(frozen=True)
class Detections:
    """Simulated detections of one frame."""

    keypoints: np.ndarray
    """(view, keypoint, 3) float32 pixel x, y, confidence; NaN, NaN, 0 = missing."""
    visible: np.ndarray
    """(view, keypoint) bool: ground truth, the keypoint projects inside the image and is not occluded."""
    occluded: np.ndarray
    """(view, keypoint) bool: ground truth, inside the image but hidden by the mesh."""
    outlier: np.ndarray
    """(view, keypoint) bool: the reported position is an outlier (offset or left/right swap)."""
    uv: np.ndarray
    """(view, keypoint, 2) float64 exact projections, pixels (NaN behind the camera)."""


def keypoint_depth_below_surface(scene: o3d.t.geometry.RaycastingScene, keypoints_world: np.ndarray) -> np.ndarray:
    """(keypoint,) distance of each keypoint to the closest mesh point, metres (0 for surface keypoints)."""
    q = o3d.core.Tensor(np.ascontiguousarray(keypoints_world, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def occlusion(
    scene: o3d.t.geometry.RaycastingScene,
    keypoints_world: np.ndarray,
    centres_world: np.ndarray,
    margin_m: float,
    nthreads: int = 0,
) -> np.ndarray:
    """(view, keypoint) bool: the first mesh hit on the ray camera -> keypoint lies in front of it by more than
    the keypoint's depth below the surface (x1.3) plus `margin_m`.

    Args:
        keypoints_world: (keypoint, 3) metres. centres_world: (view, 3) camera centres, metres.
    """
    below = keypoint_depth_below_surface(scene, keypoints_world)  # (keypoint,)
    dirs = keypoints_world[None, :, :] - centres_world[:, None, :]  # (view, keypoint, 3), s = 1 at the keypoint
    dist = np.linalg.norm(dirs, axis=-1)
    origins = np.broadcast_to(centres_world[:, None, :], dirs.shape)
    t_hit = cast_rays(scene, origins.reshape(-1, 3), dirs.reshape(-1, 3), nthreads).t_hit
    t_hit = t_hit.reshape(dist.shape).astype(np.float64)
    allowed = (1.3 * below[None, :] + margin_m) / dist  # in units of the ray parameter
    return np.isfinite(t_hit) & (t_hit < 1.0 - allowed)


def simulate_detections(
    keypoints_world: np.ndarray,
    scene: o3d.t.geometry.RaycastingScene,
    cameras: CameraArrays,
    config: SimulationConfig,
    rng: np.random.Generator,
    nthreads: int = 0,
) -> Detections:
    """OpenPose-like detections of one frame in every view (module docstring).

    Args:
        keypoints_world: (137, 3) ground-truth keypoints in the TOTAL_137 layout, metres, world frame.
        scene: ray-casting scene of the (clothed) mesh of this frame, world frame.
        cameras: the views, with their image sizes.
        config: noise, outlier and occlusion parameters.
        rng: random generator (consumed in a fixed order: same state, same detections).
    """
    K, dist, R, t = cameras.K, cameras.dist, cameras.R, cameras.t
    width, height = (cameras.image_sizes()[:, k : k + 1] for k in (0, 1))  # (view, 1) pixels
    kp = np.asarray(keypoints_world, dtype=np.float64)
    n_kp = len(TOTAL_137)
    if kp.shape != (n_kp, 3):
        raise ValueError(f"keypoints_world: expected shape ({n_kp}, 3) (TOTAL_137 layout), got {kp.shape}")
    n_view = K.shape[0]
    proj = project_points(kp, K, dist, R, t)
    uv = proj.uv  # (view, keypoint, 2)
    finite = np.all(np.isfinite(uv), axis=-1) & (proj.depth > 0) & np.all(np.isfinite(kp), axis=-1)[None]
    inside = finite & (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= height - 1)
    centres = -np.einsum("vba,vb->va", R, t)  # -R^T t
    occl = occlusion(scene, np.nan_to_num(kp), centres, config.occlusion_margin_m, nthreads) & inside
    visible = inside & ~occl

    group = TOTAL_137.group  # (keypoint,)
    sigma_of_group = np.array([config.sigma_body_px, config.sigma_hand_px, config.sigma_face_px])
    px = width / config.reference_width_px
    sigma = sigma_of_group[group][None, :] * px * config.noise_scale * np.where(occl, 3.0, 1.0)  # (view, keypoint)

    # random draws, in a fixed order and always of full size (determinism does not depend on the data)
    shape = (n_view, n_kp)
    noise = rng.standard_normal((*shape, 2))
    jitter = rng.uniform(0.9, 1.0, shape)
    drop_u = rng.random(shape)
    occl_conf = rng.uniform(0.05, 1.0, shape) * config.occluded_max_confidence
    outlier_u = rng.random(shape)
    swap_u = rng.random(shape)
    offset_dir = rng.uniform(0, 2 * np.pi, shape)
    offset_len = rng.uniform(*config.outlier_offset_px, shape) * px
    outlier_conf = rng.uniform(0.3, 0.9, shape)
    part_u = rng.random((n_view, 3))

    pos = uv + noise * sigma[..., None]
    ref_sigma = np.maximum(sigma_of_group[group][None, :] * px * np.maximum(config.noise_scale, 1e-6), 1e-9)
    r2 = np.sum((noise * sigma[..., None]) ** 2, axis=-1) / (2.0 * (2.0 * ref_sigma) ** 2)
    conf = _BASE_CONFIDENCE[group][None, :] * np.exp(-r2) * jitter
    conf = np.where(occl, np.minimum(conf, occl_conf), conf)
    reported = inside & ~(occl & (drop_u < config.occluded_drop_rate))

    # whole hands / face dropped when mostly occluded
    s = TOTAL_137.slices
    for p, part in enumerate(("hand_left", "hand_right", "face70")):
        sl = s[part]
        n_in = inside[:, sl].sum(axis=1)
        frac = occl[:, sl].sum(axis=1) / np.maximum(n_in, 1)
        drop = (frac > config.part_drop_occluded_fraction) & (part_u[:, p] < 0.5)
        reported[:, sl] &= ~drop[:, None]

    # outliers: left/right swaps (to the mirror keypoint's projection) or large offsets
    mirror = TOTAL_137.mirror
    outlier = reported & (outlier_u < config.outlier_rate)
    swap = outlier & (swap_u < config.swap_fraction) & (mirror != np.arange(n_kp))[None, :]
    swap &= np.all(np.isfinite(uv[:, mirror]), axis=-1)
    pos = np.where(swap[..., None], uv[:, mirror] + noise * sigma[..., None], pos)
    offset = outlier & ~swap
    delta = np.stack([np.cos(offset_dir), np.sin(offset_dir)], axis=-1) * offset_len[..., None]
    pos = np.where(offset[..., None], pos + delta, pos)
    conf = np.where(outlier & ~occl, outlier_conf * _BASE_CONFIDENCE[group][None, :], conf)
    in_image = (pos[..., 0] >= 0) & (pos[..., 0] <= width - 1) & (pos[..., 1] >= 0) & (pos[..., 1] <= height - 1)
    reported &= in_image

    out = np.full((*shape, 3), np.nan, dtype=np.float32)
    out[..., 2] = 0.0
    out[reported, :2] = pos[reported]
    out[reported, 2] = np.clip(conf[reported], 0.01, 1.0)
    return Detections(keypoints=out, visible=visible, occluded=occl, outlier=outlier & reported, uv=uv)


def simulate_detector_detections(
    keypoints_view: np.ndarray,
    scene: o3d.t.geometry.RaycastingScene,
    cameras: CameraArrays,
    config: SimulationConfig,
    series: dn.DetectorSeries,
    motion_ref_px: np.ndarray,
    rng: np.random.Generator,
    nthreads: int = 0,
) -> Detections:
    """Detector-like detections of one frame in every view (`tasks.sim.detector_noise`).

    Args:
        keypoints_view: (view, 137, 3) the keypoints each view sees (they differ on the jaw contour), metres,
            world; row v is seen by camera v.
        scene: ray-casting scene of the clothed mesh of this frame.
        cameras: the views. config: noise scale, reference width, occlusion and outlier parameters.
        series: this frame's draws (`DetectorSeries.frame`, leading frame axis of 1), views as `cameras`.
        motion_ref_px: (view, 137) image motion of each keypoint per frame, pixels at the reference width (blur).
        rng: generator of the random-offset outliers (consumed in a fixed order).
    """
    K, dist, R, t = cameras.K, cameras.dist, cameras.R, cameras.t
    width, height = (cameras.image_sizes()[:, k : k + 1] for k in (0, 1))  # (view, 1)
    kpv = np.asarray(keypoints_view, dtype=np.float64)
    n_view, n_kp = K.shape[0], len(TOTAL_137)
    if kpv.shape != (n_view, n_kp, 3):
        raise ValueError(f"keypoints_view: expected shape ({n_view}, {n_kp}, 3), got {kpv.shape}")
    if series.gauss.shape[1] != n_view:
        raise ValueError(f"series: {series.gauss.shape[1]} views, cameras have {n_view}")
    diag = np.arange(n_view)
    proj = project_points(kpv, K, dist, R, t)
    uv = proj.uv[diag, diag]  # (view, keypoint, 2): view v's own keypoints in camera v
    depth = proj.depth[diag, diag]
    finite = np.all(np.isfinite(uv), axis=-1) & (depth > 0) & np.all(np.isfinite(kpv), axis=-1)
    inside = finite & (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= height - 1)
    centres = -np.einsum("vba,vb->va", R, t)
    nominal = np.nan_to_num(np.nanmedian(kpv, axis=0))
    occl = occlusion(scene, nominal, centres, config.occlusion_margin_m, nthreads) & inside
    visible = inside & ~occl

    group = TOTAL_137.group
    scale_t = (dn.group_t_params()[:, 0] * dn.SCALE_CALIBRATION)[group]  # (K,) px at 1920 px, reference depth
    px = width / config.reference_width_px
    with np.errstate(invalid="ignore", divide="ignore"):
        near = np.where(depth > 0, dn.REFERENCE_DEPTH_M / depth, 1.0)
    blur = np.nan_to_num(motion_ref_px, nan=0.0)
    difficulty = (1.0 + 1.0 * occl) * (1.0 + 0.25 * np.minimum(blur / 20.0, 2.0))  # (view, keypoint)
    sigma = scale_t[None] * px * near * config.noise_scale * difficulty
    g, mix = series.gauss[0], series.mix[0]
    err = g * (mix * sigma)[..., None]
    conf = dn.CONF_BASE[group][None] * np.exp(-0.35 * (difficulty - 1.0)) * series.conf_jitter[0]
    conf = np.where(occl, np.minimum(conf, config.occluded_max_confidence * series.conf_jitter[0]), conf)

    # whole-limb swaps: the keypoints of one side reported at the other side's positions (normal confidence)
    src = np.broadcast_to(np.arange(n_kp), (n_view, n_kp)).copy()
    for p, pairs in enumerate(dn.SWAP_INDEX):
        on = series.swaps[0, :, p]
        src[np.ix_(on, pairs[:, 0])] = pairs[None, :, 1]
        src[np.ix_(on, pairs[:, 1])] = pairs[None, :, 0]
    swapped = src != np.arange(n_kp)[None]
    uv_src = np.take_along_axis(uv, src[..., None], axis=1)
    ok_src = np.take_along_axis(inside, src, axis=1)
    pos = uv_src + err
    reported = ok_src & ~(
        np.take_along_axis(occl, src, axis=1) & (series.conf_jitter[0] < 0.75 + 0.25 * config.occluded_drop_rate)
    )

    # hands and the face missed as a whole when small, blurred or mostly occluded
    s = TOTAL_137.slices
    ref = config.reference_width_px / width[:, 0]  # (view,) pixels -> reference pixels
    for part, col, size50 in (
        ("hand_left", 0, dn.HAND_SIZE50_PX),
        ("hand_right", 0, dn.HAND_SIZE50_PX),
        ("face70", 1, dn.FACE_SIZE50_PX),
    ):
        sl = s[part]
        pts = np.where(inside[:, sl, None], uv[:, sl], np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: the part is outside the image
            size = np.linalg.norm(np.nanmax(pts, axis=1) - np.nanmin(pts, axis=1), axis=-1) * ref
            mot = np.nanmean(blur[:, sl], axis=1)
        frac_occl = occl[:, sl].sum(axis=1) / np.maximum(inside[:, sl].sum(axis=1), 1)
        p_found = dn.part_found_probability(size, mot, size50) * (frac_occl <= config.part_drop_occluded_fraction)
        u = series.miss_u[0, :, col] if part != "hand_right" else (series.miss_u[0, :, col] * 7.31) % 1.0
        reported[:, sl] &= (u < p_found)[:, None]

    # random-offset outliers (the detector's gross errors besides the swaps)
    outlier_u = rng.random((n_view, n_kp))
    offset_dir = rng.uniform(0, 2 * np.pi, (n_view, n_kp))
    offset_len = rng.uniform(*config.outlier_offset_px, (n_view, n_kp)) * px
    outlier_conf = rng.uniform(0.3, 0.9, (n_view, n_kp))
    offset = reported & (outlier_u < config.outlier_rate)
    delta = np.stack([np.cos(offset_dir), np.sin(offset_dir)], axis=-1) * offset_len[..., None]
    pos = np.where(offset[..., None], pos + delta, pos)
    conf = np.where(offset, outlier_conf * dn.CONF_BASE[group][None], conf)
    in_image = (pos[..., 0] >= 0) & (pos[..., 0] <= width - 1) & (pos[..., 1] >= 0) & (pos[..., 1] <= height - 1)
    reported &= in_image & np.all(np.isfinite(pos), axis=-1)

    out = np.full((n_view, n_kp, 3), np.nan, dtype=np.float32)
    out[..., 2] = 0.0
    out[reported, :2] = pos[reported]
    out[reported, 2] = np.clip(conf[reported], 0.01, 1.0)
    return Detections(keypoints=out, visible=visible, occluded=occl, outlier=(offset | swapped) & reported, uv=uv)


__all__ = [
    "Detections",
    "simulate_detector_detections",
    "GROUP_BODY",
    "GROUP_FACE",
    "GROUP_HAND",
    "keypoint_depth_below_surface",
    "occlusion",
    "simulate_detections",
]
