"""The stage table: every stage declared once (DESIGN.md §3). Adapters here only reshape; compute lives in tasks/."""

from __future__ import annotations

import numpy as np

from pipeline.graph import Input, RunContext, Stage
from pipeline.panoptic import read_frame_detections
from pipeline.store import Instance
from schemas.config import IngestConfig, TriangulateConfig
from schemas.keypoints import TOTAL_137
from schemas.sequence import SequenceManifest


# ------------------------------------------------------------------------------------------------ ingest
def ingest_frame(manifest: SequenceManifest, frame: int, config: IngestConfig) -> dict[str, np.ndarray]:
    """Read one frame's OpenPose detections for the fitting cameras.

    Returns detections2d (person=1, view, keypoint=137, xyc) float32 pixels (NaN, NaN, 0 = missing) and
    people_count (view,) int16 (-1 = no file).
    """
    det, people = read_frame_detections(manifest, frame, manifest.rig.fit_cameras, config.require_all_views)
    return {"detections2d": det[None], "people_count": people}


def _ingest_sizes(ctx: RunContext) -> dict[str, int]:
    return {"view": len(ctx.manifest.rig.fit_cameras), "keypoint": len(TOTAL_137)}


# ------------------------------------------------------------------------------------------------ triangulate
def triangulate_frame(detections2d: np.ndarray, cameras: dict, config: TriangulateConfig) -> dict[str, np.ndarray]:
    """Triangulate one frame.

    Args:
        detections2d: (person, view, keypoint, xyc) float32 pixels.
        cameras: stacked fitting-camera arrays K (view,3,3), dist (view,5), R (view,3,3), t (view,3) metres,
            size (view,2) pixels.
    Returns keypoints3d (person, keypoint, xyzc) float32 metres + confidence, inlier_views (person, keypoint)
    int16, reprojection_error (person, keypoint) float32 pixels.
    """
    from tasks.triangulation import triangulate

    res = triangulate(
        detections2d.astype(np.float64),  # persons play the role of the frame axis
        cameras["K"],
        cameras["dist"],
        cameras["R"],
        cameras["t"],
        cameras["size"][:, 0].astype(np.float64),
        TOTAL_137.group,
        config,
    )
    xyzc = np.concatenate([res.xyz, res.confidence[..., None]], axis=-1)
    return {
        "keypoints3d": xyzc.astype(np.float32),
        "inlier_views": res.inlier_views.astype(np.int16),
        "reprojection_error": res.reprojection_error.astype(np.float32),
    }


def _triangulate_sizes(ctx: RunContext) -> dict[str, int]:
    return {"keypoint": len(TOTAL_137)}


def summarize_triangulation(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """Fraction of keypoints triangulated, mean reprojection error (px), mean inlier views, over finished frames."""
    if not done.any():
        return {"frames": 0}
    kp = inst.read_all("keypoints3d")[done]
    ok = np.isfinite(kp[..., 0])
    err = inst.read_all("reprojection_error")[done]
    views = inst.read_all("inlier_views")[done]
    out = {"frames": int(done.sum()), "triangulated": float(ok.mean())}
    for name, sl in TOTAL_137.slices.items():
        out[f"triangulated_{name}"] = float(ok[..., sl].mean())
    out["reproj_err_px"] = float(np.nanmean(err[ok])) if ok.any() else float("nan")
    out["inlier_views"] = float(views[ok].mean()) if ok.any() else 0.0
    return out


STAGES: list[Stage] = [
    Stage(
        name="ingest",
        func=ingest_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs=("detections2d", "people_count"),
        config_section="ingest",
        version="1",
        dim_sizes=_ingest_sizes,
        description="OpenPose detections of the fitting cameras",
    ),
    Stage(
        name="triangulate",
        func=triangulate_frame,
        inputs={"detections2d": Input("ingest.detections2d"), "cameras": Input("context.cameras")},
        outputs=("keypoints3d", "inlier_views", "reprojection_error"),
        config_section="triangulate",
        version="1",
        dim_sizes=_triangulate_sizes,
        summarize=summarize_triangulation,
        description="RANSAC + weighted DLT + Gauss-Newton triangulation",
    ),
]

KEYPOINT_STAGES = {"triangulate": "keypoints3d"}
"""Stages whose output holds 3D keypoints in the TOTAL_137 layout (exportable as keypoints3d.npz)."""
