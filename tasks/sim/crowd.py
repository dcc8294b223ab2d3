"""A keypoint-level multi-person simulator: people walking around each other, seen by a camera dome.

World frame as in Panoptic data (and `tasks.sim.stick_figure`): metres, y pointing down, floor at y = 0.

- **People** (`crowd_keypoints`): each person is the procedural gesturing figure of `tasks.sim.stick_figure`
  (own seed: own arm, hand, head and face motion), scaled to a stature spread over `height_m`, facing along a
  path that orbits the dome axis with a varying radius (so paths cross in the top view and people pass in front
  of each other in the images); of up to 200 draws of the paths, the first that keeps all pelvises
  `min_separation_m` apart is taken (else the one with the largest separation). A person may
  enter late or leave early (NaN outside their frames).
- **Detections** (`simulate_crowd`), per view and person: the full camera model; keypoints outside the image
  missing; a person whose body box is mostly covered by a nearer person's box is not reported, the keypoints of
  a partly covered one inside the nearer box are dropped or made noisier; a person with too few body keypoints in
  the image is not reported. Errors, confidences, whole-limb left/right swaps and misses of hands and face are
  those of the detector-like model `tasks.sim.detector_noise` (one `DetectorSeries` per person, time-correlated).
- **Mix-ups**: a hand whose wrist has another person's hand within `mixup_radius_px` in the image is reported,
  with probability `mixup_probability`, with that other hand's keypoints (what a hand detector cropping around a
  wrist does near contact).
- **False detections**: ghost skeletons (a detected person of the view, moved, scaled, less confident), Poisson
  per view and frame; then the person order of every view and frame is shuffled.

Missing entries are NaN, NaN, 0. The ground truth (`CrowdSequence`) says which person each detection is.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, GROUP_BODY, TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.sim import detector_noise as dn
from totalcapture.tasks.sim.stick_figure import animate_figure

FIGURE_HEIGHT_M = 1.72
"""Stature of the unscaled stick figure (top of the head), metres."""
_MID_HIP = BODY_25.index("MidHip")
_NECK = BODY_25.index("Neck")
_WRIST = {"hand_left": BODY_25.index("LWrist"), "hand_right": BODY_25.index("RWrist")}
_HANDS = ("hand_left", "hand_right")
_N_KP = len(TOTAL_137)
_BODY = np.flatnonzero(TOTAL_137.group == GROUP_BODY)


@dataclasses.dataclass(frozen=True)
class CrowdSequence:
    """Simulated multi-person detections of a sequence (F frames, V views, K people, D = detection slots)."""

    detections: np.ndarray
    """(frame, view, detection, 137, 3) float64 pixel x, y, confidence; NaN, NaN, 0 = missing (and padding)."""
    person: np.ndarray
    """(frame, view, detection) int64: the true person of each detection; -1 for padding and false detections."""
    false_detection: np.ndarray
    """(frame, view, detection) bool: a ghost skeleton."""
    hand_from: np.ndarray
    """(frame, view, detection, 2) int64: whose hand fills the left / right hand slot (-1: none reported);
    differs from `person` for a mix-up."""
    keypoints_world: np.ndarray
    """(frame, person, 137, 3) float64 ground truth, metres, world; NaN where the person is absent."""
    present: np.ndarray
    """(frame, person) bool: the person is in the scene."""
    views_detected: np.ndarray
    """(frame, person) int64: number of views that report the person."""
    occluded: np.ndarray
    """(frame, view, person) bool: not reported because a nearer person covers them."""
    height_m: np.ndarray
    """(person,) statures, metres."""


def crowd_keypoints(
    config: CrowdConfig,
    rng: np.random.Generator,
    enter_frame: np.ndarray | None = None,
    leave_frame: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth keypoints of `config.people` people walking around each other (module docstring).

    Args:
        config: people, frames, statures, arena, speeds, separation.
        rng: random generator (figure seeds, statures, paths).
        enter_frame, leave_frame: (person,) int, the person is present in frames [enter, leave); None = always.

    Returns:
        keypoints (frame, person, 137, 3) float64 metres (NaN where absent), present (frame, person) bool,
        statures (person,) metres.
    """
    n_p, n_f = config.people, config.frames
    enter = np.zeros(n_p, np.int64) if enter_frame is None else np.asarray(enter_frame, np.int64)
    leave = np.full(n_p, n_f, np.int64) if leave_frame is None else np.asarray(leave_frame, np.int64)
    if enter.shape != (n_p,) or leave.shape != (n_p,):
        raise ValueError(f"enter_frame, leave_frame: expected shape ({n_p},), got {enter.shape}, {leave.shape}")
    present = (np.arange(n_f)[:, None] >= enter[None]) & (np.arange(n_f)[:, None] < leave[None])  # (frame, person)
    heights = rng.permutation(np.linspace(*config.height_m, n_p)) if n_p > 1 else np.array([np.mean(config.height_m)])
    seeds = rng.integers(0, 2**31, n_p)
    centre_xz, heading = crowd_paths(config, rng, present)  # (frame, person, 2), (frame, person)
    out = np.full((n_f, n_p, _N_KP, 3), np.nan)
    for p in range(n_p):
        fig = animate_figure(n_f, config.fps, int(seeds[p]))  # (frame, 137, 3), y down, floor at 0
        fig = fig * (heights[p] / FIGURE_HEIGHT_M)  # about the floor point below the origin
        fig[..., [0, 2]] -= fig[:, _MID_HIP, None][..., [0, 2]]  # the path sets the pelvis position
        # The figure faces -z at zero yaw; turn it to face along its path: R_y(a) (0, 0, -1) = (-sin a, 0, -cos a).
        a = heading[:, p]
        c, s = np.cos(a), np.sin(a)
        x, z = fig[..., 0].copy(), fig[..., 2].copy()
        fig[..., 0] = c[:, None] * x + s[:, None] * z + centre_xz[:, p, None, 0]
        fig[..., 2] = -s[:, None] * x + c[:, None] * z + centre_xz[:, p, None, 1]
        out[:, p] = np.where(present[:, p, None, None], fig, np.nan)
    return out, present, heights


