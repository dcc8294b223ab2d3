"""Camera calibrations in the formats people have, read to and written from `Camera` (metres), one path per format.

Every format here uses the OpenCV camera model of docs/architecture.md#camera-model: ``x_cam = R X + t`` (world ->
camera), pixel = ``K · distort(x_cam / z)``, distortion ``(k1, k2, p1, p2[, k3])``. They differ in layout and in
length units:

=============  =====================================================  ===========================================
format         files                                                  rotation / translation, units
=============  =====================================================  ===========================================
``panoptic``   ``calibration_<seq>.json`` (CMU Panoptic Studio)       R 3x3, t 3x1; centimetres
``toml``       Pose2Sim ``Calib*.toml`` / anipose ``calibration.toml``  ``rotation`` = Rodrigues vector,
               (one table per camera: name, size [w, h], matrix,        ``translation``; Pose2Sim: metres; anipose:
               distortions, rotation, translation[, fisheye])           the unit of its board's square length
                                                                        (often mm): found from the camera spread
``easymocap``  ``intri.yml`` (names, K_<cam>, dist_<cam>[, H_, W_]) +   ``R_<cam>`` Rodrigues vector (``Rot_<cam>``
               ``extri.yml`` (names, R_<cam>, Rot_<cam>, T_<cam>),      3x3 is written too), ``T_<cam>`` 3x1;
               OpenCV FileStorage YAML                                  metres
``opencv``     one OpenCV FileStorage YAML per camera (``<cam>.yml``): ``R`` 3x3 (or ``rvec``), ``T`` 3x1 (or
               image_width, image_height, camera_matrix,                ``tvec``); metres
               distortion_coefficients, R, T
=============  =====================================================  ===========================================

Lengths are converted at this boundary with the unit given (or the format's default); `check_units` catches a
calibration written in another unit from the spread of its camera centres and names the unit it looks like.
"""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path

import numpy as np
from pydantic import ValidationError
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.schemas.camera import Camera
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.tasks.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat

log = logging.getLogger(__name__)

FORMATS = ("panoptic", "toml", "easymocap", "opencv")
"""The calibration formats read and written here."""
DEFAULT_UNITS = {"panoptic": "cm", "toml": "m", "easymocap": "m", "opencv": "m"}
"""Length unit of each format when nothing says otherwise (anipose TOML: see `guess_units`)."""
PLAUSIBLE_SPREAD_M = (0.3, 50.0)
"""A rig's camera centres span (largest pairwise distance) this many metres; outside it the units are wrong."""


# --------------------------------------------------------------------------------------------- detection
def calibration_format(path: str | Path) -> str:
    """The format of a calibration file or folder, from its name (see the module table)."""
    path = Path(path)
    if path.is_dir():
        if (path / "intri.yml").exists() and (path / "extri.yml").exists():
            return "easymocap"
        if any(path.glob("*.yml")) or any(path.glob("*.yaml")):
            return "opencv"
        raise InputError(f"{path}: a calibration folder needs intri.yml + extri.yml or per-camera <cam>.yml files")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "panoptic"
    if suffix == ".toml":
        return "toml"
    if path.name in ("intri.yml", "extri.yml"):
        return "easymocap"
    if suffix in (".yml", ".yaml"):
        return "opencv"
    raise InputError(f"{path}: unknown calibration format (expected .json, .toml, intri.yml + extri.yml, or .yml)")


def find_calibration(root: str | Path) -> tuple[Path, str] | None:
    """The calibration of a sequence folder and its format, or None when there is none.

    Looked for, in order: ``calibration_*.json`` (Panoptic), ``calibration/*.toml`` or ``*.toml`` (Pose2Sim,
    anipose), ``calibration/intri.yml`` + ``extri.yml`` or the same at the root (EasyMocap), ``calibration/*.yml``
    (one OpenCV YAML per camera). Several candidates of one kind are an error naming them.
    """
    root = Path(root)
    candidates: list[tuple[list[Path], str]] = [
        (sorted(root.glob("calibration_*.json")), "panoptic"),
        (sorted((root / "calibration").glob("*.toml")) or sorted(root.glob("[Cc]alib*.toml")), "toml"),
    ]
    for folder in (root / "calibration", root):
        if (folder / "intri.yml").exists() and (folder / "extri.yml").exists():
            candidates.append(([folder], "easymocap"))
            break
    opencv = sorted((root / "calibration").glob("*.yml")) + sorted((root / "calibration").glob("*.yaml"))
    if opencv:
        candidates.append(([root / "calibration"], "opencv"))
    for paths, fmt in candidates:
        if len(paths) > 1:
            raise InputError(f"{root}: several {fmt} calibration files found: {[str(p) for p in paths]}; keep one")
        if paths:
            return paths[0], fmt
    return None


