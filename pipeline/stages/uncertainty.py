"""The uncertainty stage adapter: how sure each triangulated keypoint is (`tasks.capture.uncertainty`)."""

from __future__ import annotations

import numpy as np
from totalcapture.pipeline.engine.errors import FrameSkipped
from totalcapture.pipeline.engine.store import Instance
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.uncertainty import UncertaintyConfig


def uncertainty_frame(
    keypoints3d: list[np.ndarray | None],
    detections2d: np.ndarray,
    reprojection_error: np.ndarray,
    cameras: CameraArrays,
    config: UncertaintyConfig,
    frame: int | None = None,
    track_source: np.ndarray | None = None,
    track_frames: np.ndarray | None = None,
    track_views: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """How sure each keypoint of one frame is (`tasks.capture.uncertainty`).

    Args:
        keypoints3d: the triangulated keypoints at t-1, t, t+1 ((person, keypoint, xyzc) metres; None outside the
            sequence or where that frame failed: a failed neighbour leaves jitter NaN, a failed frame is skipped).
        detections2d: (person, view, keypoint, xyc) of ingest; moved to the track slots as `triangulate_frame`.
        reprojection_error: (person, keypoint) pixels, the triangulation's.
    Returns sigma (person, keypoint) float32 metres, views (person, keypoint) int16, jitter (person, keypoint)
    float32 metres.
    """
    from totalcapture.tasks.capture.uncertainty import keypoint_uncertainty, stencil_jitter

    if track_source is not None:
        from totalcapture.pipeline.stages.people import to_track_slots

        detections2d = to_track_slots(detections2d, track_source, track_frames, frame, track_views)
    previous, current, following = keypoints3d
    if current is None:
        raise FrameSkipped("the frame's triangulation failed")
    res = keypoint_uncertainty(current, detections2d, TOTAL_137.group, cameras, config, reprojection_error)
    return {
        "sigma": res.sigma.astype(np.float32),
        "views": res.views,
        "jitter": stencil_jitter(previous, current, following).astype(np.float32),
    }


def summarize_uncertainty(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """Median sigma and jitter (mm) per keypoint group over finished frames."""
    if not done.any():
        return {"frames": 0}
    sigma, jitter = inst.read_all("sigma")[done], inst.read_all("jitter")[done]
    out: dict[str, float] = {"frames": int(done.sum())}
    for name, sl in TOTAL_137.slices.items():
        s, j = sigma[..., sl], jitter[..., sl]
        out[f"sigma_{name}_mm"] = float(np.nanmedian(s) * 1e3) if np.isfinite(s).any() else float("nan")
        out[f"jitter_{name}_mm"] = float(np.nanmedian(j) * 1e3) if np.isfinite(j).any() else float("nan")
    return out
