"""`totalcapture evaluate`: per-stage metrics of a run, with plots.

With ground truth (a simulator's `gt/` folder): keypoint error and acceleration error per group, surface
distances. With or without it: jitter per group, bone-length variation, reprojection error of the 3D keypoints
against the 2D detections per camera and group, and coverage. A stage's keypoints smoothed by the Butterworth
low-pass Pose2Sim users apply can be added as a pseudo-stage row "<stage>+butterworth6Hz".
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import warnings
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.runner import (
    ArtifactStore,
    has_output,
    latest_instance,
    read_output,
    recovering,
    resolve_stage_name,
    store_location,
)
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.report.evaluate_people import (
    expand_rows,
    identity_lines,
    load_gt_people,
    match_people,
    people_entry,
)
from totalcapture.pipeline.stages import KEYPOINT_STAGES
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.metrics import (
    BODY_LIMBS,
    KEYPOINT_GROUPS,
    LIMB_KEYPOINTS,
    SURFACE_REGIONS,
    TOTAL_BONES,
    acceleration_error,
    area_surface_distances,
    bone_length_cv,
    butterworth_lowpass,
    coverage,
    group_mean,
    jitter,
    keypoint_errors,
    nanmean_or_nan,
    region_means,
    reprojection_errors,
    summarize_distances,
    surface_distances,
)

log = logging.getLogger(__name__)
GROUPS = {"body": ("body25",), "hands": ("hand_left", "hand_right"), "face": ("face70",)}
STAGE_ORDER = tuple(KEYPOINT_STAGES)  # the stage table's order
DEFAULT_FPS = 30.0
PANOPTIC_FPS = {"hd_29_97": 29.97, "vga_25": 25.0}
GT_ROW = "gt"
"""The ground truth's own jitter and bone variation (the floor a smooth capture approaches), as a row."""


def butterworth_row(stage: str, cutoff_hz: float = 6.0) -> str:
    """Name of the pseudo-stage row of `stage`'s keypoints after the Butterworth low-pass, e.g.
    'fit_icp_2+butterworth6Hz'."""
    return f"{stage}+butterworth{cutoff_hz:g}Hz"


