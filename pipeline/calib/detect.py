"""The built-in detector on a rig that has no calibration yet.

`totalcapture detect` reads a sequence through `discover_sequence`, which needs a calibration: the one being
made. Detecting one person per view needs none (each camera is detected alone), so here the sequence is described
with stand-in cameras (a pinhole of focal = image width at the origin, never written anywhere) and the detector
(`pipeline.detect.holistic`, one person per view) writes SEQ/openpose/ as `totalcapture detect` would.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import InputError

_IMAGE = re.compile(r"^(?P<cam>.+)_(?P<frame>\d+)\.(jpg|jpeg|png)$", re.I)


def media_cameras(seq: Path) -> dict[str, dict]:
    """Camera -> {'video': path} or {'frames': [...]} (hdImgs/<cam>/<cam>_<frame>.jpg|png) of a sequence."""
    from totalcapture.pipeline.io.video import find_videos

    seq = Path(seq)
    out: dict[str, dict] = {c: {"video": p} for c, p in find_videos(seq).items()}
    imgs = seq / "hdImgs"
    if imgs.is_dir():
        for d in sorted(p for p in imgs.iterdir() if p.is_dir() and p.name not in out):
            frames = sorted(int(m["frame"]) for f in d.iterdir() if (m := _IMAGE.match(f.name)) and m["cam"] == d.name)
            if frames:
                out[d.name] = {"frames": frames}
    return out


def uncalibrated_manifest(seq: Path):
    """A `SequenceManifest` of the sequence's videos / image folders with stand-in cameras (detection only)."""
    import cv2
    from totalcapture.pipeline.calib.sync import declared_offsets
    from totalcapture.pipeline.io.panoptic import read_sequence_yaml
    from totalcapture.pipeline.io.video import video_info
    from totalcapture.schemas.camera import Camera, CameraRig
    from totalcapture.schemas.sequence import Modalities, SequenceManifest

    seq = Path(seq).resolve()
    media = media_cameras(seq)
    if not media:
        raise InputError(f"{seq}: no videos (videos/<camera>.<ext>, hdVideos/) and no images (hdImgs/<camera>/)")
    offsets = declared_offsets(seq) or {}
    cams, videos, n_frames, frames = [], {}, {}, set()
    for i, (name, m) in enumerate(sorted(media.items())):
        if "video" in m:
            info = video_info(m["video"])
            w, h = info.width, info.height
            videos[name] = str(m["video"])
            n_frames[name] = info.frames
            frames |= set(range(max(0, info.frames - int(offsets.get(name, 0)))))
        else:
            first = next(p for p in (seq / "hdImgs" / name).iterdir() if _IMAGE.match(p.name))
            img = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(f"{first}: cannot read the image")
            h, w = img.shape[:2]
            frames |= set(m["frames"])
        K = [[float(w), 0.0, w / 2.0], [0.0, float(w), h / 2.0], [0.0, 0.0, 1.0]]
        cams.append(Camera(name=name, K=K, R=np.eye(3).tolist(), t=(float(i), 0.0, 0.0), resolution=(w, h)))
    names = tuple(c.name for c in cams)
    yaml_over = read_sequence_yaml(seq / "sequence.yaml")
    return SequenceManifest(
        root=str(seq),
        name=seq.name,
        calibration_file="(none: stand-in cameras for detection)",
        calibration_format="toml",
        rig=CameraRig(cameras=tuple(cams), fit_cameras=names),
        frames=tuple(sorted(frames)),
        fps=yaml_over.fps,
        units="m",
        y_down=True,
        modalities=Modalities(
            openpose=False,
            images=any("frames" in m for m in media.values()),
            ptclouds=False,
            panoptic3d=False,
            gt=False,
            videos=bool(videos),
        ),
        detection_files=0,
        missing_detection_files=0,
        videos=videos,
        video_offsets={c: int(offsets.get(c, 0)) for c in videos},
        video_frames=n_frames,
    )


def detect_for_calibration(seq: str | Path, workers: int = 1, progress: bool = False):
    """Run the built-in detector (one person per view) on every camera of an uncalibrated sequence; returns the
    detector's report (`DetectReport`). Frames that already have an OpenPose file are kept."""
    from totalcapture.pipeline.detect.holistic import DetectorMissingError, DetectorSettings, detect_sequence

    manifest = uncalibrated_manifest(Path(seq))
    try:
        return detect_sequence(
            manifest,
            list(manifest.rig.fit_cameras),
            list(manifest.frames),
            DetectorSettings(max_people=1),
            False,
            0,
            workers,
            progress,
        )
    except DetectorMissingError as exc:
        raise InputError(str(exc)) from exc


__all__ = ["detect_for_calibration", "media_cameras", "uncalibrated_manifest"]
