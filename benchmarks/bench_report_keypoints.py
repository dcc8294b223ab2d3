"""Fit one Adam's detection targets, report another's keypoints: a finished benchmark run's fitted parameters read
again through a second model's keypoint regressor, both against the simulator's ground truth.

An Adam build's keypoint regressor is what the fit matches to the detections (paper §5.1: the detection targets).
Targets learned from the built-in detector put the mesh where MediaPipe's keypoints say, but the keypoints they
report are MediaPipe's definitions, not the simulator's (nor OpenPose's). This script measures what a model that
fits one set of targets and reports another would give, without building one: for every sequence of a
`totalcapture benchmark OUT` run it takes the last run's parameters of `--stage` (per frame, person 0), evaluates
`--report-model` at them (`tasks.models.lbs.forward`; the fitted model and the report model must share the shape
space, e.g. `tasks.adam.retarget.adam_with_targets` builds), and compares its keypoints and the stored ones with
`gt/keypoints3d.npz`.

    python benchmarks/bench_report_keypoints.py OUT --report-model assets/adam.npz [--stage flow_3] [--back N]

Results: benchmarks/results/report_keypoints.json (or --out): per sequence and group (body, hands, face) the mean
error in mm of the stored and of the re-read keypoints, and the mean per body keypoint over all sequences.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "report_keypoints.json"
GT_PARTS = ("body25", "hand_left", "hand_right", "face70")


def last_run_key(work: Path, stage: str, back: int = 0) -> str:
    """The instance key of `stage` in the newest run record of a sequence's work folder (`back` records before it)."""
    runs = sorted((work / "runs").glob("*.json"))[: len(list((work / "runs").glob("*.json"))) - back]
    if not runs:
        raise SystemExit(f"{work / 'runs'}: no such run record; run `totalcapture benchmark` first")
    keys = json.loads(runs[-1].read_text())["keys"]
    if stage not in keys:
        raise SystemExit(f"{runs[-1]}: the last run has no stage {stage!r} (stages: {', '.join(keys)})")
    return keys[stage]


def main() -> int:
    import zarr
    from totalcapture.pipeline.io.model_files import load_adam
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.models.lbs import forward

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a `totalcapture benchmark` OUT folder (sequences/, work/)")
    ap.add_argument("--report-model", type=Path, required=True, help="the Adam whose keypoints are reported")
    ap.add_argument("--stage", default="flow_3")
    ap.add_argument("--back", type=int, default=0, help="read the run this many runs before the newest")
    ap.add_argument("--out", dest="results", type=Path, default=RESULTS)
    args = ap.parse_args()

    model = load_adam(args.report_model).model
    names = list(TOTAL_137.names)
    rows = [list(model.keypoint_names).index(n) for n in names]
    groups = {
        "body": np.arange(len(names))[TOTAL_137.slices["body25"]],
        "hands": np.r_[
            np.arange(len(names))[TOTAL_137.slices["hand_left"]], np.arange(len(names))[TOTAL_137.slices["hand_right"]]
        ],
        "face": np.arange(len(names))[TOTAL_137.slices["face70"]],
    }
    per_seq, body_errors = {}, []
    for seq in sorted(p for p in (args.out / "work").iterdir() if (p / "store.zarr").is_dir()):
        gt_file = args.out / "sequences" / seq.name / "gt" / "keypoints3d.npz"
        gt_npz = np.load(gt_file)
        gt = np.concatenate([gt_npz[p] for p in GT_PARTS], axis=1)  # (frame, keypoint, 3) metres
        group = zarr.open_group(str(seq / "store.zarr"), mode="r")[args.stage][last_run_key(seq, args.stage, args.back)]
        params = np.asarray(group["params"])[:, 0].astype(np.float64)  # (frame, param), person 0
        stored = np.asarray(group["keypoints"])[:, 0].astype(np.float64)
        reread = np.full_like(stored, np.nan)
        for f, p in enumerate(params):
            if np.isfinite(p).all():
                reread[f] = forward(model, p).keypoints[rows]
        err_stored = np.linalg.norm(stored - gt, axis=-1) * 1e3  # (frame, keypoint) mm
        err_reread = np.linalg.norm(reread - gt, axis=-1) * 1e3
        per_seq[seq.name] = {
            f"{g}_{which}_mm": float(np.nanmean(e[:, ix]))
            for g, ix in groups.items()
            for which, e in (("stored", err_stored), ("reread", err_reread))
        }
        body_errors.append(np.stack([err_stored[:, groups["body"]], err_reread[:, groups["body"]]]))
    if not per_seq:
        raise SystemExit(f"{args.out / 'work'}: no sequence with a store")
    body = np.nanmean(np.concatenate(body_errors, axis=1), axis=1)  # (2, 25)
    mean = {k: float(np.mean([v[k] for v in per_seq.values()])) for k in next(iter(per_seq.values()))}
    report = {
        "out": str(args.out),
        "stage": args.stage,
        "report_model": str(args.report_model),
        "sequences": per_seq,
        "mean": mean,
        "body_keypoints_mm": {
            names[i].split(".", 1)[1]: {"stored": float(body[0, j]), "reread": float(body[1, j])}
            for j, i in enumerate(groups["body"])
        },
    }
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(report, indent=1))
    print("| sequence | body stored / re-read | hands | face |")
    print("|---|---|---|---|")
    for name, v in {**per_seq, "mean": mean}.items():
        cells = " | ".join(f"{v[f'{g}_stored_mm']:.1f} / {v[f'{g}_reread_mm']:.1f}" for g in groups)
        print(f"| {name} | {cells} |")
    print(
        "body keypoints, stored / re-read mm: "
        + ", ".join(f"{k} {v['stored']:.0f}/{v['reread']:.0f}" for k, v in report["body_keypoints_mm"].items())
    )
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
