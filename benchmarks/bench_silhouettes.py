"""Surfaces without a point cloud (issue 28 §2): keypoints only, silhouettes, clouds, on simulated sequences.

Simulates one sequence per seed (the `realistic` preset, empty-studio frames of every camera), writes a copy without
its point clouds (`ptclouds/` left out, everything else linked), and runs three pipelines through `--until`:

- `keypoints`: the copy without clouds, `silhouettes.mode: off` (the fit_icp passes are keypoint fits);
- `silhouettes`: the copy without clouds, the `silhouettes` stage on (background subtraction against the empty
  studio), the silhouette term in `fit_icp_1/2`;
- `clouds`: the original sequence (ICP to the clouds, no silhouettes).

Then `evaluate` against the ground truth (area-weighted surface error, keypoints) and the silhouette IoU of the
last stage on the held-out views. Results: OUT/silhouettes_<seeds>.json and a table on stdout.

    python benchmarks/bench_silhouettes.py OUT --seeds 101 --frames 10 --views 8
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

VARIANTS = ("keypoints", "silhouettes", "clouds")


def cloudless_copy(seq: Path, dst: Path) -> Path:
    """`dst`: every entry of `seq` linked, except `ptclouds/` (a sequence without multiview stereo)."""
    dst.mkdir(parents=True, exist_ok=True)
    for entry in seq.iterdir():
        link = dst / entry.name
        if entry.name != "ptclouds" and not link.exists():
            link.symlink_to(entry.resolve())
    return dst


def run_variant(seq: Path, work: Path, variant: str, until: str, config_extra: dict) -> dict:
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.report.evaluate import evaluate
    from totalcapture.pipeline.report.silhouettes import evaluate_silhouettes
    from totalcapture.schemas.config import PipelineConfig

    data = {"silhouettes": {"mode": "off" if variant == "keypoints" else "auto"}, **config_extra}
    config = PipelineConfig.model_validate(data)
    t0 = time.perf_counter()
    result = runner.run_pipeline(seq, str(work), config, "synchronous", 1, None, until, progress=False)
    seconds = time.perf_counter() - t0
    metrics = evaluate(str(work), seq / "gt")
    keys = ("body_mm", "hands_mm", "face_mm", "surface_area_mm", "surface_body_mm", "surface_mean_mm")
    rows = {s: {k: m[k] for k in keys if k in m} for s, m in metrics.items() if s in ("fit_keypoints", until)}
    sil = evaluate_silhouettes(seq, str(work), until)
    rows[until].update({k: v for k, v in sil.items() if k.endswith("_iou")})
    return {"stages": rows, "ok": bool(result.ok), "seconds_run": seconds}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out")
    p.add_argument("--seeds", type=int, nargs="+", default=[101])
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--until", default="fit_icp_2")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--config", help="YAML of pipeline config sections for every variant (e.g. fit_icp.silhouette)")
    args = p.parse_args()
    from totalcapture.pipeline.sim.simulate import simulate, simulation_is_current
    from totalcapture.schemas.simulation import preset_config

    extra = {}
    if args.config:
        import yaml

        extra = yaml.safe_load(Path(args.config).read_text()) or {}
    out = Path(args.out)
    results: dict = {}
    for seed in args.seeds:
        sim = preset_config(
            "realistic",
            frames=args.frames,
            views=args.views,
            eval_views=3,
            width=960,
            height=540,
            motion="gesture",
            seed=seed,
            background_fit_views=True,
        )
        seq = out / "sequences" / f"realistic_{seed}"
        if not simulation_is_current(seq, sim):
            simulate(seq, sim, scheduler="synchronous", progress=False)
        bare = cloudless_copy(seq, out / "sequences" / f"realistic_{seed}_nocloud")
        for variant in args.variants:
            work = out / "work" / f"{seed}_{variant}"
            results.setdefault(str(seed), {})[variant] = run_variant(
                seq if variant == "clouds" else bare, work, variant, args.until, extra
            )
            r = results[str(seed)][variant]["stages"][args.until]
            print(
                f"seed {seed} {variant:12s} surface {r.get('surface_area_mm', float('nan')):6.2f} mm  "
                f"IoU {r.get('fit_vs_true_iou', float('nan')):.3f}  body {r.get('body_mm', float('nan')):5.1f} mm  "
                f"({results[str(seed)][variant]['seconds_run']:.0f} s)",
                flush=True,
            )
    name = "_".join(str(s) for s in args.seeds)
    (out / f"silhouettes_{name}.json").write_text(json.dumps({"args": vars(args), "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
