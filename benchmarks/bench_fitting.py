"""Fitting speed (issue 5, Speed): per-frame median time of each fit stage on one core, against
`scipy.optimize.least_squares` with its finite-difference Jacobian, peak memory, and 1 vs 2 workers.

Run: `OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fitting.py`
(`--sample SEQ` to use an existing sequence; default `demo_work/sample` if present, else a short simulated one;
`--baseline-frames N` frames for the scipy baseline; `--no-workers` skips the 1-vs-2 worker runs).
Writes `benchmarks/results/fitting.json`.

What is measured:

- ``stage_ms``: the stage functions of `pipeline.stages` (`fit_torso_frame`, `fit_keypoints_frame`,
  `fit_icp_frame` twice, each from the previous one's parameters) called directly on the triangulated keypoints
  and prepared clouds read back from the store (`run_pipeline(..., until=...)` for triangulate and pointcloud), per frame, median;
  the fitted models are prepared beforehand (`fit_model` is cached per process, as in a worker).
- ``baseline``: on the first `--baseline-frames` frames, every phase solved again with
  `scipy.optimize.least_squares(method="trf", jac="2-point")` in place of our LM (through `fit_frame(solve=...)`):
  same start, same residual function (our residual-only evaluation), same robust rounds and ICP correspondences,
  same `ftol` and the same iteration cap (``max_nfev`` = max_iterations + 1: trf evaluates once per iteration,
  finite differences not counted). Reported
  per phase: both times, the ratio, both final costs (sum of squared residuals of the phase, all terms) and
  residual evaluations (scipy's include its finite differences). The torso phase is a 6-parameter rigid fit on
  both sides (its residual is ours), so there the ratio is about 1: the fixed cost is the final model evaluation.
- ``memory``: peak resident set of this process after the stage runs (one worker holds the same models and data;
  with a simulated sample it includes the simulation's renderer, so pass `--sample` for a clean figure),
  and the tracemalloc peak of one frame of each stage (allocations during the call).
- ``workers``: wall time of `run_pipeline` on the sample with `scheduler="local"` (processes), 1 worker vs 2, each
  on a fresh work directory, all stages from ingest to fit_icp_2.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "fitting.json"
TARGETS = {"torso_plus_keypoints_ms": 150.0, "icp_ms": 500.0, "baseline_ratio": 20.0, "workers_speedup": 1.7}
STAGES = ("fit_torso", "fit_keypoints", "fit_icp_1", "fit_icp_2")


def _sample(path: str | None, frames: int, tmp: Path) -> Path:
    if path:
        return Path(path)
    demo = ROOT / "demo_work" / "sample"
    if (demo / "sequence.yaml").exists():
        return demo
    from totalcapture.pipeline.sim.simulate import simulate
    from totalcapture.schemas.simulation import SimulationConfig

    out = tmp / "sample"
    simulate(out, SimulationConfig(frames=frames, views=16, eval_views=2), scheduler="threads", workers=2,
             progress=False)  # fmt: skip
    return out


def _inputs(seq: Path, work: Path):
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, run_pipeline, store_location

    for until in ("triangulate", "pointcloud"):
        run_pipeline(seq, str(work), until=until, scheduler="synchronous", progress=False)
    store = ArtifactStore(store_location(str(work)), create=False)
    tri, pc = latest_instance(store, "triangulate", None), latest_instance(store, "pointcloud", None)
    return (tri.read_all("keypoints3d"), pc.read_all("points"), pc.read_all("normals"), pc.read_all("count"))


def _run_stages(cfg, kp, pts, nrm, cnt):
    """The four fit stages of one frame; returns their outputs and times (s)."""
    from totalcapture.pipeline import stages as S

    outs, times = [], []
    t = time.perf_counter()
    outs.append(S.fit_torso_frame(kp, cfg.fit_torso))
    times.append(time.perf_counter() - t)
    t = time.perf_counter()
    outs.append(S.fit_keypoints_frame(kp, outs[-1]["params"], cfg.fit_keypoints))
    times.append(time.perf_counter() - t)
    for _ in range(2):
        t = time.perf_counter()
        outs.append(S.fit_icp_frame(kp, outs[-1]["params"], pts, nrm, cnt, cfg.fit_icp))
        times.append(time.perf_counter() - t)
    return outs, times


class _Solver:
    """A `fit_frame(solve=...)` hook: our LM or scipy's least_squares (2-point Jacobian), timing every solve."""

    def __init__(self, kind: str):
        self.kind, self.seconds, self.nfev = kind, 0.0, 0

    def __call__(self, fn, x0, settings, free):
        from totalcapture.tasks.capture.solver import levenberg_marquardt

        t = time.perf_counter()
        if self.kind == "ours":
            res = levenberg_marquardt(fn, x0, settings, free)
            self.nfev += res.evaluations
        else:
            free = np.ones(x0.size, bool) if free is None else free

            def residuals(z):
                self.nfev += 1
                x = x0.copy()
                x[free] = z
                try:
                    return fn(x, False)[0]
                except (ValueError, FloatingPointError):  # outside the domain (a bone scale <= 0)
                    return np.full(size, 1e6)

            size = residuals(x0[free]).size
            sol = least_squares(residuals, x0[free], jac="2-point", method="trf", ftol=settings.ftol, xtol=1e-8,
                                gtol=1e-10, max_nfev=settings.max_iterations + 1)  # fmt: skip
            x = x0.copy()
            x[free] = sol.x
            res = _Res(x, sol.nfev)
        self.seconds += time.perf_counter() - t
        return res


