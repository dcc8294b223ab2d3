"""The stage table: every stage declared once (DESIGN.md §3). Adapters here only reshape; compute lives in tasks/."""

from __future__ import annotations

import functools
import logging

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.engine.graph import Input, RunContext, Stage
from totalcapture.pipeline.engine.store import Instance
from totalcapture.pipeline.io.panoptic import pointcloud_path, read_frame_detections, read_pointcloud
from totalcapture.schemas.config import (
    FitIcpConfig,
    FitKeypointsConfig,
    FitTorsoConfig,
    IngestConfig,
    PointcloudConfig,
    TriangulateConfig,
)
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ ingest
def ingest_frame(manifest: SequenceManifest, frame: int, config: IngestConfig) -> dict[str, np.ndarray]:
    """Read one frame's OpenPose detections for the fitting cameras.

    Returns detections2d (person=1, view, keypoint=137, xyc) float32 pixels (NaN, NaN, 0 = missing) and
    people_count (view,) int16 (-1 = no file).
    """
    det, people = read_frame_detections(manifest, frame, manifest.rig.fit_cameras, config.require_all_views)
    return {"detections2d": det[None], "people_count": people}


def _ingest_sizes(ctx: RunContext, config) -> dict[str, int]:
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
    from totalcapture.tasks.capture.triangulation import triangulate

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


def _triangulate_sizes(ctx: RunContext, config) -> dict[str, int]:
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


# ------------------------------------------------------------------------------------------------ pointcloud
def pointcloud_frame(manifest: SequenceManifest, frame: int, config: PointcloudConfig) -> dict[str, np.ndarray]:
    """Read, check (units), downsample and give normals to one frame's point cloud.

    Returns points (point, xyz) and normals (point, xyz) float32 padded with NaN to `max_points`, metres, world
    frame, and count () int32. A bad cloud fails the frame or, with `on_bad_cloud: empty`, stores count 0 (ICP
    is then skipped for the frame) and logs why.
    """
    from totalcapture.tasks.capture.pointcloud import CloudError, prepare_cloud

    pts_out = np.full((config.max_points, 3), np.nan, dtype=np.float32)
    nrm_out = pts_out.copy()
    path = pointcloud_path(manifest.root, frame)
    if not manifest.modalities.ptclouds:  # the sequence has no clouds at all: nothing to warn about per frame
        return {"points": pts_out, "normals": nrm_out, "count": np.asarray(0, np.int32)}
    try:
        pts, nrm = read_pointcloud(path, manifest.unit_scale)
        pts, nrm = prepare_cloud(pts, nrm, config.voxel_size, config.max_points, config.normal_radius,
                                 config.min_extent, config.max_extent)  # fmt: skip
    except (FrameError, CloudError) as exc:
        message = str(exc) if str(path) in str(exc) else f"{path}: {exc}"
        if config.on_bad_cloud == "fail":
            raise FrameError(message) from exc
        log.warning("frame %d: %s; stored an empty cloud, ICP will skip this frame", frame, message)
        return {"points": pts_out, "normals": nrm_out, "count": np.asarray(0, np.int32)}
    pts_out[: len(pts)] = pts
    nrm_out[: len(nrm)] = nrm
    return {"points": pts_out, "normals": nrm_out, "count": np.asarray(len(pts), np.int32)}


def _pointcloud_sizes(ctx: RunContext, config: PointcloudConfig) -> dict[str, int]:
    return {"point": config.max_points}


# ------------------------------------------------------------------------------------------------ fitting
@functools.lru_cache(maxsize=8)
def fit_model(name: str, max_icp_vertices: int):
    """The model to fit, prepared once per process (`tasks.fitting.FitModel`)."""
    from totalcapture.pipeline.io.models import get_model
    from totalcapture.tasks.capture.fitting import FitModel

    model, fm = get_model(name)
    icp_mask = fm.icp_mask if fm is not None else None
    seam = fm.seam_map() if fm is not None else None
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, icp_mask, seam, max_icp_vertices)


def _weights(config):
    from totalcapture.tasks.capture.fitting import Weights

    return Weights(**config.weights.model_dump())


def _settings(config):
    from totalcapture.tasks.capture.solver import LMSettings

    return LMSettings(max_iterations=config.max_iterations, ftol=config.ftol)


def _fit_outputs(results) -> dict[str, np.ndarray]:
    return {
        "params": np.stack([r.params for r in results]),
        "vertices": np.stack([r.verts for r in results]).astype(np.float32),
        "keypoints": np.stack([r.keypoints for r in results]).astype(np.float32),
        "costs": np.stack([r.costs for r in results]).astype(np.float32),
        "iterations": np.asarray([r.iterations for r in results], np.int16),
        "icp_matches": np.asarray([r.icp_matches for r in results], np.int32),
    }


def _check_targets(keypoints3d: np.ndarray) -> None:
    if not np.isfinite(keypoints3d[..., :3]).any():
        raise FrameError("no triangulated keypoint in this frame")


def fit_torso_frame(keypoints3d: np.ndarray, config: FitTorsoConfig) -> dict[str, np.ndarray]:
    """Phase 1: global rotation and translation to the shoulders and hips (closed-form start, then LM).

    keypoints3d: (person, keypoint, xyzc) metres. Outputs per person: params (param,) float64, vertices
    (vertex, xyz), keypoints (keypoint, xyz) in TOTAL_137 order, costs (term,), iterations, icp_matches.
    """
    from totalcapture.tasks.capture.fitting import FitError, fit_frame

    fm = fit_model(config.model, 1)
    _check_targets(keypoints3d)
    try:
        res = [fit_frame(fm, kp, TOTAL_137.names, None, _weights(config), _settings(config),
                         free_blocks=("translation", "global_rotation"), torso_only=True, irls_rounds=1)
               for kp in keypoints3d]  # fmt: skip
    except FitError as exc:
        raise FrameError(str(exc)) from exc
    return _fit_outputs(res)


