"""Videos instead of image folders: one video per camera, decoded lazily with OpenCV (no extraction to disk).

Layouts recognised (docs/architecture.md#formats-and-units): Panoptic ``SEQ/hdVideos/hd_00_XX.mp4`` (camera
``00_XX``), and Pose2Sim / EasyMocap ``SEQ/videos/<camera>.<ext>``. A sequence frame ``f`` of camera ``c`` is video
frame ``f + offset[c]`` (`video_offsets` in sequence.yaml, for unsynchronized starts); frames beyond a video's end
are missing for that camera.
"""

from __future__ import annotations

import collections
import logging
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, InputError

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
_PANOPTIC_VIDEO = re.compile(r"^hd_(?P<cam>\d{2}_\d{2})\.mp4$")
SIZE_TOLERANCE_PX = 16
"""A calibration's image size may differ from its video's by this much (encoder padding, 1080 -> 1088): a warning;
more is an error."""


@dataclass(frozen=True)
class VideoInfo:
    """What a video's container says about it."""

    path: str
    frames: int
    """Number of frames (as reported by the container; decoding may find fewer)."""
    width: int
    height: int
    fps: float


def find_videos(root: str | Path) -> dict[str, Path]:
    """Camera name -> video file of a sequence folder (Panoptic ``hdVideos/`` or ``videos/``); empty when none."""
    root = Path(root)
    out: dict[str, Path] = {}
    hd = root / "hdVideos"
    if hd.is_dir():
        for f in sorted(hd.iterdir()):
            m = _PANOPTIC_VIDEO.match(f.name)
            if m:
                out[m["cam"]] = f
    vids = root / "videos"
    if vids.is_dir():
        for f in sorted(vids.iterdir()):
            if f.suffix.lower() in VIDEO_EXTENSIONS and f.is_file():
                if f.stem in out:
                    raise InputError(f"{root}: camera {f.stem!r} has two videos: {out[f.stem]} and {f}")
                out[f.stem] = f
    return out


def _open(path: Path):
    import cv2

    if not Path(path).is_file():
        raise InputError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open the video (unreadable or corrupt)")
    return cap


def video_info(path: str | Path) -> VideoInfo:
    """Frame count, size and rate of a video; an unreadable or corrupt file is an `InputError` naming it."""
    import cv2

    cap = _open(Path(path))
    try:
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        ok, img = cap.read()
    finally:
        cap.release()
    if not ok or img is None or frames <= 0 or width <= 0:
        raise InputError(f"{path}: the video has no decodable frame (corrupt or empty)")
    return VideoInfo(str(path), frames, width, height, fps)


_OPEN_READERS = threading.local()
OPEN_READERS = 64
"""Videos a thread keeps open (`thread_reader`: cameras x sequences it reads; the oldest closed beyond that)."""