# --------------------------------------------------------------------------------------------- units
def camera_spread(cameras: list[Camera]) -> float:
    """Largest distance between two camera centres (in the cameras' length unit); 0 for one camera."""
    c = np.stack([cam.center_world for cam in cameras])
    if len(c) < 2:
        return 0.0
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1)))


def guess_units(spread_raw: float) -> str:
    """The unit (m, cm, mm) that makes a rig spread of `spread_raw` file units closest to a 4 m rig (log scale)."""
    if not spread_raw > 0:
        return "m"
    return min(UNIT_TO_METRES, key=lambda u: abs(math.log(spread_raw * UNIT_TO_METRES[u] / 4.0)))


def check_units(cameras_m: list[Camera], units: str, where: str) -> None:
    """Raise `InputError` when cameras (converted to metres with `units`) span an implausible distance.

    The message names the spread and the unit(s) that would make it plausible.
    """
    spread_m = camera_spread(cameras_m)
    lo, hi = PLAUSIBLE_SPREAD_M
    if len(cameras_m) < 2 or lo <= spread_m <= hi:
        return
    raw = spread_m / UNIT_TO_METRES[units]
    likely = guess_units(raw)
    raise InputError(
        f"{where}: the camera centres span {spread_m:.3g} m when read in {units!r}, outside a rig's "
        f"{lo:g}-{hi:g} m; the calibration looks like it is in {likely!r} ({raw * UNIT_TO_METRES[likely]:.3g} m): "
        f"set `units: {likely}` in sequence.yaml"
    )


# --------------------------------------------------------------------------------------------- reading
def read_cameras(
    path: str | Path,
    fmt: str | None = None,
    units: str | None = None,
    image_sizes: dict[str, tuple[int, int]] | None = None,
) -> tuple[list[Camera], str]:
    """Read a calibration in any supported format.

    Args:
        path: the file (or, for easymocap / opencv, the folder holding the files).
        fmt: one of `FORMATS`; default: from the name (`calibration_format`).
        units: length unit of the file (m, cm, mm); default: the format's (`DEFAULT_UNITS`); for a TOML without
            a Pose2Sim `[metadata]` table (anipose) the unit is guessed from the camera spread and logged.
        image_sizes: camera name -> (width, height) pixels, for formats that may lack them (EasyMocap).

    Returns:
        the cameras (metres, world -> camera) and the unit used.
    """
    path = Path(path)
    fmt = fmt or calibration_format(path)
    if fmt not in FORMATS:
        raise InputError(f"{path}: unknown calibration format {fmt!r}; known: {', '.join(FORMATS)}")
    if units is not None and units not in UNIT_TO_METRES:
        raise InputError(f"{path}: unknown unit {units!r}; known: {', '.join(UNIT_TO_METRES)}")
    if fmt == "panoptic":
        from totalcapture.pipeline.io.panoptic import read_calibration

        units = units or DEFAULT_UNITS[fmt]
        cams = read_calibration(path, UNIT_TO_METRES[units])
    else:
        import cv2

        reader = {"toml": _read_toml, "easymocap": _read_easymocap, "opencv": _read_opencv}[fmt]
        try:
            raw, flavour_units = reader(path, image_sizes or {})
            if units is None:
                units = flavour_units or guess_units(camera_spread(_build(raw, 1.0, path)))
                if flavour_units is None:
                    log.warning("%s: no unit stated by the format; read in %r from the camera spread", path, units)
            cams = _build(raw, UNIT_TO_METRES[units], path)
        except InputError:
            raise
        except (TypeError, ValueError, OverflowError, IndexError, KeyError, SystemError, cv2.error) as exc:
            first = (str(exc).strip().splitlines() or [""])[-1][:200]
            raise InputError(f"{path}: malformed {fmt} calibration ({type(exc).__name__}: {first})") from exc
    names = [c.name for c in cams]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"{path}: duplicate camera names {dupes}")
    return cams, units


