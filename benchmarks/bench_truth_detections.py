"""How far a perfect detector gets: the benchmark suite's sequences fitted to their truth keypoints, and the part of
the truth no image shows.

Issue 28's keypoint targets (body <= 15 mm, hands <= 10, face <= 5 at `flow_3`) are measured against the
simulator's keypoints (`tasks.sim.keypoints`), which add to every keypoint of every subject a random anatomical
offset (`SUBJECT_SIGMA_M`: 6 mm per axis for the body, 1.5 for the hands, 1 for the face) that nothing in the
images shows. This script measures, on the suite's sequences (`pipeline.report.benchmark_suite`, `realistic`
preset, the seeds of `--split`):

- `invisible`: per group, the mean distance between each subject's truth keypoints and the same subject's keypoints
  without that offset (`build_subject` again with `SUBJECT_SIGMA_M` zero; the same draws), over the frames: the
  error an image-based method makes even when it finds the skeleton exactly;
- `truth`: the whole pipeline (default config and model) on a copy of the sequence whose OpenPose files are its
  truth keypoints projected exactly through each camera, confidence 1 (`pipeline.sim.truth_detections`): per stage
  the keypoint and surface errors, and per body keypoint the error at `--until`; what the model's own keypoint
  definitions and the fits give with perfect detections;
- `noise`: the same sequence with the simulator's detections (the `realistic` noise model), for reference.

    python benchmarks/bench_truth_detections.py OUT [--split dev] [--seeds 101,102] [--workers 2] [--until flow_3]
        [--width 960 --height 540] [--model frankenstein | --model-file adam.npz]

Results: benchmarks/results/truth_detections_<split>.json (or --out) and a table on stdout. The simulated sequences
and work stores are kept under OUT (a rerun only evaluates).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
GROUPS = ("body", "hands", "face")
STAGES = ("triangulate", "fit_keypoints", "fit_icp_2", "flow_3")
COLUMNS = ("body_mm", "hands_mm", "face_mm", "surface_area_mm")


def invisible_offsets(config) -> dict[str, float]:
    """Per group, mean distance (mm) between the subject's truth keypoints and the same subject's keypoints with no
    per-subject anatomical variation, over the frames of the simulation `config`."""
    import totalcapture.tasks.sim.keypoints as sim_keypoints
    from totalcapture.pipeline.sim.simulate import load_groundtruth_model
    from totalcapture.tasks.capture.metrics import KEYPOINT_GROUPS
    from totalcapture.tasks.sim.subject import build_subject

    model = load_groundtruth_model()
    truth = build_subject(model, config).keypoints_world
    sigma = sim_keypoints.SUBJECT_SIGMA_M
    sim_keypoints.SUBJECT_SIGMA_M = np.zeros_like(sigma)
    try:
        plain = build_subject(model, config).keypoints_world
    finally:
        sim_keypoints.SUBJECT_SIGMA_M = sigma
    d = np.linalg.norm(truth - plain, axis=-1) * 1000  # (frame, 137) mm
    return {g: float(np.nanmean(d[:, idx])) for g, idx in KEYPOINT_GROUPS.items() if g in GROUPS}


def body_keypoint_errors(work: Path, seq: Path, stage: str) -> dict[str, float]:
    """{BODY_25 name: mean error mm} of the latest `stage` instance of `work` against `seq/gt`."""
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, store_location
    from totalcapture.pipeline.engine.store import DONE
    from totalcapture.pipeline.report.evaluate_people import load_gt_people
    from totalcapture.schemas.keypoints import BODY_25

    inst = latest_instance(ArtifactStore(store_location(str(work)), create=False), stage, None, None)
    done = inst.status() == DONE
    frames = np.asarray(inst.frames)[done]
    est = np.asarray(inst.read_all("keypoints"), np.float64)[done][:, 0, :25, :3]
    gt_frames, gt = load_gt_people(seq / "gt")
    gt = gt[np.searchsorted(gt_frames, frames), 0, :25]
    err = np.linalg.norm(est - gt, axis=-1) * 1000
    return {str(n): float(np.nanmean(err[:, k])) for k, n in enumerate(BODY_25.names)}


def run_case(
    seq: Path, work: Path, until: str, workers: int, model: str | None, model_file: Path | None, config_file=None
) -> dict:
    from totalcapture.pipeline.commands.common import load_config
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.report.evaluate import evaluate

    config = load_config(None if config_file is None else str(config_file))
    config = config if model is None else config.with_model(model)
    config = config if model_file is None else config.with_model_file(model_file)
    t0 = time.perf_counter()
    result = runner.run_pipeline(seq, str(work), config, "local", workers, None, until, progress=False)
    seconds = time.perf_counter() - t0
    metrics = evaluate(str(work), seq / "gt")
    stages = {s: {k: metrics[s].get(k) for k in COLUMNS} for s in STAGES if s in metrics}
    return {
        "ok": bool(result.ok),
        "seconds": seconds,
        "stages": stages,
        "body_keypoints": body_keypoint_errors(work, seq, until),
    }


def main() -> int:
    from totalcapture.pipeline.report.benchmark_suite import DEV_SEEDS, TEST_SEEDS, _simulation
    from totalcapture.pipeline.sim.simulate import simulate, simulation_is_current
    from totalcapture.pipeline.sim.truth_detections import write_truth_sequence

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--split", choices=("dev", "test"), default="dev")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default: the split's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--until", default="flow_3")
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--model", default=None, help="fit model (default: the pipeline's, the bundled Adam)")
    ap.add_argument("--model-file", type=Path, default=None, help="an Adam file to fit instead of the bundled one")
    ap.add_argument(
        "--config", type=Path, default=None, help="pipeline config YAML of every run (default: the defaults)"
    )
    ap.add_argument("--tag", default=None, help="name of the work stores and results (default: the model's)")
    ap.add_argument("--results", type=Path, default=None)
    args = ap.parse_args()
    seeds = (
        [int(s) for s in args.seeds.split(",")]
        if args.seeds
        else list(DEV_SEEDS if args.split == "dev" else TEST_SEEDS)
    )
    report: dict = {"benchmark": "truth_detections", "args": {k: str(v) for k, v in vars(args).items()}, "seeds": {}}
    for seed in seeds:
        config = _simulation("realistic", seed, {"width": args.width, "height": args.height})
        seq = args.out / "sequences" / f"realistic_{seed}"
        if not simulation_is_current(seq, config):
            simulate(seq, config, scheduler="local", workers=args.workers, progress=False)
        truth_seq = args.out / "truth" / f"realistic_{seed}"
        if not truth_seq.exists():
            write_truth_sequence(seq, truth_seq)
        tag = args.tag or args.model or (args.model_file.stem if args.model_file else "default")
        entry = {"invisible": invisible_offsets(config)}
        for case, path in (("truth", truth_seq), ("noise", seq)):
            work = args.out / "work" / f"{case}_{seed}_{tag}"
            entry[case] = run_case(path, work, args.until, args.workers, args.model, args.model_file, args.config)
        report["seeds"][str(seed)] = entry
        print(f"seed {seed}: invisible offsets " + ", ".join(f"{g} {v:.1f}" for g, v in entry["invisible"].items()))
        for case in ("truth", "noise"):
            for stage, row in entry[case]["stages"].items():
                cells = " ".join(f"{k} {v:6.2f}" if isinstance(v, float) else f"{k} -" for k, v in row.items())
                print(f"  {case:5s} {stage:14s} {cells}")
    mean: dict = {"invisible": {}, "truth": {}, "noise": {}, "body_keypoints": {}}
    runs = list(report["seeds"].values())
    for g in GROUPS:
        mean["invisible"][g] = float(np.mean([r["invisible"][g] for r in runs]))
    for case in ("truth", "noise"):
        for stage in STAGES:
            vals = {k: [r[case]["stages"].get(stage, {}).get(k) for r in runs] for k in COLUMNS}
            mean[case][stage] = {
                k: float(np.mean(v)) if all(isinstance(x, float) for x in v) else None for k, v in vals.items()
            }
        names = runs[0][case]["body_keypoints"]
        mean["body_keypoints"][case] = {n: float(np.mean([r[case]["body_keypoints"][n] for r in runs])) for n in names}
    report["mean"] = mean
    print("mean over seeds: invisible " + ", ".join(f"{g} {v:.1f}" for g, v in mean["invisible"].items()))
    for case in ("truth", "noise"):
        row = mean[case].get(args.until, {})
        print(f"  {case} {args.until}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items() if v is not None))
        worst = sorted(mean["body_keypoints"][case].items(), key=lambda kv: -kv[1])[:6]
        print(f"  {case} worst body keypoints: " + ", ".join(f"{n} {v:.1f}" for n, v in worst))
    path = args.results or RESULTS / f"truth_detections_{args.split}{'' if tag == 'default' else '_' + tag}.json"
    path.write_text(json.dumps(report, indent=1))
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