def load_gt_keypoints(gt_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth `frames` (F,) and keypoints (F, 137, 3) metres from `gt_dir/keypoints3d.npz` of one person; any
    subset of the TOTAL_137 parts (body25, hand_left, hand_right, face70) may be present, the others are NaN (not
    evaluated). Several people: `load_gt_people`."""
    frames, kp = load_gt_people(gt_dir)
    if kp.shape[1] != 1:
        raise ValueError(f"{gt_dir / 'keypoints3d.npz'}: {kp.shape[1]} people; read it with load_gt_people")
    return frames, kp[:, 0]


def sequence_fps(root: str | Path | None) -> float:
    """Frame rate of a sequence: `fps` of its sequence.yaml, else the simulator's gt/simulation.json config, else
    Panoptic's hdPose3d `fpsType` (hd_29_97 = 29.97 fps), else 30 fps (logged)."""
    if root is not None and Path(root).is_dir():
        root = Path(root)
        seq_yaml = root / "sequence.yaml"
        if seq_yaml.exists():
            import yaml

            fps = (yaml.safe_load(seq_yaml.read_text()) or {}).get("fps")
            if fps is not None:
                return float(fps)
        sim = layout.gt_simulation_file(root)
        if sim.exists():
            fps = json.loads(sim.read_text()).get("config", {}).get("fps")
            if fps is not None:
                return float(fps)
        pose = next(iter(sorted((root / "hdPose3d_stage1_coco19").glob("body3DScene_*.json"))), None)
        if pose is not None:
            kind = json.loads(pose.read_text()).get("fpsType")
            if kind in PANOPTIC_FPS:
                return PANOPTIC_FPS[kind]
    log.warning(
        "%s: no frame rate found (sequence.yaml fps, gt/simulation.json, Panoptic fpsType); using %g fps",
        root,
        DEFAULT_FPS,
    )
    return DEFAULT_FPS


class Detections:
    """The fitting cameras' 2D detections of the run (ingest's `detections2d`, person 0) and their cameras."""

    def __init__(
        self, frames: np.ndarray, det: np.ndarray, cameras: CameraArrays, names: tuple[str, ...], min_confidence: float
    ):
        self.frames, self.det, self.cameras, self.names = frames, det, cameras, names
        self.min_confidence = min_confidence

    def at(self, frames: np.ndarray) -> np.ndarray:
        """(frame, view, keypoint, xyc) for `frames` (NaN rows where ingest has no finished frame)."""
        out = np.full((len(frames), *self.det.shape[1:]), np.nan)
        out[..., 2] = 0.0
        pos = np.searchsorted(self.frames, frames)
        ok = (pos < len(self.frames)) & (self.frames[np.minimum(pos, len(self.frames) - 1)] == frames)
        out[ok] = self.det[pos[ok]]
        return out


def load_detections(
    store: ArtifactStore, sequence: str | None, root: str | None, slot: int | None = None
) -> Detections | None:
    """The finished frames of the latest ingest instance (of `sequence`) with the fitting cameras of the sequence
    at `root`, detections below the triangulation's `min_confidence` masked; None when either is unavailable.
    slot: with several people, the detections of the person in that `track` slot (person 0 of ingest if None)."""
    if not store.instances("ingest") or root is None:
        return None
    try:
        from totalcapture.pipeline.io.panoptic import discover_sequence

        manifest = discover_sequence(root)
    except Exception as exc:  # a moved or changed sequence: evaluate the rest
        log.warning("%s: cannot read the sequence's cameras (%s); no reprojection error", root, exc)
        return None
    ing = latest_instance(store, "ingest", None, sequence)
    done = ing.status() == DONE
    if not done.any():
        return None
    if slot is None:
        det = ing.read_all("detections2d")[done][:, 0].astype(np.float64)  # (frame, view, keypoint, xyc)
    else:
        det = _slot_detections(store, sequence, ing, done, slot)
        if det is None:
            return None
    names = tuple(manifest.rig.fit_cameras)
    if det.shape[1] != len(names):
        log.warning(
            "%s: ingest has %d views, the sequence %d fitting cameras; no reprojection error",
            root,
            det.shape[1],
            len(names),
        )
        return None
    min_conf = 0.0
    if store.instances("triangulate"):
        min_conf = float(latest_instance(store, "triangulate", None, sequence).attrs["config"].get("min_confidence", 0))
    frames = np.asarray(ing.frames)[done]
    return Detections(frames, det, manifest.rig.arrays(names), names, min_conf)


def _slot_detections(store: ArtifactStore, sequence: str | None, ing, done: np.ndarray, slot: int):
    """(frame, view, keypoint, xyc) of ingest's finished frames: the person `track` put in `slot` (NaN, NaN, 0
    where the slot is empty); None without a finished `track`."""
    if not store.instances("track"):
        return None
    track = latest_instance(store, "track", None, sequence)
    try:
        source, track_frames = track.read_reduction("source"), np.asarray(track.read_reduction("frames"))
    except Exception as exc:  # an unfinished reduction: evaluate the rest
        log.warning("%s: no track slots (%s); no per-person reprojection error", track.path, exc)
        return None
    frames = np.asarray(ing.frames)[done]
    pos = np.searchsorted(track_frames, frames)
    ok = (pos < len(track_frames)) & (track_frames[np.minimum(pos, len(track_frames) - 1)] == frames)
    src = np.where(ok, np.asarray(source)[np.minimum(pos, len(track_frames) - 1), slot], -1).astype(np.int64)
    det = ing.read_all("detections2d")[done].astype(np.float64)  # (frame, person, view, keypoint, xyc)
    out = det[np.arange(len(frames)), np.maximum(src, 0)]
    out[src < 0] = (np.nan, np.nan, 0.0)
    try:  # a merge undone: each of the two slots sharing a person has some of its views (track 4 on)
        views = np.asarray(track.read_reduction("source_views"))[np.minimum(pos, len(track_frames) - 1), slot]
    except Exception:  # a track instance from before the split
        views = None
    if views is not None:
        out[ok[:, None] & (views == 0)] = (np.nan, np.nan, 0.0)
    return out


def keypoint_metrics(
    kp: np.ndarray,
    frames: np.ndarray,
    all_frames: int,
    gt_kp: np.ndarray | None = None,
    detections: Detections | None = None,
    detector_points: np.ndarray | None = None,
) -> dict:
    """The temporal, skeletal, reprojection and coverage metrics of one stage's keypoints.

    Args:
        kp: (frame, keypoint, 3) metres, TOTAL_137, the finished frames; frames: (frame,) their numbers.
        all_frames: number of frames the stage was asked for (coverage counts unfinished ones as not found).
        gt_kp: (frame, keypoint, 3) metres, ground truth at `frames`, or None.
        detections: the 2D detections and cameras, or None (no reprojection error).
        detector_points: (frame, keypoint, 3) metres, where the fit put the detector's keypoints
            (`detector_keypoints`), or None. Given, the reprojection error (`reproj_<group>_px`) is theirs, and
            the model's own keypoints' is `reproj_<group>_model_px` (`_model_mean_px`): a fit to the built-in detector's detections
            matches its Adam's detection targets, which lie off the model's own joints by definition (§5.1).
    Returns a flat dict (mm/frame², %, px, fractions) plus "per_frame" and "per_camera" lists.
    """
    out: dict = {"per_frame": {}}
    pf = out["per_frame"]
    jit = group_mean(jitter(kp, frames) * 1000)  # {group: (frame,)} mm/frame²
    for g, v in jit.items():
        out[f"jitter_{g}_mm"] = nanmean_or_nan(v)
        pf[f"jitter_{g}_mm"] = v.tolist()
    if gt_kp is not None:
        acc = group_mean(acceleration_error(kp, gt_kp, frames) * 1000)
        for g, v in acc.items():
            out[f"accel_{g}_mm"] = nanmean_or_nan(v)
            pf[f"accel_{g}_mm"] = v.tolist()
    cv = bone_length_cv(kp) * 100  # (bone,) %
    by_name = {name: float(c) for (name, _, _), c in zip(TOTAL_BONES, cv)}
    limbs = np.asarray([by_name[b] for b in BODY_LIMBS.values()])
    out["bone_cv_limbs_pct"] = nanmean_or_nan(limbs)
    out["bone_cv_max_pct"] = float(np.nanmax(limbs)) if np.isfinite(limbs).any() else float("nan")
    out["bone_cv_pct"] = by_name
    scale = len(frames) / max(all_frames, 1)  # unfinished frames count as not found
    for g, idx in KEYPOINT_GROUPS.items():
        out[f"coverage_{g}"] = coverage(kp, idx, 0.5) * scale if len(kp) else 0.0
    out["coverage_limbs"] = coverage(kp, LIMB_KEYPOINTS, 1.0) * scale if len(kp) else 0.0
    if detections is not None:
        det = detections.at(frames)
        points = kp if detector_points is None else detector_points
        err = reprojection_errors(points, det, detections.cameras, detections.min_confidence)
        per_cam: dict = {"camera": list(detections.names)}
        if detections.cameras.size is not None:  # the pixel figures' scale (the report judges them at 1080 rows)
            per_cam["image_height_px"] = detections.cameras.size[:, 1].astype(float).tolist()
            out["image_height_px"] = float(np.median(detections.cameras.size[:, 1]))
        with _nan_quiet():
            for g, idx in KEYPOINT_GROUPS.items():
                e = err[:, :, idx]  # (frame, view, keypoint) px
                out[f"reproj_{g}_px"], out[f"reproj_{g}_mean_px"] = _median_mean(e)
                e_v = np.moveaxis(e, 1, 0).reshape(e.shape[1], -1)  # (view, frame * keypoint)
                per_cam[f"{g}_median_px"] = np.nanmedian(e_v, axis=1).tolist()
                per_cam[f"{g}_mean_px"] = np.nanmean(e_v, axis=1).tolist()
                pf[f"reproj_{g}_px"] = np.nanmedian(e.reshape(len(e), -1), axis=1).tolist()
            if detector_points is not None:
                own = reprojection_errors(kp, det, detections.cameras, detections.min_confidence)
                for g, idx in KEYPOINT_GROUPS.items():
                    out[f"reproj_{g}_model_px"], out[f"reproj_{g}_model_mean_px"] = _median_mean(own[:, :, idx])
        out["reprojected"] = "keypoints" if detector_points is None else "detection targets"
        out["per_camera"] = per_cam
    return out


def _median_mean(err: np.ndarray) -> tuple[float, float]:
    """Median and mean of the finite values of `err` (NaN, NaN where there are none)."""
    e = err[np.isfinite(err)]
    return (float(np.median(e)), float(e.mean())) if e.size else (float("nan"), float("nan"))


def detector_keypoints(inst, sel: np.ndarray) -> np.ndarray | None:
    """(frame, slot, 137, 3) metres: where the fits of `inst` (a fit stage instance) at its frames `sel` put the
    built-in detector's keypoints: its Adam's detection targets on the fitted surface, the points those fits matched
    to the detections (`tasks.models.adam.Adam.fitting_model`). None where the fits matched the model's own
    keypoints (the detector did not feed them, or the model has no detection targets) or the model file cannot be
    read any more (with a warning). NaN for empty slots."""
    if "detect" not in (inst.attrs.get("upstream") or {}) or not has_output(inst, "params"):
        return None
    from totalcapture.pipeline.io.models import detector_model_of_config
    from totalcapture.tasks.models.lbs import forward

    try:
        model = detector_model_of_config(inst.attrs["config"])
    except (OSError, ValueError) as exc:  # the model file moved or changed since the run: evaluate the rest
        log.warning("%s: cannot read its Adam's detection targets (%s); reprojecting its keypoints", inst.path, exc)
        return None
    if model is None:
        return None
    cols = np.asarray([TOTAL_137.names.index(str(n)) for n in model.keypoint_names], np.int64)
    params = np.asarray(inst.read_all("params"), np.float64)[sel]  # (frame, slot, param)
    out = np.full((*params.shape[:2], len(TOTAL_137), 3), np.nan)
    for f, s in np.argwhere(np.isfinite(params).all(axis=-1)):
        out[f, s, cols] = forward(model, params[f, s]).keypoints
    return out


@contextlib.contextmanager
def _nan_quiet():
    """Rows that are all NaN (unfinished frames, groups not found) are expected here: no RuntimeWarning for them."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def evaluate(
    work: str,
    gt_dir: str | Path | None = None,
    stages: tuple[str, ...] = STAGE_ORDER,
    surface_every: int = 1,
    key: str | None = None,
    sequence: str | None = None,
    butterworth: tuple[str, ...] = (),
    cutoff_hz: float = 6.0,
    fps: float | None = None,
) -> dict[str, dict]:
    """`evaluate_store` (the metrics, below), `recovering` from damaged chunks: a damaged finished frame it reads
    is recomputed from its inputs (with a warning saying so), or named with the repair commands."""
    return recovering(evaluate_store, work, gt_dir, stages, surface_every, key, sequence, butterworth, cutoff_hz, fps)


def evaluate_store(
    work: str,
    gt_dir: str | Path | None = None,
    stages: tuple[str, ...] = STAGE_ORDER,
    surface_every: int = 1,
    key: str | None = None,
    sequence: str | None = None,
    butterworth: tuple[str, ...] = (),
    cutoff_hz: float = 6.0,
    fps: float | None = None,
) -> dict[str, dict]:
    """Metrics per stage (those present in the store).

    With ground truth (`gt_dir`, or else the sequence's own `gt/` folder when it has one): keypoint error per
    group (mm, keys `<group>_mm`), acceleration error per group (mm/frame², `accel_<group>_mm`) and, for fit
    stages, mean / 90th-percentile distance (mm) from the ground-truth surface to the fitted surface and back;
    then a row "gt" with the ground truth's own jitter and bone variation. Always: jitter (mean |acceleration|,
    mm/frame², `jitter_<group>_mm`), bone-length coefficient of variation (%, mean and max over the body limbs,
    per bone), coverage (fraction of frames with each group found, `coverage_<group>`), reprojection error of
    the keypoints against the fitting cameras' detections (median / mean px, per camera under "per_camera").

    `surface_every`: evaluate surfaces on every n-th frame (keypoints use every frame); `sequence`: which sequence
    of a dataset store; `butterworth`: stages whose keypoints are also evaluated after a zero-phase 4th-order
    Butterworth low-pass at `cutoff_hz` (row `<stage>+butterworth<cutoff>Hz`); `fps`: the frame rate (default:
    `sequence_fps` of the sequence). Per-frame arrays for the plots are under "per_frame".
    """
    butterworth = tuple(resolve_stage_name(s) for s in butterworth)  # fit_icp = its last pass
    unknown = [s for s in butterworth if s not in stages]
    if unknown:
        raise ValueError(f"--butterworth {unknown}: not a keypoint stage; choose from {list(stages)}")
    store = ArtifactStore(store_location(work), create=False)
    present = [s for s in stages if store.instances(s)]
    if not present:
        raise ValueError(f"{work}: no finished stage to evaluate (stages looked for: {list(stages)})")
    root = latest_instance(store, present[0], None, sequence).attrs.get("sequence")
    root = root if isinstance(root, str) else None
    if gt_dir is None and root is not None and (layout.gt_keypoints_file(Path(root))).exists():
        gt_dir = Path(root) / "gt"
        log.info("evaluating against the sequence's ground truth %s", gt_dir)
    gt_dir = None if gt_dir is None else Path(gt_dir)
    gt_frames, gt_people = load_gt_people(gt_dir) if gt_dir is not None else (None, None)
    gt_kp = None if gt_people is None or gt_people.shape[1] > 1 else gt_people[:, 0]
    fps = float(fps) if fps is not None else sequence_fps(root)
    detections = load_detections(store, sequence, root)
    slot_detections: dict[int, Detections | None] = {}
    results: dict[str, dict] = {}
    for stage in present:
        inst = latest_instance(store, stage, key if stage == stages[-1] else None, sequence)
        done = inst.status() == DONE
        frames = np.asarray(inst.frames)
        sel = np.flatnonzero(done if gt_frames is None else done & np.isin(frames, gt_frames))
        if sel.size == 0:
            continue
        gi = None if gt_frames is None else np.searchsorted(gt_frames, frames[sel])
        est_people = inst.read_all(KEYPOINT_STAGES[stage])[sel][..., :3].astype(np.float64)  # (F, slot, 137, 3)
        several = est_people.shape[1] > 1 or (gt_people is not None and gt_people.shape[1] > 1)
        detector_people = detector_keypoints(inst, sel) if detections is not None or several else None
        if several:
            for s in range(est_people.shape[1]):
                if s not in slot_detections:
                    slot_detections[s] = load_detections(store, sequence, root, slot=s)
            gt_sel = None if gi is None else gt_people[gi]
            results.update(
                _evaluate_people(
                    stage,
                    inst,
                    est_people,
                    gt_sel,
                    frames,
                    sel,
                    done,
                    fps,
                    butterworth,
                    cutoff_hz,
                    slot_detections,
                    gt_frames,
                    gt_dir,
                    surface_every,
                    detector_people,
                )
            )
            continue
        gt_sel = None if gi is None else gt_kp[gi]
        est = est_people[:, 0]
        on_det = None if detector_people is None else detector_people[:, 0]
        rows = [(stage, est, on_det)]
        if stage in butterworth:
            smooth = functools.partial(butterworth_lowpass, frames=frames[sel], fps=fps, cutoff_hz=cutoff_hz)
            rows.append((butterworth_row(stage, cutoff_hz), smooth(est), None if on_det is None else smooth(on_det)))
        for name, kp, kp_det in rows:
            entry: dict = {"frames": int(sel.size), "key": inst.key, "fps": fps}
            entry.update(keypoint_metrics(kp, frames[sel], len(frames), gt_sel, detections, kp_det))
            entry["per_frame"]["frame"] = frames[sel].tolist()
            entry["failed_frames"] = int(len(frames) - done.sum())
            if gt_sel is not None:
                n_gt_frames = int(np.isin(frames, gt_frames).sum())  # unfinished frames count as not found
                _gt_errors(entry, kp, gt_sel, n_gt_frames)
            if name == stage == "triangulate":
                _uncertainty(entry, store, sequence, frames[sel], kp, gt_sel)
            if name == stage:
                _joint_uncertainty(entry, store, inst, frames[sel], kp, gt_sel)
            if name == stage and gt_dir is not None and has_output(inst, "vertices"):
                one = 0 if (gt_dir / "meshes" / "person_0").is_dir() else None  # a one-person crowd's gt
                _surface_errors(entry, inst, sel, frames, gt_dir, surface_every, person=one)
            results[name] = entry
    if not results:
        what = f" against {gt_dir}" if gt_dir is not None else ""
        raise ValueError(f"{work}: no finished stage to evaluate{what}")
    _improvement(results, present)
    if gt_people is not None:
        persons = []
        for g in range(gt_people.shape[1]):
            entry = {"frames": int(len(gt_frames)), "key": None, "fps": fps}
            entry.update(keypoint_metrics(gt_people[:, g], gt_frames, len(gt_frames)))
            entry["per_frame"]["frame"] = np.asarray(gt_frames).tolist()
            persons.append({"person": g, "slot": None, **entry})
        if len(persons) == 1:
            results[GT_ROW] = {k: v for k, v in persons[0].items() if k not in ("person", "slot")}
        else:
            results[GT_ROW] = people_entry(persons[0], persons, None)
    return results


IMPROVED_PX = 0.05
"""A frame's median reprojection error must move by more than this (px) to count as improved or made worse."""


def _improvement(results: dict[str, dict], order: list[str]) -> None:
    """Per stage after the first: in how many frames it made each group's median reprojection error against the
    detections lower (`improved_<group>`) or higher (`worse_<group>`) than the stage before it did, over the
    frames both have (`compared_frames`): without ground truth, which stages did any work on a sequence (a fit
    stage without a cloud or silhouettes repeats its input; a failed pass improves nothing)."""
    prev = None
    for stage in order:
        row = results.get(stage)
        if row is None or "reproj_body_px" not in row.get("per_frame", {}):
            continue
        if prev is not None:
            a, b = prev["per_frame"], row["per_frame"]
            common, ia, ib = np.intersect1d(a["frame"], b["frame"], return_indices=True)
            row["compared_frames"] = int(common.size)
            for g in ("body", "hands", "face"):
                k = f"reproj_{g}_px"
                if k not in a or k not in b:
                    continue
                with np.errstate(invalid="ignore"):
                    d = np.asarray(b[k], float)[ib] - np.asarray(a[k], float)[ia]
                row[f"improved_{g}"] = int((d < -IMPROVED_PX).sum())
                row[f"worse_{g}"] = int((d > IMPROVED_PX).sum())
        prev = row


def _evaluate_people(
    stage: str,
    inst,
    est: np.ndarray,
    gt: np.ndarray | None,
    frames: np.ndarray,
    sel: np.ndarray,
    done: np.ndarray,
    fps: float,
    butterworth: tuple[str, ...],
    cutoff_hz: float,
    detections: dict,
    gt_frames: np.ndarray | None,
    gt_dir: Path | None = None,
    surface_every: int = 1,
    detector_people: np.ndarray | None = None,
) -> dict[str, dict]:
    """The rows of one multi-person stage (`evaluate_people`): est (F, slot, 137, 3) and gt (F, person, 137, 3)
    metres at frames[sel]; detections {slot: Detections | None}; detector_people (F, slot, 137, 3) or None, as
    `keypoint_metrics`' `detector_points`. A fit stage's surfaces are evaluated per matched
    (gt person, slot) pair where the ground truth has that person's meshes (`gt/meshes/person_<g>/`,
    `simulate-crowd --bodies`), as `_surface_errors` does for one person."""
    match = None if gt is None else match_people(est, gt)
    occupied = np.flatnonzero(np.isfinite(est).all(axis=-1).any(axis=(0, 2)))
    if gt is not None:
        pairs = [(g, match["slot_of"].get(g)) for g in range(gt.shape[1])]
        unmatched = [int(s) for s in occupied if s not in match["slot_of"].values()]  # rows without gt metrics
        if any(s is None for _, s in pairs):
            log.warning("%s: ground-truth persons %s match no person slot", stage, [g for g, s in pairs if s is None])
    else:
        pairs = [(None, int(s)) for s in occupied]
        unmatched = []
    n_gt_frames = None if gt_frames is None else int(np.isin(frames, gt_frames).sum())
    names = [stage] + ([butterworth_row(stage, cutoff_hz)] if stage in butterworth else [])
    rows = {}
    for name in names:
        persons = []
        for g, s in pairs + [(None, s) for s in unmatched]:
            kp = np.full(est.shape[:1] + est.shape[2:], np.nan) if s is None else est[:, s]
            kp_det = None if detector_people is None or s is None else detector_people[:, s]
            if name != stage and s is not None:
                kp = butterworth_lowpass(kp, frames[sel], fps, cutoff_hz)
                kp_det = None if kp_det is None else butterworth_lowpass(kp_det, frames[sel], fps, cutoff_hz)
            entry: dict = {
                "person": None if g is None else int(g),
                "slot": None if s is None else int(s),
                "frames": int(sel.size),
                "key": inst.key,
                "fps": fps,
            }
            with _nan_quiet():
                entry.update(
                    keypoint_metrics(
                        kp,
                        frames[sel],
                        len(frames),
                        None if g is None else gt[:, g],
                        None if s is None else detections.get(int(s)),
                        kp_det,
                    )
                )
            entry["per_frame"]["frame"] = frames[sel].tolist()
            entry["failed_frames"] = int(len(frames) - done.sum())
            if g is not None:
                _gt_errors(entry, kp, gt[:, g], n_gt_frames)
                if s is not None:
                    entry["identity_switches"] = match["switches"][g]
                    if name == stage and gt_dir is not None and has_output(inst, "vertices"):
                        _surface_errors(entry, inst, sel, frames, gt_dir, surface_every, person=g, slot=s)
            persons.append(entry)
        if not persons:
            continue
        scored = [p for p in persons if gt is None or p["person"] is not None]  # the mean: over gt persons
        rows[name] = people_entry({"frames": int(sel.size), "key": inst.key, "fps": fps}, scored, match)
        rows[name]["persons"] = persons
    return rows


def _gt_errors(entry: dict, est: np.ndarray, gt: np.ndarray, n_frames: int | None = None) -> None:
    """Keypoint error per group (mm, over the keypoints found), the fraction found among those with ground truth
    in `n_frames` requested frames (unfinished frames count as not found) and the number missed; groups without
    ground truth are left out."""
    err = keypoint_errors(est, gt)  # (F, 137)
    have = np.all(np.isfinite(gt), axis=-1)  # (F, 137)
    scale = len(est) / max(n_frames or len(est), 1)
    for group, parts in GROUPS.items():
        cols = np.concatenate([np.arange(137)[TOTAL_137.slices[p]] for p in parts])
        e, h = err[:, cols], have[:, cols]
        if not h.any():
            continue
        ok = np.isfinite(e) & h
        entry[f"{group}_mm"] = float(e[ok].mean() * 1000) if ok.any() else float("nan")
        entry[f"{group}_found"] = float(ok.sum() / h.sum() * scale)
        entry[f"{group}_missed"] = int(h.sum() - ok.sum())
        with _nan_quiet():
            entry["per_frame"][f"{group}_mm"] = (np.nanmean(np.where(h, e, np.nan), axis=1) * 1000).tolist()


def _uncertainty(
    entry: dict, store: ArtifactStore, sequence: str | None, frames: np.ndarray, est: np.ndarray, gt: np.ndarray | None
) -> None:
    """The `uncertainty` stage's view of the triangulation (single person): median predicted sigma per group
    (`sigma_<group>_mm`) and, with ground truth, RMS actual error / RMS predicted sigma (`sigma_ratio_<group>`, 1 =
    the uncertainty is right; > 1: it is too confident) over keypoints with both. `est` (frame, 137, 3) metres."""
    if not store.instances("uncertainty"):
        return
    inst = latest_instance(store, "uncertainty", None, sequence)
    done = inst.status() == DONE
    index = {int(f): i for i, f in enumerate(inst.frames)}
    rows = np.asarray([index.get(int(f), -1) for f in frames])
    have = (rows >= 0) & done[np.maximum(rows, 0)]
    if not have.any():
        return
    sigma = np.full(est.shape[:2], np.nan)
    sigma[have] = inst.read_all("sigma")[rows[have], 0]
    err = None if gt is None else np.linalg.norm(est - gt[..., :3], axis=-1)
    for group, parts in GROUPS.items():
        cols = np.concatenate([np.arange(len(TOTAL_137))[TOTAL_137.slices[p]] for p in parts])
        s = sigma[:, cols]
        if np.isfinite(s).any():
            entry[f"sigma_{group}_mm"] = float(np.nanmedian(s) * 1e3)
        if err is not None:
            e = err[:, cols]
            both = np.isfinite(s) & np.isfinite(e)
            if both.any():
                entry[f"sigma_ratio_{group}"] = float(np.sqrt(np.mean(e[both] ** 2) / np.mean(s[both] ** 2)))


COVERAGE_Z = 1.96
"""Half-width of the 95 % interval of a Gaussian in standard deviations (the per-axis interval of `cover95_*`)."""


def _joint_uncertainty(
    entry: dict, store: ArtifactStore, inst, frames: np.ndarray, est: np.ndarray, gt: np.ndarray | None
) -> None:
    """The `joint_uncertainty` stage's view of the fit instance `inst` it was computed from (single person): median
    per-axis std per group (`std_<group>_mm`) and, with ground truth, the share of (frame, keypoint, axis) whose
    error lies within the 95 % interval ``|e_axis| <= 1.96 std_axis`` (`cover95_<group>`; calibrated to 0.95);
    per frame (`per_frame`): RMS per-axis std and RMS per-axis error per group (`std_<group>_mm`,
    `axis_err_<group>_mm`), for the figure. `est` (frame, 137, 3) metres."""
    from totalcapture.pipeline.engine.runner import joint_std_of

    std = joint_std_of(store, inst, frames)
    if std is None:
        return
    std = std[:, 0].astype(np.float64)  # (frame, 137, 3)
    err = None if gt is None else np.abs(est - gt[..., :3])
    pf = entry["per_frame"]
    for group, parts in GROUPS.items():
        cols = np.concatenate([np.arange(len(TOTAL_137))[TOTAL_137.slices[p]] for p in parts])
        s = std[:, cols]
        if not np.isfinite(s).any():
            continue
        entry[f"std_{group}_mm"] = float(np.nanmedian(s) * 1e3)
        with _nan_quiet():
            pf[f"std_{group}_mm"] = (np.sqrt(np.nanmean(s**2, axis=(1, 2))) * 1e3).tolist()
        if err is not None:
            e = err[:, cols]
            both = np.isfinite(s) & np.isfinite(e)
            if both.any():
                entry[f"cover95_{group}"] = float(np.mean(e[both] <= COVERAGE_Z * s[both]))
                with _nan_quiet():
                    pf[f"axis_err_{group}_mm"] = (
                        np.sqrt(np.nanmean(np.where(both, e, np.nan) ** 2, axis=(1, 2))) * 1e3
                    ).tolist()


def _region_of_parts(vertex_part: np.ndarray) -> np.ndarray:
    """Surface region (0 body, 1 hands, 2 face) of a model's vertex parts (PART_BODY/FACE/HAND_LEFT/HAND_RIGHT)."""
    from totalcapture.tasks.models.body_model import PART_FACE, PART_HAND_LEFT, PART_HAND_RIGHT

    vp = np.asarray(vertex_part)
    return np.where(np.isin(vp, (PART_HAND_LEFT, PART_HAND_RIGHT)), 1, np.where(vp == PART_FACE, 2, 0))


def _surface_errors(
    entry: dict,
    inst,
    sel: np.ndarray,
    frames: np.ndarray,
    gt_dir: Path,
    surface_every: int,
    samples: int = 20000,
    person: int | None = None,
    slot: int = 0,
) -> None:
    """Vertex-sampled surface distances (legacy columns) and the area-weighted ones (`surface_area_mm`, both
    directions, `samples` points each, per region `surface_<region>_mm` where `gt/regions.npz` labels the ground
    truth) of the fit in person slot `slot`. `person`: None for the one person of `gt/meshes/mesh_<frame>.ply`
    (surface_region (vertex,)), else ground-truth person g of `gt/meshes/person_<g>/` (surface_region (person,
    vertex)); frames where the slot holds no fit (NaN vertices) or the person has no mesh are skipped."""
    mesh_dir = gt_dir / "meshes" if person is None else gt_dir / "meshes" / f"person_{person}"
    if not mesh_dir.is_dir():
        return
    from totalcapture.pipeline.io.models import model_of_config

    model, _ = model_of_config(inst.attrs["config"])
    regions_file = gt_dir / "regions.npz"
    gt_region = np.load(regions_file)["surface_region"] if regions_file.exists() else None
    if gt_region is not None and person is not None:
        gt_region = gt_region[person] if gt_region.ndim == 2 and person < len(gt_region) else None
    fit_region = _region_of_parts(model.vertex_part)
    g2f, f2g, per, done = [], [], [], []
    area = {"gt_to_fit": [], "fit_to_gt": [], "gt_region": [], "fit_region": []}
    for i, f in zip(sel[::surface_every], frames[sel][::surface_every]):
        path = mesh_dir / layout.mesh_file_name(f, "ply")
        if not path.exists():
            continue
        fit_v = read_output(inst, "vertices", int(i))[slot]
        if not np.all(np.isfinite(fit_v)):
            continue
        gt_v, gt_f = read_mesh(path)
        done.append(int(f))
        d = surface_distances(fit_v, model.faces, gt_v, gt_f)
        g2f.append(d["gt_to_fit"])
        f2g.append(d["fit_to_gt"])
        per.append(0.5 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()) * 1000)
        reg = gt_region if gt_region is not None and len(gt_region) == len(gt_v) else np.zeros(len(gt_v), int)
        a = area_surface_distances(fit_v, model.faces, fit_region, gt_v, gt_f, reg, samples, seed=int(f))
        for k in area:
            area[k].append(a[k])
    if not g2f:
        return
    entry["gt_to_fit_mean_mm"], entry["gt_to_fit_p90_mm"] = summarize_distances(np.concatenate(g2f))
    entry["fit_to_gt_mean_mm"], entry["fit_to_gt_p90_mm"] = summarize_distances(np.concatenate(f2g))
    entry["surface_mean_mm"] = 0.5 * (entry["gt_to_fit_mean_mm"] + entry["fit_to_gt_mean_mm"])
    a = {k: np.concatenate(v) for k, v in area.items()}
    entry["surface_area_gt_to_fit_mm"], _ = summarize_distances(a["gt_to_fit"])
    entry["surface_area_fit_to_gt_mm"], _ = summarize_distances(a["fit_to_gt"])
    entry["surface_area_mm"] = 0.5 * (entry["surface_area_gt_to_fit_mm"] + entry["surface_area_fit_to_gt_mm"])
    if gt_region is not None:
        g, fr = region_means(a["gt_to_fit"], a["gt_region"]), region_means(a["fit_to_gt"], a["fit_region"])
        for name in SURFACE_REGIONS:
            entry[f"surface_{name}_mm"] = (
                float(np.nanmean([g[name], fr[name]])) if np.isfinite([g[name], fr[name]]).any() else float("nan")
            )
    entry["per_frame"]["surface_frame"] = done
    entry["per_frame"]["surface_mm"] = per


