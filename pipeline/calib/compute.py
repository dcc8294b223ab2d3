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
from totalcapture.schemas.calibration import (
    BoardConfig,
    BoardExtrinsicsConfig,
    ExtrinsicsConfig,
    SyncConfig,
    WorldConfig,
)

log = logging.getLogger(__name__)

CALIB_NAME = "Calib.toml"


@dataclass
class ComputeOptions:
    board: BoardConfig | None = None
    world: WorldConfig = field(default_factory=WorldConfig)
    extrinsics: ExtrinsicsConfig = field(default_factory=ExtrinsicsConfig)
    board_extrinsics: BoardExtrinsicsConfig = field(default_factory=BoardExtrinsicsConfig)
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
    from totalcapture.pipeline.calib.inputs import board_cameras
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.tasks.calib.geometry import triangulation_reprojection

    seq = Path(seq)
    opts = options or ComputeOptions()
    out = check_output(seq, opts.force)
    summary: dict = {"sequence": str(seq), "cameras": {}, "seconds": {}}
    board_cams = board_cameras(seq, "extrinsics")
    if opts.detect:
        from totalcapture.pipeline.calib.detect import detect_for_calibration, media_cameras

        undetected = sorted(set(media_cameras(seq)) - set(detection_cameras(seq)))
        if undetected:
            t_det = time.perf_counter()
            rep = detect_for_calibration(seq)
            summary["detect"] = {
                "cameras": undetected,
                "written": rep.written,
                "failures": len(rep.failures),
                "missing": len(rep.missing),
            }
            summary["seconds"]["detect"] = time.perf_counter() - t_det
    people_cams = detection_cameras(seq)
    if board_cams:
        without = sorted(set(people_cams) - set(board_cams))
        if without:
            raise InputError(
                f"{seq}: cameras {', '.join(without)} have detections but no views in calibration/extrinsics/: "
                "with a board for the camera poses, every camera needs views of it (taken at the same moments as "
                "another camera's)"
            )
        cameras = board_cams
    else:
        cameras = people_cams
        if len(cameras) < 2:
            raise InputError(
                f"{seq}: detections of {len(cameras)} camera(s) in openpose/; at least two cameras are needed "
                f"(run `totalcapture detect {seq}` on the synchronized videos first, or put views of a board "
                "seen by several cameras at once in calibration/extrinsics/<camera>/)"
            )
    t0 = time.perf_counter()
    intr = load_intrinsics(seq, cameras, opts.board, opts.intrinsics)
    t_intr = time.perf_counter()
    report_dir = seq / "calibration" / "report"
    report_dir.mkdir(parents=True, exist_ok=True)
    summary["seconds"]["intrinsics"] = t_intr - t0

    with_people = len(people_cams) >= 2
    from totalcapture.pipeline.calib.sync import declared_offsets, sync_sequence

    if with_people and (opts.synchronize == "always" or (opts.synchronize == "auto" and declared_offsets(seq) is None)):
        s = sync_sequence(seq, opts.sync, opts.board, opts.intrinsics, write=True, report_dir=report_dir, intr=intr)
        summary["sync"] = {k: v for k, v in s.items() if not k.startswith("_")}
        summary["seconds"]["sync"] = s["seconds"]
    det = read_detections(seq, cameras)[1] if with_people else None
    K = np.stack([intr[c].K for c in cameras])
    dist = np.stack([intr[c].dist for c in cameras])
    sizes = np.array([intr[c].size for c in cameras])
    t_ex = time.perf_counter()
    if board_cams:
        ex = _extrinsics_from_board(seq, cameras, intr, det, K, dist, sizes, opts)
    else:
        ex = _extrinsics_from_people(seq, cameras, det, K, dist, sizes, opts)
    R, t = ex.R, ex.t
    rig = CameraArrays(K, dist, R, t, sizes)
    cams = rig.to_cameras(cameras)
    previous = _write(out, cams)
    t_done = time.perf_counter()
    summary["seconds"].update({"extrinsics": t_done - t_ex, "total": t_done - t0, "bundle": ex.seconds})
    summary["calibration"] = str(out)
    summary["previous"] = None if previous is None else str(previous)
    summary["extrinsics_from"] = ex.source
    summary["world"] = ex.world
    summary["rounds"] = ex.rounds
    summary["graph"] = ex.graph
    if ex.board is not None:
        summary["board"] = ex.board
    if ex.note:
        summary["notes"] = ex.note
    tri_view = None
    if det is not None:
        tri_mean, tri_view = triangulation_reprojection(det, rig)
        summary["triangulation_reprojection_px"] = tri_mean
    from totalcapture.pipeline.calib.report import plot_coverage, plot_rig_top

    for v, c in enumerate(cameras):
        ci = intr[c]
        entry = {
            "intrinsics_from": ci.source,
            "focal_px": [float(ci.K[0, 0]), float(ci.K[1, 1])],
            "principal_point_px": [float(ci.K[0, 2]), float(ci.K[1, 2])],
            "distortion": [float(x) for x in ci.dist],
            "size": list(ci.size),
            **ex.per_camera[c],
            "centre_m": (-R[v].T @ t[v]).tolist(),
        }
        if tri_view is not None:
            entry["triangulation_reprojection_px"] = float(tri_view[v])
        if ci.board:
            entry["board"] = {k: v2 for k, v2 in ci.board.items() if k != "corners"}
        summary["cameras"][c] = entry
        title = (
            f"{entry['observations_used']} {ex.unit}, median {entry['reprojection_median_px'] or float('nan'):.2f} px"
        )
        if ci.board:
            title += f"; intrinsics board {ci.board['used']} views, RMS {ci.board['rms_px']:.2f} px"
        corners = [a for a in (ci.board["corners"] if ci.board else None, ex.board_uv.get(c)) if a is not None]
        plot_coverage(
            report_dir / f"coverage_{c}.png",
            c,
            ci.size,
            ex.keypoints_uv.get(c),
            np.concatenate(corners) if corners else None,
            title,
        )
    meds = {c: e["reprojection_median_px"] for c, e in summary["cameras"].items() if e["reprojection_median_px"]}
    typical = float(np.median(list(meds.values()))) if meds else 0.0
    most = max(e["observations_used"] for e in summary["cameras"].values())
    what = "the person" if ex.unit == "keypoints" else "the board"
    check = "synchronization (calib sync) and its intrinsics" if ex.unit == "keypoints" else "intrinsics"
    step = " (or out of step with the others)" if ex.unit == "keypoints" else ""
    summary["warnings"] = [
        f"camera {c}: reprojection median {meds[c]:.2f} px, {meds[c] / typical:.1f} x the rig's; check its {check}"
        for c in meds
        if typical > 0 and meds[c] > 2.0 * typical
    ]
    summary["warnings"] += [
        f"camera {c}: calibrated from {e['observations_used']} {ex.unit}, under a third of the best camera's "
        f"{most}: it saw {what} little{step}"
        for c, e in summary["cameras"].items()
        if e["observations_used"] < most / 3
    ]
    summary["warnings"] += ex.warnings
    plot_rig_top(
        report_dir / "rig_top.png",
        cameras,
        R,
        t,
        ex.path_xz,
        f"{len(cameras)} cameras from above; {ex.source}; scale from {ex.world['scale_source'].replace('_', ' ')}",
        ex.path_label,
    )
    (report_dir / "calibration.json").write_text(json.dumps(summary, indent=2, default=_json))
    summary["report"] = str(report_dir)
    return summary


