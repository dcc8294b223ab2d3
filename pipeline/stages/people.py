"""Several people at once (issue 15): the multi-person ingest (per-frame association) and the `track` reduction.

With `ingest.max_people` = K > 1, ingest reads every person of every view, groups them into 3D persons per frame
(`tasks.capture.association`) and writes them best supported first; `track` links the persons of successive
frames (`tasks.capture.tracking`) from the coarse 3D body ingest writes per person (the association's verification
triangulation: no second triangulation of every frame inside the reduction), and `triangulate` puts every person in
the slot of their track. With K = 1 none of this runs (the `track` stage is inactive).
"""

from __future__ import annotations

import logging

import numpy as np
from totalcapture.pipeline.engine.graph import FrameSeries, RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.pipeline.io.panoptic import read_frame_people
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import IngestConfig
from totalcapture.schemas.keypoints import GROUP_BODY, TOTAL_137
from totalcapture.schemas.multiperson import TrackingConfig
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)

_BODY = np.flatnonzero(TOTAL_137.group == GROUP_BODY)
COUNTS = (
    "persons_found",
    "persons_dropped",
    "detections_ignored",
    "detections_unassigned",
    "hands_dropped",
    "persons_few_views",
)
"""The per-frame association summary ingest writes, (frame,) int16 each; -1 = association not run (max_people 1)."""


