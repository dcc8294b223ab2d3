"""Detect people over a sequence's frames and write OpenPose JSON (BODY_25, HAND_21, FACE_70): `totalcapture detect`.

With `DetectorSettings.max_people` > 1 (the default) every person of every image is detected
(`pipeline.detect.people.PeopleDetector`: all cameras of a frame together, so that a person found in some views is
looked for in the others), one JSON entry per person with `person_id` its per-camera track; chunks of consecutive
frames run in parallel processes with `workers > 1`. With 1, MediaPipe Holistic finds the one most prominent person
per camera (one `Holistic` instance per chunk; cameras in parallel processes with `workers > 1`).

Both track from frame to frame within a chunk of consecutive frames. The mapping to the OpenPose layouts is
`totalcapture.tasks.detect.mediapipe_layout`. A frame that cannot be read or detected is recorded as a failure
(camera, frame, message) and the other frames go on; a video shorter than the sequence leaves its last frames
without a file (missing for that camera), logged.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.io.panoptic import OPENPOSE_FIELDS, openpose_path, read_image, write_openpose
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import SequenceManifest
from totalcapture.tasks.detect.mediapipe_layout import holistic_to_total137

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "pip install 'totalcapture[detect]' && pip install --no-deps mediapipe==0.10.14  (its models are in the wheel)"
)


class DetectorMissingError(ImportError):
    """The optional detector extra is not installed."""


def require_mediapipe():
    """The `mediapipe` module, or `DetectorMissingError` with the install command."""
    from totalcapture.pipeline.logs import quiet_native_logs

    quiet_native_logs()  # before mediapipe loads its native libraries (idempotent; -v keeps them verbose)
    try:
        import mediapipe
        from mediapipe.python.solutions import holistic  # noqa: F401
    except ImportError as exc:
        raise DetectorMissingError(f"the built-in detector needs the [detect] extra: {INSTALL_HINT} ({exc})") from exc
    return mediapipe


@dataclass(frozen=True)
class DetectorSettings:
    """Detector options (Holistic's under MediaPipe's names)."""

    max_people: int = 8
    """People per image: 1 = MediaPipe Holistic's one person; more = every person (`pipeline.detect.people`)."""
    model_complexity: int = 1
    """Pose landmark model: 1 ("full") is the one the wheel bundles (0 lite and 2 heavy would be downloaded at run
    time, which this project never does)."""
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    refine_face_landmarks: bool = True
    """478-point face mesh with irises (the pupils of FACE_70)."""
    part_confidence: float = 0.8
    """Confidence given to hand and face points (see `holistic_to_total137`)."""
    person_score: float = 0.2
    """Several people: the person detector's score that starts a track (`PeopleSettings`)."""
    tiles: bool = True
    from_3d: bool = True
    mask_rounds: int = 1
    """Several people: detector on image tiles; look in every view for the people found in others; detect again
    with the people found painted over (`PeopleSettings`)."""

    def people(self):
        """The `pipeline.detect.people.PeopleSettings` of these settings."""
        from totalcapture.pipeline.detect.people import PeopleSettings

        return PeopleSettings(
            max_people=self.max_people,
            person_score=self.person_score,
            min_tracking_confidence=self.min_tracking_confidence,
            refine_face_landmarks=self.refine_face_landmarks,
            part_confidence=self.part_confidence,
            tiles=self.tiles,
            from_3d=self.from_3d,
            mask_rounds=self.mask_rounds,
        )


