"""Frame offsets from motion (`tasks.calib.sync`): known integer shifts recovered exactly, with and without the
extrinsics; sub-frame estimates near the integers; the helpers' conventions."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.tasks.calib.sync import correlate, estimate_offsets, shift_detections, video_offsets
from totalcapture.tasks.calib.synthetic import desynchronize, people_scene

TRUE = np.array([0, 7, -4, 12])
"""Camera c's frame f shows the moment f + TRUE[c]."""


@pytest.fixture(scope="module")
def scene():
    return people_scene(n_views=4, n_frames=150, sigma_px=3.0, outlier_rate=0.05, seed=6)


def _expected(ref):
    return TRUE[ref] - TRUE


def test_offsets_exact_without_extrinsics(scene):
    c = scene.cameras
    res = estimate_offsets(desynchronize(scene.detections, TRUE), c.K, c.dist, c.size)
    assert res.integer_offsets().tolist() == _expected(res.reference).tolist(), res.history
    assert res.iterations >= 1 and len(res.history) == res.iterations + 1
    for o in res.offsets:
        assert abs(o.subframe - o.offset) < 0.3
        assert o.correlation.shape == (2 * 50 + 1,)  # max_offset: at most a third of the 150 frames
    # sequence.yaml's video offsets: the video frame of sequence frame 0, the smallest 0
    vo = video_offsets(res)
    assert vo.min() == 0 and (vo - vo[0]).tolist() == (TRUE[0] - TRUE).tolist()


def test_offsets_exact_with_extrinsics_and_windows(scene):
    from totalcapture.schemas.calibration import SyncConfig

    c = scene.cameras
    res = estimate_offsets(
        desynchronize(scene.detections, TRUE), c.K, c.dist, c.size, SyncConfig(window=50), R=c.R, t=c.t, reference=0
    )
    assert res.integer_offsets().tolist() == _expected(0).tolist()
    assert res.iterations == 0
    for o in res.offsets:  # no drift: every window finds the same offset
        assert o.windows and all(w[2] == o.offset for w in o.windows), o.windows


def test_synchronized_cameras_get_zero(scene):
    c = scene.cameras
    res = estimate_offsets(scene.detections, c.K, c.dist, c.size, R=c.R, t=c.t)
    assert not res.integer_offsets().any()


def test_helpers():
    det = np.arange(5 * 2 * 1 * 3, dtype=float).reshape(5, 2, 1, 3)
    out = shift_detections(det, [0, 2])
    assert out[0, 1, 0, 0] == det[2, 1, 0, 0] and np.isnan(out[4, 1, 0, 0]) and out[4, 1, 0, 2] == 0
    a = np.sin(np.arange(100) / 5.0) + np.random.default_rng(0).normal(0, 0.05, 100)
    b = np.roll(a, 3)  # b(f + 3) = a(f)
    assert np.nanargmax(correlate(a, b, 10, 20)) - 10 == 3
