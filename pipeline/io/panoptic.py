"""Readers and writers of the CMU Panoptic Studio layout (docs/architecture.md#formats-and-units) and OpenPose JSON.

Everything read is converted to metres at this boundary; every problem is reported with the path.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_point_cloud, write_point_cloud
from totalcapture.schemas.camera import Camera, CameraRig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import Modalities, SequenceManifest, SequenceOverrides

log = logging.getLogger(__name__)

OPENPOSE_FIELDS = (
    ("pose_keypoints_2d", "body25", 25),
    ("hand_left_keypoints_2d", "hand_left", 21),
    ("hand_right_keypoints_2d", "hand_right", 21),
    ("face_keypoints_2d", "face70", 70),
)
_OPENPOSE_NAME = re.compile(r"^(?P<cam>.+)_(?P<frame>\d{8})_keypoints\.json$")


def read_text(path: Path, what: str = "file") -> str:
    """A text file as UTF-8 (a byte-order mark is dropped); unreadable or non-UTF-8 files are an `InputError`
    naming the file and the problem (not found, permission denied, a symlink loop, the offending byte)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        hint = " (it looks like UTF-16)" if data[:2] in (b"\xff\xfe", b"\xfe\xff") else ""
        raise InputError(
            f"{path}: {what} is not UTF-8 text: byte 0x{data[exc.start]:02x} at offset {exc.start}{hint}"
        ) from None


def yaml_problem(exc: Exception) -> str:
    """' at line L column C: problem' of a YAML parse error, on one line."""
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
    problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
    return f"{where}: {problem}"


def _load_json(path: Path) -> object:
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        cut = exc.pos >= len(text.rstrip()) or exc.msg.startswith("Unterminated string")
        what = "truncated" if cut else "malformed"
        raise InputError(f"{path}: {what} JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from exc
    except RecursionError:
        raise InputError(f"{path}: malformed JSON (nested too deeply)") from None


# --------------------------------------------------------------------------------------------- calibration
def read_calibration(path: str | Path, unit_scale: float) -> list[Camera]:
    """Read a Panoptic `calibration_<seq>.json`; t is converted to metres by `unit_scale`."""
    path = Path(path)
    data = _load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise InputError(f"{path}: expected an object with a 'cameras' list")
    cameras = []
    for i, entry in enumerate(data["cameras"]):
        where = f"{path}: cameras[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: expected an object, got {type(entry).__name__}")
        name = entry.get("name")
        if name is not None:
            where += f" (name {name!r})"
        missing = [k for k in ("name", "K", "R", "t", "resolution") if k not in entry]
        if missing:
            raise InputError(f"{where}: missing keys {missing}")
        try:
            K = np.asarray(entry["K"], dtype=np.float64)
            R = np.asarray(entry["R"], dtype=np.float64)
            t = np.asarray(entry["t"], dtype=np.float64).reshape(-1)
            dist = np.asarray(entry.get("distCoef", [0, 0, 0, 0, 0]), dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputError(f"{where}: non-numeric calibration values ({exc})") from exc
        for key, arr, shape in (("K", K, (3, 3)), ("R", R, (3, 3)), ("t", t, (3,))):
            if arr.shape != shape:
                raise InputError(f"{where}: {key} has shape {arr.shape}, expected {shape}")
        if dist.shape[0] not in (4, 5, 8):
            raise InputError(f"{where}: distCoef has {dist.shape[0]} values, expected 5 (k1 k2 p1 p2 k3)")
        dist = np.concatenate([dist, np.zeros(5)])[:5] if dist.shape[0] < 5 else dist[:5]
        try:
            cameras.append(
                Camera(
                    name=str(name),
                    K=K.tolist(),
                    distortion=tuple(dist.tolist()),
                    R=R.tolist(),
                    t=tuple((t * unit_scale).tolist()),
                    resolution=tuple(int(v) for v in entry["resolution"]),
                )
            )
        except ValidationError as exc:
            raise InputError(f"{where}: {_first_error(exc)}") from exc
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputError(f"{where}: {exc}") from exc
    if not cameras:
        raise InputError(f"{path}: the calibration lists no cameras")
    return cameras


def write_calibration(path: str | Path, cameras: list[Camera], unit_scale: float, source: str = "totalcapture") -> None:
    """Write cameras (metres) as a Panoptic calibration JSON in units of `unit_scale` metres."""
    out = []
    for c in cameras:
        panel, _, node = c.name.partition("_")
        out.append(
            {
                "name": c.name,
                "type": "hd",
                "resolution": list(c.resolution),
                "panel": int(panel) if panel.isdigit() else 0,
                "node": int(node) if node.isdigit() else 0,
                "K": [list(r) for r in c.K],
                "distCoef": list(c.distortion),
                "R": [list(r) for r in c.R],
                "t": [[v / unit_scale] for v in c.t],
            }
        )
    Path(path).write_text(json.dumps({"calibDataSource": source, "cameras": out}, indent=1))


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc + ': ' if loc else ''}{err['msg']}"