class HolisticDetector:
    """One MediaPipe Holistic instance (tracking state for one camera); use as a context manager."""

    def __init__(self, settings: DetectorSettings = DetectorSettings(), static_image_mode: bool = False):
        if settings.model_complexity != 1:
            raise ValueError(
                f"model_complexity {settings.model_complexity}: only 1 (the pose model bundled in the mediapipe wheel) "
                "is supported; 0 and 2 would be downloaded at run time"
            )
        mp = require_mediapipe()
        self.settings = settings
        self._holistic = mp.solutions.holistic.Holistic(
            static_image_mode=static_image_mode,
            model_complexity=settings.model_complexity,
            smooth_landmarks=not static_image_mode,
            refine_face_landmarks=settings.refine_face_landmarks,
            min_detection_confidence=settings.min_detection_confidence,
            min_tracking_confidence=settings.min_tracking_confidence,
        )

    def __enter__(self) -> HolisticDetector:
        return self

    def __exit__(self, *exc) -> None:
        self._holistic.close()

    def detect(self, rgb: np.ndarray) -> np.ndarray | None:
        """One image (height, width, 3) uint8 RGB -> (137, 3) float32 TOTAL_137 pixels + confidence, or None."""
        h, w = rgb.shape[:2]
        res = self._holistic.process(np.ascontiguousarray(rgb))
        if res.pose_landmarks is None and res.face_landmarks is None:
            return None
        scale = np.array([w, h], np.float64)

        def xy(lms):
            return None if lms is None else np.array([(p.x, p.y) for p in lms.landmark], np.float64) * scale

        pose = None
        if res.pose_landmarks is not None:
            pose = np.array([(p.x * w, p.y * h, p.visibility) for p in res.pose_landmarks.landmark], np.float64)
        return holistic_to_total137(
            pose,
            xy(res.left_hand_landmarks),
            xy(res.right_hand_landmarks),
            xy(res.face_landmarks),
            (w, h),
            self.settings.part_confidence,
        )


@dataclass
class DetectReport:
    """What a detection run did."""

    written: int = 0
    skipped_existing: int = 0
    missing: list[tuple[str, int]] = field(default_factory=list)
    """(camera, frame) with no image (a video shorter than the sequence)."""
    failures: list[tuple[str, int, str]] = field(default_factory=list)
    """(camera, frame, message) of frames that could not be read or detected."""

    def merge(self, other: DetectReport) -> None:
        self.written += other.written
        self.skipped_existing += other.skipped_existing
        self.missing += other.missing
        self.failures += other.failures

    def summary(self) -> str:
        lines = [
            f"detect: wrote {self.written} OpenPose files, kept {self.skipped_existing} existing, "
            f"{len(self.missing)} camera-frames without an image, {len(self.failures)} failed"
        ]
        lines += [f"  camera {c}, frame {f}: {m}" for c, f, m in self.failures[:20]]
        return "\n".join(lines)


def _frames_of_camera(manifest: SequenceManifest, camera: str, frames: list[int]) -> Iterable[tuple[int, object]]:
    """(frame, RGB image | None if missing | FrameError) in order, for one camera."""
    from totalcapture.pipeline.io.video import iter_video_frames

    video = manifest.videos.get(camera)
    if video is not None:
        off = manifest.video_offsets.get(camera, 0)
        lo, hi = frames[0], frames[-1] + 1
        wanted = set(frames)
        for f_video, img in iter_video_frames(video, lo + off, hi + off):
            f = f_video - off
            if f in wanted:
                yield f, img
        return
    for f in frames:
        try:
            yield f, read_image(manifest.root, camera, f)
        except FrameError as exc:
            yield f, exc


