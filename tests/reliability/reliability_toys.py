"""Toy stages for the worker-failure tests, importable by dask workers (their PYTHONPATH holds this folder)."""

from __future__ import annotations

import time

import numpy as np
from engine_toys import decl
from totalcapture.pipeline.engine.graph import Input, Stage
from totalcapture.pipeline.stages import STAGES

HUNGRY_FRAME = 3


def slow_centroid(keypoints3d, config):
    """(person, keypoint, xyzc) -> (person, xyz), after 0.4 s (long enough to kill a worker mid-task)."""
    time.sleep(0.4)
    return {"centroid": np.nanmean(keypoints3d[..., :3], axis=1)}


def hungry_centroid(keypoints3d, frame, config):
    """As `slow_centroid`, but frame `HUNGRY_FRAME` takes memory until its worker is stopped (up to 4 GB)."""
    if frame == HUNGRY_FRAME:
        hog = []
        for _ in range(80):
            hog.append(np.ones(50_000_000 // 8))
            time.sleep(0.05)
    return slow_centroid(keypoints3d, config)


def _sizes(ctx, config):
    return {}


def pipeline(hungry: bool = False) -> list[Stage]:
    func = hungry_centroid if hungry else slow_centroid
    inputs = {"keypoints3d": Input("triangulate.keypoints3d")}
    if hungry:
        inputs["frame"] = Input("context.frame")
    return STAGES[:4] + [
        Stage("centroid", func, inputs, {"centroid": decl(("frame", "person", "xyz"))}, "triangulate", "1", _sizes)
    ]
