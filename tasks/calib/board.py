"""Intrinsics from views of a calibration board: checkerboard or ChArUco corners found in grey images (arrays),
refined to sub-pixel, blurred and partial views rejected, then OpenCV's pinhole calibration with k1 k2 p1 p2 [k3].

- Checkerboard: cv2.findChessboardCornersSB on an image reduced to at most 1280 px, in both corner orders
  ((cols, rows) then (rows, cols)), the corners refined with cv2.cornerSubPix at full resolution; a view is
  rejected when its corners' edges are blurred (cv2.estimateChessboardSharpness: mean edge width above
  `max_edge_px`) or the board touches the image border. When the board is not found in any view, the same
  detector is run allowing a larger board (cv2.CALIB_CB_LARGER) to say which sizes the images do show.
- Oriented (for camera poses, `orient_checkerboard`): the corners in the one order every camera agrees on.
- ChArUco: cv2.aruco.CharucoDetector; a view keeps its corners when at least half the board's are found and
  they are not all on one line.
- Calibration: the `max_views` views that spread the corners most over the image (greedy coverage of an 8 x 8
  grid), cv2.calibrateCamera, then views with an RMS error above 3 x the median dropped and the calibration
  redone once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from totalcapture.schemas.calibration import BoardConfig

DETECT_MAX_SIDE = 1280
"""Images are searched for the board at most this large (longer side), then refined at full size."""
MAX_EDGE_PX = 4.0
"""A checkerboard view whose mean corner edge width (cv2.estimateChessboardSharpness) exceeds this is blurred."""
BORDER_PX = 4
"""Corners closer than this to the image border make a view partial (rejected)."""


class BoardError(ValueError):
    """Board views that cannot calibrate a camera; the message names the camera and what was found."""


@dataclass(frozen=True)
class BoardView:
    """The board in one image."""

    image_points: np.ndarray
    """(n, 2) float32 corner pixels."""
    object_points: np.ndarray
    """(n, 3) float32 the same corners on the board, metres (z = 0)."""


@dataclass(frozen=True)
class Detection:
    view: BoardView | None
    reason: str = ""
    """Why no view: 'not found', 'blurred (edge 6.1 px)', 'partial (touches the border)', ..."""


@dataclass(frozen=True)
class Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    """(5,) k1 k2 p1 p2 k3."""
    size: tuple[int, int]
    rms_px: float
    view_rms_px: np.ndarray
    """(used,) RMS reprojection error of each view used, pixels."""
    used: list[int]
    """Indices (into the views given) of the views calibrated from."""
    corners: np.ndarray
    """(n, 2) every corner of the views used, pixels (for the coverage picture)."""
    dropped: list[int] = field(default_factory=list)
    """Views dropped as outliers after the first calibration."""
    median_px: float = float("nan")
    """Median reprojection error over the corners used, pixels."""


def board_object_points(config: BoardConfig, cols: int | None = None, rows: int | None = None) -> np.ndarray:
    """(cols x rows, 3) float32 inner-corner positions of a checkerboard, metres, row-major as OpenCV returns."""
    cols = config.corners[0] if cols is None else cols
    rows = config.corners[1] if rows is None else rows
    s = config.square_mm / 1000.0
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32) * s
    return np.concatenate([g, np.zeros((len(g), 1), np.float32)], axis=1)


def _reduced(gray: np.ndarray) -> tuple[np.ndarray, float]:
    import cv2

    h, w = gray.shape[:2]
    f = min(1.0, DETECT_MAX_SIDE / max(h, w))
    if f == 1.0:
        return gray, 1.0
    return cv2.resize(gray, (round(w * f), round(h * f)), interpolation=cv2.INTER_AREA), f


def _as_gray(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def detect_checkerboard(image: np.ndarray, config: BoardConfig, oriented: bool = False) -> Detection:
    """The checkerboard's inner corners in one image (grey or RGB uint8); with `oriented`, in the order every view
    agrees on (`orient_checkerboard`: for camera poses from the board)."""
    import cv2

    gray = _as_gray(image)
    small, f = _reduced(gray)
    cols, rows = config.corners
    found, corners, size = False, None, None
    for size in ((cols, rows), (rows, cols)):
        found, corners = cv2.findChessboardCornersSB(small, size, cv2.CALIB_CB_NORMALIZE_IMAGE)
        if found:
            break
    if not found:
        return Detection(None, "not found")
    corners = (corners.reshape(-1, 2) + 0.5) / f - 0.5  # pixel centres at integers
    pitch = np.median(np.linalg.norm(np.diff(corners.reshape(size[1], size[0], 2), axis=1), axis=-1))
    half = int(np.clip(pitch / 4.0, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
    corners = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), crit)
    corners = corners.reshape(-1, 2)
    h, w = gray.shape
    if corners.min() < BORDER_PX or corners[:, 0].max() > w - 1 - BORDER_PX or corners[:, 1].max() > h - 1 - BORDER_PX:
        return Detection(None, "partial (touches the border)")
    edge = float(cv2.estimateChessboardSharpness(gray, size, corners.reshape(-1, 1, 2))[0][0])
    if not edge <= MAX_EDGE_PX:
        return Detection(None, f"blurred (edge width {edge:.1f} px > {MAX_EDGE_PX:g})")
    if oriented:
        corners = orient_checkerboard(gray, corners, size, config)
        if corners is None:
            return Detection(None, "ambiguous orientation (the board's two end cells look alike)")
        size = tuple(config.corners)
    obj = board_object_points(config, *size)
    return Detection(BoardView(corners.astype(np.float32), obj))


def orient_checkerboard(gray: np.ndarray, corners: np.ndarray, size: tuple[int, int], config: BoardConfig):
    """The corners of a checkerboard found as `size` (either corner order) reordered into the one order every
    camera agrees on, so that views of the same board from different cameras share its frame.

    A checkerboard's corner grid looks the same turned by 180 degrees, and its corners may come in either order
    (along the rows or the columns, from either end); OpenCV returns whichever it found. Here: the grid is laid
    out as (rows, cols) of `config.corners`; a printed board is seen from its front, where the turn from its x
    axis (along a row) to its y axis (down a column) has the sense of the image's x (right) to y (down), so a
    grid found with the other sense has its columns reversed; of the two orders left, a 180 degree turn apart,
    the one whose first inner cell (between the first 2 x 2 corners) is darker than the last is kept. The end
    cells differ in colour only when cols + rows is odd (e.g. 4 x 7 inner corners): for other boards None is
    returned.

    Args:
        gray: (h, w) uint8 image. corners: (n, 2) pixels in OpenCV's row-major order for `size` = (per row, rows).
    Returns:
        (cols x rows, 2) float64 corners in the order of `board_object_points(config)`, or None (ambiguous).
    """
    import cv2

    cols, rows = config.corners
    if (cols + rows) % 2 == 0:
        return None
    a, b = size
    G = np.asarray(corners, np.float64).reshape(b, a, 2)
    if (a, b) != (cols, rows):
        G = G.transpose(1, 0, 2)  # found in the other order: (cols, rows) -> (rows, cols)
    dx = (G[:, -1] - G[:, 0]).mean(axis=0)  # along a row
    dy = (G[-1, :] - G[0, :]).mean(axis=0)  # down the columns
    if dx[0] * dy[1] - dx[1] * dy[0] < 0:  # mirrored: reverse the columns
        G = G[:, ::-1]
    # mean brightness of the first and the last inner cell, sampled through the grid's homography
    src = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2).astype(np.float64)
    H, _ = cv2.findHomography(src, G.reshape(-1, 2))
    if H is None:
        return None
    u = np.linspace(0.3, 0.7, 5)
    cell = np.stack(np.meshgrid(u, u), axis=-1).reshape(-1, 2)
    pts = np.concatenate([cell, cell + [cols - 2, rows - 2]])
    img = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), H).reshape(-1, 2)
    xi = np.clip(np.round(img).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
    val = gray[xi[:, 1], xi[:, 0]].astype(np.float64)
    first, last = val[: len(cell)].mean(), val[len(cell) :].mean()
    if abs(first - last) < 10.0:
        return None
    if first > last:
        G = G[::-1, ::-1]
    return G.reshape(-1, 2)


def board_sizes_found(images: list[np.ndarray]) -> list[tuple[int, int]]:
    """The checkerboard sizes (inner corners, cols x rows with cols <= rows) the images show, whatever the size
    asked for (cv2.CALIB_CB_LARGER from a 3 x 3 seed), largest first, without those inside a larger one."""
    import cv2

    out = set()
    for image in images:
        small, _ = _reduced(_as_gray(image))
        found, _, meta = cv2.findChessboardCornersSBWithMeta(small, (3, 3), cv2.CALIB_CB_LARGER)
        if found and meta is not None:
            r, c = meta.shape[:2]
            out.add((min(r, c), max(r, c)))
    # a board small in an image may not grow beyond its seed: drop the sizes that fit in a larger one found
    whole = [a for a in out if not any(b != a and b[0] >= a[0] and b[1] >= a[1] for b in out)]
    return sorted(whole, key=lambda a: -a[0] * a[1])


def _charuco(config: BoardConfig):
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.aruco_dict))
    marker = (config.marker_mm or 0.75 * config.square_mm) / 1000.0
    board = cv2.aruco.CharucoBoard(tuple(config.corners), config.square_mm / 1000.0, marker, dictionary)
    return board


def charuco_board_image(config: BoardConfig, square_px: int = 80, margin_px: int = 40) -> np.ndarray:
    """The ChArUco board as a grey uint8 image (for printing or rendering), `square_px` per square."""
    board = _charuco(config)
    cols, rows = config.corners
    return board.generateImage((cols * square_px + 2 * margin_px, rows * square_px + 2 * margin_px), None, margin_px)


def detect_charuco(image: np.ndarray, config: BoardConfig) -> Detection:
    """The ChArUco corners (interpolated from the markers found) in one image."""
    import cv2

    board = _charuco(config)
    gray = _as_gray(image)
    detector = cv2.aruco.CharucoDetector(board)
    ch_corners, ch_ids, _, _ = detector.detectBoard(gray)
    n_all = (config.corners[0] - 1) * (config.corners[1] - 1)
    if ch_ids is None or len(ch_ids) < 4:
        return Detection(None, "not found")
    ids = ch_ids.reshape(-1)
    pts = ch_corners.reshape(-1, 2).astype(np.float32)
    if len(ids) < max(6, n_all // 2):
        return Detection(None, f"partial ({len(ids)} of {n_all} corners)")
    obj = np.asarray(board.getChessboardCorners(), np.float32)[ids]
    sv = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(0), compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        return Detection(None, "partial (corners on one line)")
    return Detection(BoardView(pts, obj))


def detect_board(image: np.ndarray, config: BoardConfig, oriented: bool = False) -> Detection:
    """The board in one image. `oriented`: a checkerboard's corners in the order every view agrees on (a ChArUco
    board's corners are identified by their markers anyway)."""
    if config.kind == "checkerboard":
        return detect_checkerboard(image, config, oriented)
    return detect_charuco(image, config)


