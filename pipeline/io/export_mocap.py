"""Keypoint trajectories for biomechanics and mocap tools: OpenSim / Pose2Sim `.trc`, `.c3d` (with `ezc3d`), and
EasyMocap's per-frame `keypoints3d` and parameter JSON.

Markers are the 137 TOTAL_137 keypoints (BODY_25, both HAND_21, FACE_70), named like ``body25_Nose``,
``hand_left_Thumb1``; a missing keypoint (NaN) is written as the format's "missing" (empty TRC cell, C3D residual
-1, EasyMocap confidence 0).

Frames: TRC and C3D are y-up (`WORLD_TO_YUP` of the capture world, as OpenSim expects); TRC in metres
(``Units m``), C3D in millimetres (``POINT:UNITS mm``, the C3D convention). EasyMocap files stay in the capture
world frame and metres, as EasyMocap writes its own reconstructions (with the calibration's world frame).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError, Motion, check_writable
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat


def marker_names() -> list[str]:
    """The 137 marker names (TOTAL_137 order), '.' replaced by '_'."""
    return [n.replace(".", "_") for n in TOTAL_137.names]


def _check(keypoints: np.ndarray, frames: np.ndarray, fps: float) -> None:
    if keypoints.ndim != 3 or keypoints.shape[1:] != (len(TOTAL_137), 3):
        raise ExportError(f"keypoints: shape {keypoints.shape}, expected (frame, {len(TOTAL_137)}, 3)")
    if keypoints.shape[0] == 0:
        raise ExportError("keypoints: the frame range is empty; nothing to export")
    if frames.shape != (keypoints.shape[0],):
        raise ExportError(f"frames: shape {frames.shape}, expected ({keypoints.shape[0]},)")
    if not fps > 0:
        raise ExportError(f"fps: {fps}, expected > 0")


def _yup(keypoints: np.ndarray) -> np.ndarray:
    return np.einsum("ab,fkb->fka", WORLD_TO_YUP, keypoints)


def write_trc(path: str | Path, keypoints: np.ndarray, frames: np.ndarray, fps: float, force: bool = False) -> Path:
    """OpenSim marker file. keypoints: (frame, keypoint, xyz) metres, capture world, NaN = missing;
    frames: (frame,) frame numbers; fps: frames per second. Time = (frame - first frame) / fps."""
    keypoints, frames = np.asarray(keypoints, np.float64), np.asarray(frames, np.int64)
    _check(keypoints, frames, fps)
    return _write_trc_yup(check_writable(path, force), _yup(keypoints), frames, fps)


def std_yup(std: np.ndarray) -> np.ndarray:
    """Per-axis standard deviations (..., 3) of the capture world in the y-up frame of the exports: `WORLD_TO_YUP`
    is a signed axis permutation, so the stds permute (without the signs); exact, no covariance needed."""
    perm = np.abs(WORLD_TO_YUP)
    if not np.array_equal(perm, perm.astype(bool)) or not (perm.sum(axis=0) == 1).all():
        raise ExportError("WORLD_TO_YUP is not a signed axis permutation: per-axis stds do not map to its axes")
    return np.einsum("ab,...b->...a", perm, np.asarray(std, np.float64))


def write_trc_std(path: str | Path, std: np.ndarray, frames: np.ndarray, fps: float, force: bool = False) -> Path:
    """The TRC companion of `write_trc`'s file: the same markers, frames and axes (y-up), each cell the marker's
    per-axis standard deviation in metres (the `joint_uncertainty` stage's `std`) instead of its position; empty
    where unknown. std: (frame, keypoint, 3) metres along the capture world's axes."""
    std, frames = np.asarray(std, np.float64), np.asarray(frames, np.int64)
    _check(std, frames, fps)
    return _write_trc_yup(check_writable(path, force), std_yup(std), frames, fps)


def _write_trc_yup(path: Path, xyz: np.ndarray, frames: np.ndarray, fps: float) -> Path:
    """The TRC text of (frame, marker, 3) values already in the file's axes and metres."""
    names = marker_names()
    n_f, n_m = xyz.shape[:2]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{fps:g}\t{fps:g}\t{n_f}\t{n_m}\tm\t{fps:g}\t{int(frames[0]) + 1}\t{n_f}",
        "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names).rstrip("\t"),
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n_m)),
        "",
    ]
    times = (frames - frames[0]) / fps
    for f in range(n_f):
        cells = ["" if not np.isfinite(v) else f"{v:.6f}" for v in xyz[f].reshape(-1)]
        lines.append(f"{int(frames[f]) + 1}\t{times[f]:.6f}\t" + "\t".join(cells))
    path.write_text("\n".join(lines) + "\n")
    return path


def read_trc(path: str | Path) -> tuple[list[str], np.ndarray, np.ndarray, dict]:
    """(marker names, times (F,), markers (F, M, 3) in the file's units and axes, NaN = missing, header dict)."""
    path = Path(path)
    rows = path.read_text().split("\n")
    keys, values = rows[1].split("\t"), rows[2].split("\t")
    header = dict(zip(keys, values))
    names = [n for n in rows[3].split("\t")[2:] if n]
    data = [r.split("\t") for r in rows[6:] if r.strip()]
    n_m = len(names)
    times = np.array([float(r[1]) for r in data])
    xyz = np.array(
        [[float(c) if c else np.nan for c in (r[2:] + [""] * (3 * n_m - len(r) + 2))[: 3 * n_m]] for r in data]
    )
    return names, times, xyz.reshape(len(data), n_m, 3), header


