"""Known-answer scenes for the calibration: a rig of cameras, a person walking through it, detector-like 2D
keypoints; and views of a calibration board. Used by the tests and `benchmarks/bench_calib.py`.

The person is the simulator's procedural figure (`tasks.sim.stick_figure`), carried along a loop through the
volume; the cameras are the simulator's dome (`tasks.sim.render.dome_cameras`). World frame: Panoptic, metres,
y down, the floor at y = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.calib.sync import shift_detections
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat
from totalcapture.tasks.sim.render import dome_cameras
from totalcapture.tasks.sim.stick_figure import animate_figure, noisy_detections

EYE_HEIGHT_M = 1.66
"""Eye height of the procedural figure standing (its rest pose), metres."""


@dataclass(frozen=True)
class PeopleScene:
    cameras: CameraArrays
    keypoints: np.ndarray
    """(frame, 137, 3) true keypoints, metres, world (y down)."""
    detections: np.ndarray
    """(frame, view, 137, 3) noisy detections: pixel x, y, confidence (NaN, NaN, 0 missing)."""


def walking_figure(n_frames: int, fps: float = 30.0, path_radius_m: float = 0.9, seed: int = 0) -> np.ndarray:
    """(frame, 137, 3) the gesturing figure carried around an ellipse of `path_radius_m` (one loop), turning to
    face where it walks; metres, y down, floor y = 0."""
    kp = animate_figure(n_frames, fps=fps, seed=seed)
    # walking speed varies (people speed up, slow down, pause): one loop at an irregular pace
    rng = np.random.default_rng(seed + 101)
    tt = np.arange(n_frames) / fps
    pace = (
        1.0
        + 0.7 * np.sin(2 * np.pi * 0.23 * tt + rng.uniform(0, 6.3))
        + 0.5 * np.sin(2 * np.pi * 0.61 * tt + rng.uniform(0, 6.3))
    )
    pace = np.clip(pace, 0.05, None)
    a = 2 * np.pi * np.concatenate([[0.0], np.cumsum(pace[:-1])]) / max(pace.sum(), 1e-9) + seed
    centre = np.stack([path_radius_m * np.cos(a), np.zeros(n_frames), 0.7 * path_radius_m * np.sin(a)], axis=1)
    yaw = -a
    c, s = np.cos(yaw), np.sin(yaw)
    Ry = np.zeros((n_frames, 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = c, s, 1.0, -s, c
    mid = kp[:, :25].mean(axis=1, keepdims=True) * np.array([1.0, 0.0, 1.0])
    return np.einsum("fij,fkj->fki", Ry, kp - mid) + centre[:, None]


def detector_like_detections(keypoints: np.ndarray, cameras: CameraArrays, rng: np.random.Generator) -> np.ndarray:
    """Detections with the built-in detector's error model (`tasks.sim.detector_noise`: heavy-tailed Student-t
    errors matched to MediaPipe on renders, shared by a limb and correlated over frames, left/right limb swaps,
    scaled with the distance), no occlusion. keypoints (frame, 137, 3) -> (frame, view, 137, 3)."""
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.sim import detector_noise as dn

    n_f, n_v = keypoints.shape[0], cameras.n_views
    series = dn.draw_series(rng, np.zeros((n_f, n_v), bool))
    proj = project_points(keypoints, cameras.K, cameras.dist, cameras.R, cameras.t)
    uv, depth = np.moveaxis(proj.uv, 0, 1), np.moveaxis(proj.depth, 0, 1)  # (frame, view, 137, ...)
    width = cameras.image_sizes()[:, 0].astype(np.float64)
    scale = (dn.group_t_params()[:, 0] * dn.SCALE_CALIBRATION)[TOTAL_137.group]
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = scale[None, None] * (width / 1920.0)[None, :, None] * (dn.REFERENCE_DEPTH_M / depth)
    src = np.broadcast_to(np.arange(len(TOTAL_137)), uv.shape[:3]).copy()
    for p, pairs in enumerate(dn.SWAP_INDEX):
        on = series.swaps[:, :, p]
        for a, b in pairs:
            src[on, a], src[on, b] = b, a
    pos = np.take_along_axis(uv, src[..., None], axis=2) + series.gauss * (series.mix * sigma)[..., None]
    det = np.concatenate([pos, (dn.CONF_BASE[TOTAL_137.group] * series.conf_jitter)[..., None]], axis=-1)
    w, h = cameras.image_sizes().T
    inside = (
        (det[..., 0] >= 0) & (det[..., 0] < w[None, :, None]) & (det[..., 1] >= 0) & (det[..., 1] < h[None, :, None])
    )
    det[~(inside & np.isfinite(det[..., 0]))] = (np.nan, np.nan, 0.0)
    return det


def people_scene(
    n_views: int = 4,
    n_frames: int = 100,
    width: int = 1920,
    height: int = 1080,
    sigma_px: float = 2.0,
    outlier_rate: float = 0.03,
    radius_m: tuple[float, float] = (3.6, 4.2),
    path_radius_m: float = 0.9,
    seed: int = 0,
    detector_like: bool = False,
) -> PeopleScene:
    """A rig of `n_views` dome cameras and a person walking a loop, with Gaussian detector noise (`sigma_px` at
    1920 px width), gross outliers (`outlier_rate`, offsets of ~8 % of the width) and confidences; or, with
    `detector_like`, the built-in detector's error model (`detector_like_detections`)."""
    rng = np.random.default_rng(seed)
    cams, _ = dome_cameras(n_views, 0, width, height, rng, radius_m=radius_m)
    kp = walking_figure(n_frames, path_radius_m=path_radius_m, seed=seed)
    if detector_like:
        return PeopleScene(cams, kp, detector_like_detections(kp, cams, rng))
    uv = project_points(kp, cams.K, cams.dist, cams.R, cams.t).uv  # (view, frame, 137, 2)
    det = np.stack(
        [
            noisy_detections(uv[:, f], width, height, rng, sigma_px * width / 1920.0, outlier_rate)
            for f in range(n_frames)
        ]
    )
    return PeopleScene(cams, kp, det)


