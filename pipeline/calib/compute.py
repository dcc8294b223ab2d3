"""`totalcapture calib compute SEQ`: intrinsics from board views (or a calibration reused), camera poses from the
people in the scene, written as SEQ/calibration/Calib.toml (Pose2Sim TOML, metres) with a report folder.

1. The cameras are those with detections in SEQ/openpose/; cameras with videos or images but no detections are
   detected first with the built-in detector (`pipeline.calib.detect`: `totalcapture detect` needs a calibration).
2. Intrinsics per camera (`pipeline.calib.inputs.load_intrinsics`).
3. When sequence.yaml declares no `video_offsets`, `calib sync` runs first (`pipeline.calib.sync`).
4. Extrinsics from the people (`tasks.calib.extrinsics`), put on the floor in metres (`tasks.calib.world`).
5. SEQ/calibration/Calib.toml; an existing one is replaced only with `force`, and kept beside it as
   Calib.toml.previous-<time> (not a .toml, so the sequence still has one calibration).
6. SEQ/calibration/report/: calibration.json (per camera: reprojection error, frames and observations used,
   the intrinsics' source and board views; the world frame and where its scale came from), coverage_<cam>.png,
   rig_top.png, and sync.json / sync.png when synchronized.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from totalcapture.pipeline.calib.inputs import detection_cameras, load_intrinsics, read_detections
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.schemas.calibration import BoardConfig, ExtrinsicsConfig, SyncConfig, WorldConfig

log = logging.getLogger(__name__)

CALIB_NAME = "Calib.toml"


@dataclass
class ComputeOptions:
    board: BoardConfig | None = None
    world: WorldConfig = field(default_factory=WorldConfig)
    extrinsics: ExtrinsicsConfig = field(default_factory=ExtrinsicsConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    intrinsics: Path | None = None
    """A calibration whose intrinsics are reused for cameras without board views."""
    force: bool = False
    detect: bool = True
    """Run the built-in detector first on cameras with videos or images but no detections."""
    synchronize: str = "auto"
    """auto: run `calib sync` when sequence.yaml declares no video_offsets; always; never."""


def output_path(seq: Path) -> Path:
    return Path(seq) / "calibration" / CALIB_NAME


def check_output(seq: Path, force: bool) -> Path:
    out = output_path(seq)
    if out.exists() and not force:
        raise InputError(
            f"{out} exists: pass --force to replace it (the previous file is kept beside it as "
            f"{CALIB_NAME}.previous-<time>)"
        )
    return out


def _write(out: Path, cameras) -> Path | None:
    from totalcapture.pipeline.io.calibration_formats import write_cameras

    previous = None
    if out.exists():
        previous = out.with_name(f"{out.name}.previous-{time.strftime('%Y%m%d-%H%M%S')}")
        out.rename(previous)
    write_cameras(out, cameras, "toml")
    return previous


def compute_calibration(seq: str | Path, options: ComputeOptions | None = None) -> dict:
    """Calibrate a sequence's rig; returns the report's summary (also in SEQ/calibration/report/)."""
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.tasks.calib.extrinsics import CalibrationError, calibrate_from_people
    from totalcapture.tasks.calib.geometry import triangulation_reprojection
    from totalcapture.tasks.calib.world import world_frame

    seq = Path(seq)
    opts = options or ComputeOptions()
    out = check_output(seq, opts.force)
    summary: dict = {"sequence": str(seq), "cameras": {}, "seconds": {}}
    if opts.detect:
        from totalcapture.pipeline.calib.detect import detect_for_calibration, media_cameras

        undetected = sorted(set(media_cameras(seq)) - set(detection_cameras(seq)))
        if undetected:
            t_det = time.perf_counter()
            rep = detect_for_calibration(seq)
            summary["detect"] = {"cameras": undetected, "written": rep.written, "failures": len(rep.failures),
                                 "missing": len(rep.missing)}  # fmt: skip
            summary["seconds"]["detect"] = time.perf_counter() - t_det
    cameras = detection_cameras(seq)
    if len(cameras) < 2:
        raise InputError(
            f"{seq}: detections of {len(cameras)} camera(s) in openpose/; at least two cameras are needed "
            f"(run `totalcapture detect {seq}` on the synchronized videos first)"
        )
    t0 = time.perf_counter()
    intr = load_intrinsics(seq, cameras, opts.board, opts.intrinsics)
    t_intr = time.perf_counter()
    report_dir = seq / "calibration" / "report"
    report_dir.mkdir(parents=True, exist_ok=True)
    summary["seconds"]["intrinsics"] = t_intr - t0

    from totalcapture.pipeline.calib.sync import declared_offsets, sync_sequence

    if opts.synchronize == "always" or (opts.synchronize == "auto" and declared_offsets(seq) is None):
        s = sync_sequence(seq, opts.sync, opts.board, opts.intrinsics, write=True, report_dir=report_dir, intr=intr)
        summary["sync"] = {k: v for k, v in s.items() if not k.startswith("_")}
        summary["seconds"]["sync"] = s["seconds"]
    frames, det = read_detections(seq, cameras)
    K = np.stack([intr[c].K for c in cameras])
    dist = np.stack([intr[c].dist for c in cameras])
    sizes = np.array([intr[c].size for c in cameras])
    t_ex = time.perf_counter()
    try:
        cal = calibrate_from_people(det, K, dist, sizes, opts.extrinsics, names=cameras)
        wf = world_frame(cal.points[:, : min(25, cal.points.shape[1])], cal.R, cal.t, opts.world)
    except (CalibrationError, ValueError) as exc:
        raise InputError(f"{seq}: cannot calibrate from the people: {exc}") from exc
    R, t = wf.similarity.apply_to_cameras(cal.R, cal.t)
    rig = CameraArrays(K, dist, R, t, sizes)
    cams = rig.to_cameras(cameras)
    previous = _write(out, cams)
    t_done = time.perf_counter()
    summary["seconds"].update({"extrinsics": t_done - t_ex, "total": t_done - t0, "bundle": cal.seconds})
    summary["calibration"] = str(out)
    summary["previous"] = None if previous is None else str(previous)
    summary["world"] = {
        "scale_source": wf.scale_source,
        "person_height_m": opts.world.person_height_m,
        "stature_measured_m": wf.stature_m,
        "bone_lengths_m": wf.bones_m,
        "floor_from": wf.floor_from,
        "floor_rms_m": wf.floor_rms_m,
        "tilt_deg": wf.tilt_deg,
        "axes": "metres; y down (Panoptic), floor y = 0, origin under the person's mean position, z along the "
        f"view of camera {cameras[0]}",
    }
    if wf.scale_source == "bone_prior":
        summary["world"]["note"] = (
            "no --person-height-m: the scale comes from the population prior of bone lengths (adults "
            f"{opts.world.prior_stature_m} m), good to about 5 %; give the person's height for better"
        )
    summary["rounds"] = cal.rounds
    summary["graph"] = {"edges": [{"cameras": [cameras[e.i], cameras[e.j]], "shared": e.shared,
                                   "inliers": e.inliers} for e in cal.edges],
                        "tree": [[cameras[i], cameras[j]] for i, j in cal.tree]}  # fmt: skip
    tri_mean, tri_view = triangulation_reprojection(det, rig)
    summary["triangulation_reprojection_px"] = tri_mean
    # per camera
    for v, c in enumerate(cameras):
        used = cal.used[:, v]
        err = cal.residual_px[:, v][used]
        ci = intr[c]
        entry = {
            "intrinsics_from": ci.source,
            "focal_px": [float(ci.K[0, 0]), float(ci.K[1, 1])],
            "principal_point_px": [float(ci.K[0, 2]), float(ci.K[1, 2])],
            "distortion": [float(x) for x in ci.dist],
            "size": list(ci.size),
            "frames_used": int(used.any(axis=1).sum()),
            "observations_used": int(used.sum()),
            "reprojection_median_px": float(np.median(err)) if err.size else None,
            "reprojection_rms_px": float(np.sqrt(np.mean(err**2))) if err.size else None,
            "triangulation_reprojection_px": float(tri_view[v]),
            "centre_m": (-R[v].T @ t[v]).tolist(),
        }
        if ci.board:
            entry["board"] = {k: v2 for k, v2 in ci.board.items() if k != "corners"}
        summary["cameras"][c] = entry
        uv = det[cal.frames][:, v, list(opts.extrinsics.keypoints), :2][used]
        title = (f"{entry['observations_used']} keypoints, {entry['frames_used']} frames, median "
                 f"{entry['reprojection_median_px'] or float('nan'):.2f} px")  # fmt: skip
        if ci.board:
            title += f"; board {ci.board['used']} views, RMS {ci.board['rms_px']:.2f} px"
        from totalcapture.pipeline.calib.report import plot_coverage, plot_rig_top

        plot_coverage(report_dir / f"coverage_{c}.png", c, ci.size, uv, ci.board["corners"] if ci.board else None,
                      title)  # fmt: skip
    meds = {c: e["reprojection_median_px"] for c, e in summary["cameras"].items() if e["reprojection_median_px"]}
    typical = float(np.median(list(meds.values()))) if meds else 0.0
    most = max(e["observations_used"] for e in summary["cameras"].values())
    summary["warnings"] = [
        f"camera {c}: reprojection median {meds[c]:.2f} px, {meds[c] / typical:.1f} x the rig's; check its "
        "synchronization (calib sync) and its intrinsics"
        for c in meds
        if typical > 0 and meds[c] > 2.0 * typical
    ] + [
        f"camera {c}: calibrated from {e['observations_used']} keypoints, under a third of the best camera's "
        f"{most}: it saw the person little (or out of step with the others)"
        for c, e in summary["cameras"].items()
        if e["observations_used"] < most / 3
    ]
    hips = wf.similarity.apply(cal.points[:, 8])
    plot_rig_top(report_dir / "rig_top.png", cameras, R, t, hips[np.all(np.isfinite(hips), 1)][:, [0, 2]],
                 f"{len(cameras)} cameras from above; scale from {wf.scale_source.replace('_', ' ')}")  # fmt: skip
    (report_dir / "calibration.json").write_text(json.dumps(summary, indent=2, default=_json))
    summary["report"] = str(report_dir)
    return summary


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


__all__ = ["CALIB_NAME", "ComputeOptions", "check_output", "compute_calibration", "output_path"]