# --------------------------------------------------------------------------------------------- openpose
def openpose_path(root: str | Path, camera: str, frame: int) -> Path:
    return Path(layout.openpose_file(root, camera, frame))


def read_openpose(path: str | Path) -> tuple[np.ndarray, int]:
    """Read one OpenPose JSON file.

    Returns:
        keypoints: (137, 3) float32 pixel x, y, confidence in the TOTAL_137 layout of the person with the highest
            mean body confidence; missing (`0,0,0`) entries are NaN, NaN, 0.
        people: number of `people` entries in the file.
    """
    parsed = _parse_openpose(path)
    out = np.full((len(TOTAL_137), 3), np.nan, dtype=np.float32)
    out[:, 2] = 0.0
    if not parsed:
        return out, 0
    best = int(np.argmax(_body_confidence(np.stack(parsed))))
    kp = parsed[best]
    missing = (kp[:, 2] <= 0) | ((kp[:, 0] == 0) & (kp[:, 1] == 0))
    out[~missing] = kp[~missing]
    return out, len(parsed)


def read_openpose_people(path: str | Path, max_people: int | None = None) -> tuple[np.ndarray, int]:
    """Read every person of one OpenPose JSON file.

    Returns:
        keypoints: (person, 137, 3) float32 pixel x, y, confidence in the TOTAL_137 layout, in file order; missing
            (`0,0,0`) entries are NaN, NaN, 0. With `max_people`, a file listing more keeps the `max_people` of
            highest mean body confidence (in file order; the others are logged).
        people: number of `people` entries in the file.
    """
    parsed = _parse_openpose(path)
    if not parsed:
        return np.zeros((0, len(TOTAL_137), 3), np.float32), 0
    kp = np.stack(parsed)
    if max_people is not None and len(parsed) > max_people:
        keep = np.sort(np.argsort(-_body_confidence(kp), kind="stable")[:max_people])
        log.warning(
            "%s: %d people, more than max_detections_per_view = %d; kept the most confident %s",
            path,
            len(parsed),
            max_people,
            keep.tolist(),
        )
        kp = kp[keep]
    missing = (kp[..., 2] <= 0) | ((kp[..., 0] == 0) & (kp[..., 1] == 0))
    kp[missing] = (np.nan, np.nan, 0.0)
    return kp.astype(np.float32), len(parsed)


def _body_confidence(people: np.ndarray) -> np.ndarray:
    """(person,) mean body confidence of (person, 137, 3) keypoints as parsed (missing = 0)."""
    return people[:, TOTAL_137.slices["body25"], 2].mean(axis=1)