@dataclass
class _Extrinsics:
    """What a path of the extrinsics hands the report: the rig in the world and its figures."""

    R: np.ndarray
    t: np.ndarray
    source: str
    """'people', 'board' or 'board+people'."""
    world: dict
    rounds: list
    graph: dict
    per_camera: dict
    """camera -> frames_used, observations_used, reprojection_median_px, reprojection_rms_px (+ board figures)."""
    unit: str
    """What `observations_used` counts: 'keypoints' or 'board corners'."""
    keypoints_uv: dict = field(default_factory=dict)
    board_uv: dict = field(default_factory=dict)
    path_xz: np.ndarray | None = None
    path_label: str = "person (mid hip)"
    seconds: dict = field(default_factory=dict)
    board: dict | None = None
    note: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


def _world_summary(wf, opts, cameras) -> dict:
    w = {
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
        w["note"] = (
            "no --person-height-m: the scale comes from the population prior of bone lengths (adults "
            f"{opts.world.prior_stature_m} m), good to about 5 %; give the person's height for better"
        )
    if wf.scale_source == "board" and opts.world.person_height_m is not None:
        w["note"] = (
            f"the board sets the scale; the person measures {wf.stature_m:.3f} m against the "
            f"{opts.world.person_height_m} m given"
        )
    return w


def _people_stats(used, residual_px, det_frames, keypoints, cameras) -> tuple[dict, dict]:
    per, uv_of = {}, {}
    for v, c in enumerate(cameras):
        u = used[:, v]
        err = residual_px[:, v][u]
        per[c] = {
            "frames_used": int(u.any(axis=1).sum()),
            "observations_used": int(u.sum()),
            "reprojection_median_px": float(np.median(err)) if err.size else None,
            "reprojection_rms_px": float(np.sqrt(np.mean(err**2))) if err.size else None,
        }
        uv_of[c] = det_frames[:, v, list(keypoints), :2][u]
    return per, uv_of


def _extrinsics_from_people(seq, cameras, det, K, dist, sizes, opts) -> _Extrinsics:
    from totalcapture.tasks.calib.extrinsics import CalibrationError, calibrate_from_people
    from totalcapture.tasks.calib.world import world_frame

    try:
        cal = calibrate_from_people(det, K, dist, sizes, opts.extrinsics, names=cameras)
        wf = world_frame(cal.points[:, : min(25, cal.points.shape[1])], cal.R, cal.t, opts.world)
    except (CalibrationError, ValueError) as exc:
        raise InputError(f"{seq}: cannot calibrate from the people: {exc}") from exc
    R, t = wf.similarity.apply_to_cameras(cal.R, cal.t)
    per, uv_of = _people_stats(cal.used, cal.residual_px, det[cal.frames], opts.extrinsics.keypoints, cameras)
    graph = {
        "edges": [
            {"cameras": [cameras[e.i], cameras[e.j]], "shared": e.shared, "inliers": e.inliers} for e in cal.edges
        ],
        "tree": [[cameras[i], cameras[j]] for i, j in cal.tree],
    }
    hips = wf.similarity.apply(cal.points[:, 8])
    return _Extrinsics(
        R,
        t,
        "people",
        _world_summary(wf, opts, cameras),
        cal.rounds,
        graph,
        per,
        "keypoints",
        uv_of,
        {},
        hips[np.all(np.isfinite(hips), 1)][:, [0, 2]],
        seconds=cal.seconds,
    )


def _extrinsics_from_board(seq, cameras, intr, det, K, dist, sizes, opts) -> _Extrinsics:
    """Camera poses from the board views of SEQ/calibration/extrinsics/, refined with the people when their
    detections exist; the world from the people's floor (the board's scale), else from the board."""
    from totalcapture.pipeline.calib.inputs import board_extrinsic_views
    from totalcapture.schemas.calibration import BoardConfig
    from totalcapture.tasks.calib.board_extrinsics import board_errors, calibrate_from_board, refine_with_people
    from totalcapture.tasks.calib.extrinsics import CalibrationError
    from totalcapture.tasks.calib.world import board_world_frame, world_frame

    board_cfg = opts.board or BoardConfig()
    views, info = board_extrinsic_views(seq, cameras, board_cfg)
    for c in cameras:
        if c in info and tuple(info[c]["size"]) != tuple(intr[c].size):
            w, h = info[c]["size"]
            raise InputError(
                f"camera {c}: its extrinsic board views are {w}x{h} but its intrinsics are for "
                f"{intr[c].size[0]}x{intr[c].size[1]} images ({intr[c].source})"
            )
    try:
        cal = calibrate_from_board(views, K, dist, sizes, opts.board_extrinsics, names=cameras)
    except CalibrationError as exc:
        raise InputError(f"{seq}: cannot calibrate from the board: {exc}") from exc
    notes, warnings = [], []
    joint = None
    if det is not None:
        try:
            joint = refine_with_people(cal, det, K, dist, sizes, opts.extrinsics, opts.board_extrinsics)
        except CalibrationError as exc:
            notes.append(f"not refined with the people: {exc}")
    ob = cal.observations
    n_moments = len(cal.moments)
    board = {
        "kind": board_cfg.kind,
        "corners": list(board_cfg.corners),
        "square_mm": board_cfg.square_mm,
        "moments_seen_by_two_or_more": n_moments,
        "reference_moment": cal.moments[cal.reference],
        "views": {
            c: {
                **{k: v for k, v in info[c].items() if k != "size"},
                "used": int(cal.used[i]),
                "dropped": int(cal.dropped[i]),
            }
            for i, c in enumerate(cameras)
        },
        "rounds": cal.rounds,
        "seconds": cal.seconds,
    }
    graph = {
        "edges": [
            {"cameras": [cameras[e.i], cameras[e.j]], "shared_moments": e.shared, "agreeing_moments": e.inliers}
            for e in cal.edges
        ],
        "tree": [[cameras[i], cameras[j]] for i, j in cal.tree],
        "root": cameras[cal.root],
    }
    weak = [f"{cameras[e.i]}-{cameras[e.j]}" for e in cal.edges if (e.i, e.j) in cal.tree and e.inliers < 3]
    if weak:
        warnings.append(
            f"camera pairs {', '.join(weak)} joined the rig through fewer than 3 shared board views: record more "
            "views of the board that both see at once"
        )
    err = board_errors(cal.R, cal.t, cal.Q, cal.d, ob["cam"], ob["obj"], ob["P"], ob["uv"], K, dist)
    board_uv = {c: ob["uv"][ob["cam"] == i] for i, c in enumerate(cameras)}
    per = {}
    for i, c in enumerate(cameras):
        e = err[ob["cam"] == i]
        per[c] = {
            "board_views_used": int(cal.used[i]),
            "board_views_dropped": int(cal.dropped[i]),
            "board_reprojection_median_px": float(np.median(e)) if e.size else None,
            "board_reprojection_rms_px": float(np.sqrt(np.mean(e**2))) if e.size else None,
        }
    if joint is None:
        if det is None:
            notes.append("no detections of people: the camera poses come from the board alone")
        sim = board_world_frame(cal.Q[cal.reference], cal.d[cal.reference])
        R, t = sim.apply_to_cameras(cal.R, cal.t)
        world = {
            "scale_source": "board",
            "floor_from": "board",
            "reference_moment": cal.moments[cal.reference],
            "axes": f"metres; the board of moment {cal.moments[cal.reference]} is the floor: origin at its "
            "first corner, x along its rows of corners, y down through it (away from the cameras), "
            "z = x cross y",
        }
        for i, c in enumerate(cameras):
            per[c]["observations_used"] = int((ob["cam"] == i).sum())
            per[c]["reprojection_median_px"] = per[c]["board_reprojection_median_px"]
            per[c]["reprojection_rms_px"] = per[c]["board_reprojection_rms_px"]
        centres_b = sim.apply(cal.d + np.einsum("mij,j->mi", cal.Q, ob["P"].mean(axis=0)))
        return _Extrinsics(
            R,
            t,
            "board",
            world,
            cal.rounds,
            graph,
            per,
            "board corners",
            {},
            board_uv,
            centres_b[:, [0, 2]],
            "board (centre per moment)",
            cal.seconds,
            board,
            notes,
            warnings,
        )
    try:
        wf = world_frame(joint.points[:, : min(25, joint.points.shape[1])], joint.R, joint.t, opts.world, metric=True)
    except ValueError as exc:
        raise InputError(f"{seq}: cannot find the floor from the people: {exc}") from exc
    R, t = wf.similarity.apply_to_cameras(joint.R, joint.t)
    pstats, uv_of = _people_stats(joint.used, joint.residual_px, det[joint.frames], opts.extrinsics.keypoints, cameras)
    err_j = board_errors(joint.R, joint.t, joint.Q, joint.d, ob["cam"], ob["obj"], ob["P"], ob["uv"], K, dist)
    for i, c in enumerate(cameras):
        e = err_j[ob["cam"] == i]
        per[c].update(pstats[c])
        per[c]["board_reprojection_median_px_after_people"] = float(np.median(e)) if e.size else None
    board["weight_against_keypoints"] = joint.board_weight
    board["median_px_after_people"] = joint.board_median_px
    hips = wf.similarity.apply(joint.points[:, 8])
    return _Extrinsics(
        R,
        t,
        "board+people",
        _world_summary(wf, opts, cameras),
        joint.rounds,
        graph,
        per,
        "keypoints",
        uv_of,
        board_uv,
        hips[np.all(np.isfinite(hips), 1)][:, [0, 2]],
        seconds={"board": cal.seconds, "joint": joint.seconds},
        board=board,
        note=notes,
        warnings=warnings,
    )


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


__all__ = ["CALIB_NAME", "ComputeOptions", "check_output", "compute_calibration", "output_path"]