def crowd_paths(config: CrowdConfig, rng: np.random.Generator, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis positions (frame, person, 2) (world x, z) and headings (frame, person) radians.

    Each person orbits the dome axis, direction and speed random, with a radius that swings between 0.25 and 1
    times the arena radius (so paths cross); redrawn (up to 200 times) until the people present at the same time
    stay `min_separation_m` apart (else the draw with the largest separation is kept).
    """
    n_f, n_p = present.shape
    t = np.arange(n_f + 1) / config.fps  # one extra frame for the headings
    r_max = config.arena_radius_m
    best, best_sep = None, -np.inf
    for _ in range(200):
        speed = rng.uniform(*config.speed_m_s, n_p) * rng.choice([-1.0, 1.0], n_p)
        r0 = rng.uniform(0.35, 0.9, n_p) * r_max
        amp = np.minimum(r0 - 0.25 * r_max, r_max - r0) * rng.uniform(0.5, 1.0, n_p)
        period = rng.uniform(2.0, 5.0, n_p)
        phase = rng.uniform(0, 2 * np.pi, n_p)
        radius = r0 + amp * np.sin(2 * np.pi * t[:, None] / period + phase)  # (frame + 1, person)
        theta0 = rng.uniform(0, 2 * np.pi, n_p)
        # angular speed = speed / radius, integrated over the frames
        dtheta = speed[None] / radius / config.fps
        theta = theta0 + np.concatenate([np.zeros((1, n_p)), np.cumsum(dtheta[:-1], axis=0)])
        xz = radius[..., None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)  # (frame + 1, person, 2)
        d = np.linalg.norm(xz[:n_f, :, None] - xz[:n_f, None, :], axis=-1)  # (frame, person, person)
        both = present[:, :, None] & present[:, None, :] & ~np.eye(n_p, dtype=bool)[None]
        sep = float(np.min(d[both])) if both.any() else np.inf
        if sep > best_sep:
            best, best_sep = xz, sep
        if sep >= config.min_separation_m:
            break
    vel = np.diff(best, axis=0)  # (frame, person, 2)
    heading = np.arctan2(-vel[..., 0], -vel[..., 1])
    return best[:n_f], heading


def simulate_crowd(
    cameras: CameraArrays,
    config: CrowdConfig,
    rng: np.random.Generator,
    enter_frame: np.ndarray | None = None,
    leave_frame: np.ndarray | None = None,
    keypoints_world: np.ndarray | None = None,
) -> CrowdSequence:
    """Multi-person detections of a sequence in every view (module docstring).

    Args:
        cameras: the views, with their image sizes.
        config: people, motion and detector parameters.
        rng: random generator (consumed in a fixed order: same state, same sequence).
        enter_frame, leave_frame: (person,) frames in which each person enters / leaves (see `crowd_keypoints`).
        keypoints_world: (frame, person, 137, 3) ground truth to use instead of `crowd_keypoints` (NaN = absent);
            then `config.people` and `config.frames` must match its shape.
    """
    if not isinstance(cameras, CameraArrays):
        raise TypeError(f"cameras: expected CameraArrays, got {type(cameras).__name__}")
    if keypoints_world is None:
        gt, present, heights = crowd_keypoints(config, rng, enter_frame, leave_frame)
    else:
        gt = np.asarray(keypoints_world, dtype=np.float64)
        if gt.shape != (config.frames, config.people, _N_KP, 3):
            raise ValueError(
                f"keypoints_world: expected shape (frames, people, 137, 3) = "
                f"({config.frames}, {config.people}, {_N_KP}, 3), got {gt.shape}"
            )
        present = np.any(np.isfinite(gt[..., 0]), axis=-1)
        heights = np.full(config.people, np.nan)
    n_f, n_p = present.shape
    n_v = cameras.n_views
    size = cameras.image_sizes().astype(np.float64)  # (view, 2)
    px = size[:, 0] / config.reference_width_px  # (view,) pixels per reference pixel

    # --- projection: (frame, view, person, keypoint)
    proj = project_points(np.nan_to_num(gt, nan=0.0), cameras.K, cameras.dist, cameras.R, cameras.t)
    uv = np.moveaxis(proj.uv, 0, 1)  # (frame, view, person, keypoint, 2)
    depth = np.moveaxis(proj.depth, 0, 1)
    exists = present[:, None, :, None] & (depth > 0) & np.all(np.isfinite(uv), axis=-1)
    w_, h_ = size[None, :, None, None, 0], size[None, :, None, None, 1]
    inside = exists & (uv[..., 0] >= 0) & (uv[..., 0] <= w_ - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h_ - 1)

    # --- occlusion by nearer people: body boxes and their overlap
    occl_person, in_nearer_box = _box_occlusion(uv, depth, inside, config.occluded_fraction)
    drop_u = rng.random(inside.shape)
    occl_kp = in_nearer_box & inside
    reported = inside & ~(occl_kp & (drop_u < config.occluded_keypoint_drop))

    # --- detector-like errors per person (time-correlated series), as `tasks.sim.detections`
    det = np.full((n_f, n_v, n_p, _N_KP, 3), np.nan)
    det[..., 2] = 0.0
    group = TOTAL_137.group
    scale_t = (dn.group_t_params()[:, 0] * dn.SCALE_CALIBRATION)[group]  # (keypoint,) px at 1920 px, ref. depth
    with np.errstate(all="ignore"):
        motion_ref = np.linalg.norm(np.diff(uv, axis=0, prepend=uv[:1]), axis=-1) / px[None, :, None, None]
        near = np.where(depth > 0, dn.REFERENCE_DEPTH_M / depth, 1.0)
    motion_ref = np.where(np.isfinite(motion_ref), motion_ref, 0.0)
    back = _back_views(gt, cameras.centres_world)  # (frame, view, person)
    n_idx = np.arange(_N_KP)
    for p in range(n_p):
        series = dn.draw_series(rng, back[:, :, p])
        difficulty = (1.0 + 1.0 * occl_kp[:, :, p]) * (1.0 + 0.25 * np.minimum(motion_ref[:, :, p] / 20.0, 2.0))
        sigma = scale_t[None, None] * px[None, :, None] * near[:, :, p] * config.noise_scale * difficulty
        err = series.gauss * (series.mix * sigma)[..., None]  # (frame, view, keypoint, 2)
        conf = dn.CONF_BASE[group][None, None] * np.exp(-0.35 * (difficulty - 1.0)) * series.conf_jitter
        # whole-limb left/right swaps: one side's keypoints reported at the other side's positions
        src = np.broadcast_to(n_idx, (n_f, n_v, _N_KP)).copy()
        for s_i, pairs in enumerate(dn.SWAP_INDEX):
            on = series.swaps[..., s_i] & config.limb_swaps  # (frame, view)
            src[..., pairs[:, 0]] = np.where(on[..., None], pairs[None, None, :, 1], src[..., pairs[:, 0]])
            src[..., pairs[:, 1]] = np.where(on[..., None], pairs[None, None, :, 0], src[..., pairs[:, 1]])
        uv_src = np.take_along_axis(uv[:, :, p], src[..., None], axis=2)
        ok = np.take_along_axis(reported[:, :, p], src, axis=2)
        # hands and the face missed as a whole when small in the image
        for part, col, size50 in (
            ("hand_left", 0, dn.HAND_SIZE50_PX),
            ("hand_right", 0, dn.HAND_SIZE50_PX),
            ("face70", 1, dn.FACE_SIZE50_PX),
        ):
            sl = TOTAL_137.slices[part]
            pts = np.where(inside[:, :, p, sl, None], uv[:, :, p, sl], np.nan)
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: the part is outside the image
                extent = np.linalg.norm(np.nanmax(pts, axis=2) - np.nanmin(pts, axis=2), axis=-1) / px[None]
                blur = np.nanmean(motion_ref[:, :, p, sl], axis=2)
            p_found = dn.part_found_probability(extent, blur, size50)
            u = series.miss_u[..., col] if part != "hand_right" else (series.miss_u[..., col] * 7.31) % 1.0
            ok[..., sl] &= (u < p_found)[..., None]
        pos = uv_src + err
        ok &= np.all(np.isfinite(pos), axis=-1)
        ok &= (
            (pos[..., 0] >= 0) & (pos[..., 0] <= w_[..., 0] - 1) & (pos[..., 1] >= 0) & (pos[..., 1] <= h_[..., 0] - 1)
        )
        det[:, :, p, :, :2] = np.where(ok[..., None], pos, np.nan)
        det[:, :, p, :, 2] = np.where(ok, np.clip(conf, 0.01, 1.0), 0.0)

    n_body = np.sum(det[:, :, :, _BODY, 2] > 0, axis=-1)  # (frame, view, person)
    shown = (n_body >= config.min_body_keypoints) & ~occl_person & present[:, None, :]
    det[~shown] = (np.nan, np.nan, 0.0)
    hand_from = np.where(shown[..., None], np.arange(n_p)[None, None, :, None], -1).repeat(2, axis=-1)
    for h, part in enumerate(_HANDS):
        has = np.any(det[:, :, :, TOTAL_137.slices[part], 2] > 0, axis=-1)
        hand_from[..., h] = np.where(has, hand_from[..., h], -1)

    det, hand_from = _mix_up_hands(det, uv, hand_from, px, config, rng)
    det, person, false_det, hand_from = _add_false_detections(det, hand_from, size, config, rng)
    # shuffle the person order of every view and frame
    order = np.argsort(rng.random(person.shape), axis=-1)  # (frame, view, detection)
    det = np.take_along_axis(det, order[..., None, None], axis=2)
    person = np.take_along_axis(person, order, axis=2)
    false_det = np.take_along_axis(false_det, order, axis=2)
    hand_from = np.take_along_axis(hand_from, order[..., None], axis=2)
    return CrowdSequence(
        detections=det,
        person=person,
        false_detection=false_det,
        hand_from=hand_from,
        keypoints_world=gt,
        present=present,
        views_detected=shown.sum(axis=1),
        occluded=occl_person & present[:, None, :],
        height_m=heights,
    )


def _box_occlusion(
    uv: np.ndarray, depth: np.ndarray, inside: np.ndarray, occluded_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which people are hidden by a nearer person, by body-box overlap.

    Args:
        uv: (frame, view, person, keypoint, 2) pixels; depth: (frame, view, person, keypoint) metres;
        inside: (frame, view, person, keypoint) bool, projects inside the image.

    Returns:
        hidden (frame, view, person) bool: a nearer person's box covers >= `occluded_fraction` of the box;
        in_nearer_box (frame, view, person, keypoint) bool: the keypoint lies in a nearer person's box.
    """
    body_in = inside[..., _BODY]
    pts = np.where(body_in[..., None], uv[..., _BODY, :], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # people with no keypoint in the image
        lo = np.nanmin(pts, axis=3)  # (frame, view, person, 2)
        hi = np.nanmax(pts, axis=3)
        d_person = np.nanmedian(np.where(body_in, depth[..., _BODY], np.nan), axis=3)  # (frame, view, person)
    pad = 0.1 * (hi - lo)  # the skeleton's box is a little smaller than the body's silhouette
    lo, hi = lo - pad, hi + pad
    ov = np.clip(
        np.minimum(hi[:, :, :, None], hi[:, :, None, :]) - np.maximum(lo[:, :, :, None], lo[:, :, None, :]), 0, None
    )
    inter = ov[..., 0] * ov[..., 1]  # (frame, view, a, b)
    area = np.prod(hi - lo, axis=-1)  # (frame, view, a)
    nearer = d_person[:, :, None, :] < d_person[:, :, :, None] - 0.1  # b nearer than a by > 10 cm
    with np.errstate(all="ignore"):
        frac = np.where(nearer, inter / area[..., None], 0.0)
    hidden = np.nan_to_num(np.max(frac, axis=3), nan=0.0) >= occluded_fraction
    kp = uv[:, :, :, None]  # (frame, view, a, 1, keypoint, 2)
    in_box = np.all((kp >= lo[:, :, None, :, None]) & (kp <= hi[:, :, None, :, None]), axis=-1)  # (f, v, a, b, k)
    in_nearer = np.any(in_box & nearer[..., None], axis=3)
    return hidden, in_nearer


def _back_views(gt: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(frame, view, person) bool: the camera sees the person's back (facing from the shoulders, y down)."""
    r = gt[:, :, BODY_25.index("RShoulder")]
    le = gt[:, :, BODY_25.index("LShoulder")]
    across = le - r  # towards the subject's left
    down = np.array([0.0, 1.0, 0.0])
    forward = np.cross(across, down)  # left x down = forward for a right-handed frame
    to_cam = centres[None, :, None, :] - gt[:, None, :, _NECK]  # (frame, view, person, 3)
    return np.nan_to_num(np.einsum("fvpd,fpd->fvp", to_cam, forward), nan=1.0) < 0


def _mix_up_hands(
    det: np.ndarray, uv: np.ndarray, hand_from: np.ndarray, px: np.ndarray, config: CrowdConfig, rng
) -> tuple[np.ndarray, np.ndarray]:
    """Report some hands with the keypoints of another person's hand near their wrist in the image.

    `det`: (frame, view, person, 137, 3); `uv`: exact projections (frame, view, person, 137, 2); `hand_from`:
    (frame, view, person, 2). Candidates: the other person's reported hand whose true wrist is within
    `mixup_radius_px` of this person's true body wrist; the nearest is taken with `mixup_probability`.
    """
    n_f, n_v, n_p = det.shape[:3]
    u = rng.random((n_f, n_v, n_p, 2))
    if n_p < 2 or config.mixup_probability == 0:
        return det, hand_from
    wrists = np.stack([uv[:, :, :, _WRIST[h]] for h in _HANDS], axis=3)  # (frame, view, person, 2 sides, 2)
    hand_wrists = np.stack([uv[:, :, :, TOTAL_137.slices[h].start] for h in _HANDS], axis=3)
    # distance of person a's body wrist (side s) to person b's hand wrist (side t): (f, v, a, s, b, t)
    d = np.linalg.norm(wrists[:, :, :, :, None, None] - hand_wrists[:, :, None, None], axis=-1)
    has_hand = hand_from >= 0  # (f, v, b, t): b's own hand reported
    ok = has_hand[:, :, None, None] & ~np.eye(n_p, dtype=bool)[None, None, :, None, :, None]
    ok &= hand_from[:, :, None, None] == np.arange(n_p)[None, None, None, None, :, None]  # b's own hand, not a mix
    d = np.where(ok & np.isfinite(d), d, np.inf).reshape(n_f, n_v, n_p, 2, n_p * 2)
    best = np.argmin(d, axis=-1)
    d_best = np.take_along_axis(d, best[..., None], axis=-1)[..., 0]
    mix = (d_best <= config.mixup_radius_px * px[None, :, None, None]) & (u < config.mixup_probability)
    mix &= np.any(det[..., _BODY, 2] > 0, axis=-1)[..., None]  # the receiving person is reported
    out = det.copy()
    out_from = hand_from.copy()
    f, v, a, s = np.nonzero(mix)
    b, t = np.divmod(best[f, v, a, s], 2)
    starts = np.array([TOTAL_137.slices[h].start for h in _HANDS])
    rows = starts[s][:, None] + np.arange(21)[None]  # (n, 21) keypoints of the receiving hand
    src_rows = starts[t][:, None] + np.arange(21)[None]
    out[f[:, None], v[:, None], a[:, None], rows] = det[f[:, None], v[:, None], b[:, None], src_rows]
    out_from[f, v, a, s] = b
    return out, out_from


def _add_false_detections(
    det: np.ndarray, hand_from: np.ndarray, size: np.ndarray, config: CrowdConfig, rng
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Append `max_false_per_view` slots of ghost skeletons (Poisson count per view and frame).

    A ghost is a reported person of the same view moved to a random place in the image, scaled by 0.6-1.2,
    with confidences x 0.4-0.9 and its hands and face dropped half of the time. Returns detections, true person,
    false flag and hand sources over the person + ghost slots.
    """
    n_f, n_v, n_p = det.shape[:3]
    n_g = config.max_false_per_view
    count = np.minimum(rng.poisson(config.false_per_view, (n_f, n_v)), n_g)
    src = rng.integers(0, n_p, (n_f, n_v, max(n_g, 1)))[..., :n_g]
    scale = rng.uniform(0.6, 1.2, (n_f, n_v, n_g))
    target = rng.uniform(0.15, 0.85, (n_f, n_v, n_g, 2)) * size[None, :, None]
    conf_scale = rng.uniform(0.4, 0.9, (n_f, n_v, n_g))
    drop_parts = rng.random((n_f, n_v, n_g, 3)) < 0.5
    ghosts = np.take_along_axis(det, src[..., None, None], axis=2).copy()  # (frame, view, ghost, 137, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmean(ghosts[..., _BODY, :2], axis=3)  # (frame, view, ghost, 2)
    ghosts[..., :2] = (ghosts[..., :2] - centre[..., None, :]) * scale[..., None, None] + target[..., None, :]
    ghosts[..., 2] *= conf_scale[..., None]
    for i, part in enumerate(("hand_left", "hand_right", "face70")):
        sl = TOTAL_137.slices[part]
        ghosts[..., sl, :] = np.where(drop_parts[..., i, None, None], (np.nan, np.nan, 0.0), ghosts[..., sl, :])
    w_, h_ = size[None, :, None, None, 0], size[None, :, None, None, 1]
    gx, gy = ghosts[..., 0], ghosts[..., 1]
    off = ~((gx >= 0) & (gx <= w_ - 1) & (gy >= 0) & (gy <= h_ - 1))
    ghosts[off] = (np.nan, np.nan, 0.0)
    used = np.arange(n_g)[None, None] < count[..., None]  # (frame, view, ghost)
    used &= np.sum(ghosts[..., _BODY, 2] > 0, axis=-1) >= config.min_body_keypoints
    ghosts[~used] = (np.nan, np.nan, 0.0)
    person = np.where(np.any(det[..., 2] > 0, axis=-1), np.arange(n_p)[None, None], -1)
    out = np.concatenate([det, ghosts], axis=2)
    person = np.concatenate([person, np.full((n_f, n_v, n_g), -1)], axis=2)
    false_det = np.concatenate([np.zeros((n_f, n_v, n_p), bool), used], axis=2)
    hand_from = np.concatenate([hand_from, np.full((n_f, n_v, n_g, 2), -1)], axis=2)
    return out, person, false_det, hand_from


__all__ = ["FIGURE_HEIGHT_M", "CrowdSequence", "crowd_keypoints", "crowd_paths", "simulate_crowd"]