COLUMNS = (
    ("body_mm", "body"),
    ("hands_mm", "hands"),
    ("face_mm", "face"),
    ("surface_mean_mm", "surface"),
    ("surface_area_mm", "surf area"),
    ("surface_body_mm", "surf body"),
    ("surface_hands_mm", "surf hands"),
    ("surface_face_mm", "surf face"),
    ("gt_to_fit_mean_mm", "gt->fit"),
    ("gt_to_fit_p90_mm", "gt->fit p90"),
    ("fit_to_gt_mean_mm", "fit->gt"),
    ("fit_to_gt_p90_mm", "fit->gt p90"),
)
TEMPORAL_COLUMNS = (
    ("accel_body_mm", "acc body"),
    ("accel_hands_mm", "acc hands"),
    ("accel_face_mm", "acc face"),
    ("jitter_body_mm", "jit body"),
    ("jitter_hands_mm", "jit hands"),
    ("jitter_face_mm", "jit face"),
    ("bone_cv_limbs_pct", "boneCV %"),
    ("bone_cv_max_pct", "boneCV max"),
)
"""Acceleration error and jitter in mm/frame², bone-length CV over the body limbs in %."""
GT_FREE_COLUMNS = (
    ("reproj_body_px", "rep body"),
    ("reproj_hands_px", "rep hands"),
    ("reproj_face_px", "rep face"),
    ("coverage_body", "cov body"),
    ("coverage_hands", "cov hands"),
    ("coverage_face", "cov face"),
    ("coverage_limbs", "cov limbs"),
    ("body_found", "found body"),
    ("hands_found", "found hands"),
    ("face_found", "found face"),
)
"""Median reprojection error in px; coverage as fractions of frames."""
IMPROVEMENT_COLUMNS = (
    ("compared_frames", "compared"),
    ("improved_body", "body +"),
    ("worse_body", "body -"),
    ("improved_hands", "hands +"),
    ("worse_hands", "hands -"),
    ("improved_face", "face +"),
    ("worse_face", "face -"),
)
"""Frames in which a stage lowered / raised a group's median reprojection error by more than `IMPROVED_PX` against
the stage before it (`_improvement`)."""
UNCERTAINTY_COLUMNS = (
    ("sigma_body_mm", "σ body"),
    ("sigma_hands_mm", "σ hands"),
    ("sigma_face_mm", "σ face"),
    ("sigma_ratio_body", "e/σ body"),
    ("sigma_ratio_hands", "e/σ hands"),
    ("sigma_ratio_face", "e/σ face"),
)
"""The `uncertainty` stage on the triangulation: median predicted 3D error (mm) and, with ground truth, RMS actual
error / RMS predicted (1 = right, > 1 = too confident)."""
JOINT_UNCERTAINTY_COLUMNS = (
    ("std_body_mm", "std body"),
    ("std_hands_mm", "std hands"),
    ("std_face_mm", "std face"),
    ("cover95_body", "in95 body"),
    ("cover95_hands", "in95 hands"),
    ("cover95_face", "in95 face"),
)
"""The `joint_uncertainty` stage on the final fit: median per-axis std (mm) and, with ground truth, the share of
per-axis errors within the 95 % interval (1.96 std; calibrated to 0.95)."""