def detect_camera(
    manifest: SequenceManifest,
    camera: str,
    frames: list[int],
    settings: DetectorSettings = DetectorSettings(),
    overwrite: bool = False,
    chunk_frames: int = 0,
    progress=None,
) -> DetectReport:
    """Detect one camera's `frames` (consecutive chunks of `chunk_frames`, 0 = one chunk), writing OpenPose JSON."""
    report = DetectReport()
    todo = [f for f in frames if overwrite or not openpose_path(manifest.root, camera, f).exists()]
    report.skipped_existing = len(frames) - len(todo)
    if not todo:
        return report
    size = chunk_frames if chunk_frames > 0 else len(todo)
    for c0 in range(0, len(todo), size):
        chunk = todo[c0 : c0 + size]
        with HolisticDetector(settings) as det:
            for f, img in _frames_of_camera(manifest, camera, chunk):
                if isinstance(img, FrameError):
                    report.failures.append((camera, f, str(img)))
                elif img is None:
                    report.missing.append((camera, f))
                else:
                    try:
                        kp = det.detect(img)
                        write_openpose(openpose_path(manifest.root, camera, f), [] if kp is None else [kp])
                        report.written += 1
                    except Exception as exc:  # a detector failure is a per-frame failure
                        report.failures.append((camera, f, f"{type(exc).__name__}: {exc}"))
                if progress is not None:
                    progress.update(1)
    if report.missing:
        log.warning(
            "camera %s: %d frames have no image (video shorter than the sequence): treated as missing",
            camera,
            len(report.missing),
        )
    return report


def write_openpose_people(path: str | Path, people: list[np.ndarray], ids: list[int]) -> None:
    """OpenPose JSON of several people (each (137, 3); NaN / confidence 0 written 0,0,0) with their `person_id`."""
    import json

    entries = []
    for kp, pid in zip(people, ids):
        kp = np.where(np.isfinite(kp) & (kp[:, 2:3] > 0), kp, 0.0)
        entry = {"person_id": [int(pid)]}
        for name, part, _n in OPENPOSE_FIELDS:
            entry[name] = [round(float(v), 3) for v in kp[TOTAL_137.slices[part]].reshape(-1)]
        entries.append(entry)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"version": 1.3, "people": entries}))


def detect_people_frames(
    manifest: SequenceManifest,
    cameras: list[str],
    frames: list[int],
    settings: DetectorSettings,
    overwrite: bool = False,
    chunk_frames: int = 0,
    progress=None,
) -> DetectReport:
    """Every person of `cameras` over `frames` (consecutive chunks of `chunk_frames`, 0 = one chunk; a fresh
    `PeopleDetector` per chunk and wherever a frame does not follow the previous one), writing OpenPose JSON. A
    frame is detected when a camera lacks its file (or `overwrite`); existing files are kept unless `overwrite`."""
    from totalcapture.pipeline.detect.people import PeopleDetector

    report = DetectReport()
    todo = [f for f in frames if overwrite or not all(openpose_path(manifest.root, c, f).exists() for c in cameras)]
    report.skipped_existing = (len(frames) - len(todo)) * len(cameras)
    if not todo:
        return report
    try:
        cams = manifest.rig.arrays(tuple(cameras))
    except KeyError:
        cams = None  # cameras without calibration: no 3D proposals
    previous = dict(zip(manifest.frames[1:], manifest.frames[:-1]))
    size = chunk_frames if chunk_frames > 0 else len(todo)
    for c0 in range(0, len(todo), size):
        chunk = todo[c0 : c0 + size]
        with PeopleDetector(len(cameras), settings.people(), cams) as det, _Images(manifest) as reader:
            last = None
            for f in chunk:
                if last is not None and previous.get(f) != last:
                    for v in range(len(cameras)):
                        det.reset_view(v)
                last = f
                images = []
                for cam in cameras:
                    try:
                        img = reader.image(cam, f)
                    except FrameError as exc:
                        img = None
                        report.failures.append((cam, f, str(exc)))
                    else:
                        if img is None:
                            report.missing.append((cam, f))
                    images.append(img)
                try:
                    kp, ids = det.detect(images, f)
                except Exception as exc:  # a detector failure is a per-frame failure
                    report.failures += [(cam, f, f"{type(exc).__name__}: {exc}") for cam in cameras]
                    continue
                for v, cam in enumerate(cameras):
                    path = openpose_path(manifest.root, cam, f)
                    if images[v] is None or (path.exists() and not overwrite):
                        continue
                    keep = np.flatnonzero(ids[v] >= 0)
                    write_openpose_people(path, list(kp[v, keep]), ids[v, keep].tolist())
                    report.written += 1
                if progress is not None:
                    progress.update(len(cameras))
    return report