def _build(raw: list[dict], scale: float, path: Path) -> list[Camera]:
    out = []
    for entry in raw:
        where = f"{path}: camera {entry['name']!r}"
        try:
            K = np.asarray(entry["K"], np.float64).reshape(3, 3)
            dist = np.asarray(entry["dist"], np.float64).reshape(-1)
            R = np.asarray(entry["R"], np.float64)
            t = np.asarray(entry["t"], np.float64).reshape(3)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: bad calibration values ({exc})") from exc
        if R.size == 3:
            R = _rodrigues(R.reshape(3))
        if R.shape != (3, 3):
            raise InputError(f"{where}: rotation has shape {R.shape}, expected a Rodrigues vector (3) or 3x3")
        if dist.size not in (4, 5, 8, 12, 14):
            raise InputError(f"{where}: {dist.size} distortion values, expected 4 or 5 (k1 k2 p1 p2 [k3])")
        if dist.size > 5 and np.any(dist[5:] != 0):
            raise InputError(f"{where}: rational / thin-prism distortion (k4..) is not supported")
        dist = np.concatenate([dist, np.zeros(5)])[:5]
        try:
            out.append(
                Camera(
                    name=str(entry["name"]),
                    K=K.tolist(),
                    distortion=tuple(dist.tolist()),
                    R=R.tolist(),
                    t=tuple((t * scale).tolist()),
                    resolution=entry["size"],
                )
            )
        except ValidationError as exc:
            err = exc.errors()[0]
            raise InputError(f"{where}: {'.'.join(map(str, err['loc']))}: {err['msg']}") from exc
    if not out:
        raise InputError(f"{path}: the calibration lists no cameras")
    return out


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    return rotvec_to_rotmat(np.asarray(rvec, np.float64).reshape(3))


def _size(value, where: str) -> tuple[int, int]:
    try:
        w, h = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: size must be [width, height], got {value!r}") from None
    if w != int(w) or h != int(h):
        raise InputError(f"{where}: size must be whole pixels, got {value!r}")
    return int(w), int(h)


