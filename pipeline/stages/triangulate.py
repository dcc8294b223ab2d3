"""The triangulation stage adapter."""

from __future__ import annotations

import logging

import numpy as np
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import (
    TriangulateConfig,
)
from totalcapture.schemas.keypoints import GROUP_FACE, GROUP_HAND, TOTAL_137

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ triangulate
def triangulate_frame(
    detections2d: np.ndarray,
    cameras: CameraArrays,
    config: TriangulateConfig,
    frame: int | None = None,
    track_source: np.ndarray | None = None,
    track_frames: np.ndarray | None = None,
    track_views: np.ndarray | None = None,
    detected: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Triangulate one frame.

    Args:
        detections2d: (person, view, keypoint, xyc) float32 pixels.
        cameras: the fitting cameras (`CameraRig.arrays`), metres, with their image sizes.
        frame, track_source, track_frames, track_views: with several people, the `track` slots ((seq_frame,
            person), (seq_frame,) and the views each slot uses, (seq_frame, person, view)): person k of the outputs
            is the track in slot k; None (single person): as given.
        detected: the `detect` stage's people counts where the built-in detector made the detections (its hand and
            face keypoints then lose the detector's offsets, `config.detector_offsets`), else None.
    Returns keypoints3d (person, keypoint, xyzc) float32 metres + confidence, inlier_views (person, keypoint)
    int16, reprojection_error (person, keypoint) float32 pixels, face_views (person, view, keypoint, xyc) float32
    pixels + confidence (`tasks.capture.triangulation.face_views`; all NaN with `config.face_views` off).
    """
    from totalcapture.tasks.capture.triangulation import (
        face_views,
        hand_views,
        retriangulate_face_from_front,
        triangulate,
    )

    if track_source is not None:
        from totalcapture.pipeline.stages.people import to_track_slots

        detections2d = to_track_slots(detections2d, track_source, track_frames, frame, track_views)
    detections = detections2d.astype(np.float64)
    res = triangulate(detections, cameras, TOTAL_137.group, config)  # persons as frames
    res, away = retriangulate_face_from_front(detections, res, cameras, TOTAL_137.group, TOTAL_137.names, config)
    if away.any():
        log.debug(
            "triangulate: frame %s: face detections of %d view(s) more than %.0f degrees off the face's front left out",
            frame,
            int(away.sum()),
            config.max_face_view_angle_deg,
        )
    xyzc = np.concatenate([res.xyz, res.confidence[..., None]], axis=-1)
    drop_detached(xyzc, res.inlier_views, res.reprojection_error, config, frame)
    offsets = None
    if detected is not None and config.detector_offsets:
        from totalcapture.pipeline.io.detector_offsets import detector_offsets_of
        from totalcapture.tasks.capture.detector_offsets import remove_face_offsets_2d, remove_offsets

        offsets = detector_offsets_of(config)
        xyzc[..., :3] = remove_offsets(xyzc[..., :3], offsets, config.detector_offsets)
    if config.face_views:
        in_2d = face_views(detections, xyzc[..., :3], cameras, TOTAL_137.group, TOTAL_137.names, config)
        if offsets is not None and "face" in config.detector_offsets:
            in_2d = remove_face_offsets_2d(in_2d, xyzc[..., :3], offsets, cameras)
    else:
        in_2d = np.full(detections.shape, np.nan)
    if config.hand_views:
        hands = hand_views(detections, xyzc[..., :3], cameras, TOTAL_137.names, config)
        in_2d = np.where(np.isfinite(hands), hands, in_2d)
    return {
        "keypoints3d": xyzc.astype(np.float32),
        "inlier_views": res.inlier_views.astype(np.int16),
        "reprojection_error": res.reprojection_error.astype(np.float32),
        "face_views": in_2d.astype(np.float32),
    }


def drop_detached(xyzc: np.ndarray, views: np.ndarray, error: np.ndarray, config, frame: int | None) -> None:
    """Drop in place (NaN, confidence 0, no views), with a warning:
    - the worse of each body wrist and elbow too far apart to be a forearm (`tasks.capture.triangulation.stray_wrists`):
      the one fewer views agree on, or with as many views the one with the larger reprojection error, the wrist where
      nothing tells them apart; the hand is kept. In a crowd of four (seed 2, 10 views of 960 x 540) an elbow 3 views
      agreed on lay 16-22 cm off while its wrist, 4 views, lay 3-4 cm off;
    - each face or hand whose keypoints' centre lies farther from its body anchor than the config allows
      (`tasks.capture.triangulation.detached_parts`);
    - each face whose nose and pupils lie too far from the body's head (`face_head_gap`)."""
    from totalcapture.tasks.capture.triangulation import (
        FOREARM_MAX_M,
        PART_ANCHORS,
        WRIST_ELBOWS,
        detached_parts,
        face_head_gap,
        stray_wrists,
    )

    wrists = list(WRIST_ELBOWS)
    for p, j in zip(*np.nonzero(stray_wrists(xyzc[..., :3], TOTAL_137.names))):
        wrist, elbow = TOTAL_137.names.index(wrists[j]), TOTAL_137.names.index(WRIST_ELBOWS[wrists[j]])
        # the one fewer views agree on, or as many but worse; the wrist where nothing tells them apart
        elbow_worse = (views[p, elbow], -error[p, elbow]) < (views[p, wrist], -error[p, wrist])
        i, kept = (elbow, wrist) if elbow_worse else (wrist, elbow)
        log.warning(
            "triangulate: frame %s person %d: the body's %s lies more than %.2f m from its elbow; the %s is dropped "
            "(%d views, %.1f px, against %d views, %.1f px; the hand is kept)",
            frame,
            p,
            wrists[j].split(".")[1],
            FOREARM_MAX_M,
            "elbow" if elbow_worse else "wrist",
            views[p, i],
            error[p, i],
            views[p, kept],
            error[p, kept],
        )
        _drop(xyzc, views, error, p, slice(i, i + 1))
    parts = list(PART_ANCHORS)
    limits = {part: config.max_face_offset_m if part == "face70" else config.max_hand_offset_m for part in parts}
    far = detached_parts(xyzc[..., :3], TOTAL_137.names, limits)
    for p, j in zip(*np.nonzero(far)):
        part = parts[j]
        log.warning(
            "triangulate: frame %s person %d: the %s lies more than %.2f m from the body's %s; dropped",
            frame,
            p,
            part,
            limits[part],
            PART_ANCHORS[part].split(".")[1],
        )
        _drop(xyzc, views, error, p, TOTAL_137.slices[part])
    gap = face_head_gap(xyzc[..., :3], TOTAL_137.names)
    with np.errstate(invalid="ignore"):  # NaN: no pair to compare, kept
        off_head = np.nonzero(gap > config.max_face_head_gap_m)[0]
    for p in off_head:
        log.warning(
            "triangulate: frame %s person %d: the face's nose and pupils lie %.0f mm from the body's nose and eyes "
            "(more than %.0f mm); the face is dropped",
            frame,
            p,
            gap[p] * 1e3,
            config.max_face_head_gap_m * 1e3,
        )
        _drop(xyzc, views, error, p, TOTAL_137.slices["face70"])


def _drop(xyzc: np.ndarray, views: np.ndarray, error: np.ndarray, person: int, rows: slice) -> None:
    xyzc[person, rows, :3] = np.nan
    xyzc[person, rows, 3] = 0.0
    views[person, rows] = 0
    error[person, rows] = np.nan


def _triangulate_sizes(ctx: RunContext, config) -> dict[str, int]:
    return {"view": len(ctx.manifest.rig.fit_cameras), "keypoint": len(TOTAL_137)}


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
    in_2d = np.isfinite(inst.read_all("face_views")[done][..., 0]).any(axis=2)  # (frame, person, keypoint)
    out["face_in_2d"] = float(in_2d[..., TOTAL_137.group == GROUP_FACE].any(axis=-1).mean())
    out["hands_in_2d"] = float(in_2d[..., TOTAL_137.group == GROUP_HAND].any(axis=-1).mean())
    return out