class _Res:
    def __init__(self, x, iterations):
        self.x, self.iterations = x, iterations


def _phases(cfg, kp, pts, nrm, cnt, kind: str):
    """The four phases through `fit_frame` with the given solver: per phase (seconds, final cost, evaluations)."""
    from totalcapture.pipeline import stages as S
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.fitting import fit_frame

    names = TOTAL_137.names
    n = int(cnt)
    cloud = (pts[:n].astype(np.float64), nrm[:n].astype(np.float64))
    kp = kp[0]
    rows = []
    calls = [
        (S.fit_model(cfg.fit_torso.model, 1), cfg.fit_torso, dict(free_blocks=("translation", "global_rotation"),
                                                                  torso_only=True, irls_rounds=1)),
        (S.fit_model(cfg.fit_keypoints.model, 1), cfg.fit_keypoints, dict(irls_rounds=cfg.fit_keypoints.robust_rounds)),
    ] + [
        (S.fit_model(cfg.fit_icp.model, cfg.fit_icp.max_vertices), cfg.fit_icp,
         dict(irls_rounds=1, cloud=cloud, icp_max_distance=cfg.fit_icp.max_distance,
              icp_max_normal_angle_deg=cfg.fit_icp.max_normal_angle_deg))
    ] * 2  # fmt: skip
    x = None
    for fm, c, kw in calls:
        solver = _Solver(kind)
        t = time.perf_counter()
        res = fit_frame(fm, kp, names, x, S._weights(c), S._settings(c), solve=solver, **kw)
        total = time.perf_counter() - t
        rows.append({"seconds": total, "solver_seconds": solver.seconds, "cost": float(res.costs.sum()),
                     "evaluations": solver.nfev})  # fmt: skip
        x = res.params
    return rows