class _Images:
    """Images of a sequence by camera and frame: image files, or videos decoded in order (one reader per camera;
    None past a video's end)."""

    def __init__(self, manifest: SequenceManifest):
        self.manifest = manifest
        self._videos: dict = {}

    def __enter__(self) -> _Images:
        return self

    def __exit__(self, *exc) -> None:
        for video in self._videos.values():
            video.close()
        self._videos.clear()

    def image(self, camera: str, frame: int) -> np.ndarray | None:
        from totalcapture.pipeline.io.panoptic import image_path, read_image_file
        from totalcapture.pipeline.io.video import VideoReader

        path = image_path(self.manifest.root, camera, frame)
        if path is not None:
            return read_image_file(path)
        video = self.manifest.videos.get(camera)
        if video is None:
            return read_image(self.manifest.root, camera, frame)  # the FrameError naming what is missing
        if camera not in self._videos:
            self._videos[camera] = VideoReader(video)
        return self._videos[camera].read(frame + self.manifest.video_offsets.get(camera, 0))


def _detect_people_job(args) -> DetectReport:
    manifest, cameras, frames, settings, overwrite, chunk_frames = args
    return detect_people_frames(manifest, cameras, frames, settings, overwrite, chunk_frames)


def _detect_camera_job(args) -> DetectReport:
    manifest, camera, frames, settings, overwrite, chunk_frames = args
    return detect_camera(manifest, camera, frames, settings, overwrite, chunk_frames)


def detect_sequence(
    manifest: SequenceManifest,
    cameras: list[str] | None = None,
    frames: list[int] | None = None,
    settings: DetectorSettings = DetectorSettings(),
    overwrite: bool = False,
    chunk_frames: int = 0,
    workers: int = 1,
    progress: bool = True,
) -> DetectReport:
    """Detect every camera (default: fitting + evaluation cameras that have images or a video) over `frames`."""
    require_mediapipe()
    from tqdm import tqdm

    root = Path(manifest.root)
    if cameras is None:
        cams = list(manifest.rig.fit_cameras) + list(manifest.rig.eval_cameras)
        cameras = [c for c in cams if c in manifest.videos or (root / "hdImgs" / c).is_dir()]
    if not cameras:
        raise FrameError(f"{root}: no camera has images (hdImgs/<cam>/) or a video to detect")
    frames = list(manifest.frames if frames is None else frames)
    report = DetectReport()
    bar = tqdm(total=len(cameras) * len(frames), desc="detect", unit="img", disable=not progress)
    try:
        if settings.max_people > 1:
            size = chunk_frames if chunk_frames > 0 else len(frames)
            chunks = [frames[i : i + size] for i in range(0, len(frames), size)]
            if workers <= 1 or len(chunks) == 1:
                report.merge(detect_people_frames(manifest, cameras, frames, settings, overwrite, chunk_frames, bar))
            else:
                jobs = [(manifest, cameras, ch, settings, overwrite, chunk_frames) for ch in chunks]
                with ProcessPoolExecutor(max_workers=workers) as pool:
                    for r, ch in zip(pool.map(_detect_people_job, jobs), chunks):
                        report.merge(r)
                        bar.update(len(ch) * len(cameras))
        elif workers <= 1 or len(cameras) == 1:
            for cam in cameras:
                report.merge(detect_camera(manifest, cam, frames, settings, overwrite, chunk_frames, bar))
        else:
            jobs = [(manifest, cam, frames, settings, overwrite, chunk_frames) for cam in cameras]
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for r in pool.map(_detect_camera_job, jobs):
                    report.merge(r)
                    bar.update(len(frames))
    finally:
        bar.close()
    return report
