"""`totalcapture benchmark`: the held-out accuracy suite -- fixed seeds and noise settings, simulated, run, evaluated.

Two seed sets: `DEV_SEEDS` for tuning (defaults of the fit may be tuned on them only) and `TEST_SEEDS` for reporting
(the table of docs/accuracy.md#the-benchmark-suite). Every seed is simulated under each noise setting (`legacy`: the
simulator's defaults; `realistic`: `schemas.simulation.REALISTIC`), the pipeline runs up to `until` (default
`joint_uncertainty`: the last fit, `flow_3`, and each joint's uncertainty on it, as `totalcapture run` delivers
them), `evaluate` measures every stage against the ground truth (and, on the last fit's row, how often the joints'
95 % intervals hold the truth) and the silhouette evaluation runs on the held-out views. The table gives mean ± std across seeds per noise setting,
stage and metric; the JSON keeps every seed's figures.

The default runs are small (8 frames at 960x540, 16 fitting + 3 held-out views: about 2-3 min per run on two
cores); the simulated sequences and work stores are kept under OUT and reused (a rerun only evaluates).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

DEV_SEEDS = (101, 102, 103)
"""Seeds for tuning."""
TEST_SEEDS = (201, 202, 203)
"""Seeds for reporting; never used while tuning."""
NOISE_SETTINGS = ("legacy", "realistic")
SIM_DEFAULTS = {"frames": 8, "views": 16, "eval_views": 3, "width": 960, "height": 540, "motion": "gesture"}
"""Simulation of one benchmark sequence (overridable per run)."""
METRICS = (
    ("body_mm", "body mm"),
    ("hands_mm", "hands mm"),
    ("face_mm", "face mm"),
    ("body_found", "body found"),
    ("hands_found", "hands found"),
    ("face_found", "face found"),
    ("surface_area_mm", "surf area mm"),
    ("surface_body_mm", "surf body"),
    ("surface_hands_mm", "surf hands"),
    ("surface_face_mm", "surf face"),
    ("surface_mean_mm", "surf vertex"),
    ("fit_vs_true_iou", "sil IoU"),
    ("bgsub_vs_true_iou", "bgsub IoU"),
    ("cover95_body", "in95 body"),
    ("cover95_hands", "in95 hands"),
    ("cover95_face", "in95 face"),
)
"""(key, column title) of the table; the silhouette and `in95` columns (the share of per-axis errors within the
joints' 95 % intervals, `joint_uncertainty`; calibrated: 0.95) belong to the last fit stage."""


def _simulation(noise: str, seed: int, overrides: dict):
    from totalcapture.schemas.simulation import preset_config

    fields = {**SIM_DEFAULTS, **overrides, "seed": seed}
    if noise == "legacy":
        fields.setdefault("background_frames", 8)  # the silhouette evaluation needs the empty studio
    return preset_config(noise, **fields)


def run_one(
    out: Path,
    noise: str,
    seed: int,
    until: str,
    overrides: dict,
    workers: int | None,
    scheduler: str = "local",
    pipeline_config=None,
) -> dict:
    """Simulate (or reuse), run (with `pipeline_config`, default the defaults) and evaluate one (noise, seed);
    returns {stage: {metric: value}} plus timings."""
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.report.evaluate import evaluate
    from totalcapture.pipeline.report.silhouettes import evaluate_silhouettes
    from totalcapture.pipeline.sim.simulate import simulate, simulation_is_current
    from totalcapture.schemas.config import PipelineConfig

    config = _simulation(noise, seed, overrides)
    seq, work = out / "sequences" / f"{noise}_{seed}", out / "work" / f"{noise}_{seed}"
    t0 = time.perf_counter()
    if not simulation_is_current(seq, config):
        simulate(seq, config, scheduler=scheduler, workers=workers, progress=False)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    config_run = pipeline_config or PipelineConfig()
    result = runner.run_pipeline(seq, str(work), config_run, scheduler, workers, None, until, progress=False)
    t_run = time.perf_counter() - t0
    metrics = evaluate(str(work), seq / "gt")
    rows = {stage: {k: v for k, v in entry.items() if isinstance(v, (int, float))} for stage, entry in metrics.items()}
    fit_stages = [s for s in metrics if s not in ("gt",) and "surface_area_mm" in metrics[s]]
    if fit_stages:
        sil = evaluate_silhouettes(seq, str(work), fit_stages[-1])
        rows[fit_stages[-1]].update({k: v for k, v in sil.items() if k.endswith("_iou")})
    return {
        "stages": rows,
        "ok": bool(result.ok),
        "seconds_simulate": t_sim,
        "seconds_run": t_run,
        "config": config.model_dump(mode="json"),
        "pipeline_config": config_run.model_dump(mode="json"),
    }


def aggregate(runs: dict[str, dict[int, dict]]) -> dict:
    """{noise: {stage: {metric: {"mean", "std", "n"}}}} across seeds (NaN-free values only)."""
    out: dict = {}
    for noise, by_seed in runs.items():
        stages: dict = {}
        for run in by_seed.values():
            for stage, row in run["stages"].items():
                for k, v in row.items():
                    stages.setdefault(stage, {}).setdefault(k, []).append(float(v))
        out[noise] = {
            stage: {
                k: {
                    "mean": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan"),
                    "std": float(np.nanstd(v)) if np.isfinite(v).any() else float("nan"),
                    "n": int(np.isfinite(v).sum()),
                }
                for k, v in row.items()
            }
            for stage, row in stages.items()
        }
    return out


def format_suite_table(summary: dict, stages: tuple[str, ...] | None = None) -> str:
    """Markdown table: one row per (noise, stage), mean ± std across seeds of each `METRICS` column."""
    head = "| noise | stage | " + " | ".join(t for _, t in METRICS) + " |"
    lines = [head, "|" + "---|" * (len(METRICS) + 2)]
    for noise, by_stage in summary.items():
        for stage, row in by_stage.items():
            if stage == "gt" or (stages is not None and stage not in stages) or "body_mm" not in row:
                continue
            cells = []
            for k, _ in METRICS:
                m = row.get(k)
                if m is None or not np.isfinite(m["mean"]):
                    cells.append("-")
                elif k.endswith(("_found", "_iou")) or k.startswith("cover95_"):
                    cells.append(f"{m['mean']:.3f} ± {m['std']:.3f}")
                else:
                    cells.append(f"{m['mean']:.1f} ± {m['std']:.1f}")
            lines.append(f"| {noise} | {stage} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_suite(
    out: str | Path,
    split: str = "dev",
    noise: tuple[str, ...] = NOISE_SETTINGS,
    until: str = "joint_uncertainty",
    seeds: tuple[int, ...] | None = None,
    workers: int | None = None,
    scheduler: str = "local",
    pipeline_config=None,
    **overrides,
) -> dict:
    """Run the suite into `out`; returns {"split", "seeds", "runs": {noise: {seed: run}}, "summary"} and writes
    `out/benchmark_<split>.json`. `overrides` change `SIM_DEFAULTS` (e.g. frames=4)."""
    if split not in ("dev", "test"):
        raise ValueError(f"split {split!r}: expected 'dev' or 'test'")
    unknown = [n for n in noise if n not in NOISE_SETTINGS]
    if unknown:
        raise ValueError(f"noise {unknown}: expected a subset of {NOISE_SETTINGS}")
    seeds = tuple(seeds) if seeds else (DEV_SEEDS if split == "dev" else TEST_SEEDS)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict = {n: {} for n in noise}
    for n in noise:
        for seed in seeds:
            log.warning("benchmark: %s noise, seed %d", n, seed)
            runs[n][seed] = run_one(out, n, seed, until, overrides, workers, scheduler, pipeline_config)
    result = {
        "split": split,
        "seeds": list(seeds),
        "until": until,
        "overrides": overrides,
        "runs": runs,
        "summary": aggregate(runs),
    }
    (out / f"benchmark_{split}.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def benchmark_main(args) -> int:
    """`totalcapture benchmark OUT`: run the suite, print the table, write the JSON."""
    overrides = {
        k: v
        for k, v in (("frames", args.frames), ("views", args.views), ("width", args.width), ("height", args.height))
        if v is not None
    }
    seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else None
    config = None
    if args.config or args.model:
        from totalcapture.pipeline.commands.common import load_config

        config = load_config(args.config, args.model)
    result = run_suite(
        args.out,
        args.split,
        tuple(args.noise.split(",")),
        args.until,
        seeds,
        args.workers,
        args.scheduler,
        config,
        **overrides,
    )
    print(format_suite_table(result["summary"]))
    print(f"wrote {Path(args.out) / f'benchmark_{args.split}.json'}")
    return 0


def register(subparsers) -> None:
    """The `benchmark` subcommand: its arguments, `benchmark_main` its handler (`totalcapture.pipeline.commands`)."""
    p = subparsers.add_parser("benchmark", help="held-out accuracy suite: fixed seeds x noise settings, mean ± std")
    p.add_argument("out", help="directory for the sequences, work stores and benchmark_<split>.json")
    p.add_argument("--split", choices=("dev", "test"), default="dev", help="dev (tuning) or test (reporting) seeds")
    p.add_argument("--noise", default="legacy,realistic", help="comma-separated subset of legacy,realistic")
    p.add_argument(
        "--until",
        default="joint_uncertainty",
        help="last stage of each run (default joint_uncertainty: the last fit, flow_3, and its joints' uncertainty; "
        "flow_3 skips the uncertainty, fit_icp_2 the flow passes)",
    )
    p.add_argument("--seeds", help="comma-separated seeds replacing the split's")
    p.add_argument("--frames", type=int, help=f"frames per sequence (default {SIM_DEFAULTS['frames']})")
    p.add_argument("--views", type=int, help=f"fitting views (default {SIM_DEFAULTS['views']})")
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--workers", type=int)
    p.add_argument("--scheduler", default="local")
    p.add_argument("--config", help="pipeline config YAML for every run (default: the defaults), e.g. to compare one")
    m = p.add_mutually_exclusive_group()
    from totalcapture.schemas.config import BUNDLED_FIT_MODELS

    m.add_argument(
        "--model",
        choices=(*BUNDLED_FIT_MODELS, "adam"),
        help="model of every fit stage (overrides the config's; adam: the bundled Adam)",
    )
    m.add_argument("--model-file", dest="model", type=Path, metavar="ADAM.npz", help="fit this Adam build")
    p.set_defaults(handler=benchmark_main)


__all__ = ["DEV_SEEDS", "TEST_SEEDS", "aggregate", "benchmark_main", "format_suite_table", "run_suite"]