def _workers(seq: Path, tmp: Path, workers: int) -> float:
    from totalcapture.pipeline.engine.runner import run_pipeline

    work = tmp / f"work_w{workers}"
    shutil.rmtree(work, ignore_errors=True)
    t = time.perf_counter()
    run_pipeline(seq, str(work), scheduler="local", workers=workers, progress=False)
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sample", default=None, help="sequence directory (default: demo_work/sample or simulated)")
    ap.add_argument("--frames", type=int, default=8, help="frames of the simulated sample when there is none")
    ap.add_argument("--baseline-frames", type=int, default=2)
    ap.add_argument("--no-workers", action="store_true", help="skip the 1-vs-2 worker pipeline runs")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    from totalcapture.pipeline import stages as S
    from totalcapture.schemas.config import PipelineConfig

    tmp = Path(tempfile.mkdtemp(prefix="bench_fitting_"))
    try:
        seq = _sample(args.sample, args.frames, tmp)
        kp, pts, nrm, cnt = _inputs(seq, tmp / "work_inputs")
        cfg = PipelineConfig()
        S.fit_model(cfg.fit_torso.model, 1)
        S.fit_model(cfg.fit_icp.model, cfg.fit_icp.max_vertices)
        n_frames = kp.shape[0]
        _run_stages(cfg, kp[0], pts[0], nrm[0], cnt[0])  # warm-up (plans, caches)
        times = np.array([_run_stages(cfg, kp[f], pts[f], nrm[f], cnt[f])[1] for f in range(n_frames)])  # (F, 4)
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        traced = []
        from totalcapture.pipeline import stages as st

        prev = None
        for i, name in enumerate(STAGES):
            tracemalloc.start()
            if i == 0:
                prev = st.fit_torso_frame(kp[0], cfg.fit_torso)
            elif i == 1:
                prev = st.fit_keypoints_frame(kp[0], prev["params"], cfg.fit_keypoints)
            else:
                prev = st.fit_icp_frame(kp[0], prev["params"], pts[0], nrm[0], cnt[0], cfg.fit_icp)
            traced.append(tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
            del name
        med = np.median(times, axis=0) * 1000
        baseline = []
        for f in range(min(args.baseline_frames, n_frames)):
            ours = _phases(cfg, kp[f], pts[f], nrm[f], cnt[f], "ours")
            ref = _phases(cfg, kp[f], pts[f], nrm[f], cnt[f], "scipy")
            baseline.append({"frame": f, "ours": ours, "scipy": ref})
        speed = {}
        if not args.no_workers:
            t1 = _workers(seq, tmp, 1)
            t2 = _workers(seq, tmp, 2)
            speed = {"frames": n_frames, "workers_1_s": t1, "workers_2_s": t2, "speedup": t1 / t2}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    report = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1},
        "sample": str(seq) if args.sample or "demo_work" in str(seq) else f"simulated, {args.frames} frames",
        "frames": n_frames,
        "stage_ms": {s: float(m) for s, m in zip(STAGES, med)},
        "torso_plus_keypoints_ms": float(np.median(times[:, 0] + times[:, 1]) * 1000),
        "memory": {"peak_rss_mb": rss_mb, "tracemalloc_peak_mb": dict(zip(STAGES, traced))},
        "baseline": baseline,
        "workers": speed,
        "targets": TARGETS,
    }
    print(f"{'stage':<15}{'ours ms (median)':>18}{'traced MB':>11}")
    for s, m, tr in zip(STAGES, med, traced):
        print(f"{s:<15}{m:>18.1f}{tr:>11.1f}")
    print(f"fit_torso + fit_keypoints: {report['torso_plus_keypoints_ms']:.1f} ms (target <= 150); "
          f"peak RSS {rss_mb:.0f} MB")  # fmt: skip
    print(f"\n{'frame':<6}{'stage':<15}{'ours ms':>9}{'scipy ms':>11}{'ratio':>8}{'cost ours':>12}{'cost scipy':>12}"
          f"{'evals':>7}{'scipy evals':>12}")  # fmt: skip
    ratios = []
    for b in baseline:
        for s, o, r in zip(STAGES, b["ours"], b["scipy"]):
            ratio = r["seconds"] / o["seconds"]
            ratios.append(ratio)
            o["ratio"] = ratio
            print(f"{b['frame']:<6}{s:<15}{1000 * o['seconds']:>9.1f}{1000 * r['seconds']:>11.0f}{ratio:>8.0f}"
                  f"{o['cost']:>12.3f}{r['cost']:>12.3f}{o['evaluations']:>7}{r['evaluations']:>12}")  # fmt: skip
    if ratios:
        tot = [sum(p["seconds"] for p in b[k]) for b in baseline for k in ("ours", "scipy")]
        report["baseline_ratio_all_phases"] = float(sum(tot[1::2]) / sum(tot[0::2]))
        print(f"all four phases: ours {1000 * sum(tot[0::2]):.0f} ms, scipy {1000 * sum(tot[1::2]):.0f} ms, "
              f"ratio {report['baseline_ratio_all_phases']:.0f}x")  # fmt: skip
        report["baseline_ratio_min"] = float(min(ratios))
        report["baseline_ratio_median"] = float(np.median(ratios))
        print(f"ratio scipy/ours: min {min(ratios):.0f}x, median {np.median(ratios):.0f}x (target >= 20x)")
    if speed:
        print(f"\npipeline, {n_frames} frames, scheduler local: 1 worker {speed['workers_1_s']:.1f} s, "
              f"2 workers {speed['workers_2_s']:.1f} s, speed-up {speed['speedup']:.2f}x (target >= 1.7x)")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