def _parse_openpose(path: str | Path) -> list[np.ndarray]:
    """The `people` of one OpenPose JSON file as (137, 3) float64 arrays in the TOTAL_137 layout, as written
    (missing = 0, 0, 0); malformed entries raise `FrameError` naming the file, person and field."""
    path = Path(path)
    data = _load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("people", None), list):
        raise FrameError(f"{path}: expected an object with a 'people' list")
    parsed = []
    for p_idx, person in enumerate(data["people"]):
        if not isinstance(person, dict):
            raise FrameError(f"{path}: people[{p_idx}] is not an object")
        kp = np.zeros((len(TOTAL_137), 3), dtype=np.float64)
        for field, part, n in OPENPOSE_FIELDS:
            values = person.get(field)
            if values is None or (isinstance(values, list) and len(values) == 0):
                continue
            try:
                arr = np.asarray(values, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError, OverflowError):
                raise FrameError(f"{path}: people[{p_idx}].{field} is not a list of numbers") from None
            if arr.shape[0] != 3 * n:
                raise FrameError(
                    f"{path}: people[{p_idx}].{field} has {arr.shape[0]} values, expected {3 * n} ({n} x, y, c)"
                )
            if not np.all(np.isfinite(arr)):
                raise FrameError(f"{path}: people[{p_idx}].{field} contains NaN or infinite values")
            kp[TOTAL_137.slices[part]] = arr.reshape(n, 3)
        parsed.append(kp)
    return parsed


def write_openpose(path: str | Path, people: list[np.ndarray]) -> None:
    """Write OpenPose JSON; `people` is a list of (137, 3) arrays (NaN / conf 0 = missing, written as 0,0,0)."""
    entries = []
    for kp in people:
        kp = np.where(np.isfinite(kp) & (kp[:, 2:3] > 0), kp, 0.0)
        entry = {"person_id": [-1]}
        for field, part, _n in OPENPOSE_FIELDS:
            entry[field] = [round(float(v), 3) for v in kp[TOTAL_137.slices[part]].reshape(-1)]
        entries.append(entry)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"version": 1.3, "people": entries}))


