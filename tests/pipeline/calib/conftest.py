"""Shared scenes of the calibration command tests."""

from __future__ import annotations

import pytest
from totalcapture.tasks.calib.synthetic import people_scene


@pytest.fixture(scope="session")
def scene4():
    """4 cameras (1920 x 1080), 100 frames of a person walking, 2 px noise and 3 % gross outliers."""
    return people_scene(n_views=4, n_frames=100, sigma_px=2.0, outlier_rate=0.03, seed=21)