def thread_reader(path: str | Path) -> VideoReader:
    """This thread's open `VideoReader` of `path`, opened on first use and kept (up to `OPEN_READERS`, keyed by the
    file's path, size, modification time and inode, so a rewritten file is opened again): reading a camera's frames
    in order decodes each once instead of opening the video and seeking to every frame (about 40 ms a 1080p
    frame). `InputError` naming a missing or unreadable file."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return VideoReader(path)  # raises the error naming the file
    key = (str(path), st.st_size, st.st_mtime_ns, st.st_ino)
    readers = _OPEN_READERS.__dict__.setdefault("readers", collections.OrderedDict())
    video = readers.pop(key, None)
    if video is None:
        video = VideoReader(path)
    readers[key] = video
    while len(readers) > OPEN_READERS:
        readers.popitem(last=False)[1].close()
    return video


def read_video_frame(path: str | Path, index: int) -> np.ndarray:
    """Decode one frame (video frame number `index`) as (height, width, 3) uint8 RGB from this thread's open
    reader (`thread_reader`); `FrameError` if absent."""
    if index < 0:
        raise FrameError(f"{path}: frame {index} is before the start of the video")
    img = thread_reader(path).read(index)
    if img is None:
        raise FrameError(f"{path}: no frame {index} (the video is shorter, or the frame is corrupt)")
    return img


class VideoReader:
    """One open video read mostly in order: `read(i)` decodes video frame i as RGB, seeking only when i is not the
    frame after the last one read; None past the end (or before 0). Use as a context manager, or `close()`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._cap = _open(self.path)
        self._next, self._ended = 0, False

    @property
    def next_index(self) -> int:
        """The frame `read` decodes without seeking."""
        return self._next

    def read(self, index: int) -> np.ndarray | None:
        import cv2

        if index < 0:
            return None
        if index != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, int(index))
            self._ended = False
        ok, img = (False, None) if self._ended else self._cap.read()
        self._next, self._ended = index + 1, not ok or img is None
        return None if self._ended else img[:, :, ::-1].copy()

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def iter_video_frames(path: str | Path, start: int, stop: int) -> Iterator[tuple[int, np.ndarray | None]]:
    """Decode frames ``start .. stop-1`` in order (one seek, then sequential reads), RGB; None past the end."""
    with VideoReader(path) as video:
        for i in range(start, stop):
            yield i, video.read(i)


def check_video_size(camera: str, calib_size: tuple[int, int], info: VideoInfo) -> None:
    """Compare a camera's calibrated image size with its video's: a few pixels off warns, more is an error."""
    dw, dh = abs(calib_size[0] - info.width), abs(calib_size[1] - info.height)
    if dw == 0 and dh == 0:
        return
    msg = (
        f"camera {camera!r}: the calibration says {calib_size[0]}x{calib_size[1]} px, its video {info.path} is "
        f"{info.width}x{info.height} px"
    )
    if max(dw, dh) <= SIZE_TOLERANCE_PX:
        log.warning("%s (encoder padding?); using the calibration", msg)
        return
    raise InputError(f"{msg}: wrong calibration for this video, or a rotated / rescaled video")


_SIZE_WARNED: set[tuple[str, int, int, int, int]] = set()


def match_calibration_size(image: np.ndarray, calib_size: tuple[int, int], camera: str, where: str) -> np.ndarray:
    """`image` (H, W[, C]) brought to the calibrated (width, height): up to `SIZE_TOLERANCE_PX` larger is cropped
    (bottom / right), smaller is padded by repeating the last row / column (decoders differ on encoder padding:
    1088 rows stored, 1080 shown), with one warning per camera and size; more than that raises `FrameError` naming
    `where`. Pixel coordinates are unchanged (the origin is the top-left corner either way)."""
    w, h = (int(x) for x in calib_size)
    ih, iw = image.shape[:2]
    if (iw, ih) == (w, h):
        return image
    if max(abs(iw - w), abs(ih - h)) > SIZE_TOLERANCE_PX:
        raise FrameError(f"{where}: image is {iw}x{ih} but camera {camera} is calibrated for {w}x{h}")
    key = (camera, iw, ih, w, h)
    if key not in _SIZE_WARNED:
        _SIZE_WARNED.add(key)
        log.warning(
            "camera %s: images are %dx%d, the calibration %dx%d (encoder padding?): %s to the calibration",
            camera,
            iw,
            ih,
            w,
            h,
            "cropped" if iw >= w and ih >= h else "cropped / padded",
        )
    out = image[:h, :w]
    pad = [(0, h - out.shape[0]), (0, w - out.shape[1])] + [(0, 0)] * (image.ndim - 2)
    if pad[0][1] or pad[1][1]:
        out = np.pad(out, pad, mode="edge")
    return np.ascontiguousarray(out)


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    """Write RGB frames (height, width, 3) uint8 as an MP4 (mp4v) video; returns the path."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not out.isOpened():
        raise OSError(f"{path}: cannot open a video writer")
    try:
        for img in frames:
            out.write(np.ascontiguousarray(img[:, :, ::-1]))
    finally:
        out.release()
    return path
