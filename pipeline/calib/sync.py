"""`totalcapture calib sync SEQ`: each camera's frame offset from the people's motion (`tasks.calib.sync`),
written as `video_offsets` in SEQ/sequence.yaml.

The detections in SEQ/openpose/ were made with the offsets sequence.yaml declared then (none: 0); the offsets
found are relative to them. After writing the new offsets, the OpenPose files of every camera whose offset
changed are renumbered to the new sequence frames (the originals are moved to
SEQ/openpose_before_sync/<camera>/), so the detections stay consistent with the videos without detecting again.
Video offsets apply to videos (`SEQ/videos/`, `SEQ/hdVideos/`): image folders are not renumbered (logged).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.calib.inputs import detection_cameras, load_intrinsics, openpose_files, read_detections
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.schemas.calibration import BoardConfig, SyncConfig

log = logging.getLogger(__name__)

AMBIGUOUS_SUBFRAME = 0.35
"""A sub-frame estimate this far from its integer offset is reported as ambiguous (maybe one frame off)."""


def declared_offsets(seq: Path) -> dict[str, int] | None:
    """The `video_offsets` sequence.yaml declares (None when the key is absent: synchronization not declared)."""
    from totalcapture.pipeline.io.panoptic import read_sequence_yaml

    path = Path(seq) / "sequence.yaml"
    if not path.exists():
        return None
    raw = yaml.safe_load(path.read_text()) or {}
    if not isinstance(raw, dict) or "video_offsets" not in raw:
        return None
    return dict(read_sequence_yaml(path).video_offsets)


def write_offsets(seq: Path, offsets: dict[str, int]) -> Path:
    """Set `video_offsets` in SEQ/sequence.yaml (other keys kept; the file is created when absent)."""
    path = Path(seq) / "sequence.yaml"
    raw = (yaml.safe_load(path.read_text()) or {}) if path.exists() else {}
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected a mapping")
    raw["video_offsets"] = {str(k): int(v) for k, v in offsets.items()}
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def renumber_detections(seq: Path, camera: str, delta: int) -> int:
    """Move camera's OpenPose files to openpose_before_sync/<camera>/ and write them back as frame f - delta;
    returns the number of files written (frames that fall before 0 are dropped)."""
    from totalcapture.pipeline.io.panoptic import openpose_path

    src_dir = Path(seq) / "openpose" / camera
    backup = Path(seq) / "openpose_before_sync" / camera
    if backup.exists():
        backup = backup.with_name(f"{camera}.{time.strftime('%Y%m%d-%H%M%S')}")
    backup.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(src_dir), str(backup))
    src_dir.mkdir(parents=True)
    n = 0
    for f, path in sorted(openpose_files(backup, camera).items()):
        g = f - delta
        if g >= 0:
            shutil.copy2(path, openpose_path(seq, camera, g))
            n += 1
    return n


def sync_sequence(
    seq: str | Path,
    config: SyncConfig | None = None,
    board: BoardConfig | None = None,
    intrinsics: Path | None = None,
    write: bool = True,
    report_dir: Path | None = None,
    intr: dict | None = None,
) -> dict:
    """Estimate the offsets of a sequence's cameras; with `write`, set them in sequence.yaml and renumber the
    detections. Returns a summary (also written to the report folder as sync.json with a plot). `intr`: the
    cameras' intrinsics when already loaded (`pipeline.calib.inputs.load_intrinsics`)."""
    from totalcapture.pipeline.io.calibration_formats import find_calibration, read_cameras
    from totalcapture.tasks.calib.extrinsics import CalibrationError
    from totalcapture.tasks.calib.sync import estimate_offsets, video_offsets

    seq = Path(seq)
    config = config or SyncConfig()
    cameras = detection_cameras(seq)
    if len(cameras) < 2:
        raise InputError(f"{seq}: detections of {len(cameras)} camera(s) in openpose/: at least two are needed")
    intr = intr or load_intrinsics(seq, cameras, board, intrinsics)
    frames, det = read_detections(seq, cameras)
    K = np.stack([intr[c].K for c in cameras])
    dist = np.stack([intr[c].dist for c in cameras])
    sizes = np.array([intr[c].size for c in cameras])
    R = t = None
    found = find_calibration(seq)
    if found is not None:  # a full calibration of these cameras: sync with its extrinsics
        cams = {c.name: c for c in read_cameras(found[0])[0]}
        if all(c in cams for c in cameras):
            R = np.stack([cams[c].R_array for c in cameras])
            t = np.stack([cams[c].t_array for c in cameras])
    start = time.perf_counter()
    try:
        res = estimate_offsets(det, K, dist, sizes, config, R=R, t=t)
    except (CalibrationError, ValueError) as exc:
        raise InputError(f"{seq}: cannot synchronize: {exc}") from exc
    seconds = time.perf_counter() - start
    declared = declared_offsets(seq) or {}
    prev = np.array([int(declared.get(c, 0)) for c in cameras])
    new = video_offsets(res, prev)
    by_cam = {o.camera: o for o in res.offsets}
    summary = {
        "sequence": str(seq),
        "reference": cameras[res.reference],
        "with_extrinsics": R is not None,
        "rounds": res.iterations,
        "seconds": seconds,
        "previous_video_offsets": dict(zip(cameras, prev.tolist())),
        "video_offsets": dict(zip(cameras, new.tolist())),
        "cameras": {},
    }
    for v, c in enumerate(cameras):
        o = by_cam.get(v)
        entry = {"offset_frames": 0 if o is None else o.offset, "subframe": 0.0 if o is None else o.subframe}
        if o is not None:
            finite = {d: x for d, x in o.cost.items() if np.isfinite(x)}
            entry["reprojection_px_at_offset"] = finite.get(o.offset)
            if abs(o.subframe - o.offset) >= AMBIGUOUS_SUBFRAME:
                entry["ambiguous"] = (
                    f"the error is nearly as low one frame away (sub-frame {o.subframe:+.2f}): "
                    "the offset may be off by one; a sharp motion (a jump, a clap) settles it"
                )
            if o.windows:
                entry["windows"] = [{"frames": [a, b], "offset": d} for a, b, d in o.windows]
                drift = sorted({d for _, _, d in o.windows} - {o.offset})
                if drift:
                    entry["drift"] = f"the offset changes over the recording: windows give {drift}"
        summary["cameras"][c] = entry
    changed = {c: int(n - p) for c, n, p in zip(cameras, new, prev) if n != p}
    summary["changed"] = changed
    if write:
        write_offsets(seq, summary["video_offsets"])
        renumbered = {c: renumber_detections(seq, c, d) for c, d in changed.items()}
        summary["renumbered_detections"] = renumbered
        from totalcapture.pipeline.io.video import find_videos

        no_video = sorted(set(changed) - set(find_videos(seq)))
        if no_video:
            summary["note"] = (
                f"cameras {', '.join(no_video)} have no video: video_offsets do not apply to "
                "image folders; their detections were renumbered, their images were not"
            )
    report_dir = Path(report_dir) if report_dir else seq / "calibration" / "report"
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "sync.json").write_text(json.dumps(summary, indent=2, default=float))
    from totalcapture.pipeline.calib.report import plot_sync

    plot_sync(res, cameras, report_dir / "sync.png")
    summary["report"] = str(report_dir)
    summary["_result"] = res
    summary["_frames"] = frames
    return summary


__all__ = ["declared_offsets", "renumber_detections", "sync_sequence", "write_offsets"]
