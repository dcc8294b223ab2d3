"""The Adam build stages end to end on a simulated population (`simulate-dataset` + `run DATASET --until adam_*`).

Run: `.venv/bin/python benchmarks/bench_adam_build.py [--subjects 4 --poses 3 --held-out 2 --components 8]`
(`--scheduler local` by default; sets the BLAS thread variables to 1 itself). Writes
`benchmarks/results/adam_build.json`.

Measured:

- ``simulate_s``: `simulate_dataset` wall time (training + held-out subjects, the default capture: 16 + 2 views,
  480 x 270); ``run_s`` the training build `run_pipeline(..., until=adam_shape)` plus `adam_targets` wall time
  (every fit stage included), and ``task_s`` the summed task seconds per stage;
- ``targets``: the learned detection targets (`adam_targets`) against the hand-made keypoints of the Frankenstein,
  both evaluated on the **held-out** subjects' `fit_icp_2` meshes (their fits run with `--until fit_icp_2`) against
  the simulated ground-truth keypoints (the detector's keypoints before noise): median 3D error per group, mm;
- ``delta``: area-weighted surface error (both directions, 20 k samples each) to the rendered clothed ground-truth
  mesh of every training frame, `fit_icp_2` vs `adam_delta`, mm;
- ``shape``: the shape space's RMS vertex reconstruction error of the training meshes, and of the held-out
  subjects' Δ-fitted meshes unposed and projected on it (their `adam_delta` runs in their own work dir), mm.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result
from totalcapture.pipeline.engine.runner import read_output, run_pipeline
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_mesh
from totalcapture.pipeline.sim.dataset import DEFAULT_BASE, simulate_dataset
from totalcapture.pipeline.stages.adam import adam_base_model
from totalcapture.schemas.adam import AdamConfig, AdamShapeConfig
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND, TOTAL_137
from totalcapture.schemas.simulation import PRESETS, SimulationConfig
from totalcapture.tasks.adam.regressor import apply_regressor
from totalcapture.tasks.adam.shape_space import ShapeSpace
from totalcapture.tasks.adam.targets import regressor_from_rows
from totalcapture.tasks.adam.unpose import unpose_surface, vertex_transforms
from totalcapture.tasks.capture.metrics import area_surface_distances
from totalcapture.tasks.models.lbs import forward

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {"body": GROUP_BODY, "hands": GROUP_HAND, "face": GROUP_FACE}


def _gt_keypoints(seq: Path) -> np.ndarray:
    gt = np.load(layout.gt_keypoints_file(seq))
    return np.concatenate([gt[part] for part in TOTAL_137.slices], axis=1)  # (F, 137, 3), TOTAL_137 order


def _unposed(model, verts: np.ndarray, params: np.ndarray) -> np.ndarray:
    return unpose_surface(vertex_transforms(model, forward(model, params.astype(np.float64))), verts.astype(np.float64))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--held-out", type=int, default=2)
    ap.add_argument("--components", type=int, default=8)
    ap.add_argument("--preset", choices=("legacy", "realistic"), default="legacy", help="every subject's capture")
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "adam_build.json"))
    ap.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    args = ap.parse_args()
    load_before = os.getloadavg()
    model, _ = adam_base_model("frankenstein")
    cfg = PipelineConfig(adam=AdamConfig(build=True, shape=AdamShapeConfig(components=args.components)))
    with tempfile.TemporaryDirectory(prefix="bench_adam_") as tmp:
        tmp = Path(args.keep or tmp)
        t0 = time.perf_counter()
        base = SimulationConfig.model_validate({**DEFAULT_BASE.model_dump(), **PRESETS[args.preset]})
        dataset = simulate_dataset(
            tmp / "pop",
            args.subjects,
            args.poses,
            args.held_out,
            seed=0,
            base=base,
            scheduler=args.scheduler,
            workers=args.workers,
            progress=False,
        )
        simulate_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_pipeline(
            dataset, str(tmp / "work"), cfg, args.scheduler, args.workers, until="adam_shape", progress=False
        )
        res_t = run_pipeline(
            dataset, str(tmp / "work"), cfg, args.scheduler, args.workers, until="adam_targets", progress=False
        )
        run_s = time.perf_counter() - t0
        failed = [r.error for r in (*res.summary.failed, *res_t.summary.failed) if r.stage.startswith("adam")]
        if failed:
            raise SystemExit("the build failed:\n" + "\n".join(failed))
        task_s = {}
        for r in (res, res_t):
            for rec in r.summary.records:
                task_s[rec.stage] = task_s.get(rec.stage, 0.0) + rec.seconds
        targets = res_t.instances[("adam_targets", None)]
        shape = res.instances[("adam_shape", None)]
        index, weight = targets.read_reduction("vertex_index"), targets.read_reduction("weight")
        learned = targets.read_reduction("learned").astype(bool)
        reg = regressor_from_rows(index, weight, model.num_verts_out)

        # surface error of the training frames, before / after the clothing offsets
        before, after = [], []
        names = [c for c in res.plan.contexts]
        for seq in names:
            root = Path(res.plan.contexts[seq].manifest.root)
            fit, delta = res.instances[("fit_icp_2", seq)], res.instances[("adam_delta", seq)]
            for i, f in enumerate(fit.frames):
                if not (fit.frame_done(i) and delta.frame_done(i)):
                    continue
                gt_v, gt_f = read_mesh(layout.gt_mesh_file(root, f))
                for verts, out in (
                    (read_output(fit, "vertices", i)[0], before),
                    (delta.read_frame("vertices", i)[0], after),
                ):
                    d = area_surface_distances(
                        verts.astype(np.float64),
                        model.faces,
                        np.zeros(len(verts), int),
                        gt_v,
                        gt_f,
                        np.zeros(len(gt_v), int),
                        20000,
                        seed=f,
                    )
                    out.append(500 * (d["gt_to_fit"].mean() + d["fit_to_gt"].mean()))

        # held-out subjects: their fits and Δ, the learned targets and the shape space applied to them
        held = dataset.parent / "held_out" / "dataset.yaml"
        err = {"learned": {g: [] for g in GROUPS}, "model": {g: [] for g in GROUPS}}
        held_rms = []
        space = ShapeSpace(
            mean=shape.read_reduction("mean"),
            components=shape.read_reduction("components").astype(np.float64),
            stddev=shape.read_reduction("stddev"),
            explained_variance_ratio=shape.read_reduction("explained_variance_ratio"),
        )
        if args.held_out:
            res_h = run_pipeline(
                held, str(tmp / "work_held"), cfg, args.scheduler, args.workers, until="adam_delta", progress=False
            )
            for seq, ctx in res_h.plan.contexts.items():
                fit, delta = res_h.instances[("fit_icp_2", seq)], res_h.instances[("adam_delta", seq)]
                gt = _gt_keypoints(Path(ctx.manifest.root))
                done = fit.status() == 1
                verts = np.stack([read_output(fit, "vertices", int(i))[0] for i in np.flatnonzero(done)])
                pred = apply_regressor(reg, verts)
                own = fit.read_all("keypoints")[:, 0][done]
                for g, code in GROUPS.items():
                    sel = learned & (TOTAL_137.group == code)
                    err["learned"][g].append(np.linalg.norm(pred[:, sel] - gt[done][:, sel], axis=-1).ravel())
                    err["model"][g].append(np.linalg.norm(own[:, sel] - gt[done][:, sel], axis=-1).ravel())
                params = fit.read_all("params")[:, 0]
                for i in np.flatnonzero(done & (delta.status() == 1)):
                    rest = _unposed(model, delta.read_frame("vertices", int(i))[0], params[i])
                    rec = space.reconstruct(space.project(rest[None]))[0]
                    held_rms.append(float(np.sqrt(((rec - rest) ** 2).sum(-1).mean())))
        # everything the result needs is read here: the store goes with the temporary folder
        train_rms = {k: targets.read_reduction(k) for k in ("rms_learned", "rms_model")}
        train_recon = shape.read_reduction("reconstruction_rms")
    result = {
        "command": "benchmarks/bench_adam_build.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("out", "keep")),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "subjects": args.subjects,
        "poses": args.poses,
        "held_out": args.held_out,
        "simulate_s": round(simulate_s, 1),
        "run_s": round(run_s, 1),
        "task_s": {k: round(v, 1) for k, v in task_s.items()},
        "targets": {
            "keypoints_learned": int(learned.sum()),
            "support_max": int((index >= 0).sum(axis=1).max()),
            "train_rms_learned_mm": round(float(np.nanmean(train_rms["rms_learned"])) * 1000, 2),
            "train_rms_model_mm": round(float(np.nanmean(train_rms["rms_model"])) * 1000, 2),
            **{
                f"heldout_{w}_{g}_median_mm": round(float(np.median(np.concatenate(v))) * 1000, 2)
                for w in err
                for g, v in err[w].items()
                if v and np.concatenate(v).size
            },
        },
        "delta": {
            "frames": len(before),
            "surface_fit_icp_2_mm": round(float(np.mean(before)), 2),
            "surface_adam_delta_mm": round(float(np.mean(after)), 2),
        },
        "shape": {
            "components": args.components,
            "explained_variance": round(float(space.explained_variance_ratio.sum()), 4),
            "train_reconstruction_rms_mm": [round(float(x) * 1000, 2) for x in train_recon],
            "heldout_reconstruction_rms_mm": round(float(np.mean(held_rms)) * 1000, 2) if held_rms else None,
        },
    }
    write_result(result, args.out, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