def _table(results: dict[str, dict], columns, title: str, fmt: str = ".2f") -> str:
    width = max(17, *(len(s) + 2 for s in results))
    lines = [f"{title:<{width}}{'frames':>7}" + "".join(f"{t:>11}" for _, t in columns)]
    for stage, r in results.items():
        cells = "".join(f"{r[k]:>11{fmt}}" if k in r else f"{'-':>11}" for k, _ in columns)
        lines.append(f"{stage:<{width}}{r['frames']:>7}{cells}")
    return "\n".join(lines)


def format_table(results: dict[str, dict]) -> str:
    """The accuracy table (mm; rows with ground truth only), then the temporal table (mm/frame², %) and the
    ground-truth-free table (px, fractions); several people: a '<stage> (mean)' row, one '<stage>[person g]' row
    per person and the identity match with its switch count."""
    parts = []
    ids = identity_lines(results)
    gt_free = expand_rows({s: r for s, r in results.items() if s != GT_ROW})
    results = expand_rows(results)
    with_gt = {s: r for s, r in results.items() if any(k in r for k, _ in COLUMNS)}
    if with_gt:
        width = max(15, *(len(s) + 2 for s in with_gt))
        head = f"{'stage (mm)':<{width}}{'frames':>7}" + "".join(f"{t:>13}" for _, t in COLUMNS)
        lines = [head]
        for stage, r in with_gt.items():
            cells = "".join(f"{r[k]:>13.2f}" if k in r else f"{'-':>13}" for k, _ in COLUMNS)
            lines.append(f"{stage:<{width}}{r['frames']:>7}{cells}")
        parts.append("\n".join(lines))
    parts.append(_table(results, TEMPORAL_COLUMNS, "stage (mm/frame²)"))
    if any("reproj_body_px" in r for r in results.values()) or any("coverage_body" in r for r in results.values()):
        parts.append(_table(gt_free, GT_FREE_COLUMNS, "stage (px, frac)"))
    with_change = {s: r for s, r in gt_free.items() if "compared_frames" in r}
    if with_change:
        parts.append(_table(with_change, IMPROVEMENT_COLUMNS, "frames better+/worse-", "d"))
    with_sigma = {s: r for s, r in gt_free.items() if any(k in r for k, _ in UNCERTAINTY_COLUMNS)}
    if with_sigma:
        parts.append(_table(with_sigma, UNCERTAINTY_COLUMNS, "uncertainty (mm)"))
    with_std = {s: r for s, r in gt_free.items() if any(k in r for k, _ in JOINT_UNCERTAINTY_COLUMNS)}
    if with_std:
        parts.append(_table(with_std, JOINT_UNCERTAINTY_COLUMNS, "joint uncertainty (mm, frac)"))
    if ids:
        parts.append("\n".join(["identities (ground-truth person -> slot, matched once per sequence):", *ids]))
    return "\n\n".join(parts)


def write_report(results: dict[str, dict], report_dir: str | Path) -> list[Path]:
    """WORK/report/evaluation.json and figures: errors_per_frame.png (with ground truth), acceleration_per_frame.png,
    bone_cv.png, reprojection_per_camera.png (with detections), joint_uncertainty.png (with the joint_uncertainty
    stage); see `plots`."""
    from totalcapture.pipeline.report import plots

    report_dir = Path(report_dir)
    (report_dir / "figures").mkdir(parents=True, exist_ok=True)
    written = [report_dir / "evaluation.json"]
    written[0].write_text(json.dumps(results, indent=1))
    written += plots.write_figures(results, report_dir / "figures", STAGE_ORDER)
    return written