# --------------------------------------------------------------------------------------------- point clouds
def read_pointcloud(path: str | Path, unit_scale: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a sequence's PLY point cloud (`pipeline.io.meshes`); returns points (N, 3) metres and normals (N, 3)
    or None. A missing, empty or unreadable file is a `FrameError` naming it."""
    try:
        pts, nrm = read_point_cloud(path)
    except (FileNotFoundError, ValueError) as exc:
        raise FrameError(str(exc)) from exc
    with np.errstate(invalid="ignore"):  # non-finite points are dropped by the pointcloud stage
        return pts * unit_scale, nrm


def write_pointcloud(
    path: str | Path, points: np.ndarray, normals: np.ndarray | None, unit_scale: float, dtype=np.float64
) -> None:
    """Write points (N, 3) metres (+ normals) as binary PLY in units of `unit_scale` metres, stored as `dtype`."""
    nrm = None if normals is None else np.asarray(normals, dtype)
    write_point_cloud(path, (np.asarray(points, np.float64) / unit_scale).astype(dtype), nrm)


# --------------------------------------------------------------------------------------------- images
def image_path(root: str | Path, camera: str, frame: int) -> Path | None:
    base = Path(root) / "hdImgs" / camera / f"{camera}_{frame:08d}"
    for ext in (".jpg", ".png"):
        if base.with_suffix(ext).exists():
            return base.with_suffix(ext)
    return None


def read_image(root: str | Path, camera: str, frame: int) -> np.ndarray:
    """Read one colour image as (height, width, 3) uint8 RGB: from `hdImgs/<cam>/`, else decoded from the camera's
    video (frame + its `video_offsets` entry)."""
    path = image_path(root, camera, frame)
    if path is None:
        from totalcapture.pipeline.io.video import find_videos, read_video_frame

        video = find_videos(root).get(camera)
        if video is not None:
            offset = read_sequence_yaml(Path(root) / "sequence.yaml").video_offsets.get(camera, 0)
            return read_video_frame(video, frame + offset)
        raise FrameError(f"{Path(root) / 'hdImgs' / camera}: no image for frame {frame} (.jpg or .png) and no video")
    return read_image_file(path)


def read_image_file(path: str | Path) -> np.ndarray:
    """One image file as (height, width, 3) uint8 RGB; `FrameError` if it cannot be decoded."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameError(f"{path}: cannot decode image")
    return img[:, :, ::-1].copy()


# --------------------------------------------------------------------------------------------- sequence
def read_sequence_yaml(path: Path) -> SequenceOverrides:
    if not path.exists() and not path.is_symlink():
        return SequenceOverrides()
    try:
        data = yaml.safe_load(read_text(path)) or {}
    except (yaml.YAMLError, RecursionError) as exc:
        raise InputError(f"{path}: not valid YAML{yaml_problem(exc)}") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping, got {type(data).__name__}")
    known = set(SequenceOverrides.model_fields)
    for key in sorted(map(str, set(data) - known)):
        log.warning("%s: unknown key %r ignored (known: %s)", path, key, ", ".join(sorted(known)))
    try:
        return SequenceOverrides.model_validate({k: v for k, v in data.items() if k in known})
    except ValidationError as exc:
        raise InputError(f"{path}: {_first_error(exc)}") from exc


def discover_sequence(root: str | Path) -> SequenceManifest:
    """Scan a sequence directory; whole-sequence problems raise `InputError` before any compute.

    Recognised without a `sequence.yaml`: a calibration in any format of `pipeline.io.calibration_formats`
    (Panoptic JSON, Pose2Sim / anipose TOML, EasyMocap intri/extri.yml, OpenCV YAML per camera), OpenPose JSON
    detections, and images (`hdImgs/<cam>/`) or one video per camera (`hdVideos/hd_00_XX.mp4`, `videos/<cam>.<ext>`).
    A sequence with images or videos but no detections yet is valid (`modalities.openpose` false: run
    `totalcapture detect` first). When nothing matches, the error lists what was found.
    """
    from totalcapture.pipeline.io.calibration_formats import check_units, find_calibration, read_cameras
    from totalcapture.pipeline.io.video import check_video_size, find_videos, video_info

    root = Path(root).resolve()
    if not root.is_dir():
        raise InputError(f"{root}: sequence directory not found")
    overrides = read_sequence_yaml(root / "sequence.yaml")
    found_calib = find_calibration(root)
    if found_calib is None:
        listing = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())[:30]
        raise InputError(
            f"{root}: no calibration found: no calibration_<seq>.json, calibration/*.toml or Calib*.toml, "
            f"calibration/intri.yml + extri.yml or calibration/<cam>.yml; the folder holds: {listing}"
        )
    calib, calib_format = found_calib
    name = calib.stem[len("calibration_") :] if calib_format == "panoptic" else root.name
    videos_all = find_videos(root)
    infos = {}
    for cam, path in videos_all.items():
        try:
            infos[cam] = video_info(path)
        except InputError as exc:
            if overrides.on_bad_video == "fail":
                raise InputError(f"{exc} (camera {cam}; set `on_bad_video: skip` in sequence.yaml to skip it)") from exc
            log.warning("%s; camera %s skipped (on_bad_video: skip)", exc, cam)
    sizes = {cam: (i.width, i.height) for cam, i in infos.items()}
    cameras, units = read_cameras(calib, calib_format, overrides.units, sizes)
    where = f"{calib}" + (f" (units: {units} from {root / 'sequence.yaml'})" if overrides.units else "")
    if overrides.units is None:
        check_units(cameras, units, where)
    else:
        try:
            check_units(cameras, units, where)
        except InputError as exc:
            log.warning("%s", exc)
    known = {c.name for c in cameras}
    unknown_videos = sorted(set(videos_all) - known)
    if unknown_videos:
        raise InputError(
            f"{root}: videos of cameras the calibration {calib.name} lacks: {unknown_videos}; "
            f"calibrated cameras: {sorted(known)}"
        )
    for cam, info in infos.items():
        check_video_size(cam, next(c.resolution for c in cameras if c.name == cam), info)
    offsets = {c: int(overrides.video_offsets.get(c, 0)) for c in infos}
    unknown_offsets = sorted(set(overrides.video_offsets) - set(infos))
    if unknown_offsets:
        log.warning(
            "%s: video_offsets for cameras without a video ignored: %s", root / "sequence.yaml", unknown_offsets
        )

    op_root = root / "openpose"
    found: dict[str, set[int]] = {}
    if op_root.is_dir():
        for cam_dir in sorted(p for p in op_root.iterdir() if p.is_dir()):
            frames = set()
            for f in cam_dir.iterdir():
                m = _OPENPOSE_NAME.match(f.name)
                if m is None or m["cam"] != cam_dir.name:
                    continue
                frames.add(int(m["frame"]))
            if frames:
                found[cam_dir.name] = frames
    unknown = sorted(set(found) - known)
    if unknown:
        raise InputError(
            f"{op_root}: detections for cameras the calibration {calib.name} lacks: {unknown}; "
            f"calibrated cameras: {sorted(known)}"
        )
    has_openpose = bool(found)
    if not has_openpose:
        # Nothing detected yet: the frames come from the videos or images (to be detected by `totalcapture detect`).
        for cam, info in infos.items():
            found[cam] = set(range(max(0, -offsets[cam]), info.frames - offsets[cam]))
        for cam in known - set(found):
            imgs = _image_frames(root, cam)
            if imgs:
                found[cam] = imgs
        if not found:
            listing = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())[:30]
            raise InputError(
                f"{root}: empty sequence: no OpenPose files under {op_root}/<camera>/, no videos (hdVideos/hd_00_XX.mp4, "
                f"videos/<camera>.mp4) and no images (hdImgs/<camera>/); the folder holds: {listing}"
            )

    fit = (
        overrides.fit_cameras
        if overrides.fit_cameras is not None
        else tuple(c.name for c in cameras if c.name in found and c.name not in overrides.eval_cameras)
    )
    try:
        rig = CameraRig(cameras=tuple(cameras), fit_cameras=tuple(fit), eval_cameras=overrides.eval_cameras)
    except ValidationError as exc:
        raise InputError(f"{root / 'sequence.yaml'}: {_first_error(exc)}") from exc
    if len(rig.fit_cameras) < 2:
        raise InputError(f"{root}: at least 2 fitting cameras are needed, found {list(rig.fit_cameras)}")

    all_frames = set().union(*(found.get(c, set()) for c in rig.fit_cameras))
    what = "OpenPose file" if has_openpose else "video frame or image"
    if overrides.frames is not None:
        absent = sorted(set(overrides.frames) - all_frames)
        if absent:
            raise InputError(
                f"{root / 'sequence.yaml'}: frames {absent[:10]}{'...' if len(absent) > 10 else ''} "
                f"have no {what} in any fitting camera"
            )
        frames = sorted(set(overrides.frames))
    else:
        frames = sorted(all_frames)
    if not frames:
        raise InputError(f"{root}: empty sequence: the fitting cameras have no {what}s")
    frame_set = set(frames)
    for cam in rig.fit_cameras:
        if cam in infos and not has_openpose:
            beyond = len(frame_set - found[cam])
            if beyond:
                log.warning(
                    "%s: video %s is shorter than the sequence: %d frames missing for camera %s",
                    root,
                    infos[cam].path,
                    beyond,
                    cam,
                )
    n_files = sum(len(found.get(c, set()) & frame_set) for c in rig.fit_cameras) if has_openpose else 0
    n_missing = len(frames) * len(rig.fit_cameras) - n_files if has_openpose else 0
    if n_missing:
        log.warning("%s: %d camera-frame OpenPose files missing; those views are treated as empty", root, n_missing)
    first_cam = rig.fit_cameras[0]
    return SequenceManifest(
        root=str(root),
        name=name,
        calibration_file=str(calib),
        calibration_format=calib_format,
        rig=rig,
        frames=tuple(frames),
        fps=overrides.fps,
        units=units,
        y_down=overrides.y_down,
        modalities=Modalities(
            openpose=has_openpose,
            images=(root / "hdImgs" / first_cam).is_dir(),
            ptclouds=(root / "ptclouds").is_dir(),
            panoptic3d=(root / "hdPose3d_stage1_coco19").is_dir(),
            gt=(root / "gt").is_dir(),
            videos=bool(infos),
        ),
        detection_files=n_files,
        missing_detection_files=n_missing,
        videos={c: str(Path(i.path).resolve()) for c, i in infos.items()},
        video_offsets=offsets,
        video_frames={c: i.frames for c, i in infos.items()},
    )


