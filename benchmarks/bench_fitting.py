"""Fitting speed (issues 5 and 8): per-frame stage times on one core, our LM against
`scipy.optimize.least_squares` with our analytic Jacobian and with finite differences, peak memory per worker
process, and the whole pipeline on 1 vs 2 workers.

Run: `.venv/bin/python benchmarks/bench_fitting.py` (one BLAS thread: `benchmarks/_prologue.py`)
(`--sample SEQ` to use an existing sequence; default `demo_work/sample` if present, else a short simulated one;
`--baseline-frames N` frames for the solver comparison; `--no-workers` skips the 1-vs-2 worker runs).
Writes `benchmarks/results/fitting.json`; `benchmarks/readme_table.py` renders the speed table of docs/speed.md from it.

What is measured:

- ``stage_ms``: the four phases through the pipeline's stage functions (`fit_torso_frame`, `fit_keypoints_frame`,
  `fit_icp_frame` twice, each from the previous one's parameters) on the triangulated keypoints and prepared
  clouds read back from the store, per frame, median; the fitted models are prepared beforehand (`fit_model` is
  cached per process, as in a worker).
- ``solvers``: on the first `--baseline-frames` frames, every phase solved by four solvers through
  `fit_frame(solve=...)`, each phase from the same start (our production fit's previous phase), so every solver
  gets the same problem (same start, robust weights of the first round, ICP correspondences):

  - ``ours``: our LM on the normal equations assembled term by term (`fast=True`, what the pipeline runs);
  - ``ours_dense``: our LM on the dense residual/Jacobian function (`fast=False`);
  - ``scipy_jac``: `least_squares(method="trf", jac=<our analytic Jacobian>)` on that same dense function: the
    solver-vs-solver comparison (same residuals, same Jacobian, same start);
  - ``scipy_fd``: `least_squares(method="trf", jac="2-point")` on our residual-only evaluation (the cheapest we
    have; the Jacobian by finite differences).

  Stopping semantics are matched as far as the two solvers allow: the same ``ftol`` (relative cost decrease; trf
  also asks for a gain ratio > 0.25), ``xtol`` (step against ``||x||``, the same formula), ``gtol`` (max-norm of
  the gradient; trf's without bounds is the same), and the same iteration cap: ``max_nfev`` = max_iterations + 1,
  since trf evaluates the residuals once per iteration (accepted or not) plus once at the start, as ours does
  (finite differences and Jacobian calls are not counted by either). scipy's options are its defaults otherwise
  (``x_scale=1``, exact trust-region solves): in a trial on frame 0 of the demo sample, ``x_scale="jac"`` (the
  Marquardt scaling ``D = diag(J^T J)`` ours uses) and ``method="lm"`` (MINPACK) were both slower than this,
  so this is the strongest of the three. Reported per solver and phase: the whole `fit_frame` time,
  the time inside the solver, final cost (sum of squared residuals of the phase, all terms), iterations,
  residual-only evaluations and evaluations with the Jacobian (the finite-difference ones counted as residual
  evaluations). Ratios are scipy's time over ours, measured in the same process: against ``ours`` (what the
  pipeline runs) and, for ``scipy_jac``, against ``ours_dense`` too (the same function on both sides, so the
  solvers alone). The torso phase is a 6-parameter rigid fit, so the fixed costs (closed-form start, final
  model evaluation) dominate there.
- ``memory``: the peak RSS of each dask worker process during the two pipeline runs (VmHWM, sampled; see
  `benchmarks/_memory.py` for why not ``ru_maxrss``), and, separately, of this benchmark process (it holds the
  models, all frames' inputs and the scipy runs, and hosts the LocalCluster's scheduler and nannies), plus the
  tracemalloc peak of one frame of each stage (Python allocations during the call).
- ``workers``: wall time of `run_pipeline` on the sample with `scheduler="local"` (processes), 1 worker vs 2, each
  on a fresh work directory, all stages from ingest to fit_icp_2 (cluster start-up included).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _memory import WorkerPeaks, self_peak_mb
from _results import write_result
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "fitting.json"
PHASES = ("fit_torso", "fit_keypoints", "fit_icp_1", "fit_icp_2")
SOLVERS = ("ours", "ours_dense", "scipy_jac", "scipy_fd")
TARGETS = {
    "torso_plus_keypoints_ms": 150.0,
    "icp_ms": 500.0,
    "baseline_ratio": 20.0,
    "baseline_cost_tolerance": 1e-3,
    "workers_speedup": 1.7,
}
"""Issue 5: torso + keypoints <= 150 ms, each ICP pass <= 500 ms per frame, >= 20x faster than the scipy baseline
at equal or lower final cost (ours at most `baseline_cost_tolerance` relatively above scipy's in every phase),
2 workers >= 1.7x 1 worker. Issue 8 makes the analytic-Jacobian run the solver baseline; the ratio target is
checked against both scipy rows."""


# ==================================================================================================================
# ADAPTER: every call this benchmark makes into `tasks.capture.fitting` and `pipeline.stages.fit` is in this one
# function.
# ==================================================================================================================
def fit_phase(
    cfg, phase: int, frame: tuple, x0: np.ndarray | None, *, solve=None, fast: bool = True, stage: bool = False
) -> tuple[np.ndarray, float]:
    """One fit phase of one frame, with the arguments the pipeline's stage function uses.

    Args:
        cfg: the `PipelineConfig`.
        phase: index into PHASES (0 fit_torso, 1 fit_keypoints, 2 and 3 fit_icp).
        frame: (keypoints3d (person, K, 4), points (N, 3), normals (N, 3), count ()) as the store holds them.
        x0: (P,) start (the previous phase's parameters); None for the torso phase (closed-form start).
        solve: replaces our `levenberg_marquardt` (`fit_frame`'s hook); None = ours.
        fast: False = the dense residual/Jacobian path of `fit_frame`.
        stage: True = through the pipeline stage function (what a worker runs); `solve`, `fast` unused.
    Returns (params (P,) of the first person, final cost: sum of squared residuals of all terms).
    """
    from totalcapture.pipeline.stages import fit as F
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.fitting import FitPhase, fit_frame

    kp, pts, nrm, cnt = frame
    conf = (cfg.fit_torso, cfg.fit_keypoints, cfg.fit_icp, cfg.fit_icp)[phase]
    if stage:
        if phase == 0:
            out = F.fit_torso_frame(kp, conf)
        elif phase == 1:
            out = F.fit_keypoints_frame(kp, x0[None], conf)
        else:
            out = F.fit_icp_frame(kp, x0[None], pts, nrm, cnt, conf)
        return out["params"][0], float(out["costs"][0].astype(np.float64).sum())
    cloud = None
    if phase == 0:
        fm, spec = F.fit_model(conf.model, 1), FitPhase.torso(conf)
    elif phase == 1:
        fm, spec = F.fit_model(conf.model, 1), FitPhase.keypoints(conf)
    else:
        n = int(cnt)
        cloud = (pts[:n].astype(np.float64), nrm[:n].astype(np.float64)) if n >= conf.min_matches else None
        fm, spec = F.fit_model(conf.model, conf.max_vertices), FitPhase.icp(conf)
    res = fit_frame(fm, kp[0], TOTAL_137.names, x0, spec, cloud=cloud, fast=fast, solve=solve)
    return res.params, float(res.costs.sum())


# ==================================================================================================================


def _sample(path: str | None, frames: int, tmp: Path) -> Path:
    if path:
        return Path(path)
    demo = ROOT / "demo_work" / "sample"
    if (demo / "sequence.yaml").exists():
        return demo
    from totalcapture.pipeline.sim.simulate import simulate
    from totalcapture.schemas.simulation import SimulationConfig

    out = tmp / "sample"
    simulate(
        out, SimulationConfig(frames=frames, views=16, eval_views=2), scheduler="threads", workers=2, progress=False
    )
    return out


def _inputs(seq: Path, work: Path):
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, run_pipeline, store_location

    for until in ("triangulate", "pointcloud"):
        run_pipeline(seq, str(work), until=until, scheduler="synchronous", progress=False)
    store = ArtifactStore(store_location(str(work)), create=False)
    tri, pc = latest_instance(store, "triangulate", None), latest_instance(store, "pointcloud", None)
    return (tri.read_all("keypoints3d"), pc.read_all("points"), pc.read_all("normals"), pc.read_all("count"))


def _run_stages(cfg, frame) -> list[float]:
    """The four stage functions on one frame, each from the previous one's parameters; their times (s)."""
    times, x = [], None
    for phase in range(len(PHASES)):
        t = time.perf_counter()
        x, _ = fit_phase(cfg, phase, frame, x, stage=True)
        times.append(time.perf_counter() - t)
    return times


class _Result:
    """What `fit_frame` reads from a solver's result."""

    def __init__(self, x: np.ndarray, iterations: int):
        self.x, self.iterations = x, iterations


class Solver:
    """A `fit_frame(solve=...)` hook (see the module docstring for the kinds): times the solves and counts
    iterations, residual-only evaluations (`nfev`) and evaluations with the Jacobian (`njev`)."""

    def __init__(self, kind: str):
        if kind not in SOLVERS:
            raise ValueError(f"solver kind {kind!r}: expected one of {SOLVERS}")
        self.kind = kind
        self.seconds = 0.0
        self.iterations = self.nfev = self.njev = 0

    def __call__(self, fn, x0: np.ndarray, settings, free: np.ndarray | None):
        from totalcapture.tasks.capture.solver import levenberg_marquardt

        def counted(x, want_jac):
            if want_jac:
                self.njev += 1
            else:
                self.nfev += 1
            return fn(x, want_jac)

        t = time.perf_counter()
        if self.kind.startswith("ours"):
            res = levenberg_marquardt(counted, x0, settings, free)
            self.iterations += res.iterations
        else:
            res = self._scipy(counted, x0, settings, free)
        self.seconds += time.perf_counter() - t
        return res

    def _scipy(self, fn, x0, settings, free):
        free = np.ones(x0.size, bool) if free is None else np.asarray(free, bool)

        def expand(z):
            x = x0.copy()
            x[free] = z
            return x

        size = []

        def residuals(z):
            try:
                r = fn(expand(z), False)[0]
            except (ValueError, FloatingPointError):  # outside the domain (a bone scale <= 0), as ours treats it
                return np.full(size[0], 1e6)  # the first evaluation, at the (valid) start, set the size
            size[:] = [r.size]
            return r

        def jacobian(z):
            return fn(expand(z), True)[1][:, free]

        jac = jacobian if self.kind == "scipy_jac" else "2-point"
        sol = least_squares(
            residuals,
            x0[free],
            jac=jac,
            method="trf",
            ftol=settings.ftol,
            xtol=settings.xtol,
            gtol=settings.gtol,
            max_nfev=settings.max_iterations + 1,
        )
        self.iterations += int(sol.nfev) - 1  # trf: one residual evaluation per iteration after the first
        return _Result(expand(sol.x), int(sol.nfev) - 1)

    def record(self, seconds: float, cost: float) -> dict:
        return {
            "seconds": seconds,
            "solver_seconds": self.seconds,
            "cost": cost,
            "iterations": self.iterations,
            "nfev": self.nfev,
            "njev": self.njev,
        }


def _compare(cfg, frame) -> dict[str, list[dict]]:
    """Per solver kind, per phase: the record of `Solver.record`; every phase starts where our production fit's
    previous phase ended."""
    starts, rows = [], {k: [] for k in SOLVERS}
    x = None
    for phase in range(len(PHASES)):
        starts.append(x)
        solver = Solver("ours")
        t = time.perf_counter()
        x, cost = fit_phase(cfg, phase, frame, x, solve=solver, fast=True)
        rows["ours"].append(solver.record(time.perf_counter() - t, cost))
    for kind in SOLVERS[1:]:
        for phase in range(len(PHASES)):
            solver = Solver(kind)
            t = time.perf_counter()
            _, cost = fit_phase(cfg, phase, frame, starts[phase], solve=solver, fast=kind == "scipy_fd")
            rows[kind].append(solver.record(time.perf_counter() - t, cost))
    return rows


def _summarise_solvers(frames: list[dict]) -> dict:
    """Totals over frames and phases, ratios, and the cost condition of the ratio target."""
    tot = {k: sum(r["seconds"] for f in frames for r in f["rows"][k]) for k in SOLVERS}
    sol = {k: sum(r["solver_seconds"] for f in frames for r in f["rows"][k]) for k in SOLVERS}
    out = {"frames": len(frames), "total_seconds": tot, "solver_seconds": sol}
    for ref in ("scipy_jac", "scipy_fd"):
        per_phase = [r["seconds"] / o["seconds"] for f in frames for o, r in zip(f["rows"]["ours"], f["rows"][ref])]
        excess = [
            (o["cost"] - r["cost"]) / r["cost"] for f in frames for o, r in zip(f["rows"]["ours"], f["rows"][ref])
        ]
        out[ref] = {
            "ratio_all_phases": tot[ref] / tot["ours"],
            "ratio_per_phase_median": float(np.median(per_phase)),
            "ratio_per_phase_min": float(np.min(per_phase)),
            "ratio_without_torso": sum(r["seconds"] for f in frames for r in f["rows"][ref][1:])
            / sum(r["seconds"] for f in frames for r in f["rows"]["ours"][1:]),
            "ours_cost_excess_max": float(np.max(excess)),
            "ours_cost_excess_per_phase": excess,
        }
    out["scipy_jac"]["ratio_all_phases_vs_ours_dense"] = tot["scipy_jac"] / tot["ours_dense"]
    out["scipy_jac"]["solver_ratio_vs_ours_dense"] = sol["scipy_jac"] / sol["ours_dense"]
    return out


def _workers(seq: Path, tmp: Path, workers: int) -> tuple[float, dict]:
    from totalcapture.pipeline.engine.runner import run_pipeline

    work = tmp / f"work_w{workers}"
    shutil.rmtree(work, ignore_errors=True)
    with WorkerPeaks() as peaks:
        t = time.perf_counter()
        run_pipeline(seq, str(work), scheduler="local", workers=workers, progress=False)
        seconds = time.perf_counter() - t
    return seconds, peaks.summary()


def _print(report: dict) -> None:
    print(f"{'stage':<15}{'ours ms (median)':>18}{'traced MB':>11}")
    for s in PHASES:
        print(f"{s:<15}{report['stage_ms'][s]:>18.1f}{report['memory']['tracemalloc_peak_mb'][s]:>11.1f}")
    print(f"fit_torso + fit_keypoints: {report['torso_plus_keypoints_ms']:.1f} ms (target <= 150)")
    print(
        f"\n{'frame':<6}{'stage':<15}"
        + "".join(f"{k + ' ms':>15}" for k in SOLVERS)
        + "".join(f"{k + ' cost':>17}" for k in SOLVERS)
        + "   iterations / nfev / njev"
    )
    for f in report["solvers"]["per_frame"]:
        for p, s in enumerate(PHASES):
            rows = [f["rows"][k][p] for k in SOLVERS]
            its = "  ".join(f"{r['iterations']}/{r['nfev']}/{r['njev']}" for r in rows)
            print(
                f"{f['frame']:<6}{s:<15}"
                + "".join(f"{1000 * r['seconds']:>15.1f}" for r in rows)
                + "".join(f"{r['cost']:>17.4f}" for r in rows)
                + "   "
                + its
            )
    sm = report["solvers"]["summary"]
    for ref in ("scipy_jac", "scipy_fd"):
        print(
            f"{ref}: all phases {sm[ref]['ratio_all_phases']:.1f}x our time (median per phase "
            f"{sm[ref]['ratio_per_phase_median']:.1f}x, min {sm[ref]['ratio_per_phase_min']:.1f}x); our cost at "
            f"most {100 * sm[ref]['ours_cost_excess_max']:+.3f}% relative to its"
        )
    print(
        f"scipy_jac vs ours on the same dense function: {sm['scipy_jac']['ratio_all_phases_vs_ours_dense']:.1f}x "
        f"(solver time only {sm['scipy_jac']['solver_ratio_vs_ours_dense']:.1f}x)"
    )
    w = report["workers"]
    if w:
        print(
            f"\npipeline, {w['frames']} frames, scheduler local: 1 worker {w['workers_1_s']:.1f} s, "
            f"2 workers {w['workers_2_s']:.1f} s, speed-up {w['speedup']:.2f}x (target >= 1.7x)"
        )
        for n in ("1", "2"):
            print(f"peak RSS per worker process, {n} worker(s): {report['memory']['workers'][n]['peak_rss_mb']} MB")
    bp = report["memory"]["benchmark_process_peak_rss_mb"]
    print(
        f"this benchmark process: {bp['after_stage_timing']:.0f} MB after the stage timing, {bp['at_end']:.0f} MB "
        "at the end"
    )
    print("met:", ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in report["met"].items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sample", default=None, help="sequence directory (default: demo_work/sample or simulated)")
    ap.add_argument("--frames", type=int, default=8, help="frames of the simulated sample when there is none")
    ap.add_argument("--baseline-frames", type=int, default=2)
    ap.add_argument("--no-workers", action="store_true", help="skip the 1-vs-2 worker pipeline runs")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    from totalcapture.schemas.config import PipelineConfig

    load_start = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench_fitting_"))
    try:
        seq = _sample(args.sample, args.frames, tmp)
        kp, pts, nrm, cnt = _inputs(seq, tmp / "work_inputs")
        frames = [(kp[f], pts[f], nrm[f], cnt[f]) for f in range(kp.shape[0])]
        cfg = PipelineConfig()
        _run_stages(cfg, frames[0])  # warm-up: models prepared, plans and caches built
        times = np.array([_run_stages(cfg, fr) for fr in frames])  # (F, 4) seconds
        rss_after_stages = self_peak_mb()
        traced, x = [], None
        for phase in range(len(PHASES)):
            tracemalloc.start()
            x, _ = fit_phase(cfg, phase, frames[0], x, stage=True)
            traced.append(tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
        per_frame = [
            {"frame": f, "rows": _compare(cfg, frames[f])} for f in range(min(args.baseline_frames, len(frames)))
        ]
        speed, worker_mem = {}, {}
        if not args.no_workers:
            t1, worker_mem["1"] = _workers(seq, tmp, 1)
            t2, worker_mem["2"] = _workers(seq, tmp, 2)
            speed = {"frames": len(frames), "workers_1_s": t1, "workers_2_s": t2, "speedup": t1 / t2}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    med = np.median(times, axis=0) * 1000
    summary = _summarise_solvers(per_frame) if per_frame else {}
    report = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "threads": 1,
            "load_average_1_5_15_min": {"start": load_start, "end": os.getloadavg()},
        },
        "sample": str(seq) if args.sample or "demo_work" in str(seq) else f"simulated, {args.frames} frames",
        "frames": len(frames),
        "stage_ms": {s: float(m) for s, m in zip(PHASES, med)},
        "torso_plus_keypoints_ms": float(np.median(times[:, 0] + times[:, 1]) * 1000),
        "memory": {
            "workers": worker_mem,
            "benchmark_process_peak_rss_mb": {"after_stage_timing": rss_after_stages, "at_end": self_peak_mb()},
            "tracemalloc_peak_mb": dict(zip(PHASES, traced)),
        },
        "solvers": {"kinds": list(SOLVERS), "per_frame": per_frame, "summary": summary},
        "workers": speed,
        "targets": TARGETS,
    }
    met = {
        "torso_plus_keypoints_ms": report["torso_plus_keypoints_ms"] <= TARGETS["torso_plus_keypoints_ms"],
        "icp_ms": max(report["stage_ms"]["fit_icp_1"], report["stage_ms"]["fit_icp_2"]) <= TARGETS["icp_ms"],
    }
    for ref in ("scipy_jac", "scipy_fd") if summary else ():
        met[f"baseline_ratio_{ref}"] = bool(
            summary[ref]["ratio_all_phases"] >= TARGETS["baseline_ratio"]
            and summary[ref]["ours_cost_excess_max"] <= TARGETS["baseline_cost_tolerance"]
        )
    if speed:
        met["workers_speedup"] = speed["speedup"] >= TARGETS["workers_speedup"]
    report["met"] = {k: bool(v) for k, v in met.items()}
    _print(report)
    write_result(report, args.out, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
