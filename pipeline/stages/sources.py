"""Source stages: they read the sequence on disk (OpenPose detections, point clouds)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import read_frame_detections, read_pointcloud
from totalcapture.pipeline.stages.array_cache import ArrayCache, file_key
from totalcapture.schemas.config import (
    IngestConfig,
    PointcloudConfig,
)
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ ingest
def ingest_frame(
    manifest: SequenceManifest,
    frame: int,
    config: IngestConfig,
    detected: np.ndarray | None = None,
    detected_people: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Read one frame's OpenPose detections for the fitting cameras, or take the built-in detector's (`detected`
    (view, detection, 137, xyc) and `detected_people` (view,), from the `detect` stage, when it ran on this
    sequence).

    Returns detections2d (person, view, keypoint=137, xyc) float32 pixels (NaN, NaN, 0 = missing) and
    people_count (view,) int16 (-1 = no file). With max_people = 1 the person is the most confident of each view;
    with more, every person is read and associated across views (`stages.people.ingest_people`, which also says
    what the other outputs hold). `max_people: auto` reaches a frame only when the run did not resolve it
    (`stages.people_count.resolve_people`): it counts as 1, logged once.
    """
    from totalcapture.pipeline.stages.people import ingest_people, single_person_extras

    if config.max_people == "auto":
        _warn_unresolved()
    if detected is not None:
        people = np.asarray(detected_people, np.int16)
        if config.require_all_views and (people < 0).any():
            missing = [c for c, n in zip(manifest.rig.fit_cameras, people) if n < 0]
            raise FrameError(f"frame {frame}: no image for cameras {missing} (ingest.require_all_views)")
        found = np.asarray(detected, np.float32)  # (view, detection, 137, 3)
        if config.people_count > 1:
            return ingest_people(manifest, frame, config, (found, people))
        det = most_confident(found)
    elif config.people_count > 1:
        return ingest_people(manifest, frame, config)
    else:
        det, people = read_frame_detections(manifest, frame, manifest.rig.fit_cameras, config.require_all_views)
    return {"detections2d": det[None], "people_count": people, **single_person_extras(det[None])}


def most_confident(detections: np.ndarray) -> np.ndarray:
    """(view, 137, 3) the person of highest mean body confidence of each view of (view, detection, 137, 3) (the
    first of equals; missing = 0), as a single-person ingest reads an OpenPose file."""
    conf = np.nan_to_num(detections[:, :, TOTAL_137.slices["body25"], 2], nan=0.0).mean(axis=-1)  # (view, det)
    best = np.argmax(conf, axis=1)
    return detections[np.arange(detections.shape[0]), best]


_warned = False


def _warn_unresolved() -> None:
    global _warned
    if not _warned:
        _warned = True
        log.warning(
            "ingest.max_people is auto but was not resolved before planning: capturing one person "
            "(totalcapture.pipeline.stages.people_count.resolve_people resolves it)"
        )


def ingest_files(manifest: SequenceManifest, frame: int, config: IngestConfig) -> list[str]:
    """The OpenPose files one frame reads (one per fitting camera); strings, since this runs for every frame's
    stamp and building Paths costs more than the files' `os.stat`."""
    return [layout.openpose_file(manifest.root, cam, frame) for cam in manifest.rig.fit_cameras]


def _ingest_sizes(ctx: RunContext, config) -> dict[str, int]:
    return {"view": len(ctx.manifest.rig.fit_cameras), "keypoint": len(TOTAL_137)}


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
    path = layout.pointcloud_file(manifest.root, frame)
    if not manifest.modalities.ptclouds:  # the sequence has no clouds at all: nothing to warn about per frame
        return {"points": pts_out, "normals": nrm_out, "count": np.asarray(0, np.int32)}
    try:
        pts, nrm = read_pointcloud(path, manifest.unit_scale)
        pts, nrm = prepare_cloud(
            pts, nrm, config.voxel_size, config.max_points, config.normal_radius, config.min_extent, config.max_extent
        )
    except (FrameError, CloudError) as exc:
        message = str(exc) if str(path) in str(exc) else f"{path}: {exc}"
        if config.on_bad_cloud == "fail":
            raise FrameError(message) from exc
        log.warning("frame %d: %s; stored an empty cloud, ICP will skip this frame", frame, message)
        return {"points": pts_out, "normals": nrm_out, "count": np.asarray(0, np.int32)}
    pts_out[: len(pts)] = pts
    nrm_out[: len(nrm)] = nrm
    return {"points": pts_out, "normals": nrm_out, "count": np.asarray(len(pts), np.int32)}


def derive_cloud(
    stored: dict[str, np.ndarray], context: RunContext, frame: int, config: PointcloudConfig
) -> dict[str, np.ndarray]:
    """`points` and `normals` of a frame, prepared again from its file (deterministic: the same arrays the stage
    computed; about 15 ms for 20k points with normals, 90 ms when they are estimated)."""
    if int(stored["count"]) == 0:  # no cloud (or a bad one stored as empty): no need to read the file
        empty = np.full((config.max_points, 3), np.nan, dtype=np.float32)
        return {"points": empty, "normals": empty.copy()}
    manifest = context.manifest
    path = layout.pointcloud_file(manifest.root, frame)
    try:
        key = (*file_key(path), manifest.unit_scale, config.model_dump_json())
    except OSError:  # gone: pointcloud_frame says what is wrong
        key = None
    both = None if key is None else _CLOUDS.get(key)
    if both is None:
        out = pointcloud_frame(manifest, frame, config)
        both = np.stack([out["points"], out["normals"]])
        if key is not None:
            _CLOUDS.put(key, both)
    return {"points": both[0], "normals": both[1]}


CLOUD_CACHE_BYTES = 64 * 2**20
"""Prepared clouds a process keeps for `derive_cloud`: identity, fit_icp_1/2 and the three flow passes each read a
frame's cloud (six preparations of the same file, ~6 ms each at 20k points); 64 MB holds 130 frames of 20k points
(the scheduler runs a block's later stages soon after its first). Read-only; a hit is the same bits."""
_CLOUDS = ArrayCache(CLOUD_CACHE_BYTES)


def pointcloud_files(manifest: SequenceManifest, frame: int, config: PointcloudConfig) -> list[Path]:
    """The point-cloud file one frame reads (none when the sequence has no clouds)."""
    return [layout.pointcloud_file(manifest.root, frame)] if manifest.modalities.ptclouds else []


def _pointcloud_sizes(ctx: RunContext, config: PointcloudConfig) -> dict[str, int]:
    return {"point": config.max_points}
