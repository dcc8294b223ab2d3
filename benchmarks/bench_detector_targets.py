"""Detection targets learned from the built-in detector (issue 28 §1, paper §5.1 as the paper does it), against
hand-made targets and targets learned from the simulator's noise model, under the real detector.

Run: `.venv/bin/python benchmarks/bench_detector_targets.py --subjects 24 --poses 3 --held-out 6 --seed 28
--width 960 --height 540 --components 20 --workers 1 --keep DIR [--population POP] [--suite]` (sets the BLAS
thread variables to 1 itself). Writes `benchmarks/results/detector_targets.json`.

What runs, in one process (everything cached under `--keep`, so a rerun resumes):

1. the training population and held-out subjects (`simulate_dataset`, realistic preset, or `--population`: a
   `totalcapture simulate-dataset` folder): the renders and the simulator's OpenPose files (its noise model);
2. two Adam builds over the same renders (`build_adam_file`): **detector** with `detect: {mode: always,
   max_people: 1}` (MediaPipe Holistic on every render, its detections replace the files: the Frankenstein fits
   and `adam_targets` read the detector's triangulated detections, checked on the plan) and **noise model**
   (the simulator's OpenPose files, as the bundled `assets/adam.npz` was built);
3. the models compared, all on the detector build's shape space unless named: `handmade` (the Frankenstein's
   keypoints), `noise_targets` (the noise-model build's targets), `detector_targets` (the detector build's
   targets), `noise_build` (the noise-model build whole), the bundled `assets/adam.npz` (70 x 5, noise-model
   targets) and `bundled_detector_targets` (the bundled shape space with the detector build's targets,
   `tasks.adam.retarget.adam_with_targets`), and the Frankenstein;
4. held-out subjects under the real detector (`detect: {mode: always}`): every model fitted to `fit_icp_2`, Table 1's
   metrics (`pipeline.report.table1`: silhouette IoU on the held-out views, area-weighted surface error, median
   keypoint error per group) for the first `--dev` held-out subjects (dev) and the rest (test);
5. with `--suite`: the benchmark suite's test seeds (`run_suite`, realistic preset, 8 frames at 960 x 540) under the
   real detector to `flow_3` for the Frankenstein and the Adam models (`--suite-models`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
from _results import write_result
from totalcapture.pipeline.build.adam_build import adam_from_instances, build_adam_file
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.io import detection_source as D
from totalcapture.pipeline.io.model_files import load_adam, save_adam
from totalcapture.pipeline.io.models import bundled_adam_path, resolve_model_parts
from totalcapture.pipeline.report.table1 import table1
from totalcapture.pipeline.sim.dataset import DEFAULT_BASE, simulate_dataset
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig, AdamTargetsConfig
from totalcapture.schemas.config import DetectConfig, IngestConfig, PipelineConfig
from totalcapture.schemas.simulation import PRESETS, SimulationConfig

ROOT = Path(__file__).resolve().parents[1]
DETECTOR = {"detect": DetectConfig(mode="always", max_people=1), "ingest": IngestConfig(max_people=1)}
"""The real detector on every render (its detections replace the simulator's OpenPose files), one person."""
KEYS = (
    ("body", "keypoints_body_median_mm"),
    ("hands", "keypoints_hands_median_mm"),
    ("face", "keypoints_face_median_mm"),
    ("surface", "surface_mm"),
    ("iou", "iou_true_mean"),
)
SUITE_KEYS = (
    ("body", "body_mm"),
    ("hands", "hands_mm"),
    ("face", "face_mm"),
    ("surface", "surface_area_mm"),
    ("iou", "fit_vs_true_iou"),
)


def _build(dataset, work, out, config, args, learned=True):
    t0 = time.perf_counter()
    path, adam, results = build_adam_file(
        dataset, str(work), out, config, args.scheduler, args.workers, progress=False, learned_targets=learned
    )
    return path, adam, results, time.perf_counter() - t0


def _round(row: dict, keys) -> dict:
    return {name: (None if row.get(k) is None else round(float(row[k]), 4)) for name, k in keys}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=24)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--held-out", type=int, default=6)
    ap.add_argument("--dev", type=int, default=2, help="the first DEV held-out subjects are the dev set")
    ap.add_argument("--seed", type=int, default=28)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--components", type=int, default=20)
    ap.add_argument("--population", default=None, help="a `totalcapture simulate-dataset` folder to use")
    ap.add_argument("--surface-samples", type=int, default=20000)
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--suite", action="store_true", help="also the suite's test seeds to flow_3")
    ap.add_argument("--suite-split", default="test", choices=("dev", "test"))
    ap.add_argument(
        "--suite-models",
        default="frankenstein,bundled,detector_targets,noise_targets,handmade,bundled_detector_targets",
    )
    ap.add_argument("--min-samples", type=int, default=None, help="adam.targets.min_samples (default: the config's)")
    ap.add_argument("--cv-folds", type=int, default=None, help="adam.targets.cv_folds (default: the config's)")
    ap.add_argument("--suite-frames", type=int, default=None, help="frames per suite sequence (default: the suite's)")
    ap.add_argument("--suite-seeds", default=None, help="comma-separated seeds replacing the split's")
    ap.add_argument("--keep", required=True, help="work folder (kept; a rerun resumes)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "detector_targets.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    keep = Path(args.keep).resolve()
    keep.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    # ---- 1. population
    pop = Path(args.population).resolve() if args.population else keep / "pop"
    dataset, held = pop / "dataset.yaml", pop / "held_out" / "dataset.yaml"
    if not dataset.exists():
        t0 = time.perf_counter()
        fields = {"width": args.width, "height": args.height}
        base = SimulationConfig.model_validate({**DEFAULT_BASE.model_dump(), **PRESETS["realistic"], **fields})
        simulate_dataset(
            pop, args.subjects, args.poses, args.held_out, args.seed, base, args.scheduler, args.workers, False
        )
        timings["simulate_s"] = time.perf_counter() - t0
    population = json.loads((pop / "population.json").read_text())
    # ---- 2. the two builds
    targets = AdamTargetsConfig(
        **{k: v for k, v in (("min_samples", args.min_samples), ("cv_folds", args.cv_folds)) if v is not None}
    )
    build_cfg = PipelineConfig(
        adam=AdamConfig(build=True, targets=targets, shape=AdamShapeConfig(components=args.components))
    )
    det_cfg = build_cfg.model_copy(update=DETECTOR)
    noise_cfg = build_cfg.model_copy(update={"ingest": IngestConfig(max_people=1)})
    models_dir = keep / "models"
    models_dir.mkdir(exist_ok=True)
    det_path, det_adam, det_results, timings["build_detector_s"] = _build(
        dataset, keep / "work_build_detector", models_dir / "detector_targets.npz", det_cfg, args
    )
    noise_path, noise_adam, noise_results, timings["build_noise_model_s"] = _build(
        dataset, keep / "work_build_noise", models_dir / "noise_build.npz", noise_cfg, args
    )
    det_plan = det_results[0].plan
    (targets_pi,) = det_plan.instances_of("adam_targets")
    reads_detector = all(  # adam_targets <- triangulate <- ingest <- detect, for every training sequence
        targets_pi.upstream["triangulate"][s] == det_plan.lookup("triangulate", s).key
        and det_plan.lookup("triangulate", s).upstream["ingest"] == det_plan.lookup("ingest", s).key
        and "detect" in det_plan.lookup("ingest", s).upstream
        for s in det_plan.contexts
    )
    noise_reads_files = all(
        "detect" not in noise_results[0].plan.lookup("ingest", s).upstream for s in det_plan.contexts
    )
    det_targets = det_results[0].instances[("adam_targets", None)]
    noise_targets = noise_results[0].instances[("adam_targets", None)]
    det_shape = det_results[1].instances[("adam_shape", None)]
    det_meta, noise_meta = det_adam.model.metadata, noise_adam.model.metadata
    det_source, noise_source = det_meta[D.TARGETS_SOURCE_KEY], noise_meta[D.TARGETS_SOURCE_KEY]
    provenance = {k: det_meta[k] for k in ("dataset", "components_config")}
    # ---- 3. the models
    from totalcapture.pipeline.io.models import get_model
    from totalcapture.tasks.adam.retarget import adam_with_targets

    paths = {"detector_targets": det_path, "noise_build": noise_path, "bundled": bundled_adam_path()}
    hand = adam_from_instances(
        det_targets, det_shape, "frankenstein", {**provenance, D.TARGETS_SOURCE_KEY: D.HAND_MADE}, False
    )
    paths["handmade"] = save_adam(models_dir / "handmade.npz", hand)
    noise_on_det = adam_from_instances(
        noise_targets,
        det_shape,
        "frankenstein",
        {**provenance, **{k: noise_meta[k] for k in (D.TARGETS_SOURCE_KEY, D.TARGETS_SOURCES_KEY)}},
    )
    paths["noise_targets"] = save_adam(models_dir / "noise_targets.npz", noise_on_det)
    bundled = load_adam(bundled_adam_path())
    det_triple = tuple(det_targets.read_reduction(k) for k in ("vertex_index", "weight", "learned"))
    grafted = adam_with_targets(
        bundled,
        get_model("frankenstein")[0],
        det_triple,
        {D.TARGETS_SOURCE_KEY: det_source, "targets_key": det_targets.key, "targets_from": "bench_detector_targets"},
    )
    paths["bundled_detector_targets"] = save_adam(models_dir / "bundled_detector_targets.npz", grafted)
    learned = {name: int(load_adam(p).model.metadata.get("keypoints_learned", 0)) for name, p in paths.items()}
    # ---- 4. held-out subjects under the real detector, fit_icp_2
    det_run = PipelineConfig().model_copy(update=DETECTOR)
    runs = {"frankenstein": det_run}
    runs.update({name: resolve_model_parts(det_run.with_model_file(p)) for name, p in paths.items()})
    held_results = {}
    for name, cfg in runs.items():
        t0 = time.perf_counter()
        held_results[name] = run_pipeline(
            held, str(keep / "work_held"), cfg, args.scheduler, args.workers, until="fit_icp_2", progress=False
        )
        timings[f"held_out_fit_{name}_s"] = time.perf_counter() - t0
    seqs = {n: Path(c.manifest.root) for n, c in held_results["frankenstein"].plan.contexts.items()}
    names = list(seqs)
    splits = {"dev": names[: args.dev], "test": names[args.dev :]}
    held_table = {}
    t0 = time.perf_counter()
    for split, subset in splits.items():
        if not subset:
            continue
        rows = {m: {n: held_results[m].instances[("fit_icp_2", n)] for n in subset} for m in runs}
        table, _ = table1(rows, {n: seqs[n] for n in subset}, args.surface_samples)
        held_table[split] = {m: {**_round(table[m], KEYS), "failed_frames": table[m]["failed_frames"]} for m in runs}
    timings["held_out_evaluate_s"] = time.perf_counter() - t0
    result = {
        "command": "benchmarks/bench_detector_targets.py "
        + " ".join(
            f"--{k.replace('_', '-')} {v}"
            for k, v in vars(args).items()
            if k not in ("out", "keep", "suite") and v is not None
        )
        + (" --suite" if args.suite else ""),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_before": [round(x, 2) for x in load_before],
        "population": {
            "folder": str(pop),
            **{k: population.get(k) for k in ("subjects", "poses", "held_out", "seed", "seconds")},
            "views": population.get("base", {}).get("views"),
            "resolution": f"{population.get('base', {}).get('width')}x{population.get('base', {}).get('height')}",
            "keypoint_definition": population.get("base", {}).get("keypoint_definition"),
            "detector_noise": population.get("base", {}).get("detector_noise"),
            "dev": splits["dev"],
            "test": splits["test"],
        },
        "builds": {
            "detector": {
                "targets_source": det_source,
                "adam_targets_reads_the_detectors_detections": reads_detector,
                "keypoints_learned": learned["detector_targets"],
                "components": args.components,
                "build_s": round(timings["build_detector_s"], 1),
            },
            "noise_model": {
                "targets_source": noise_source,
                "reads_openpose_files": noise_reads_files,
                "keypoints_learned": learned["noise_build"],
                "build_s": round(timings["build_noise_model_s"], 1),
            },
        },
        "models": {name: {"file": str(p), "keypoints_learned": learned[name]} for name, p in paths.items()},
        "held_out_fit_icp_2": held_table,
        "held_out_triangulate": held_results["frankenstein"].metrics.get("triangulate"),
    }
    # ---- 5. the suite's seeds to flow_3
    if args.suite:
        from totalcapture.pipeline.report.benchmark_suite import run_suite

        suite = {}
        for name in args.suite_models.split(","):
            cfg = runs[name] if name in runs else None
            if cfg is None:
                raise SystemExit(f"--suite-models: {name!r} is not one of {sorted(runs)}")
            t0 = time.perf_counter()
            res = run_suite(
                keep / "suite",
                args.suite_split,
                ("realistic",),
                "flow_3",
                tuple(int(x) for x in args.suite_seeds.split(",")) if args.suite_seeds else None,
                args.workers,
                args.scheduler,
                cfg,
                **({"frames": args.suite_frames} if args.suite_frames else {}),
            )
            timings[f"suite_{name}_s"] = time.perf_counter() - t0
            summ = res["summary"]["realistic"]
            suite[name] = {
                stage: {k: round(summ[stage][m]["mean"], 4) for k, m in SUITE_KEYS if m in summ.get(stage, {})}
                for stage in ("fit_icp_2", "flow_3")
            }
            suite[name]["per_seed_flow_3"] = {
                str(seed): _round(run["stages"]["flow_3"], SUITE_KEYS) for seed, run in res["runs"]["realistic"].items()
            }
            suite[name]["seeds"] = res["seeds"]
        result["suite"] = {"split": args.suite_split, "noise": "realistic + detect always", "models": suite}
    result["timings_s"] = {k: round(v, 1) for k, v in timings.items()}
    result["load_after"] = [round(x, 2) for x in os.getloadavg()]
    write_result(result, args.out, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