def _read_toml(path: Path, image_sizes: dict) -> tuple[list[dict], str | None]:
    from totalcapture.pipeline.io.panoptic import read_text

    try:
        data = tomllib.loads(read_text(path, "calibration"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from exc
    raw = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        where = f"{path}: [{key}]"
        missing = [k for k in ("size", "matrix", "distortions", "rotation", "translation") if k not in table]
        if missing:
            raise InputError(f"{where}: missing keys {missing}")
        if table.get("fisheye", False):
            raise InputError(f"{where}: fisheye cameras are not supported (the OpenCV pinhole model only)")
        raw.append(
            {
                "name": str(table.get("name", key)),
                "K": table["matrix"],
                "dist": table["distortions"],
                "R": table["rotation"],
                "t": table["translation"],
                "size": _size(table["size"], where),
            }
        )
    # Pose2Sim writes `fisheye` per camera and states metres; anipose's unit is its board's (unknown here).
    pose2sim = all("fisheye" in t for k, t in data.items() if k != "metadata" and isinstance(t, dict))
    return raw, ("m" if pose2sim and raw else None)


class _Matrix(dict):
    """An ``!!opencv-matrix`` mapping (rows, cols, dt, data) as PyYAML read it."""


def _opencv_yaml_loader():
    """A PyYAML loader for OpenCV FileStorage YAML: ``!!opencv-matrix`` builds a `_Matrix`, any other tag a plain
    node."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def plain(loader, suffix, node):
        if isinstance(node, yaml.MappingNode):
            return loader.construct_mapping(node, deep=True)
        if isinstance(node, yaml.SequenceNode):
            return loader.construct_sequence(node, deep=True)
        return loader.construct_scalar(node)

    def matrix(loader, node):
        if not isinstance(node, yaml.MappingNode):
            raise yaml.constructor.ConstructorError(None, None, "an opencv-matrix must be a mapping", node.start_mark)
        return _Matrix(loader.construct_mapping(node, deep=True))

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", matrix)
    Loader.add_multi_constructor("", plain)
    Loader.add_multi_constructor("tag:yaml.org,2002:", plain)
    return Loader


def _filestorage(path: Path) -> dict:
    """An OpenCV FileStorage YAML file (as OpenCV, EasyMocap and Pose2Sim write it) read by PyYAML.

    OpenCV's own parser is not used on input files: fuzzing found garbled files that make it corrupt memory and
    abort the process, where PyYAML raises. Matrices stay `_Matrix` mappings until `_mat` checks them.
    """
    import yaml
    from totalcapture.pipeline.io.panoptic import read_text, yaml_problem

    if not path.exists():
        raise InputError(f"{path}: file not found")
    lines = read_text(path, "calibration").splitlines()
    if lines and lines[0].startswith("%YAML"):  # OpenCV writes YAML 1.0's directive, which PyYAML rejects
        lines = lines[1:]
    try:
        doc = yaml.load("\n".join(lines), Loader=_opencv_yaml_loader())  # noqa: S506 (a safe loader subclass)
    except (yaml.YAMLError, RecursionError, ValueError, TypeError, OverflowError) as exc:
        raise InputError(f"{path}: not valid OpenCV FileStorage YAML{yaml_problem(exc)}") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not OpenCV FileStorage YAML (expected a mapping of named entries at the top)")
    return doc


def _numbers(values, path: Path, key: str) -> np.ndarray:
    try:
        out = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{path}: {key} holds values that are not numbers") from None
    if out.dtype == object or out.ndim > 1:
        raise InputError(f"{path}: {key} is not a flat list of numbers")
    return out.ravel()


def _mat(doc: dict, key: str, path: Path, required: bool = True) -> np.ndarray | None:
    """Entry `key` of a FileStorage document as float64: a matrix (rows, cols), a list (n,) or a number (1,)."""
    value = doc.get(key)
    if value is None:
        if required:
            raise InputError(f"{path}: missing {key}")
        return None
    if isinstance(value, bool) or isinstance(value, str):
        raise InputError(f"{path}: {key} is {value!r}, not a number or matrix")
    if isinstance(value, (int, float)):
        return np.asarray([float(value)])
    if isinstance(value, list):
        return _numbers(value, path, key)
    if not isinstance(value, _Matrix):
        raise InputError(f"{path}: {key} is not a matrix (expected !!opencv-matrix with rows, cols, dt, data)")
    missing = [k for k in ("rows", "cols", "data") if k not in value]
    if missing:
        raise InputError(f"{path}: {key} (opencv-matrix) misses {missing}")
    rows, cols, dt = value["rows"], value["cols"], str(value.get("dt", "d"))
    channels = int(dt[0]) if dt[:1].isdigit() else 1
    if not all(isinstance(n, int) and not isinstance(n, bool) and 0 < n <= 10_000 for n in (rows, cols)):
        raise InputError(f"{path}: {key}: rows / cols must be positive integers, got {rows!r} / {cols!r}")
    data = _numbers(value["data"] if isinstance(value["data"], list) else [value["data"]], path, key)
    if data.size != rows * cols * channels:
        raise InputError(f"{path}: {key}: {data.size} values for a {rows}x{cols} matrix with {channels} channel(s)")
    return data.reshape(rows, cols * channels)


def _name_list(doc: dict, path: Path) -> list[str] | None:
    names = doc.get("names")
    if names is None:
        return None
    if not isinstance(names, list) or not all(isinstance(n, (str, int)) and not isinstance(n, bool) for n in names):
        raise InputError(f"{path}: `names` must be a list of camera names")
    return [str(n) for n in names]


def _read_easymocap(path: Path, image_sizes: dict) -> tuple[list[dict], str | None]:
    folder = path if path.is_dir() else path.parent
    intri_path, extri_path = folder / "intri.yml", folder / "extri.yml"
    intri, extri = _filestorage(intri_path), _filestorage(extri_path)
    names = _name_list(intri, intri_path)
    if not names:
        raise InputError(f"{intri_path}: missing the `names` list")
    ext_names = _name_list(extri, extri_path)
    if ext_names is not None:
        if sorted(ext_names) != sorted(names):
            raise InputError(f"{extri_path}: names {ext_names} differ from {intri_path}'s {names}")
    raw = []
    for name in names:
        K = _mat(intri, f"K_{name}", intri_path)
        dist = _mat(intri, f"dist_{name}", intri_path, required=False)
        rot = _mat(extri, f"Rot_{name}", extri_path, required=False)
        R = rot if rot is not None else _mat(extri, f"R_{name}", extri_path)
        T = _mat(extri, f"T_{name}", extri_path)
        H, W = _mat(intri, f"H_{name}", intri_path, False), _mat(intri, f"W_{name}", intri_path, False)
        if H is not None and W is not None:
            size = (int(W.ravel()[0]), int(H.ravel()[0]))
        elif name in image_sizes:
            size = tuple(int(v) for v in image_sizes[name])
        else:
            size = (int(round(2 * K[0, 2])), int(round(2 * K[1, 2])))
            log.warning(
                "%s: no image size for camera %r (H_/W_); taking twice the principal point %s", intri_path, name, size
            )
        raw.append({"name": name, "K": K, "dist": np.zeros(5) if dist is None else dist, "R": R, "t": T, "size": size})
    return raw, "m"


def _read_opencv(path: Path, image_sizes: dict) -> tuple[list[dict], str | None]:
    files = sorted(path.glob("*.yml")) + sorted(path.glob("*.yaml")) if path.is_dir() else [path]
    raw = []
    for f in files:
        fs = _filestorage(f)
        K = _mat(fs, "camera_matrix", f)
        dist = _mat(fs, "distortion_coefficients", f, required=False)
        R = _mat(fs, "R", f, required=False)
        if R is None:
            R = _mat(fs, "rvec", f)
        T = _mat(fs, "T", f, required=False)
        if T is None:
            T = _mat(fs, "tvec", f)
        camera_name = fs.get("camera_name")
        name = str(camera_name) if isinstance(camera_name, (str, int)) and str(camera_name) else f.stem
        w, h = _mat(fs, "image_width", f, False), _mat(fs, "image_height", f, False)
        if w is not None and h is not None:
            size = (int(w.ravel()[0]), int(h.ravel()[0]))
        elif name in image_sizes:
            size = tuple(int(v) for v in image_sizes[name])
        else:
            raise InputError(f"{f}: missing image_width / image_height")
        raw.append({"name": name, "K": K, "dist": np.zeros(5) if dist is None else dist, "R": R, "t": T, "size": size})
    return raw, "m"


# --------------------------------------------------------------------------------------------- writing
def write_cameras(path: str | Path, cameras: list[Camera], fmt: str, units: str | None = None) -> list[Path]:
    """Write cameras (metres) in format `fmt`, lengths in `units` (default: the format's); returns the files.

    `toml` is written as Pose2Sim writes it (one table per camera named after it, `fisheye = false`,
    `[metadata]`); `easymocap` as intri.yml + extri.yml in the folder `path`; `opencv` as one `<cam>.yml` per
    camera in the folder `path`.
    """
    path = Path(path)
    units = units or DEFAULT_UNITS.get(fmt, "m")
    if fmt not in FORMATS:
        raise ValueError(f"unknown calibration format {fmt!r}; known: {', '.join(FORMATS)}")
    if units not in UNIT_TO_METRES:
        raise ValueError(f"unknown unit {units!r}; known: {', '.join(UNIT_TO_METRES)}")
    scale = 1.0 / UNIT_TO_METRES[units]
    if fmt == "panoptic":
        from totalcapture.pipeline.io.panoptic import write_calibration

        path.parent.mkdir(parents=True, exist_ok=True)
        write_calibration(path, cameras, UNIT_TO_METRES[units])
        return [path]
    if fmt == "toml":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(_toml_text(cameras, scale))
        return [path]
    path.mkdir(parents=True, exist_ok=True)
    if fmt == "easymocap":
        return _write_easymocap(path, cameras, scale)
    return _write_opencv(path, cameras, scale)


def _rvec(R: np.ndarray) -> np.ndarray:
    return rotmat_to_rotvec(np.asarray(R, np.float64))


def _num(v: float) -> str:
    return repr(float(v))


def _vec(v) -> str:
    return "[ " + ", ".join(_num(x) for x in v) + "]"


def _toml_text(cameras: list[Camera], scale: float) -> str:
    parts = []
    for c in cameras:
        d = list(c.distortion)
        dist = d[:4] if d[4] == 0 else d
        parts.append(
            f"[{_toml_key(c.name)}]\n"
            f'name = "{c.name}"\n'
            f"size = {_vec(c.resolution)}\n"
            f"matrix = [ {', '.join(_vec(r) for r in c.K)}]\n"
            f"distortions = {_vec(dist)}\n"
            f"rotation = {_vec(_rvec(c.R_array))}\n"
            f"translation = {_vec(c.t_array * scale)}\n"
            "fisheye = false\n"
        )
    parts.append("[metadata]\nadjusted = false\nerror = 0.0\n")
    return "\n".join(parts)


def _toml_key(name: str) -> str:
    return name if name.replace("_", "").replace("-", "").isalnum() else f'"{name}"'


def _cv_matrix(name: str, m: np.ndarray) -> str:
    m = np.atleast_2d(np.asarray(m, np.float64))
    data = ", ".join(_num(v) for v in m.ravel())
    return f"{name}: !!opencv-matrix\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  dt: d\n  data: [{data}]\n"


def _write_easymocap(folder: Path, cameras: list[Camera], scale: float) -> list[Path]:
    header = "%YAML:1.0\n---\nnames:\n" + "".join(f'  - "{c.name}"\n' for c in cameras)
    intri, extri = [header], [header]
    for c in cameras:
        intri += [
            _cv_matrix(f"K_{c.name}", c.K_array),
            _cv_matrix(f"dist_{c.name}", np.asarray(c.distortion)[None]),
            f"H_{c.name}: {c.resolution[1]}\n",
            f"W_{c.name}: {c.resolution[0]}\n",
        ]
        extri += [
            _cv_matrix(f"R_{c.name}", _rvec(c.R_array)[:, None]),
            _cv_matrix(f"Rot_{c.name}", c.R_array),
            _cv_matrix(f"T_{c.name}", (c.t_array * scale)[:, None]),
        ]
    paths = [folder / "intri.yml", folder / "extri.yml"]
    paths[0].write_text("".join(intri))
    paths[1].write_text("".join(extri))
    return paths


def _write_opencv(folder: Path, cameras: list[Camera], scale: float) -> list[Path]:
    paths = []
    for c in cameras:
        text = (
            f'%YAML:1.0\n---\ncamera_name: "{c.name}"\nimage_width: {c.resolution[0]}\n'
            f"image_height: {c.resolution[1]}\n"
            + _cv_matrix("camera_matrix", c.K_array)
            + _cv_matrix("distortion_coefficients", np.asarray(c.distortion)[None])
            + _cv_matrix("R", c.R_array)
            + _cv_matrix("T", (c.t_array * scale)[:, None])
        )
        p = folder / f"{c.name}.yml"
        p.write_text(text)
        paths.append(p)
    return paths


def convert_calibration(
    src: str | Path,
    dst: str | Path,
    src_format: str | None = None,
    dst_format: str | None = None,
    src_units: str | None = None,
    dst_units: str | None = None,
) -> list[Path]:
    """Convert a calibration between formats (`totalcapture calib convert`); returns the files written."""
    cams, _ = read_cameras(src, src_format, src_units)
    dst = Path(dst)
    if dst_format is None:
        dst_format = "easymocap" if dst.suffix == "" else calibration_format_from_name(dst)
    return write_cameras(dst, cams, dst_format, dst_units)


def calibration_format_from_name(path: Path) -> str:
    """The format a destination name implies (.json panoptic, .toml toml, a folder easymocap)."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "panoptic"
    if suffix == ".toml":
        return "toml"
    if suffix in (".yml", ".yaml"):
        raise InputError(f"{path}: give a folder for EasyMocap / OpenCV YAML output (and --to easymocap|opencv)")
    raise InputError(f"{path}: cannot tell the output format from the name; pass --to {'|'.join(FORMATS)}")