def ingest_people(
    manifest: SequenceManifest, frame: int, config: IngestConfig, detected: tuple[np.ndarray, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """Read (or take from the built-in detector: `detected` = its (view, detection, 137, xyc) and people per view)
    and associate every person of one frame (max_people > 1).

    Returns detections2d (person=K, view, 137, xyc) float32 pixels, the persons best supported first (most views),
    empty slots NaN, NaN, 0; people_count (view,) int16; body3d (person, 137, xyz) float32 metres, the body
    keypoints of the association's triangulation (others NaN); person_views (person,) int16; and the `COUNTS`.
    With `fit_min_views`, persons with fewer views are left out (counted in persons_few_views, before the cut to
    max_people).
    """
    from totalcapture.tasks.capture.association import associate, person_detections

    cams = manifest.rig.fit_cameras
    if detected is None:
        det, people = read_frame_people(manifest, frame, cams, config.require_all_views, config.max_detections_per_view)
    else:
        det, people = detected
    cameras = manifest.rig.arrays(cams)
    assoc = associate(det[None].astype(np.float64), cameras, config.association)
    per = person_detections(det[None], assoc)[0]  # (P, view, 137, 3), best supported first
    n_views, body_world = assoc.n_views[0], assoc.body_world[0]
    few = 0
    if config.fit_min_views is not None:
        enough = n_views[: per.shape[0]] >= config.fit_min_views
        few = int((~enough & (n_views[: per.shape[0]] > 0)).sum())
        if few:
            log.info(
                "frame %d: %d persons seen by fewer than %d views (views %s): reported, not fitted",
                frame,
                few,
                config.fit_min_views,
                n_views[: per.shape[0]][~enough].tolist(),
            )
        per, n_views, body_world = per[enough], n_views[: per.shape[0]][enough], body_world[: per.shape[0]][enough]
    n_k, n_v, n_p = config.max_people, len(cams), per.shape[0]
    if n_p > n_k:
        log.warning(
            "frame %d: %d persons, more than max_people = %d; kept the best supported (views %s), dropped persons "
            "seen in %s views",
            frame,
            n_p,
            n_k,
            n_views[:n_k].tolist(),
            n_views[n_k:n_p].tolist(),
        )
    n = min(n_p, n_k)
    out = np.full((n_k, n_v, len(TOTAL_137), 3), np.nan, np.float32)
    out[..., 2] = 0.0
    out[:n] = per[:n]
    body = np.full((n_k, len(TOTAL_137), 3), np.nan, np.float32)
    body[:n, _BODY] = body_world[:n]
    views = np.zeros(n_k, np.int16)
    views[:n] = n_views[:n]
    if assoc.n_ignored[0]:
        log.info("frame %d: %d detections with people but too few body keypoints ignored", frame, assoc.n_ignored[0])
    counts = (n_p, max(0, n_p - n_k), assoc.n_ignored[0], assoc.n_unassigned[0], assoc.n_hands_dropped[0], few)
    return {
        "detections2d": out,
        "people_count": people,
        "body3d": body,
        "person_views": views,
        **{name: np.asarray(c, np.int16) for name, c in zip(COUNTS, counts)},
    }


def single_person_extras(detections2d: np.ndarray) -> dict[str, np.ndarray]:
    """The multi-person arrays of a single-person ingest: no association (body3d NaN, counts -1), person_views =
    views with any keypoint of the person. detections2d: (1, view, 137, xyc)."""
    views = np.any(detections2d[..., 2] > 0, axis=-1).sum(axis=-1).astype(np.int16)  # (1,)
    return {
        "body3d": np.full((1, len(TOTAL_137), 3), np.nan, np.float32),
        "person_views": views,
        **{name: np.asarray(-1, np.int16) for name in COUNTS},
    }


# ------------------------------------------------------------------------------------------------ track
def track_reduce(
    body3d: FrameSeries,
    person_views: FrameSeries,
    manifest: SequenceManifest,
    config: TrackingConfig,
    detections2d: FrameSeries | None = None,
    cameras: CameraArrays | None = None,
) -> dict[str, np.ndarray]:
    """Link the persons of every frame into tracks (`tasks.capture.tracking.track_persons`).

    body3d: (frame, person, 137, xyz) coarse bodies of ingest; person_views: (frame, person) views per person
    (the support: more views = better); detections2d: (frame, person, view, 137, xyc) of ingest (lazy: read in
    merged frames only) and cameras: the fitting cameras, for undoing merges (`config.split`; None: not undone).
    The frame rate is the sequence's. Returns frames (seq_frame,) int32 frame numbers; source (seq_frame, person)
    int16, the ingest person in each slot (-1 = none: free slot, coasting track or frame not ingested); track_id
    (seq_frame, person) int32 (-1 where source is -1); new_ids (seq_frame,) int16 tracks started, ended_early
    (seq_frame,) int16 tracks ended to make room (their identity not kept); merged_with (seq_frame, person) int16,
    the slot each unobserved track merged into (two people seen as one, `merged_runs`; logged as a warning naming
    the frames and slots), -1 = none; split_with (seq_frame, person) int16, the slot whose ingest person this slot
    shares (a merge undone, logged), -1 = none; source_views (seq_frame, person, view) int8, 1 where the slot uses
    its source person's detection of that view (0: a split gave it to the other slot; 1 everywhere else).
    """
    from totalcapture.tasks.capture.tracking import track_persons

    cfg = config.model_copy(update={"fps": float(manifest.fps)})
    xyz = np.array(body3d.values, dtype=np.float64)
    xyz[~body3d.done] = np.nan
    support = np.where(person_views.done[:, None], np.asarray(person_views.values, np.float64), 0.0)
    split = None
    if config.split and detections2d is not None and cameras is not None:
        split = _split_from_views(detections2d, cameras, config)
    tracks = track_persons(xyz, support, cfg, split=split)
    first = np.full(tracks.n_ids, -1)
    f_i, s_i = np.nonzero(tracks.person_id >= 0)
    for f, s in zip(f_i[::-1], s_i[::-1]):  # first frame of each id
        first[tracks.person_id[f, s]] = f
    new_ids = np.bincount(first[first >= 0], minlength=len(body3d.frames))
    log.info("track: %d identities over %d frames", tracks.n_ids, len(body3d.frames))
    for line in merged_runs(tracks.merged_with, np.asarray(body3d.frames)):
        log.warning("track: %s", line)
    for line in split_runs(tracks.split_with, np.asarray(body3d.frames)):
        log.info("track: %s", line)
    n_v = cameras.n_views if cameras is not None else len(manifest.rig.fit_cameras)
    source_views = np.ones((*tracks.source.shape, n_v), np.int8)
    for (f, s), views in tracks.split_views.items():
        source_views[f, s] = views
    return {
        "frames": np.asarray(body3d.frames, np.int32),
        "source": tracks.source.astype(np.int16),
        "track_id": tracks.person_id.astype(np.int32),
        "new_ids": new_ids.astype(np.int16),
        "ended_early": tracks.ended_early.astype(np.int16),
        "merged_with": tracks.merged_with.astype(np.int16),
        "split_with": tracks.split_with.astype(np.int16),
        "source_views": source_views,
    }


def _split_from_views(detections2d: FrameSeries, cameras: CameraArrays, config: TrackingConfig):
    """`track_persons`' split: the views of ingest person `person` of row `f` shared between the two predicted
    bodies (`tasks.capture.association.split_person`, with the association's default thresholds)."""
    from totalcapture.schemas.multiperson import AssociationConfig
    from totalcapture.tasks.capture.association import split_person

    assoc = AssociationConfig()

    def split(f: int, person: int, predicted: np.ndarray):
        if not detections2d.done[f]:
            return None
        det = np.asarray(detections2d.values[f], np.float64)[person]  # (view, 137, 3)
        return split_person(
            det, predicted, cameras, config.split_gate_px, config.split_margin, config.split_min_views, assoc
        )

    return split


def split_runs(split_with: np.ndarray, frames: np.ndarray) -> list[str]:
    """One line per pair of slots whose merge was undone (`tasks.capture.tracking`, step 6), naming the frames.
    split_with: (row, slot) the partner slot, -1 none; frames: (row,) frame numbers."""
    split_with = np.asarray(split_with)
    lines = []
    for a, b in sorted({tuple(sorted((int(s), int(split_with[r, s])))) for r, s in zip(*np.nonzero(split_with >= 0))}):
        rows = np.flatnonzero(split_with[:, a] == b)
        lines.append(
            f"slots {a} and {b} seen as one person in frames {_runs(frames, rows)} ({len(rows)} frames): told apart "
            "by their predictions, each with the views nearest its own"
        )
    return lines


def _runs(frames: np.ndarray, rows: np.ndarray) -> str:
    """'A-B, C' for the frame numbers of `rows` (runs of consecutive rows)."""
    runs, start = [], 0
    for i in range(1, len(rows) + 1):
        if i == len(rows) or rows[i] != rows[i - 1] + 1:
            a, b = int(frames[rows[start]]), int(frames[rows[i - 1]])
            runs.append(str(a) if a == b else f"{a}-{b}")
            start = i
    return ", ".join(runs)


def merged_runs(merged_with: np.ndarray, frames: np.ndarray) -> list[str]:
    """One line per pair of slots whose tracks merged (`tasks.capture.tracking`: an unobserved track whose
    prediction lies on another track's person — two people seen as one), naming the frames (runs of consecutive
    rows as 'A-B'). merged_with: (row, slot) the slot merged into, -1 none; frames: (row,) frame numbers."""
    merged_with = np.asarray(merged_with)
    lines = []
    pairs = sorted({(int(s), int(merged_with[r, s])) for r, s in zip(*np.nonzero(merged_with >= 0))})
    for s, into in pairs:
        rows = np.flatnonzero(merged_with[:, s] == into)
        lines.append(
            f"slot {s} merged into slot {into} in frames {_runs(frames, rows)} ({len(rows)} frames): two people seen as "
            f"one (overlapping in the views); slot {s} was not observed there and may lose its identity"
        )
    return lines


def _track_sizes(ctx: RunContext, config: TrackingConfig) -> dict[str, int]:
    return {"seq_frame": len(ctx.manifest.frames), "view": len(ctx.manifest.rig.fit_cameras)}


def track_active(config: TrackingConfig) -> bool:
    """`track` runs only with several people."""
    return config.max_people > 1


def summarize_track(inst: Instance, done: np.ndarray) -> dict[str, float]:
    if not done.any():
        return {"frames": 0}
    ids = inst.read_reduction("track_id")
    merged = np.asarray(inst.read_reduction("merged_with")) >= 0
    split = np.asarray(inst.read_reduction("split_with")) >= 0
    return {
        "identities": int(ids.max()) + 1 if (ids >= 0).any() else 0,
        "tracked_person_frames": int((ids >= 0).sum()),
        "ended_early": int(inst.read_reduction("ended_early").sum()),
        "merged_frames": int(merged.any(axis=1).sum()),
        "split_frames": int(split.any(axis=1).sum()),
    }


def to_track_slots(
    detections2d: np.ndarray,
    source: np.ndarray,
    frames: np.ndarray,
    frame: int,
    source_views: np.ndarray | None = None,
) -> np.ndarray:
    """(slot, view, 137, xyc) the persons of `frame` moved to their track's slot (empty slots NaN, NaN, 0).

    detections2d: (person, view, 137, xyc) of ingest; source (seq_frame, slot) and frames (seq_frame,) of `track`;
    source_views (seq_frame, slot, view) of `track`: a view at 0 is left out of the slot (a split merge).
    """
    hit = np.flatnonzero(np.asarray(frames) == frame)
    if hit.size != 1:
        raise ValueError(f"track has no row for frame {frame}")
    src = np.asarray(source[hit[0]], np.int64)
    out = detections2d[np.maximum(src, 0)].copy()
    out[src < 0] = (np.nan, np.nan, 0.0)
    if source_views is not None:
        out[np.asarray(source_views[hit[0]]) == 0] = (np.nan, np.nan, 0.0)
    return out