def _coverage_order(views: list[BoardView], size: tuple[int, int], n: int) -> list[int]:
    """Greedy choice of at most n views covering the most cells of an 8 x 8 grid over the image."""
    w, h = size
    cells = []
    for v in views:
        ij = np.clip((v.image_points / [w, h] * 8).astype(int), 0, 7)
        cells.append(set((ij[:, 1] * 8 + ij[:, 0]).tolist()))
    chosen, covered = [], set()
    left = list(range(len(views)))
    while left and len(chosen) < n:
        best = max(left, key=lambda i: (len(cells[i] - covered), len(cells[i])))
        chosen.append(best)
        covered |= cells[best]
        left.remove(best)
    return sorted(chosen)


def calibrate_intrinsics(views: list[BoardView], size: tuple[int, int], config: BoardConfig) -> Intrinsics:
    """cv2.calibrateCamera on the board views (pinhole, k1 k2 p1 p2 [k3]); outlier views dropped once."""
    import cv2

    if len(views) < config.min_views:
        raise BoardError(f"{len(views)} usable board views, at least {config.min_views} needed")
    idx = _coverage_order(views, size, config.max_views)
    flags = 0 if config.k3 else cv2.CALIB_FIX_K3

    def run(sel):
        obj = [views[i].object_points for i in sel]
        img = [views[i].image_points.reshape(-1, 1, 2) for i in sel]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
        per, every = [], []
        for o, p, r, t in zip(obj, img, rvecs, tvecs):
            proj, _ = cv2.projectPoints(o, r, t, K, dist)
            e = np.linalg.norm(proj.reshape(-1, 2) - p.reshape(-1, 2), axis=1)
            per.append(float(np.sqrt(np.mean(e**2))))
            every.append(e)
        return (
            float(rms),
            K,
            np.asarray(dist, np.float64).reshape(-1),
            np.asarray(per),
            float(np.median(np.concatenate(every))),
        )

    rms, K, dist, per, med = run(idx)
    bad = per > max(3.0 * np.median(per), 0.5)
    dropped = []
    if bad.any() and (~bad).sum() >= config.min_views:
        dropped = [i for i, b in zip(idx, bad) if b]
        idx = [i for i, b in zip(idx, bad) if not b]
        rms, K, dist, per, med = run(idx)
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = dist[:5]
    corners = np.concatenate([views[i].image_points for i in idx])
    return Intrinsics(np.asarray(K, np.float64), dist5, tuple(size), rms, per, idx, corners, dropped, med)


__all__ = [
    "BoardError",
    "BoardView",
    "Detection",
    "Intrinsics",
    "board_object_points",
    "board_sizes_found",
    "calibrate_intrinsics",
    "charuco_board_image",
    "detect_board",
    "detect_charuco",
    "detect_checkerboard",
    "orient_checkerboard",
]
