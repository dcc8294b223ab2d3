"""What a calibration reads from a sequence folder: the people's detections, the board views, the intrinsics.

```
SEQ/openpose/<cam>/<cam>_<frame:08d>_keypoints.json   detections (the built-in detector's, or OpenPose's)
SEQ/calibration/intrinsics/<cam>/                      board views: images, or one video (every N-th frame)
SEQ/calibration/extrinsics/<cam>/                      views of one board several cameras see at the same moments
                                                       (same file names / number in them, or the same video frame)
SEQ/calibration/Calib.toml (or any readable calibration)  intrinsics to reuse when a camera has no board views
SEQ/sequence.yaml                                      video_offsets (declared synchronization)
```
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.schemas.calibration import BoardConfig
from totalcapture.schemas.keypoints import TOTAL_137

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
_OPENPOSE = re.compile(r"^(?P<cam>.+)_(?P<frame>\d+)_keypoints\.json$")
MAX_FX_FY_RATIO = 1.03
"""Board intrinsics with fx / fy further from 1 than this are refused (non-square pixels: an anamorphic video, or
images resized unevenly)."""


# ------------------------------------------------------------------------------------------------ detections
def detection_cameras(seq: Path) -> list[str]:
    """Cameras with an OpenPose folder holding at least one file, sorted."""
    root = Path(seq) / "openpose"
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir() if d.is_dir() and any(d.glob("*_keypoints.json")))


def detection_frames(seq: Path, camera: str) -> dict[int, Path]:
    """Frame -> OpenPose file of one camera of a sequence."""
    return openpose_files(Path(seq) / "openpose" / camera, camera)


def openpose_files(folder: Path, camera: str) -> dict[int, Path]:
    """Frame -> file of the `<camera>_<frame>_keypoints.json` files in a folder."""
    out = {}
    for f in Path(folder).glob("*_keypoints.json"):
        m = _OPENPOSE.match(f.name)
        if m and m["cam"] == camera:
            out[int(m["frame"])] = f
    return out


def read_detections(seq: Path, cameras: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The detections of every camera over the frame range they span.

    Returns frames (frame,) int64 (consecutive, from the first file to the last) and detections
    (frame, view, 137, 3) float64 pixel x, y, confidence (the most confident person; NaN, NaN, 0 where none).
    """
    from totalcapture.pipeline.io.panoptic import read_openpose

    files = {c: detection_frames(seq, c) for c in cameras}
    every = sorted(set().union(*(set(f) for f in files.values())))
    if not every:
        raise InputError(f"{seq}: no OpenPose files in openpose/<camera>/: run `totalcapture detect {seq}` first")
    frames = np.arange(every[0], every[-1] + 1)
    det = np.full((len(frames), len(cameras), len(TOTAL_137), 3), np.nan)
    det[..., 2] = 0.0
    for v, c in enumerate(cameras):
        for f, path in files[c].items():
            try:
                det[f - frames[0], v] = read_openpose(path)[0]
            except FrameError as exc:
                log.warning("%s (frame skipped)", exc)
    return frames, det


# ------------------------------------------------------------------------------------------------ board views
@dataclass
class BoardImages:
    camera: str
    source: str
    """The folder or video the images came from."""
    names: list[str]
    images: list[np.ndarray] = field(repr=False)
    """Grey uint8 images."""
    size: tuple[int, int]
    moments: list[str] = field(default_factory=list)
    """Per image, the moment it shows (`moment_key`): equal across cameras for views taken at the same instant."""


_TRAILING_NUMBER = re.compile(r"(\d+)$")


def moment_key(stem: str) -> str:
    """The moment of a board image from its file name without extension: the number it ends with (leading zeros
    dropped: cam_a_0007 and 7 are the same moment), else the whole name."""
    m = _TRAILING_NUMBER.search(stem)
    return str(int(m.group(1))) if m else stem


def board_folder(seq: Path, camera: str, kind: str = "intrinsics") -> Path:
    """SEQ/calibration/<kind>/<camera>/, kind 'intrinsics' or 'extrinsics'."""
    return Path(seq) / "calibration" / kind / camera


def board_cameras(seq: Path, kind: str = "intrinsics") -> list[str]:
    """Cameras with a folder in SEQ/calibration/<kind>/ (kind 'intrinsics' or 'extrinsics')."""
    root = Path(seq) / "calibration" / kind
    return sorted(d.name for d in root.iterdir() if d.is_dir()) if root.is_dir() else []


