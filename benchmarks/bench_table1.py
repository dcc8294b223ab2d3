"""Table 1 of the paper on our data: silhouettes, surfaces and keypoints of four fits of held-out subjects.

Run: `.venv/bin/python benchmarks/bench_table1.py [--subjects 12 --poses 3 --held-out 3 --components 20]`
(`--scheduler local` by default; sets the BLAS thread variables to 1 itself). Writes
`benchmarks/results/table1.json` and the overlay figure `benchmarks/results/table1_overlay.png`.

What runs, in one process:

1. `simulate_dataset`: a clothed training population and held-out subjects (default capture: 16 fitting + 2
   held-out views, 480 x 270, default noise);
2. the Adam build over the training population (`pipeline.build.adam_build.build_adam_file`: the Frankenstein fits,
   `adam_targets`, `adam_delta`, `adam_shape`, the model assembled) -> `adam.npz`;
3. the held-out subjects fitted three times (one work folder: ingest, triangulation and clouds are shared): the body-only model (`body_only`,
   keypoints only: up to `fit_keypoints`), the Frankenstein (up to `fit_icp_2`: its `fit_keypoints` is the
   "Frankenstein" row, its `fit_icp_2` "Frankenstein ICP"), and Adam (`model_file: adam.npz`, up to `fit_icp_2`,
   "Adam ICP");
4. per row, over every held-out subject, finished frame and held-out view: the IoU of the rendered fit with the
   simulator's true silhouette (and, where the capture has empty-studio frames, with the background-subtraction
   silhouette of `pipeline.report.silhouettes`), mean and standard deviation; the area-weighted surface distance to
   the clothed ground-truth mesh (both directions, 20 k samples each, mean of the two); the keypoint error of the
   fit's own keypoints to the simulated ground-truth keypoints (median per group, mm).

The overlay (the paper's figure): for one held-out frame and view, the true silhouette in red, the rendered fit in
green, overlap yellow, one panel per row.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
from _results import write_result
from totalcapture.pipeline.build.adam_build import build_adam_file
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.io.model_files import load_adam
from totalcapture.pipeline.io.models import resolve_model_parts
from totalcapture.pipeline.report.table1 import table1, write_overlay
from totalcapture.pipeline.sim.dataset import DEFAULT_BASE, simulate_dataset
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.simulation import PRESETS, SimulationConfig

ROOT = Path(__file__).resolve().parents[1]
ROWS = (
    ("body_only", "body_only", "fit_keypoints"),
    ("frankenstein", "frankenstein", "fit_keypoints"),
    ("frankenstein_icp", "frankenstein", "fit_icp_2"),
    ("adam_icp", "adam", "fit_icp_2"),
)
"""(row, run, stage): the paper's SMPL / Franken / Franken ICP / Adam ICP columns."""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=12)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--held-out", type=int, default=3)
    ap.add_argument("--components", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--preset",
        choices=("legacy", "realistic"),
        default="legacy",
        help="every subject's capture (realistic: detections of the simulator's own keypoint definition "
        "with detector-like noise, where learned targets can beat the hand-made ones)",
    )
    ap.add_argument("--surface-samples", type=int, default=20000)
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "table1.json"))
    ap.add_argument("--figure", default=str(ROOT / "benchmarks" / "results" / "table1_overlay.png"))
    ap.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    ap.add_argument(
        "--adam",
        default=None,
        metavar="FILE",
        help="evaluate this Adam build (e.g. assets/adam.npz, built from --subjects/--seed's training "
        "population) instead of building one: only the held-out subjects are simulated",
    )
    ap.add_argument(
        "--adam-config",
        default=None,
        metavar="YAML",
        help="pipeline config of the Adam ICP row (default: the defaults, Adam selected)",
    )
    ap.add_argument(
        "--no-learned-targets",
        dest="learned_targets",
        action="store_false",
        help="Adam with the Frankenstein's hand-made keypoints (what the learned targets change)",
    )
    args = ap.parse_args()
    load_before = os.getloadavg()
    timings = {}
    cfg = PipelineConfig(adam=AdamConfig(build=True, shape=AdamShapeConfig(components=args.components)))
    base = SimulationConfig.model_validate({**DEFAULT_BASE.model_dump(), **PRESETS[args.preset]})
    with tempfile.TemporaryDirectory(prefix="bench_table1_") as tmp:
        tmp = Path(args.keep or tmp)
        t0 = time.perf_counter()
        dataset = tmp / "pop" / "dataset.yaml"
        held = dataset.parent / "held_out" / "dataset.yaml"
        if not (held if args.adam else dataset).exists():
            simulate_dataset(
                tmp / "pop",
                args.subjects,
                args.poses,
                args.held_out,
                seed=args.seed,
                base=base,
                scheduler=args.scheduler,
                workers=args.workers,
                progress=False,
                splits=("held_out",) if args.adam else ("train", "held_out"),
            )
        timings["simulate_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if args.adam:
            adam_path = Path(args.adam).resolve()
            adam = load_adam(adam_path)
        else:
            adam_path, adam, _ = build_adam_file(
                dataset,
                str(tmp / "work_build"),
                tmp / "adam.npz",
                cfg,
                args.scheduler,
                args.workers,
                progress=False,
                learned_targets=args.learned_targets,
            )
        timings["build_s"] = time.perf_counter() - t0
        adam_cfg = PipelineConfig.from_yaml(args.adam_config) if args.adam_config else PipelineConfig()
        runs = {
            "body_only": (PipelineConfig().with_model("body_only"), "fit_keypoints"),
            "frankenstein": (PipelineConfig().with_model("frankenstein"), "fit_icp_2"),
            "adam": (resolve_model_parts(adam_cfg.with_model_file(adam_path)), "fit_icp_2"),
        }
        results = {}
        for run, (rcfg, until) in runs.items():
            t0 = time.perf_counter()
            results[run] = run_pipeline(
                held, str(tmp / "work_held"), rcfg, args.scheduler, args.workers, until=until, progress=False
            )
            timings[f"fit_{run}_s"] = time.perf_counter() - t0
        seqs = {n: Path(c.manifest.root) for n, c in results["frankenstein"].plan.contexts.items()}
        t0 = time.perf_counter()
        rows = {row: {n: results[run].instances[(stage, n)] for n in seqs} for row, run, stage in ROWS}
        table, panels = table1(rows, seqs, args.surface_samples)
        for row, run, stage in ROWS:
            table[row] = {"model": run, "stage": stage, **table[row]}
        timings["evaluate_s"] = time.perf_counter() - t0
        write_overlay(panels, Path(args.figure))
        adam_info = {
            k: adam.model.metadata.get(k)
            for k in ("components", "keypoints_learned", "subjects_used", "meshes", "vertices_dropped")
        }
        adam_info.update(
            vertices=adam.model.num_verts, triangles=int(adam.model.faces.shape[0]), open_loops=adam.open_loops
        )
    iou = [table[r]["iou_true_mean"] for r, _, _ in ROWS]
    result = {
        "command": "benchmarks/bench_table1.py "
        + " ".join(
            f"--{k.replace('_', '-')} {v}"
            for k, v in vars(args).items()
            if k not in ("out", "keep", "figure", "learned_targets") and v is not None
        )
        + ("" if args.learned_targets else " --no-learned-targets"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "adam": adam_info,
        "table": table,
        "ordering_reproduced": bool(iou[0] < iou[1] < iou[2] <= iou[3]),
        "adam_icp_surface_vs_frankenstein_icp": round(
            table["adam_icp"]["surface_mm"] / table["frankenstein_icp"]["surface_mm"], 3
        ),
        "figure": str(Path(args.figure).relative_to(ROOT)) if Path(args.figure).is_relative_to(ROOT) else args.figure,
    }
    write_result(result, args.out, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