_IMAGE_NAME = re.compile(r"^(?P<cam>.+)_(?P<frame>\d{8})\.(jpg|png)$")


def _image_frames(root: Path, camera: str) -> set[int]:
    folder = root / "hdImgs" / camera
    if not folder.is_dir():
        return set()
    out = set()
    for f in folder.iterdir():
        m = _IMAGE_NAME.match(f.name)
        if m and m["cam"] == camera:
            out.add(int(m["frame"]))
    return out


def read_frame_detections(
    manifest: SequenceManifest, frame: int, cameras: tuple[str, ...], require_all_views: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Detections of one frame for `cameras`.

    Returns:
        detections: (view, 137, 3) float32 pixel x, y, confidence (NaN, NaN, 0 = missing).
        people: (view,) int16 number of people OpenPose reported in each view (-1 = no file).
    """
    det = np.full((len(cameras), len(TOTAL_137), 3), np.nan, dtype=np.float32)
    det[..., 2] = 0.0
    people = np.full(len(cameras), -1, dtype=np.int16)
    for v, cam in enumerate(cameras):
        path = openpose_path(manifest.root, cam, frame)
        if not path.exists():
            if require_all_views:
                raise FrameError(f"{path}: missing OpenPose file (camera {cam}, frame {frame})")
            continue
        try:
            det[v], people[v] = read_openpose(path)
        except InputError as exc:  # malformed JSON in one file is a per-frame problem
            raise FrameError(f"camera {cam}, frame {frame}: {exc}") from exc
    return det, people


def read_frame_people(
    manifest: SequenceManifest,
    frame: int,
    cameras: tuple[str, ...],
    require_all_views: bool = False,
    max_per_view: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Every person of one frame for `cameras` (multi-person capture).

    Returns:
        detections: (view, detection, 137, 3) float32 pixel x, y, confidence in file order per view, padded with
            NaN, NaN, 0 to the most people of a view (at least 1); at most `max_per_view` per view.
        people: (view,) int16 number of people OpenPose reported in each view (-1 = no file).
    """
    per_view, people = [], np.full(len(cameras), -1, dtype=np.int16)
    for v, cam in enumerate(cameras):
        path = openpose_path(manifest.root, cam, frame)
        if not path.exists():
            if require_all_views:
                raise FrameError(f"{path}: missing OpenPose file (camera {cam}, frame {frame})")
            per_view.append(np.zeros((0, len(TOTAL_137), 3), np.float32))
            continue
        try:
            kp, people[v] = read_openpose_people(path, max_per_view)
        except InputError as exc:  # malformed JSON in one file is a per-frame problem
            raise FrameError(f"camera {cam}, frame {frame}: {exc}") from exc
        per_view.append(kp)
    det = np.full((len(cameras), max(1, max(len(k) for k in per_view)), len(TOTAL_137), 3), np.nan, np.float32)
    det[..., 2] = 0.0
    for v, kp in enumerate(per_view):
        det[v, : len(kp)] = kp
    return det, people