def read_board_images(seq: Path, camera: str, every: int, kind: str = "intrinsics") -> BoardImages:
    """The board views of one camera: the images of its folder, or every `every`-th frame of its one video
    (folder SEQ/calibration/<kind>/<camera>/)."""
    import cv2
    from totalcapture.pipeline.io.video import VIDEO_EXTENSIONS, iter_video_frames, video_info

    folder = board_folder(seq, camera, kind)
    files = sorted(p for p in folder.iterdir() if p.is_file())
    images = [p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS]
    videos = [p for p in files if p.suffix.lower() in VIDEO_EXTENSIONS]
    out, names, moments = [], [], []
    if images:
        source = str(folder)
        for p in images:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"camera {camera}: {p}: cannot read the image (unreadable or corrupt)")
            out.append(img)
            names.append(p.name)
            moments.append(moment_key(p.stem))
    elif videos:
        if len(videos) > 1:
            raise InputError(f"camera {camera}: {folder} holds {len(videos)} videos; keep one (or images)")
        info = video_info(videos[0])
        source = str(videos[0])
        for f, img in iter_video_frames(videos[0], 0, info.frames):
            if img is not None and f % every == 0:
                out.append(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
                names.append(f"{videos[0].name}#{f}")
                moments.append(str(f))
        if not out:
            raise InputError(f"camera {camera}: {videos[0]}: no frame could be decoded")
    else:
        raise InputError(f"camera {camera}: {folder} holds no images ({', '.join(IMAGE_EXTENSIONS)}) and no video")
    sizes = sorted({(im.shape[1], im.shape[0]) for im in out})
    if len(sizes) > 1:
        raise InputError(
            f"camera {camera}: board images of different sizes in {folder}: "
            + ", ".join(f"{w}x{h}" for w, h in sizes)
            + "; one camera's views must all have its image size"
        )
    if len(set(moments)) < len(moments):
        dup = sorted({k for k in moments if moments.count(k) > 1})
        raise InputError(
            f"camera {camera}: several board images show moment {dup[0]} ({folder}); name each view once, by "
            "the moment it was taken (the same name or number in every camera)"
        )
    return BoardImages(camera, source, names, out, sizes[0], moments)


# ------------------------------------------------------------------------------------------------ intrinsics
@dataclass
class CameraIntrinsics:
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    source: str
    """'board', or the calibration file reused."""
    board: dict | None = None
    """Board calibration details (views tried / used / rejected, RMS, corners) when from a board."""


def _sizes_hint(images: list[np.ndarray], config: BoardConfig) -> str:
    """For a checkerboard found in no image: which sizes the images do show (a few images searched)."""
    from totalcapture.tasks.calib.board import board_sizes_found

    if config.kind != "checkerboard":
        return ""
    sizes = board_sizes_found(images[:: max(1, len(images) // 6)][:6])
    if not sizes:
        return "; no checkerboard of any size was found (is it in view, sharp and whole?)"
    return (
        "; the images show a board of " + " / ".join(f"{c}x{r}" for c, r in sizes) + " inner corners"
        f": pass --corners {sizes[0][0]}x{sizes[0][1]}"
    )


def board_intrinsics(seq: Path, camera: str, config: BoardConfig) -> CameraIntrinsics:
    """Intrinsics of one camera from its board views; errors name the camera and what was found."""
    from totalcapture.tasks.calib.board import BoardError, calibrate_intrinsics, detect_board

    imgs = read_board_images(seq, camera, config.video_every)
    dets = [detect_board(im, config) for im in imgs.images]
    views = [d.view for d in dets if d.view is not None]
    reasons: dict[str, int] = {}
    for d in dets:
        if d.view is None:
            key = d.reason.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    what = f"{config.corners[0]}x{config.corners[1]} {config.kind}"
    if not views:
        msg = f"camera {camera}: the {what} was found in none of the {len(dets)} images tried ({imgs.source})"
        raise InputError(msg + _sizes_hint(imgs.images, config))
    try:
        res = calibrate_intrinsics(views, imgs.size, config)
    except BoardError as exc:
        rejected = ", ".join(f"{n} {k}" for k, n in sorted(reasons.items()))
        raise InputError(
            f"camera {camera}: {len(views)} usable views of the {what} in {len(dets)} images tried "
            f"({rejected or 'none rejected'}); at least {config.min_views} needed: add views of the board over "
            f"the whole image ({imgs.source})"
        ) from exc
    ratio = res.K[0, 0] / res.K[1, 1]
    if not 1 / MAX_FX_FY_RATIO <= ratio <= MAX_FX_FY_RATIO:
        raise InputError(
            f"camera {camera}: fx / fy = {ratio:.3f} from the board: non-square pixels (an anamorphic video or "
            "unevenly resized images?); the calibration assumes nearly square pixels"
        )
    board = {
        "images": len(dets),
        "usable": len(views),
        "used": len(res.used),
        "rejected": reasons,
        "dropped_outlier_views": len(res.dropped),
        "rms_px": res.rms_px,
        "corners": res.corners,
        "source": imgs.source,
    }
    return CameraIntrinsics(res.K, res.dist, res.size, "board", board)


def board_extrinsic_views(seq: Path, cameras: list[str], config: BoardConfig) -> tuple[list[dict], dict]:
    """Per camera (in `cameras` order), moment -> the board in its view of SEQ/calibration/extrinsics/<camera>/,
    corners in the order every camera agrees on; and per camera what was found (images, found, rejected).

    Raises:
        InputError: a checkerboard whose 180 degree turn looks the same (no common frame), a camera in whose
            views the board is never found (named, with the count of images tried).
    """
    from totalcapture.tasks.calib.board import detect_board

    cols, rows = config.corners
    if config.kind == "checkerboard" and (cols + rows) % 2 == 0:
        raise InputError(
            f"the {cols}x{rows} checkerboard looks the same turned by 180 degrees, so cameras cannot agree on its "
            "corners: camera poses from a board need a checkerboard with an odd and an even number of inner "
            "corners (e.g. 4x7), or a ChArUco board"
        )
    views, info = [], {}
    for c in cameras:
        per: dict = {}
        if c in board_cameras(seq, "extrinsics"):
            imgs = read_board_images(seq, c, config.video_every, "extrinsics")
            reasons: dict[str, int] = {}
            for img, k in zip(imgs.images, imgs.moments):
                d = detect_board(img, config, oriented=True)
                if d.view is None:
                    key = d.reason.split(" (")[0]
                    reasons[key] = reasons.get(key, 0) + 1
                else:
                    per[k] = d.view
            info[c] = {
                "images": len(imgs.images),
                "found": len(per),
                "rejected": reasons,
                "source": imgs.source,
                "size": imgs.size,
            }
            if not per:
                raise InputError(
                    f"camera {c}: the {cols}x{rows} {config.kind} was found in none of the {len(imgs.images)} "
                    f"extrinsic board images tried ({imgs.source}; "
                    + (", ".join(f"{n} {k}" for k, n in sorted(reasons.items())) or "none")
                    + ")"
                    + _sizes_hint(imgs.images, config)
                )
        views.append(per)
    return views, info


def reusable_intrinsics(path: Path | None, seq: Path) -> tuple[dict, str | None]:
    """Camera -> (K, dist, size) of a calibration file (`path`, else the sequence's own if any)."""
    from totalcapture.pipeline.io.calibration_formats import find_calibration, read_cameras

    if path is None:
        found = find_calibration(seq)
        if found is None:
            return {}, None
        path = found[0]
    cams, _ = read_cameras(path)
    return {c.name: (c.K_array, np.asarray(c.distortion), tuple(c.resolution)) for c in cams}, str(path)


def load_intrinsics(seq: Path, cameras: list[str], board: BoardConfig | None, reuse: Path | None):
    """Per camera: from its board views when it has some, else from `reuse` or the sequence's calibration."""
    out: dict[str, CameraIntrinsics] = {}
    with_boards = set(board_cameras(seq))
    known, known_from = reusable_intrinsics(reuse, seq)
    missing = []
    for c in cameras:
        if c in with_boards:
            out[c] = board_intrinsics(seq, c, board or BoardConfig())
        elif c in known:
            K, dist, size = known[c]
            out[c] = CameraIntrinsics(K, dist, size, known_from)
        else:
            missing.append(c)
    if missing:
        raise InputError(
            f"{seq}: no intrinsics for cameras {', '.join(missing)}: put views of a board in "
            f"calibration/intrinsics/<camera>/ (images or a video; --board, --corners, --square-mm describe it), "
            "or give a calibration with them (--intrinsics FILE)"
        )
    _check_video_sizes(seq, out)
    return out


def _check_video_sizes(seq: Path, intr: dict[str, CameraIntrinsics]) -> None:
    from totalcapture.pipeline.io.video import SIZE_TOLERANCE_PX, find_videos, video_info

    for cam, path in find_videos(seq).items():
        if cam not in intr:
            continue
        info = video_info(path)
        w, h = intr[cam].size
        if abs(info.width - w) > SIZE_TOLERANCE_PX or abs(info.height - h) > SIZE_TOLERANCE_PX:
            raise InputError(
                f"camera {cam}: its video {path} is {info.width}x{info.height} but its intrinsics are for "
                f"{w}x{h} images ({intr[cam].source}): calibrate from views at the video's resolution"
            )


__all__ = [
    "BoardImages",
    "CameraIntrinsics",
    "board_cameras",
    "board_extrinsic_views",
    "board_intrinsics",
    "detection_cameras",
    "load_intrinsics",
    "moment_key",
    "read_board_images",
    "read_detections",
]