def write_c3d(path: str | Path, keypoints: np.ndarray, frames: np.ndarray, fps: float, force: bool = False) -> Path:
    """C3D point file (ezc3d). keypoints: (frame, keypoint, xyz) metres, capture world, NaN = missing; written
    y-up in millimetres with POINT:RATE = fps and POINT:UNITS = mm; residual 0 for a point, -1 for a missing one
    (the C3D convention)."""
    import ezc3d

    keypoints, frames = np.asarray(keypoints, np.float64), np.asarray(frames, np.int64)
    _check(keypoints, frames, fps)
    path = check_writable(path, force)
    n_f, n_m = keypoints.shape[:2]
    xyz = _yup(keypoints) * 1000.0
    missing = ~np.isfinite(xyz).all(axis=2)  # (F, M)
    pts = np.zeros((4, n_m, n_f))
    pts[:3] = np.transpose(np.where(missing[..., None], 0.0, xyz), (2, 1, 0))
    pts[3] = 1.0
    resid = np.zeros((1, n_m, n_f))
    resid[0][missing.T] = -1.0
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = marker_names()
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c3d["data"]["points"] = pts
    c3d["data"]["meta_points"]["residuals"] = resid
    c3d.add_parameter("TRIAL", "ACTUAL_START_FIELD", [int(frames[0]) + 1, 0])
    c3d.add_parameter("TRIAL", "ACTUAL_END_FIELD", [int(frames[-1]) + 1, 0])
    c3d.write(str(path))
    return path


def write_easymocap(
    out_dir: str | Path,
    keypoints: np.ndarray,
    frames: np.ndarray,
    confidence: np.ndarray | None,
    motion: Motion | None,
    force: bool = False,
) -> dict[str, Path]:
    """EasyMocap layout under `out_dir`: ``keypoints3d/<frame:06d>.json`` = ``[{"id": 0, "keypoints3d":
    [[x, y, z, c] x 137]}]`` (BODY_25 + hand left + hand right + face, EasyMocap's "total" order; metres, capture
    world; c = confidence, 1 for model keypoints, 0 = missing) and, with a `motion`,
    ``params/<frame:06d>.json`` = ``[{"id": 0, "Rh": [[3]], "Th": [[3]], "poses": [[...]], "shapes": [[...]],
    "expression": [[...]], "handl": [[...]], "handr": [[...]]}]``. EasyMocap's body convention is
    ``v = R(Rh) v_local + Th`` (rotation about the origin); here ``Th = t + J_0 - R(Rh) J_0`` with J_0 the rest root
    joint, so that holds for the model posed with zero global rotation and translation. poses = body pose
    rotation vectors, handl/handr = hand Euler angles then bone scales, shapes = body then face identity."""
    keypoints, frames = np.asarray(keypoints, np.float64), np.asarray(frames, np.int64)
    _check(keypoints, frames, 1.0)
    out = Path(out_dir)
    kp_dir, par_dir = out / "keypoints3d", out / "params"
    targets = [kp_dir / f"{int(f):06d}.json" for f in frames]
    if motion is not None:
        targets += [par_dir / f"{int(f):06d}.json" for f in motion.frames]
    existing = [p for p in targets if p.exists()]
    if existing and not force:
        raise ExportError(f"{existing[0]}: exists ({len(existing)} EasyMocap files do); pass --force to overwrite")
    kp_dir.mkdir(parents=True, exist_ok=True)
    conf = np.ones(keypoints.shape[:2]) if confidence is None else np.asarray(confidence, np.float64)
    missing = ~np.isfinite(keypoints).all(axis=2)
    kp4 = np.concatenate([np.where(missing[..., None], 0.0, keypoints), np.where(missing, 0.0, conf)[..., None]], 2)
    for f, path in zip(range(len(frames)), targets):
        path.write_text(json.dumps([{"id": 0, "keypoints3d": np.round(kp4[f], 6).tolist()}]))
    written = {"easymocap_keypoints3d": kp_dir}
    if motion is not None:
        from totalcapture.tasks.models.lbs import rest_shape

        par_dir.mkdir(parents=True, exist_ok=True)
        root = np.stack([rest_shape(motion.model, p)[1][0] for p in motion.params])  # (F, 3) rest root joint
        rh = motion.block("global_rotation")
        th = motion.block("translation") + root - np.einsum("fij,fj->fi", rotvec_to_rotmat(rh), root)
        for i, f in enumerate(motion.frames):
            b = {n: motion.block(n)[i].tolist() for n in motion.model.param_slices}
            entry = {
                "id": 0,
                "Rh": [rh[i].tolist()],
                "Th": [th[i].tolist()],
                "poses": [b["body_pose"]],
                "shapes": [b["body_identity"] + b["face_identity"]],
                "expression": [b["face_expression"]],
                "handl": [b["hand_left_pose"] + b["hand_left_scale"]],
                "handr": [b["hand_right_pose"] + b["hand_right_scale"]],
            }
            (par_dir / f"{int(f):06d}.json").write_text(json.dumps([entry]))
        written["easymocap_params"] = par_dir
    return written
