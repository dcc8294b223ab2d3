"""2D detection error statistics of a simulated sequence against its ground truth (pixels at the image width).

`python -m totalcapture.pipeline.sim.noise_stats OUT [--preset realistic] [--frames 6] [--seed 1]` simulates (or
reuses) OUT at 1920x1080 with 8 fitting views and prints, per part, the median and 90th-percentile error of the
reported keypoints against the projections of the ground-truth keypoints with the true cameras, the fraction of
views in which the part was found, and the Spearman correlation of confidence and error -- the figures compared
with the MediaPipe measurement in `tasks.sim.detector_noise`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io import layout


def noise_stats(out: str | Path, preset: str = "realistic", frames: int = 6, seed: int = 1) -> dict:
    """The statistics (module docstring) as a dict."""
    from scipy.stats import spearmanr
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_detections
    from totalcapture.pipeline.sim.simulate import make_rig, simulate, simulation_is_current
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.schemas.simulation import preset_config
    from totalcapture.tasks.geometry.camera import project_points

    out = Path(out)
    c = preset_config(
        preset, frames=frames, views=8, eval_views=0, width=1920, height=1080, seed=seed, background_frames=0
    )
    if not simulation_is_current(out, c):
        simulate(out, c, scheduler="synchronous", progress=False)
    cams, fit, _ = make_rig(c)
    arr = CameraArrays.from_cameras(cams)
    man = discover_sequence(out)
    gt = np.load(layout.gt_keypoints_file(out))
    kp = np.concatenate([gt[k] for k in TOTAL_137.slices], axis=1)
    errs = {g: [] for g in TOTAL_137.slices}
    found = {g: [] for g in TOTAL_137.slices}
    confs, es = [], []
    for f in range(c.frames):
        det, _ = read_frame_detections(man, f, tuple(fit))
        uv = project_points(kp[f], arr.K, arr.dist, arr.R, arr.t).uv
        for g, sl in TOTAL_137.slices.items():
            d = det[:, sl]
            ok = d[..., 2] > 0
            e = np.linalg.norm(d[..., :2] - uv[:, sl], axis=-1)
            errs[g].append(e[ok])
            found[g].append(ok.any(axis=1))
            confs.append(d[..., 2][ok])
            es.append(e[ok])
    res: dict = {}
    for g in errs:
        e = np.concatenate(errs[g])
        res[g] = {
            "median_px": float(np.median(e)) if e.size else float("nan"),
            "p90_px": float(np.percentile(e, 90)) if e.size else float("nan"),
            "found": float(np.concatenate(found[g]).mean()),
            "n": int(e.size),
        }
    res["spearman_confidence_error"] = float(spearmanr(np.concatenate(confs), np.concatenate(es)).statistic)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--preset", default="realistic", choices=("legacy", "realistic"))
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args(argv)
    print(json.dumps(noise_stats(a.out, a.preset, a.frames, a.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