def desynchronize(detections: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Detections as unsynchronized cameras record them: camera c's frame f shows the moment f + offsets[c]
    (frames beyond the recording are missing)."""
    return shift_detections(detections, offsets)


# ------------------------------------------------------------------------------------------------ boards
def checkerboard_image(cols: int, rows: int, square_px: int = 60, margin_px: int = 60) -> np.ndarray:
    """A flat checkerboard of (cols, rows) inner corners, uint8 grey, white margin; the first inner corner at
    (margin + square, margin + square) pixels."""
    nx, ny = cols + 1, rows + 1
    h, w = ny * square_px + 2 * margin_px, nx * square_px + 2 * margin_px
    img = np.full((h, w), 255, np.uint8)
    yy, xx = np.mgrid[0:ny, 0:nx]
    for i, j in zip(yy[(yy + xx) % 2 == 0], xx[(yy + xx) % 2 == 0]):
        y0, x0 = margin_px + i * square_px, margin_px + j * square_px
        img[y0 : y0 + square_px, x0 : x0 + square_px] = 0
    return img


def board_pose(
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (0.9, 2.0),
    tilt_deg: float = 40.0,
    board_centre_m: tuple[float, float] = (0.0, 0.0),
):
    """A random board pose in front of a camera: (R, t) board -> camera with the board point `board_centre_m`
    (board metres, z = 0) near the optical axis, tilted up to `tilt_deg`."""
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    R = rotvec_to_rotmat(ax * np.radians(rng.uniform(5, tilt_deg)))
    d = rng.uniform(*distance_m)
    centre = np.array([rng.uniform(-0.2, 0.2) * d, rng.uniform(-0.12, 0.12) * d, d])
    t = centre - R @ np.array([board_centre_m[0], board_centre_m[1], 0.0])
    return R, t


def render_board_view(
    board: np.ndarray,
    board_px_to_m: float,
    board_origin_px: tuple[float, float],
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    noise: float = 3.0,
    blur_px: float = 0.0,
    box: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Image (uint8 grey, size = (width, height)) of a flat board texture seen by a distorted camera.

    Each image pixel is undistorted, cast onto the board plane (z = 0 in board metres, x right, y down, the
    origin at `board_origin_px` of the texture) and the texture sampled there (bilinear); off-board pixels get a
    mid-grey background. Sensor noise (`noise` grey levels) and an optional Gaussian blur are added. `box`
    (x0, y0, x1, y1): only those pixels are cast (the rest is background; faster for a board small in the image).
    """
    import cv2
    from totalcapture.tasks.geometry.camera import undistort_pixels

    if box is not None:
        x0, y0, x1, y1 = (int(b) for b in box)
        full = np.full((size[1], size[0]), 128.0)
        if x1 > x0 and y1 > y0:
            c = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1]]) @ K  # the box's own pixel frame
            full[y0:y1, x0:x1] = render_board_view(
                board, board_px_to_m, board_origin_px, c, dist, R, t, (x1 - x0, y1 - y0), rng, 0.0, 0.0
            )
        if blur_px > 0:
            full = cv2.GaussianBlur(full, (0, 0), blur_px)
        full += rng.normal(scale=noise, size=full.shape)
        return np.clip(full, 0, 255).astype(np.uint8)
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xn = undistort_pixels(np.stack([u, v], -1)[None], K[None], dist[None])[0]  # (h, w, 2)
    rays = np.concatenate([xn, np.ones((h, w, 1))], axis=-1) @ R  # board frame directions (R^T d)
    origin = -R.T @ t  # camera centre in the board frame
    s = -origin[2] / rays[..., 2]
    pts = origin + s[..., None] * rays  # (h, w, 3), z = 0
    map_x = (pts[..., 0] / board_px_to_m + board_origin_px[0]).astype(np.float32)
    map_y = (pts[..., 1] / board_px_to_m + board_origin_px[1]).astype(np.float32)
    bad = ~(s > 0)
    map_x[bad] = -1e4
    map_y[bad] = -1e4
    img = cv2.remap(board, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    img = img.astype(np.float64)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img += rng.normal(scale=noise, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class BoardRigScene:
    """A board moved through a rig: its pose at each moment and what each camera sees of it."""

    cameras: CameraArrays
    Q: np.ndarray
    """(moment, 3, 3) board-to-world rotations (board x along a row of corners, y down the columns, z away from
    the cameras that see its face)."""
    d: np.ndarray
    """(moment, 3) board-to-world translations (the board's origin: its first inner corner), metres."""
    corners_uv: np.ndarray
    """(view, moment, corner, 2) true corner pixels (NaN where the camera does not see the whole board)."""
    visible: np.ndarray
    """(view, moment) bool: the whole board is in the image, its face towards the camera."""
    images: list
    """[view][moment] grey uint8 image of the board (None where not visible or not rendered)."""
    object_points: np.ndarray
    """(corner, 3) the corners in the board frame, metres (`tasks.calib.board.board_object_points`)."""


def board_rig_scene(
    cameras: CameraArrays,
    n_moments: int,
    corners: tuple[int, int] = (4, 7),
    square_m: float = 0.1,
    seed: int = 0,
    centre: tuple[float, float, float] = (0.0, -0.95, 0.0),
    spread_m: tuple[float, float, float] = (0.6, 0.4, 0.6),
    render: bool = True,
    margin_px: float = 8.0,
    max_view_deg: float = 65.0,
    blur_px: float = 0.6,
    kind: str = "checkerboard",
) -> BoardRigScene:
    """A checkerboard of `corners` inner corners (`square_m` squares; `kind` 'charuco': a ChArUco board of
    `corners` squares, markers 0.75 x the square, its origin at the outer corner) held at `n_moments` poses in the volume,
    each turned to face a random camera pair (so most moments are seen by 2-3 cameras, few by all), rendered
    through the true cameras (`render_board_view`, only around the board) where the whole board is in view
    with its face towards the camera at most `max_view_deg` off its normal."""
    from totalcapture.schemas.calibration import BoardConfig
    from totalcapture.tasks.calib.board import board_object_points

    rng = np.random.default_rng(seed)
    n_view = cameras.n_views
    C = -np.einsum("vba,vb->va", cameras.R, cameras.t)  # (view, 3) centres
    cfg = BoardConfig(kind=kind, corners=tuple(corners), square_mm=1000.0 * square_m)
    if kind == "charuco":  # corners = squares; the origin at the board's outer corner
        from totalcapture.tasks.calib.board import _charuco

        P = np.asarray(_charuco(cfg).getChessboardCorners(), np.float64)
    else:
        P = board_object_points(cfg).astype(np.float64)  # (corner, 3)
    mid = P.mean(axis=0)
    Q = np.zeros((n_moments, 3, 3))
    d = np.zeros((n_moments, 3))
    for m in range(n_moments):
        pos = np.asarray(centre) + rng.uniform(-1, 1, 3) * np.asarray(spread_m)
        a = rng.integers(n_view)
        near = np.argsort(np.linalg.norm(C - C[a], axis=1))[1]
        target = (C[a] + C[near]) / 2 + rng.normal(scale=0.3, size=3)
        z = pos - target
        z /= np.linalg.norm(z)
        x = np.cross(rng.normal(size=3), z)
        x /= np.linalg.norm(x)
        Q[m] = np.stack([x, np.cross(z, x), z], axis=1)  # columns: the board's axes in the world
        d[m] = pos - Q[m] @ mid
    Xw = np.einsum("mij,cj->mci", Q, P) + d[:, None]  # (moment, corner, 3)
    uv = project_points(Xw, cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (view, moment, corner, 2)
    w, h = cameras.image_sizes().T.astype(np.float64)
    inside = np.all(
        (uv[..., 0] >= margin_px)
        & (uv[..., 0] <= w[:, None, None] - 1 - margin_px)
        & (uv[..., 1] >= margin_px)
        & (uv[..., 1] <= h[:, None, None] - 1 - margin_px),
        axis=2,
    )
    to_cam = C[:, None] - (d + np.einsum("mij,j->mi", Q, mid))[None]  # (view, moment, 3)
    cos = -np.einsum("vmi,mi->vm", to_cam, Q[:, :, 2]) / np.linalg.norm(to_cam, axis=-1)
    visible = inside & (cos > np.cos(np.radians(max_view_deg)))
    uv = np.where(visible[..., None, None], uv, np.nan)
    images: list = [[None] * n_moments for _ in range(n_view)]
    if render:
        sq_px = 40
        if kind == "charuco":
            from totalcapture.tasks.calib.board import charuco_board_image

            tex = charuco_board_image(cfg, square_px=sq_px, margin_px=sq_px)
            origin = (sq_px - 0.5, sq_px - 0.5)  # texture pixel of the board's outer corner
        else:
            tex = checkerboard_image(corners[0], corners[1], square_px=sq_px, margin_px=sq_px)
            origin = (2 * sq_px - 0.5, 2 * sq_px - 0.5)  # texture pixel of the first inner corner
        for v, m in zip(*np.nonzero(visible)):
            R_bc = cameras.R[v] @ Q[m]
            t_bc = cameras.R[v] @ d[m] + cameras.t[v]
            pitch = np.linalg.norm(uv[v, m, 1] - uv[v, m, 0])
            lo = np.floor(uv[v, m].min(axis=0) - 3 * pitch).astype(int)  # the board with its white margin
            hi = np.ceil(uv[v, m].max(axis=0) + 3 * pitch).astype(int)
            box = (max(lo[0], 0), max(lo[1], 0), min(hi[0], int(w[v])), min(hi[1], int(h[v])))
            images[v][m] = render_board_view(
                tex,
                square_m / sq_px,
                origin,
                cameras.K[v],
                cameras.dist[v],
                R_bc,
                t_bc,
                (int(w[v]), int(h[v])),
                rng,
                blur_px=blur_px,
                box=box,
            )
    return BoardRigScene(cameras, Q, d, uv, visible, images, P)


__all__ = [
    "BoardRigScene",
    "EYE_HEIGHT_M",
    "PeopleScene",
    "board_pose",
    "board_rig_scene",
    "checkerboard_image",
    "desynchronize",
    "detector_like_detections",
    "people_scene",
    "render_board_view",
    "walking_figure",
]
