"""The built-in 2D detector as a graph stage: every person of every image of the fitting cameras of a sequence that
has images or videos but no OpenPose files (`detect.mode: auto`), feeding `ingest` instead of the JSON files.

With `detect.max_people` > 1 (the default) the detector is `pipeline.detect.people.PeopleDetector`: MediaPipe's
person detector and one Holistic landmark pipeline per person, per-camera tracks, and people found in some views
looked for in the others at their projected 3D body; with 1, MediaPipe Holistic on the whole image (one person).

Both track from frame to frame, so the stage keeps its trackers for a run of `detect.track_frames` consecutive
frames: that run is the stage's block (`Stage.block_of`), its state (`DetectState`) lives for one block, and a
block's frames are detected in order. A video is decoded in order too (one seek per block). A frame resumed alone
after an interruption starts fresh trackers, which can move its points by a pixel or so (or find its people in
another order) against an uninterrupted run; a rerun of the whole instance reproduces it exactly.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.io.panoptic import image_path, read_image_file
from totalcapture.pipeline.io.video import VideoReader
from totalcapture.schemas.config import DetectConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)


def _cameras_with_images(manifest: SequenceManifest) -> list[str]:
    root = Path(manifest.root)
    return [c for c in manifest.rig.fit_cameras if c in manifest.videos or (root / "hdImgs" / c).is_dir()]


def detect_active_for(context: RunContext, config: DetectConfig) -> bool:
    """Whether `detect` runs on this sequence; an `InputError` with the install command when it should and the
    [detect] extra is missing (at planning, before any work)."""
    manifest = context.manifest
    if config.mode == "off" or (config.mode == "auto" and manifest.modalities.openpose):
        return False
    if not _cameras_with_images(manifest):
        if config.mode == "always":
            raise InputError(
                f"{manifest.root}: detect.mode always, but no fitting camera has images (hdImgs/<cam>/) or a video"
            )
        return False
    from totalcapture.pipeline.detect.holistic import DetectorMissingError, require_mediapipe

    try:
        require_mediapipe()
    except DetectorMissingError as exc:
        raise InputError(f"{manifest.root}: no OpenPose detections, and {exc}") from exc
    return True


class DetectState:
    """One block's trackers (Holistic: one per camera, made when first needed; several people: one
    `PeopleDetector` for all cameras) and video readers."""

    def __init__(self, context: RunContext, config: DetectConfig):
        from totalcapture.pipeline.detect.holistic import DetectorSettings, require_mediapipe

        require_mediapipe()
        self.manifest = context.manifest
        self.config = config
        self.settings = DetectorSettings(
            min_detection_confidence=config.min_detection_confidence,
            min_tracking_confidence=config.min_tracking_confidence,
            refine_face_landmarks=config.refine_face_landmarks,
            part_confidence=config.part_confidence,
        )
        frames = self.manifest.frames
        self._previous = dict(zip(frames[1:], frames[:-1]))  # frame -> the sequence's frame before it
        self._trackers: dict[str, tuple[object, int]] = {}  # camera -> (HolisticDetector, last frame)
        self._videos: dict[str, VideoReader] = {}
        self._people = None  # PeopleDetector, made when first needed
        self._people_last: int | None = None

    def __enter__(self) -> DetectState:
        return self

    def __exit__(self, *exc) -> None:
        for det, _ in self._trackers.values():
            det.__exit__(None, None, None)
        for video in self._videos.values():
            video.close()
        if self._people is not None:
            self._people.close()
            self._people = None
        self._trackers.clear()
        self._videos.clear()

    def people(self, frame: int):
        """The `PeopleDetector` for `frame`: fresh trackers unless it last saw the sequence's frame before."""
        from totalcapture.pipeline.detect.people import PeopleDetector

        if self._people is None:
            cams = self.manifest.rig.fit_cameras
            self._people = PeopleDetector(len(cams), people_settings(self.config), self.manifest.rig.arrays(cams))
        elif self._people_last is None or self._people_last != self._previous.get(frame):
            for v in range(len(self._people.views)):
                self._people.reset_view(v)
        self._people_last = frame
        return self._people

    def tracker(self, camera: str, frame: int):
        """The camera's tracker for `frame`: a fresh one unless it last saw the sequence's frame before."""
        from totalcapture.pipeline.detect.holistic import HolisticDetector

        det, last = self._trackers.get(camera, (None, None))
        if det is None or last is None or last != self._previous.get(frame):
            if det is not None:
                det.__exit__(None, None, None)
            det = HolisticDetector(self.settings)
        self._trackers[camera] = (det, frame)
        return det

    def image(self, camera: str, frame: int) -> np.ndarray | None:
        """(height, width, 3) uint8 RGB of `camera` at sequence frame `frame`; None past the end of its video (or
        before its start); `FrameError` when it cannot be read."""
        path = image_path(self.manifest.root, camera, frame)
        if path is not None:
            return read_image_file(path)
        video = self.manifest.videos.get(camera)
        if video is None:
            raise FrameError(f"{Path(self.manifest.root) / 'hdImgs' / camera}: no image for frame {frame} and no video")
        if camera not in self._videos:
            self._videos[camera] = VideoReader(video)
        return self._videos[camera].read(frame + self.manifest.video_offsets.get(camera, 0))


