"""`totalcapture evaluate`: per-stage accuracy against a simulated sequence's ground truth, with plots."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, store_location
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.stages import KEYPOINT_STAGES
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.metrics import keypoint_errors, summarize_distances, surface_distances

log = logging.getLogger(__name__)
GROUPS = {"body": ("body25",), "hands": ("hand_left", "hand_right"), "face": ("face70",)}
STAGE_ORDER = tuple(KEYPOINT_STAGES)  # the stage table's order


def _load_gt_keypoints(gt_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    path = gt_dir / "keypoints3d.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path}: ground-truth keypoints not found (is {gt_dir} a simulator gt/ folder?)")
    data = np.load(path)
    missing = [k for k in ("frames", *TOTAL_137.slices) if k not in data]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing}")
    kp = np.concatenate([data[k] for k in TOTAL_137.slices], axis=1)  # (F, 137, 3)
    return np.asarray(data["frames"]), kp


def evaluate(work: str, gt_dir: str | Path, stages: tuple[str, ...] = STAGE_ORDER, surface_every: int = 1,
             key: str | None = None, sequence: str | None = None) -> dict[str, dict]:  # fmt: skip
    """Metrics per stage (those present in the store): keypoint error per group (mm) and, for fit stages, mean /
    90th-percentile distance (mm) from the ground-truth surface to the fitted surface and back.

    `surface_every`: evaluate surfaces on every n-th frame (keypoints use every frame); `sequence`: which sequence
    of a dataset store (the one whose `gt_dir` this is). Also returns per-frame
    arrays under "per_frame" for the plots.
    """
    gt_dir = Path(gt_dir)
    gt_frames, gt_kp = _load_gt_keypoints(gt_dir)
    store = ArtifactStore(store_location(work), create=False)
    results: dict[str, dict] = {}
    for stage in stages:
        if not store.instances(stage):
            continue
        inst = latest_instance(store, stage, key if stage == stages[-1] else None, sequence)
        done = inst.status() == DONE
        frames = np.asarray(inst.frames)
        sel = np.flatnonzero(done & np.isin(frames, gt_frames))
        if sel.size == 0:
            continue
        gi = np.searchsorted(gt_frames, frames[sel])
        est = inst.read_all(KEYPOINT_STAGES[stage])[sel][:, 0, :, :3]
        err = keypoint_errors(est, gt_kp[gi])  # (F, 137)
        entry: dict = {"frames": int(sel.size), "key": inst.key, "per_frame": {"frame": frames[sel].tolist()}}
        for group, parts in GROUPS.items():
            cols = np.concatenate([np.arange(137)[TOTAL_137.slices[p]] for p in parts])
            e = err[:, cols]
            entry[f"{group}_mm"] = float(np.nanmean(e) * 1000) if np.isfinite(e).any() else float("nan")
            entry[f"{group}_found"] = float(np.isfinite(e).mean())
            with np.errstate(all="ignore"):
                entry["per_frame"][f"{group}_mm"] = (np.nanmean(e, axis=1) * 1000).tolist()
        if "vertices" in inst.array_names() and (gt_dir / "meshes").is_dir():
            from totalcapture.pipeline.io.models import model_of_config

            model, _ = model_of_config(inst.attrs["config"])
            g2f, f2g, per = [], [], []
            for i, f in zip(sel[::surface_every], frames[sel][::surface_every]):
                gt_v, gt_f = read_mesh(gt_dir / "meshes" / f"mesh_{f:08d}.ply")
                d = surface_distances(inst.read_frame("vertices", int(i))[0], model.faces, gt_v, gt_f)
                g2f.append(d["gt_to_fit"])
                f2g.append(d["fit_to_gt"])
                per.append(0.5 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()) * 1000)
            entry["gt_to_fit_mean_mm"], entry["gt_to_fit_p90_mm"] = summarize_distances(np.concatenate(g2f))
            entry["fit_to_gt_mean_mm"], entry["fit_to_gt_p90_mm"] = summarize_distances(np.concatenate(f2g))
            entry["surface_mean_mm"] = 0.5 * (entry["gt_to_fit_mean_mm"] + entry["fit_to_gt_mean_mm"])
            entry["per_frame"]["surface_frame"] = frames[sel][::surface_every].tolist()
            entry["per_frame"]["surface_mm"] = per
        results[stage] = entry
    if not results:
        raise ValueError(f"{work}: no finished stage to evaluate against {gt_dir}")
    return results


COLUMNS = (("body_mm", "body"), ("hands_mm", "hands"), ("face_mm", "face"), ("surface_mean_mm", "surface"),
           ("gt_to_fit_mean_mm", "gt->fit"), ("gt_to_fit_p90_mm", "gt->fit p90"), ("fit_to_gt_mean_mm", "fit->gt"),
           ("fit_to_gt_p90_mm", "fit->gt p90"))  # fmt: skip


def format_table(results: dict[str, dict]) -> str:
    head = f"{'stage (mm)':<15}{'frames':>7}" + "".join(f"{t:>13}" for _, t in COLUMNS)
    lines = [head]
    for stage, r in results.items():
        cells = "".join(f"{r[k]:>13.2f}" if k in r else f"{'-':>13}" for k, _ in COLUMNS)
        lines.append(f"{stage:<15}{r['frames']:>7}{cells}")
    return "\n".join(lines)


def write_report(results: dict[str, dict], report_dir: str | Path) -> list[Path]:
    """WORK/report/evaluation.json and figures/errors_per_frame.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    report_dir = Path(report_dir)
    (report_dir / "figures").mkdir(parents=True, exist_ok=True)
    written = [report_dir / "evaluation.json"]
    written[0].write_text(json.dumps(results, indent=1))
    metrics = [("body_mm", "body keypoints"), ("hands_mm", "hand keypoints"), ("face_mm", "face keypoints"),
               ("surface_mm", "surface (mean of both directions)")]  # fmt: skip
    fig, axes = plt.subplots(len(metrics), 1, figsize=(9, 2.6 * len(metrics)), sharex=True)
    colours = {stage: f"C{i}" for i, stage in enumerate(STAGE_ORDER)}  # one colour per stage in every panel
    for ax, (m, title) in zip(axes, metrics):
        for stage, r in results.items():
            pf = r["per_frame"]
            if m in pf:
                x = pf["surface_frame"] if m == "surface_mm" else pf["frame"]
                ax.plot(x, pf[m], marker=".", label=stage, color=colours.get(stage))
        ax.set_yscale("log")  # the torso phase is centimetres off, the final fits millimetres
        ax.set_ylabel("mm (log)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("frame")
    fig.tight_layout()
    path = report_dir / "figures" / "errors_per_frame.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    written.append(path)
    return written
