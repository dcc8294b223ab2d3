"""Dataset scale (issue 16, item 5): the engine's cost per frame against the stages' own compute, the store's files
and bytes per frame, graph build time and peak memory, for `ingest` + `triangulate` on a long synthetic sequence.

Run: `.venv/bin/python benchmarks/bench_scale.py [--frames 10000] [--views 8] [--build-frames 1000 10000 100000]
[--baseline-frames 2000]`. Writes `benchmarks/results/scale.json` and prints a table. The engine runs in frame
blocks (`Stage.block`, `engine.block_frames`); ``--baseline-frames N`` also runs N frames with one task per frame
(`engine.block_frames` 1 for every stage: the engine's layout before blocks) with 2 workers, in the same process,
as the same-run baseline. (`benchmarks/results/scale_before_blocks.json` is this benchmark's run on the engine as
it was before blocks, commit 8fc7370.)

What is measured:

- the sequence: `pipeline/sim/stick_sample.py::write_sample` (a moving stick figure's OpenPose JSON per view and
  frame, the calibration; no images, no clouds), `--frames` x `--views`, 960x540 (generation time reported);
- ``runs``: `run_pipeline(until="triangulate", scheduler="local")` with 1 and with 2 workers (a LocalCluster of
  processes started by `scheduling.compute`, start-up included), each into a fresh work directory. Per stage, wall
  time per frame is the run's whole wall time split over the stages by their share of the summed task seconds
  (`RunSummary.task_seconds`, measured inside `run_task`: read inputs, call, write, stamp); ``task_ms`` is that
  per-task time per frame itself. The whole run's wall time per frame (both stages) is reported too;
- ``compute_ms``: the stage functions called directly in this process, single thread (BLAS limited to 1), on the
  same frames, timed before and after the runs (the mean of both; each in ``compute_s_before_and_after_runs``):
  `ingest_frame(manifest, frame, config.ingest)` and `triangulate_frame(detections2d, cameras,
  config.triangulate, frame=f)` on ingest's outputs; ``overhead_ratio`` = run wall per frame / compute per frame
  (1 worker: the engine's cost over the compute on one core; 2 workers: with the parallel speed-up folded in);
- ``store``: files and bytes under `WORK/store.zarr/<stage>` after the 2-worker run, per frame;
- ``graph_build``: `run_pipeline` plans and builds its graph inline (`G.plan`, `G.ensure_instances`,
  `_graph_with_verified_inputs` -> `G.build_graph`), so these are timed directly, in this process, on a fresh store:
  for the sequence up to triangulate, and, build only (no compute), for `--build-frames` frames x every stage (the
  sequence's manifest with its frame list lengthened; the stages' files are never read while nothing is done).
  A size is skipped when the previous one, scaled linearly, would take more than `--build-budget` seconds; the
  skipped sizes' times are then extrapolated linearly from the largest measured one (marked ``extrapolated``);
- ``memory``: peak RSS (VmHWM) of this process (it hosts the LocalCluster's scheduler and nannies) after each
  phase, and of each worker process (`benchmarks/_memory.py::WorkerPeaks`). Each graph build runs in a fresh
  spawned process: ``rss_growth_mb`` is its RSS with the plan, instances and graph held minus its RSS before the
  build (after the imports and a 2-frame warm-up plan, which loads the body models), ``peak_growth_mb`` its VmHWM growth over the build: what the process that builds
  the graph (the client; the distributed scheduler's own task state comes on top) holds for it.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import psutil
from _memory import WorkerPeaks, self_peak_mb, vm_hwm_mb
from _results import write_result

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "scale.json"
RUN_STAGES = ("ingest", "triangulate")
TARGETS = {"overhead_fraction_of_compute": 0.20, "graph_build_100k_all_stages_s": 30.0, "scheduler_memory_gb": 2.0}
"""Issue 16: engine overhead <= 20 % of compute (ingest + triangulate, 10,000 frames), graph build for 100,000
frames x all stages <= 30 s and <= 2 GB. This benchmark reports against them; it is the baseline, not the fix."""


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _store_usage(work: Path, stages: tuple[str, ...], frames: int) -> dict:
    """Files and bytes under WORK/store.zarr/<stage>, in all and per frame."""
    out = {}
    for s in stages:
        files = [p for p in (work / "store.zarr" / s).rglob("*") if p.is_file()]
        size = sum(p.stat().st_size for p in files)
        out[s] = {
            "files": len(files),
            "bytes": size,
            "files_per_frame": len(files) / frames,
            "bytes_per_frame": size / frames,
        }
    out["total"] = {k: sum(out[s][k] for s in stages) for k in ("files", "bytes", "files_per_frame", "bytes_per_frame")}
    return out


def _compute_times(seq: Path) -> dict:
    """Stage functions called in-process, one thread, on every frame: seconds in all per stage."""
    from threadpoolctl import threadpool_limits
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.stages.sources import ingest_frame
    from totalcapture.pipeline.stages.triangulate import triangulate_frame
    from totalcapture.schemas.config import PipelineConfig

    cfg = PipelineConfig()
    manifest = discover_sequence(seq)
    cameras = manifest.rig.arrays(manifest.rig.fit_cameras)
    with threadpool_limits(limits=1):
        det0 = ingest_frame(manifest, manifest.frames[0], cfg.ingest)["detections2d"]  # warm-up
        triangulate_frame(det0, cameras, cfg.triangulate, frame=manifest.frames[0])
        t_ing = t_tri = 0.0
        for f in manifest.frames:
            t = time.perf_counter()
            det = ingest_frame(manifest, f, cfg.ingest)["detections2d"]
            t_ing += time.perf_counter() - t
            t = time.perf_counter()
            triangulate_frame(det, cameras, cfg.triangulate, frame=f)
            t_tri += time.perf_counter() - t
    return {"ingest": t_ing, "triangulate": t_tri}


def _run(seq: Path, work: Path, workers: int, block: int | None = None) -> dict:
    from totalcapture.pipeline.engine.runner import run_pipeline
    from totalcapture.schemas.config import PipelineConfig

    config = PipelineConfig()
    if block is not None:
        config = PipelineConfig.model_validate({"engine": {"block_frames": {s: block for s in RUN_STAGES}}})
    shutil.rmtree(work, ignore_errors=True)
    with WorkerPeaks() as peaks:
        t = time.perf_counter()
        res = run_pipeline(
            seq, str(work), config, scheduler="local", workers=workers, until="triangulate", progress=False
        )
        wall = time.perf_counter() - t
    s = res.summary
    failed = len(s.failed)
    return {
        "workers": workers,
        "block": block or "default",
        "wall_s": wall,
        "compute_s_in_run": s.seconds,
        "frame_records": len(s.records),
        "failed_tasks": failed,
        "task_seconds": s.to_json()["task_seconds"],
        "compute_seconds_in_run": s.to_json()["compute_seconds"],
        "worker_memory": peaks.summary(),
        "benchmark_process_peak_rss_mb": self_peak_mb(),
    }


def _build(seq: Path, work: Path, n_frames: int | None, until: str | None, fresh: bool = True) -> dict:
    """Plan + create instances + build the graph on a fresh store (or, `fresh` False, on `work` as it is: a replan
    of a finished run checks every frame's stamp), no compute; `n_frames` lengthens the frame list."""
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine.runner import (
        _graph_with_verified_inputs,
        load_sequences,
        store_location,
    )
    from totalcapture.pipeline.engine.store import ArtifactStore
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.schemas.config import PipelineConfig

    if fresh:
        shutil.rmtree(work, ignore_errors=True)
    location = store_location(str(work))
    contexts = load_sequences(seq, location)
    if n_frames is not None:
        contexts = [
            G.RunContext(c.manifest.model_copy(update={"frames": tuple(range(n_frames))}), location) for c in contexts
        ]
    # warm-up on 2 frames: the first plan of a process loads the body models (fit stages' cache keys), not graph
    short = [G.RunContext(c.manifest.model_copy(update={"frames": c.manifest.frames[:2]}), location) for c in contexts]
    G.plan(STAGES, PipelineConfig(), short, until, None)
    rss0 = _rss_mb()
    hwm0 = vm_hwm_mb()
    t0 = time.perf_counter()
    p = G.plan(STAGES, PipelineConfig(), contexts, until, None)
    t1 = time.perf_counter()
    instances = G.ensure_instances(p, ArtifactStore(location))
    t2 = time.perf_counter()
    graph, keys, _ = _graph_with_verified_inputs(p, instances)
    t3 = time.perf_counter()
    out = {
        "frames": len(contexts[0].manifest.frames),
        "stages": [pi.name for pi in p.instances],
        "tasks": len(keys),
        "plan_s": t1 - t0,
        "ensure_instances_s": t2 - t1,
        "build_graph_s": t3 - t2,
        "total_s": t3 - t0,
        "ms_per_task": 1000 * (t3 - t0) / max(len(keys), 1),
        "rss_growth_mb": _rss_mb() - rss0,
        "process_rss_before_mb": rss0,
        "process_peak_rss_mb": vm_hwm_mb(),
        "peak_growth_mb": (vm_hwm_mb() or 0.0) - (hwm0 or 0.0),
    }
    del graph, keys, instances, p
    if fresh:
        shutil.rmtree(work, ignore_errors=True)
    return out


def _build_in_child(seq: Path, work: Path, n_frames: int | None, until: str | None, fresh: bool = True) -> dict:
    """`_build` in a fresh spawned process, so its memory figures are the build's alone (no earlier phase's)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(_build, seq, work, n_frames, until, fresh).result()


def _per_stage(runs: dict, compute: dict, frames: int) -> dict:
    out = {}
    total_compute = sum(compute.values())
    for s in RUN_STAGES:
        row = {"compute_ms": 1000 * compute[s] / frames}
        for n, r in runs.items():
            ts = r["task_seconds"]
            share = ts[s] / sum(ts[k] for k in RUN_STAGES)
            wall = 1000 * r["wall_s"] * share / frames
            row[f"workers_{n}"] = {
                "wall_ms": wall,
                "task_ms": 1000 * ts[s] / frames,
                "overhead_ratio": wall / row["compute_ms"],
            }
        out[s] = row
    both = {"compute_ms": 1000 * total_compute / frames}
    for n, r in runs.items():
        wall = 1000 * r["wall_s"] / frames
        both[f"workers_{n}"] = {"wall_ms": wall, "overhead_ratio": wall / both["compute_ms"]}
    out["ingest+triangulate"] = both
    if "1" in runs:  # the issue's target: the engine's cost on one worker as a fraction of the compute
        both["overhead_fraction_of_compute_1w"] = both["workers_1"]["overhead_ratio"] - 1.0
        # the same with the compute timed inside the run's own worker (the stage functions alone, TaskRecord.compute):
        # both sides measured at the same time in the same process, so less sensitive to other jobs on the machine
        inside = sum(runs["1"]["compute_seconds_in_run"][k] for k in RUN_STAGES)
        both["overhead_fraction_of_in_run_compute_1w"] = runs["1"]["wall_s"] / inside - 1.0
        both["in_run_compute_ms_1w"] = 1000 * inside / frames
    if "2" in runs:
        both["parallel_efficiency_2w"] = both["compute_ms"] / (2 * both["workers_2"]["wall_ms"])
    return out


def _print(rep: dict) -> None:
    ps = rep["per_stage"]
    print(f"{rep['frames']} frames x {rep['views']} views; wall per frame split by task-time share")
    print(
        f"{'stage':<20}{'compute ms':>11}"
        + "".join(f"{f'wall ms ({n}w)':>14}{f'ratio ({n}w)':>12}" for n in rep["runs"])
        + f"{'files/fr':>10}{'KB/fr':>9}"
    )
    for s, row in ps.items():
        st = rep["store"].get(s if s in rep["store"] else "total", {"files_per_frame": 0.0, "bytes_per_frame": 0.0})
        print(
            f"{s:<20}{row['compute_ms']:>11.2f}"
            + "".join(
                f"{row[f'workers_{n}']['wall_ms']:>14.2f}{row[f'workers_{n}']['overhead_ratio']:>12.1f}"
                for n in rep["runs"]
            )
            + f"{st['files_per_frame']:>10.2f}{st['bytes_per_frame'] / 1000:>9.2f}"
        )
    both = ps["ingest+triangulate"]
    if "overhead_fraction_of_compute_1w" in both:
        print(
            f"engine overhead on 1 worker: {100 * both['overhead_fraction_of_compute_1w']:.1f} % of the compute "
            f"timed alone, {100 * both['overhead_fraction_of_in_run_compute_1w']:.1f} % of the stage functions' "
            f"time inside the run ({both['in_run_compute_ms_1w']:.2f} ms/frame)"
        )
    for n, r in rep["runs"].items():
        print(
            f"{n} worker(s): {r['wall_s']:.1f} s wall, failed tasks {r['failed_tasks']}, worker peak RSS "
            f"{r['worker_memory']['peak_rss_mb']} MB, this process {r['benchmark_process_peak_rss_mb']:.0f} MB"
        )
    print(
        f"\n{'graph build':<34}{'tasks':>9}{'plan s':>8}{'create s':>9}{'graph s':>9}{'total s':>9}{'ms/task':>8}{'+RSS MB':>9}{'+peak MB':>9}"
    )
    for b in rep["graph_build"]:
        tag = " (extrapolated)" if b.get("extrapolated") else ""
        print(
            f"{b['label'][:34]:<34}{b['tasks']:>9}{b['plan_s']:>8.2f}{b['ensure_instances_s']:>9.2f}"
            f"{b['build_graph_s']:>9.2f}{b['total_s']:>9.2f}{b['ms_per_task']:>8.2f}{b['rss_growth_mb']:>9.0f}"
            f"{b['peak_growth_mb']:>9.0f}{tag}"
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument(
        "--baseline-frames",
        type=int,
        default=2000,
        help="frames of the same-run baseline with one task per frame (2 workers); 0: none",
    )
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="LocalCluster sizes (none: no runs)")
    ap.add_argument(
        "--build-frames",
        type=int,
        nargs="*",
        default=[1000, 10000, 100000],
        help="frame counts for the build-only graph timing over all stages",
    )
    ap.add_argument("--build-budget", type=float, default=90.0, help="seconds one build-only size may take")
    ap.add_argument("--keep", type=Path, default=None, help="write the sequence and work dirs here and keep them")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)

    from totalcapture.pipeline.sim.stick_sample import write_sample

    load_start = os.getloadavg()
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        t = time.perf_counter()
        seq = write_sample(tmp / "seq", n_frames=args.frames, n_views=args.views)
        gen_s = time.perf_counter() - t
        rss = {"after_generation": self_peak_mb()}
        compute = _compute_times(seq)
        rss["after_compute"] = self_peak_mb()
        builds = [
            {
                "label": f"sequence, {args.frames} frames, to triangulate",
                **_build_in_child(seq, tmp / "build", None, "triangulate"),
            }
        ]
        runs, store = {}, {}
        for n in args.workers:
            runs[str(n)] = _run(seq, tmp / f"work_w{n}", n)
            store = _store_usage(tmp / f"work_w{n}", RUN_STAGES, args.frames)
        # timed again after the runs: this machine's speed drifts over minutes, so the ratios use the mean of both
        compute_timings = [compute, _compute_times(seq)]
        compute = {s: sum(c[s] for c in compute_timings) / 2 for s in RUN_STAGES}
        if args.workers:
            n = max(args.workers)
            builds.append(
                {
                    "label": f"replan, {args.frames} frames done, to triangulate",
                    **_build_in_child(seq, tmp / f"work_w{n}", None, "triangulate", fresh=False),
                }
            )
        baseline = None
        if args.baseline_frames:
            bseq = write_sample(tmp / "seq_base", n_frames=args.baseline_frames, n_views=args.views)
            bcompute = _compute_times(bseq)
            b = {str(n): _run(bseq, tmp / "work_base", n, block=1) for n in (2,)}
            bstore = _store_usage(tmp / "work_base", RUN_STAGES, args.baseline_frames)
            b_blocks = {"2": _run(bseq, tmp / "work_base_blocks", 2)}
            baseline = {
                "frames": args.baseline_frames,
                "compute_s": bcompute,
                "per_frame_tasks": {
                    "per_stage": _per_stage(b, bcompute, args.baseline_frames),
                    "runs": b,
                    "store": bstore,
                },
                "blocks": {
                    "per_stage": _per_stage(b_blocks, bcompute, args.baseline_frames),
                    "runs": b_blocks,
                    "store": _store_usage(tmp / "work_base_blocks", RUN_STAGES, args.baseline_frames),
                },
            }
            pf = baseline["per_frame_tasks"]["per_stage"]["ingest+triangulate"]["workers_2"]["wall_ms"]
            bl = baseline["blocks"]["per_stage"]["ingest+triangulate"]["workers_2"]["wall_ms"]
            baseline["speedup_blocks_over_per_frame_2w"] = pf / bl
        rss["after_runs"] = self_peak_mb()
        measured = None
        for n in args.build_frames:
            label = f"build only, {n} frames, all stages"
            if measured is not None and measured["total_s"] * n / measured["frames"] > args.build_budget:
                scale = n / measured["frames"]
                builds.append(
                    {
                        "label": label,
                        "extrapolated": f"linear from {measured['frames']} frames",
                        "frames": n,
                        "stages": measured["stages"],
                        "tasks": round(measured["tasks"] * scale),
                        "ms_per_task": measured["ms_per_task"],
                        **{
                            k: measured[k] * scale
                            for k in (
                                "plan_s",
                                "ensure_instances_s",
                                "build_graph_s",
                                "total_s",
                                "rss_growth_mb",
                                "peak_growth_mb",
                            )
                        },
                    }
                )
                continue
            measured = {"label": label, **_build_in_child(seq, tmp / "build", n, None)}
            builds.append(measured)
        rss["at_end"] = self_peak_mb()
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)

    rep = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average_1_5_15_min": {"start": load_start, "end": os.getloadavg()},
        },
        "frames": args.frames,
        "views": args.views,
        "generation_s": gen_s,
        "compute_s": compute,
        "compute_s_before_and_after_runs": compute_timings,
        "per_stage": _per_stage(runs, compute, args.frames),
        "runs": runs,
        "store": store,
        "graph_build": builds,
        "baseline": baseline,
        "memory": {"benchmark_process_peak_rss_mb": rss},
        "targets": TARGETS,
    }
    _print(rep)
    if baseline:
        print(
            f"same-run baseline, {baseline['frames']} frames, 2 workers: per-frame tasks "
            f"{baseline['per_frame_tasks']['runs']['2']['wall_s']:.1f} s, blocks "
            f"{baseline['blocks']['runs']['2']['wall_s']:.1f} s: {baseline['speedup_blocks_over_per_frame_2w']:.2f}x"
        )
    write_result(rep, args.out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
