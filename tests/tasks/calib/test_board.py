"""Intrinsics from board views (`tasks.calib.board`): checkerboard and ChArUco views rendered through a known
distorted camera; blurred and partial views rejected; a wrong board size says which sizes the images show."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.schemas.calibration import BoardConfig
from totalcapture.tasks.calib.board import (
    BoardError,
    board_sizes_found,
    calibrate_intrinsics,
    charuco_board_image,
    detect_board,
)
from totalcapture.tasks.calib.synthetic import board_pose, checkerboard_image, render_board_view

SIZE = (960, 540)
K = np.array([[610.0, 0, 482.0], [0, 612.0, 268.0], [0, 0, 1]])
DIST = np.array([-0.09, 0.03, 0.0008, -0.0005, 0.0])


def _views(texture, px_to_m, origin_px, n, seed, blur=0.6, distance=(0.8, 1.6)):
    """Views of a texture whose board origin is at texture pixel origin_px, centred on the texture's middle."""
    rng = np.random.default_rng(seed)
    h, w = texture.shape
    mid = ((w / 2 - origin_px[0]) * px_to_m, (h / 2 - origin_px[1]) * px_to_m)
    return [
        render_board_view(
            texture, px_to_m, origin_px, K, DIST, *board_pose(rng, distance, 40, mid), SIZE, rng, blur_px=blur
        )
        for _ in range(n)
    ]


@pytest.fixture(scope="module")
def checker_views():
    tex = checkerboard_image(4, 7, square_px=60, margin_px=60)  # the first inner corner at texture (119.5, 119.5)
    return _views(tex, 0.06 / 60, (119.5, 119.5), 12, seed=5)


def test_checkerboard_intrinsics_within_two_percent(checker_views):
    cfg = BoardConfig(corners=(4, 7), square_mm=60)
    dets = [detect_board(img, cfg) for img in checker_views]
    views = [d.view for d in dets if d.view is not None]
    assert len(views) >= 10, [d.reason for d in dets]
    res = calibrate_intrinsics(views, SIZE, cfg)
    assert abs(res.K[0, 0] / K[0, 0] - 1) < 0.02 and abs(res.K[1, 1] / K[1, 1] - 1) < 0.02, res.K
    assert np.abs(res.K[:2, 2] - K[:2, 2]).max() < 5.0
    assert abs(res.dist[0] - DIST[0]) < 0.03
    assert res.rms_px < 0.5
    assert res.corners.shape[1] == 2 and len(res.used) == len(res.view_rms_px)


def test_blurred_and_partial_views_are_rejected(checker_views):
    cfg = BoardConfig(corners=(4, 7), square_mm=60)
    tex = checkerboard_image(4, 7, square_px=60, margin_px=60)
    blurred = _views(tex, 0.06 / 60, (119.5, 119.5), 1, seed=5, blur=3.5)[0]
    assert detect_board(blurred, cfg).reason.startswith(("blurred", "not found"))
    half = checker_views[0].copy()
    half[:, : SIZE[0] // 2] = 128  # half the board hidden
    assert detect_board(half, cfg).view is None


def test_a_wrong_board_size_is_reported_with_the_sizes_found(checker_views):
    wrong = BoardConfig(corners=(5, 8), square_mm=60)
    assert all(detect_board(img, wrong).view is None for img in checker_views[:2])
    assert board_sizes_found(checker_views[:2]) == [(4, 7)]


def test_too_few_views():
    with pytest.raises(BoardError, match="2 usable board views, at least 6"):
        calibrate_intrinsics([None, None], SIZE, BoardConfig())  # type: ignore[list-item]


def test_charuco_intrinsics():
    cfg = BoardConfig(kind="charuco", corners=(5, 7), square_mm=40, marker_mm=30)
    tex = charuco_board_image(cfg, square_px=80, margin_px=40)
    # ChArUco object points start at the board's outer corner: texture (39.5, 39.5); 40 mm per 80 px
    imgs = _views(tex, 0.04 / 80, (39.5, 39.5), 14, seed=8, distance=(0.45, 0.9))
    views = [d.view for d in (detect_board(img, cfg) for img in imgs) if d.view is not None]
    assert len(views) >= 7
    res = calibrate_intrinsics(views, SIZE, cfg)
    assert abs(res.K[0, 0] / K[0, 0] - 1) < 0.02, res.K
    assert res.rms_px < 0.6