def fit_keypoints_frame(keypoints3d: np.ndarray, params: np.ndarray, config: FitKeypointsConfig):
    """Phase 2: all keypoints, all parameters, weak priors, from the torso fit (`params` (person, param))."""
    from totalcapture.tasks.capture.fitting import fit_frame

    fm = fit_model(config.model, 1)
    res = [fit_frame(fm, kp, TOTAL_137.names, x0, _weights(config), _settings(config), irls_rounds=config.robust_rounds)
           for kp, x0 in zip(keypoints3d, params)]  # fmt: skip
    return _fit_outputs(res)


def fit_icp_frame(keypoints3d: np.ndarray, params: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  count: np.ndarray, config: FitIcpConfig):  # fmt: skip
    """Phase 3: keypoints + point-to-plane ICP (new correspondences per solve) + seams + priors.

    points, normals: (point, xyz) metres padded with NaN; count () valid points. Without a usable cloud (count below
    `min_matches`) the frame is fitted without the ICP term (icp_matches = 0 records it).
    """
    from totalcapture.tasks.capture.fitting import fit_frame

    fm = fit_model(config.model, config.max_vertices)
    n = int(count)
    cloud = (points[:n].astype(np.float64), normals[:n].astype(np.float64)) if n >= config.min_matches else None
    if cloud is None and n > 0:
        log.warning(
            "fit_icp: only %d cloud points (< min_matches %d): fitting without the ICP term", n, config.min_matches
        )
    res = []
    for kp, x0 in zip(keypoints3d, params):
        r = fit_frame(fm, kp, TOTAL_137.names, x0, _weights(config), _settings(config), irls_rounds=1, cloud=cloud,
                      icp_max_distance=config.max_distance, icp_max_normal_angle_deg=config.max_normal_angle_deg)  # fmt: skip
        res.append(r)
    return _fit_outputs(res)


def _fit_sizes(ctx: RunContext, config) -> dict[str, int]:
    fm = fit_model(config.model, 1)
    return {"param": fm.model.num_params, "vertex": fm.model.num_verts_out, "keypoint": len(TOTAL_137), "term": 4}


def summarize_fit(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """Mean final cost per term and iterations over finished frames; keypoint residual to the targets is in
    `totalcapture evaluate`."""
    if not done.any():
        return {"frames": 0}
    from totalcapture.tasks.capture.fitting import TERMS

    costs = inst.read_all("costs")[done][:, 0]
    out = {"frames": int(done.sum())}
    out.update({f"cost_{t}": float(costs[:, i].mean()) for i, t in enumerate(TERMS)})
    out["iterations"] = float(inst.read_all("iterations")[done].mean())
    matches = inst.read_all("icp_matches")[done]
    if matches.any():
        out["icp_matches"] = float(matches.mean())
    return out


FIT_OUTPUTS = ("params", "vertices", "keypoints", "costs", "iterations", "icp_matches")


@functools.cache
def _models_fingerprint() -> str:
    """Short hash of the bundled model files: rebuilt assets give fit stages new cache keys."""
    import hashlib

    from totalcapture.pipeline.io.models import ASSETS

    digest = hashlib.sha256()
    for path in sorted(ASSETS.glob("anny_*.npz")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


FIT_VERSION = f"1+models.{_models_fingerprint()}"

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
    Stage(
        name="pointcloud",
        func=pointcloud_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs=("points", "normals", "count"),
        config_section="pointcloud",
        version="1",
        dim_sizes=_pointcloud_sizes,
        description="multiview-stereo point clouds: units, voxel downsampling, normals",
    ),
    Stage(
        name="fit_torso",
        func=fit_torso_frame,
        inputs={"keypoints3d": Input("triangulate.keypoints3d")},
        outputs=FIT_OUTPUTS,
        config_section="fit_torso",
        version=FIT_VERSION,
        dim_sizes=_fit_sizes,
        summarize=summarize_fit,
        description="phase 1: torso keypoints, global rotation + translation",
    ),
    Stage(
        name="fit_keypoints",
        func=fit_keypoints_frame,
        inputs={"keypoints3d": Input("triangulate.keypoints3d"), "params": Input("fit_torso.params")},
        outputs=FIT_OUTPUTS,
        config_section="fit_keypoints",
        version=FIT_VERSION,
        dim_sizes=_fit_sizes,
        summarize=summarize_fit,
        description="phase 2: all keypoints, weak priors",
    ),
    *[
        Stage(
            name=f"fit_icp_{i}",
            func=fit_icp_frame,
            inputs={
                "keypoints3d": Input("triangulate.keypoints3d"),
                "params": Input(f"{'fit_keypoints' if i == 1 else f'fit_icp_{i - 1}'}.params"),
                "points": Input("pointcloud.points"),
                "normals": Input("pointcloud.normals"),
                "count": Input("pointcloud.count"),
            },
            outputs=FIT_OUTPUTS,
            config_section="fit_icp",
            version=FIT_VERSION,
            dim_sizes=_fit_sizes,
            summarize=summarize_fit,
            description=f"phase 3, pass {i}: ICP to the point cloud",
        )
        for i in (1, 2)
    ],
]

KEYPOINT_STAGES = {
    "triangulate": "keypoints3d",
    "fit_torso": "keypoints",
    "fit_keypoints": "keypoints",
    "fit_icp_1": "keypoints",
    "fit_icp_2": "keypoints",
}
"""Stages whose output holds 3D keypoints in the TOTAL_137 layout (exportable as keypoints3d.npz)."""
