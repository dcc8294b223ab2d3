"""The built-in sample: a procedural moving figure seen by a camera dome, written in the Panoptic layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.panoptic import openpose_path, write_calibration, write_openpose
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.sim.render import dome_cameras
from totalcapture.tasks.sim.stick_figure import animate_figure, noisy_detections

UNITS = "cm"
"""Length unit of the sample on disk."""


def write_sample(
    out: str | Path, n_frames: int = 30, n_views: int = 12, width: int = 960, height: int = 540, seed: int = 0
) -> Path:
    """Write a sample sequence (calibration in cm, OpenPose JSON, sequence.yaml, gt/keypoints3d.npz).

    Reuses an existing sample written with the same options.
    """
    out = Path(out)
    options = {"n_frames": n_frames, "n_views": n_views, "width": width, "height": height, "seed": seed, "v": 2}
    stamp = out / "sample_options.json"
    if stamp.exists() and json.loads(stamp.read_text()) == options:
        return out
    out.mkdir(parents=True, exist_ok=True)
    cams, _ = dome_cameras(n_views, 0, width, height, np.random.default_rng(seed + 1))
    names = [f"00_{i:02d}" for i in range(n_views)]
    cameras = cams.to_cameras(names)
    write_calibration(
        out / "calibration_sample.json", cameras, UNIT_TO_METRES[UNITS], source="totalcapture built-in sample"
    )
    kp = animate_figure(n_frames, seed=seed)  # (frame, 137, 3) metres
    rng = np.random.default_rng(seed + 7)
    sigma = 1.5 * width / 1920.0
    for f in range(n_frames):
        uv = project_points(kp[f], cams.K, cams.dist, cams.R, cams.t).uv  # (view, 137, 2)
        det = noisy_detections(uv, width, height, rng, sigma, outlier_rate=0.05)
        for v, n in enumerate(names):
            write_openpose(openpose_path(out, n, f), [det[v]])
    (out / "sequence.yaml").write_text(f"units: {UNITS}\nfps: 30\n")
    gt = out / "gt"
    gt.mkdir(exist_ok=True)
    arrays = {"frames": np.arange(n_frames)}
    for part, sl in TOTAL_137.slices.items():
        arrays[part] = kp[:, sl]
    np.savez_compressed(gt / "keypoints3d.npz", **arrays)
    (gt / "README.md").write_text(
        "Ground truth of the built-in sample: keypoints3d.npz holds frames and body25 / hand_left / hand_right /\n"
        "face70 arrays (frame, keypoint, 3) in metres, in the calibration's world frame (y points down).\n"
    )
    stamp.write_text(json.dumps(options))
    return out