def people_settings(config: DetectConfig):
    """The `PeopleSettings` of a `DetectConfig`."""
    from totalcapture.pipeline.detect.people import PeopleSettings

    return PeopleSettings(
        max_people=config.max_people,
        person_score=config.person_score,
        min_tracking_confidence=config.min_tracking_confidence,
        refine_face_landmarks=config.refine_face_landmarks,
        part_confidence=config.part_confidence,
        tiles=config.tiles,
        from_3d=config.from_3d,
        mask_rounds=config.mask_rounds,
    )


def detect_frame(manifest: SequenceManifest, frame: int, config: DetectConfig, state: DetectState) -> dict:
    """Detect every person (`detect.max_people` > 1; with 1, Holistic's one person) in every fitting camera's image
    of one frame.

    Returns keypoints2d (view, person=max_people, keypoint=137, xyc) float32 pixels of the distorted image +
    confidence (NaN, NaN, 0 = missing), the OpenPose layouts as `ingest` reads them, a view's people first (oldest
    track first), then padding; person_id (view, person) int32 the per-camera track of each (-1 = padding); and
    people_count (view,) int16: people detected, -1 no image (past a video's end, or unreadable: logged). Fails
    the frame only when no camera could be read.
    """
    cams = manifest.rig.fit_cameras
    n_d = config.max_people
    keypoints = np.full((len(cams), n_d, len(TOTAL_137), 3), np.nan, dtype=np.float32)
    keypoints[..., 2] = 0.0
    person_id = np.full((len(cams), n_d), -1, dtype=np.int32)
    count = np.full(len(cams), -1, dtype=np.int16)
    problems = []
    images: list[np.ndarray | None] = []
    for cam in cams:
        try:
            images.append(state.image(cam, frame))
        except FrameError as exc:
            problems.append(str(exc))
            images.append(None)
    if problems and len(problems) == len(cams):
        raise FrameError("; ".join(problems))
    for p in problems:
        log.warning("detect, frame %d: %s (that camera is missing in this frame)", frame, p)
    if n_d > 1:
        keypoints, person_id = state.people(frame).detect(images, frame)
        for v, img in enumerate(images):
            if img is not None:
                count[v] = int((person_id[v] >= 0).sum())
        return {"keypoints2d": keypoints, "person_id": person_id, "people_count": count}
    for v, (cam, img) in enumerate(zip(cams, images)):
        if img is None:
            continue
        found = state.tracker(cam, frame).detect(img)
        count[v] = 0 if found is None else 1
        if found is not None:
            keypoints[v, 0] = found
            person_id[v, 0] = 0
    return {"keypoints2d": keypoints, "person_id": person_id, "people_count": count}


def detect_files(manifest: SequenceManifest, frame: int, config: DetectConfig) -> list[Path]:
    """The images (or videos) one frame reads."""
    out = []
    for cam in manifest.rig.fit_cameras:
        path = image_path(manifest.root, cam, frame)
        out.append(path if path is not None else Path(manifest.videos.get(cam, Path(manifest.root) / "hdImgs" / cam)))
    return out


def detect_block(config: DetectConfig) -> int:
    return config.track_frames


def _detect_sizes(ctx: RunContext, config: DetectConfig) -> dict[str, int]:
    # `person` here: the people of one view (the detector's own number), not the capture's person axis
    return {"view": len(ctx.manifest.rig.fit_cameras), "person": config.max_people, "keypoint": len(TOTAL_137)}
