"""The built-in detector's learned hand and face offsets (`tasks.capture.detector_offsets`): the file and the
bundled one (`pipeline.build.detector_offsets` learns them).

The file is an .npz with `hand` (21, 3), `face` (70, 3), `hand_samples` (21,), `face_samples` (70,) and `metadata`
(a JSON string: the detector, the image height the renders had, the sequences it was learned from).

Learning (`python -m totalcapture.pipeline.build.detector_offsets`) reads `totalcapture benchmark OUT` folders whose
runs detected with the built-in detector and triangulated with the offsets off (`triangulate: {detector_offsets:
[]}`): each sequence's truth (`sequences/<name>/gt`) and its newest run's `triangulate` keypoints.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
from totalcapture import ASSETS_DIR, resource_path
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.io.digest import file_sha256
from totalcapture.schemas.triangulation import TriangulateConfig
from totalcapture.tasks.capture.detector_offsets import DetectorOffsets

DETECTOR_OFFSETS_ASSET = "detector_offsets.npz"
ARRAYS = ("hand", "face", "hand_samples", "face_samples")


def save_detector_offsets(path: Path, offsets: DetectorOffsets, metadata: dict) -> None:
    """Write `offsets` and `metadata` (JSON-serializable) to `path` (.npz)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: np.asarray(getattr(offsets, name)) for name in ARRAYS}
    with open(path, "wb") as fh:
        np.savez(fh, metadata=np.array(json.dumps(metadata, sort_keys=True)), **arrays)


def load_detector_offsets(path: Path) -> tuple[DetectorOffsets, dict]:
    """The offsets and metadata of a file written by `save_detector_offsets`; `InputError` naming the file and
    the problem otherwise."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: detector offsets file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [n for n in (*ARRAYS, "metadata") if n not in data]
            if missing:
                raise InputError(f"{path}: not a detector offsets file (missing {', '.join(missing)})")
            arrays = {n: np.asarray(data[n]) for n in ARRAYS}
            metadata = json.loads(str(data["metadata"]))
        return DetectorOffsets(**arrays), metadata
    except InputError:
        raise
    except (ValueError, OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable detector offsets file ({exc})") from exc


def bundled_detector_offsets_path() -> Path:
    return resource_path(ASSETS_DIR) / DETECTOR_OFFSETS_ASSET


def bundled_detector_offsets() -> DetectorOffsets:
    """The bundled offsets of the built-in detector (`assets/detector_offsets.npz`)."""
    return _offsets_of(bundled_detector_offsets_path())


def detector_offsets_path(config: TriangulateConfig) -> Path:
    """The offsets file a triangulation with `config` takes off: its `detector_offsets_file`, else the bundled one."""
    if config.detector_offsets_file is None:
        return bundled_detector_offsets_path()
    return Path(config.detector_offsets_file).expanduser()


def detector_offsets_of(config: TriangulateConfig) -> DetectorOffsets:
    """The offsets of `detector_offsets_path(config)`, read again when the file's content changes; `InputError`
    naming the file otherwise."""
    return _offsets_of(detector_offsets_path(config))


def detector_offsets_key(config: TriangulateConfig) -> str:
    """Extra cache-key text of the `triangulate` stage (computed when planning): the sha256 of the offsets file in
    use, so a file learned anew triangulates again; "" with the offsets off. `InputError` naming the file (and the
    setting) where it is missing."""
    if not config.detector_offsets:
        return ""
    path = detector_offsets_path(config)
    return f"offsets.{_sha256_of(path)[:12]}"


def resolve_detector_offsets_file(config):
    """`config` (a `PipelineConfig`) with `triangulate.detector_offsets_file` made absolute (from the working
    directory: the workers of a cluster read it too); `InputError` naming the file where it is not one."""
    given = config.triangulate.detector_offsets_file
    if given is None:
        return config
    path = Path(given).expanduser().resolve()
    _require_file(path)
    triangulate = config.triangulate.model_copy(update={"detector_offsets_file": path})
    return config.model_copy(update={"triangulate": triangulate})


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise InputError(
            f"{path}: detector offsets file not found (triangulate.detector_offsets_file; "
            "`triangulate: {detector_offsets: []}` turns the offsets off)"
        )


def _sha256_of(path: Path) -> str:
    _require_file(path)
    return file_sha256(path)


def _offsets_of(path: Path) -> DetectorOffsets:
    """The offsets of the file `path`, loaded once per process and content."""
    return _load_once(str(path), _sha256_of(path))


@functools.cache
def _load_once(path: str, sha256: str) -> DetectorOffsets:
    """One file's offsets (`sha256` only keys the cache)."""
    return load_detector_offsets(Path(path))[0]
