"""`totalcapture demo`: write the built-in sample, run the whole pipeline on it, compare with its ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import runner
from pipeline.demo_sample import write_sample


def keypoint_errors_mm(estimate: dict, gt: dict) -> dict[str, tuple[float, float]]:
    """Per part: (mean error in mm over keypoints present in both, fraction of ground-truth keypoints recovered)."""
    out = {}
    idx = np.searchsorted(gt["frames"], estimate["frames"])
    for part in ("body25", "hand_left", "hand_right", "face70"):
        e = np.linalg.norm(estimate[part] - gt[part][idx], axis=-1)
        out[part] = (
            float(np.nanmean(e) * 1000) if np.isfinite(e).any() else float("nan"),
            float(np.isfinite(e).mean()),
        )
    return out


def run_demo(work: str, config_path: str | None, scheduler: str, workers: int | None, frames: str | None,
             progress: bool) -> int:  # fmt: skip
    from schemas.config import PipelineConfig

    work_dir = Path(work)
    seq = write_sample(work_dir / "sample")
    print(f"built-in sample: {runner.check_sequence(seq)}")
    config = PipelineConfig.from_yaml(config_path) if config_path else PipelineConfig()
    result = runner.run_pipeline(seq, str(work_dir), config, scheduler, workers, frames, progress=progress)
    print(runner.format_summary(result))
    path = runner.export_keypoints(str(work_dir), "triangulate", work_dir / "results" / "triangulate")
    print(f"exported {path}")
    est, gt = np.load(path), np.load(seq / "gt" / "keypoints3d.npz")
    print("triangulation vs ground truth:")
    for part, (err, frac) in keypoint_errors_mm(dict(est), dict(gt)).items():
        print(f"  {part:<11} mean error {err:6.2f} mm, {100 * frac:5.1f}% of keypoints triangulated")
    return 0 if result.ok else 1
