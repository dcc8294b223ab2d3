"""Where the pipeline's time goes (issue 26, part 1): every stage up to `flow_3` on one core, profiled by function.

Run: `.venv/bin/python benchmarks/bench_pipeline_profile.py [--frames-second 20 --seed-second 1]` (one BLAS thread:
`benchmarks/_prologue.py`). Writes `benchmarks/results/pipeline_profile.json`; `benchmarks/profile_table.py
--write` renders the profile table of docs/speed.md from it. Takes tens of minutes on a loaded 2-core machine.

Sequences: the demo's built-in sample (`pipeline.demo.DEMO_SIMULATION`: 60 frames, 16 fitting + 5 evaluation views,
960x540, seed 0) and a second one simulated with another seed (`--seed-second`, `--frames-second` frames, otherwise
the same), each simulated once into `--cache` (`pipeline.demo.ensure_sample`; reused while current).

Each sequence runs twice through `run_pipeline(..., scheduler="synchronous", until="flow_3")` with the CLI's
default config (`load_config(None)`) fitting the Frankenstein (issue 26's model), each run in a fresh process (cold model caches, as a `totalcapture run`) into
a fresh work folder, on the code of one commit (`--code`, default HEAD: a `git archive` of it under `--cache`,
first on the runs' PYTHONPATH, so edits in the checkout while the benchmark runs change nothing; ``code`` in the
JSON; `--code worktree` runs the checkout as it is):

- **plain**: nothing added. Its per-frame records (`RunResult.summary.records`: ``seconds`` = the frame's share of
  its task, reading inputs to writing; ``compute`` = inside the stage function) give ``task_s_per_frame`` and
  ``compute_s_per_frame`` per stage, per frame of the sequence (a reduction's one task divided by the frames too);
  the run's wall time less the summed task seconds is the engine's time outside tasks (planning, graph build,
  dask's scheduling, summaries).
- **sampled**: the same run with a sampling profiler: a thread reads the main thread's Python stack every
  `--interval-ms` (`sys._current_frames`) and charges the wall time since its previous sample to it. A sample
  taken while a C function runs (BLAS, cv2, open3d, a KD-tree query) lands on the Python function that called it,
  so C time counts where it was called from (cProfile would see neither Cython nor most pybind11 calls, and its
  per-call cost would inflate Python-heavy code). The run is otherwise unchanged: `graph.run_task` is wrapped to
  name the stage whose task runs, and `levenberg_marquardt` (as `tasks.capture.fitting` and
  `tasks.capture.identity` call it) to count solves, iterations, and evaluations of the residual function with
  and without the Jacobian (their seconds measured around each call) and to tell the sampler which is running.
  ``sampling_overhead`` = sampled run wall / plain run wall.

Each sample goes to one category (`classify`: the first rule that matches anywhere in the stack, in this order):

- imports (a module's first use, function-level imports; once per process) and model set-up
  (`stages.fit.fit_model`, `stages.temporal.flow_vertices`: loading the body model and its fitting structures,
  cached per process; planning calls them too, for the stages' array sizes);
- engine, outside the tasks: planning and graph build (`graph.plan`, `ensure_instances`,
  `runner._graph_with_verified_inputs`), after the run (`runner.stage_metrics`, run log, records), dask and other;
- derived inputs, wherever read (`graph.derive_frame`): point clouds re-read and prepared from their files
  (`stages.sources.derive_cloud`), vertices re-posed from stored parameters (`stages.fit.derive_vertices`), and
  the reads and file-stamp checks around them;
- engine, inside a task but outside the stage function: store reads (`graph._BlockInputs.read`), store writes
  (`graph._BlockTask._flush`), bookkeeping (stamps, checks);
- inside the stage function: the solver (`tasks.capture.solver.levenberg_marquardt`): evaluations with the
  Jacobian, residual-only evaluations, and the rest of the solver (damped Cholesky solves, step control);
  correspondence search (`fitting.icp_correspondences`, `cloud_share.person_shares`: KD-tree build and query);
  fit set-up outside the solver (`fitting.fit_frame`, `identity.fit_sequence_identity`: start, robust weights,
  vertex normals, the final model evaluation); flow visibility (`flow.visible_vertices`, `stages.temporal._visible`:
  open3d ray casting); optical flow (`flow.dense_flow`: cv2 DIS); image reading and decoding
  (`stages.temporal.read_grey_images`, `FrameImages`, `_grey_image`: cv2.imread or video, and the image cache);
  triangulation of the tracked flow vertices (`triangulation` inside `flow.propagate_mesh`); the rest of the
  propagation (projection, crops, bilinear sampling); keypoint
  triangulation (`tasks.capture.triangulation`); association and tracking; uncertainty; OpenPose JSON reading
  (`io.panoptic.read_frame_detections`); point-cloud files read (`io.panoptic.read_pointcloud`) and prepared
  (`pointcloud.prepare_cloud`: voxels, normals); other.

Per category also the innermost `totalcapture` function of its samples (``detail``), and per stage the Python
functions the samples landed in (``self_top``). ``iterations``: LM iterations stored by each fit stage
(`iterations`, summed over the IRLS rounds and persons) per frame.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import tarfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result
from totalcapture.pipeline.demo import DEMO_SIMULATION, ensure_sample

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "pipeline_profile.json"
CACHE = ROOT / ".cache" / "bench_pipeline_profile"
UNTIL = "flow_3"
OUTSIDE = "(outside tasks)"
"""The stage name of the samples taken while no task runs."""

# ------------------------------------------------------------------------------------------------ categories
ENGINE_PLANNING = "engine: planning and graph build"
ENGINE_AFTER = "engine: after the run (summaries, log)"
ENGINE_SCHEDULER = "engine: dask scheduler and other"
ENGINE_READS = "engine: store reads"
ENGINE_WRITES = "engine: store writes"
ENGINE_TASK = "engine: task bookkeeping (stamps, checks)"
DERIVED_CLOUDS = "derived inputs: point clouds re-read"
DERIVED_VERTICES = "derived inputs: vertices re-posed"
DERIVED_OTHER = "derived inputs: reads, file-stamp checks"
IMPORTS = "imports (a module's first use)"
MODEL_SETUP = "model set-up (once per process)"
SOLVER_JAC = "solver: evaluations with Jacobian"
SOLVER_RES = "solver: residual-only evaluations"
SOLVER_REST = "solver: Cholesky solves, step control"
CORRESPONDENCES = "correspondence search (KD-tree)"
FIT_OTHER = "fit: start, robust weights, final evaluation"
VISIBILITY = "flow: visibility (ray casting)"
OPTICAL_FLOW = "flow: optical flow (cv2 DIS)"
IMAGES = "images: reading and decoding"
FLOW_TRIANGULATION = "flow: triangulating tracked vertices"
FLOW_OTHER = "flow: projection, crops, sampling"
TRIANGULATION = "keypoint triangulation"
DETECTIONS = "detections: reading OpenPose JSON"
ASSOCIATION = "association and tracking"
CLOUD_READ = "point clouds: reading files"
CLOUD_PREPARE = "point clouds: voxels, normals"
UNCERTAINTY = "uncertainty propagation"
STAGE_OTHER = "stage: other"

ENGINE_CATEGORIES = (ENGINE_PLANNING, ENGINE_AFTER, ENGINE_SCHEDULER, ENGINE_READS, ENGINE_WRITES, ENGINE_TASK)

OWN_FOLDERS = ("tasks/", "pipeline/", "schemas/")
"""The package's folders (its frames are named by path inside the package)."""
SOLVER = ("tasks/capture/solver.py", "levenberg_marquardt")
DERIVE = ("pipeline/engine/graph.py", "derive_frame")
IN_TASK_ENGINE = (
    (("pipeline/engine/graph.py", "_BlockTask._flush"), ENGINE_WRITES),
    (("pipeline/engine/graph.py", "_BlockInputs.read"), ENGINE_READS),
)
OUTSIDE_RULES = (
    (
        {
            ("pipeline/engine/graph.py", "plan"),
            ("pipeline/engine/graph.py", "ensure_instances"),
            ("pipeline/engine/runner.py", "_graph_with_verified_inputs"),
            ("pipeline/engine/runner.py", "load_sequences"),
            ("pipeline/engine/graph.py", "build_graph"),
        },
        ENGINE_PLANNING,
    ),
    (
        {
            ("pipeline/engine/runner.py", "stage_metrics"),
            ("pipeline/engine/runner.py", "_write_run_log"),
            ("pipeline/engine/runner.py", "_task_records"),
            ("pipeline/engine/store.py", "Instance.set_attrs"),
        },
        ENGINE_AFTER,
    ),
)
MODEL_FUNCS = {("pipeline/stages/fit.py", "fit_model"), ("pipeline/stages/temporal.py", "flow_vertices")}
STAGE_RULES = (
    (
        {("tasks/capture/fitting.py", "icp_correspondences"), ("tasks/capture/cloud_share.py", "person_shares")},
        CORRESPONDENCES,
    ),
    ({("tasks/capture/fitting.py", "fit_frame"), ("tasks/capture/identity.py", "fit_sequence_identity")}, FIT_OTHER),
    ({("tasks/capture/flow.py", "visible_vertices"), ("pipeline/stages/temporal.py", "_visible")}, VISIBILITY),
    ({("tasks/capture/flow.py", "dense_flow")}, OPTICAL_FLOW),
    (
        {
            ("pipeline/stages/temporal.py", "read_grey_images"),
            ("pipeline/stages/temporal.py", "FrameImages.__init__"),
            ("pipeline/stages/temporal.py", "FrameImages.image"),
            ("pipeline/stages/temporal.py", "_grey_image"),
        },
        IMAGES,
    ),
)
FILE_RULES = (
    ("tasks/capture/triangulation.py", TRIANGULATION),
    ("tasks/capture/association.py", ASSOCIATION),
    ("tasks/capture/tracking.py", ASSOCIATION),
    ("tasks/capture/uncertainty.py", UNCERTAINTY),
)
FUNCTION_RULES = (
    (
        {
            ("pipeline/io/panoptic.py", "read_frame_detections"),
            ("pipeline/io/panoptic.py", "read_frame_people"),
            ("pipeline/io/panoptic.py", "_parse_openpose"),
        },
        DETECTIONS,
    ),
    ({("pipeline/io/panoptic.py", "read_pointcloud"), ("pipeline/io/meshes.py", "read_point_cloud")}, CLOUD_READ),
    ({("tasks/capture/pointcloud.py", "prepare_cloud")}, CLOUD_PREPARE),
)


def classify(
    stack: list[tuple[str, str]], stage: str | None, evaluating: str | None, stage_funcs: set[tuple[str, str]]
) -> str:
    """The category of one sample: `stack` (root -> leaf) of (file relative to the package, qualified name) for
    the package's frames (other frames as (library path, name)), the stage whose task runs (None: no task), which
    evaluation of the solver's residual function runs ("jacobian", "residual", None)."""
    frames = set(stack)
    if any(f.startswith("<frozen importlib") for f, _ in stack):
        return IMPORTS
    if frames & MODEL_FUNCS:
        return MODEL_SETUP
    if stage is None:
        for names, category in OUTSIDE_RULES:
            if frames & names:
                return category
        return ENGINE_SCHEDULER
    if DERIVE in frames:
        files = {f for f, _ in stack[stack.index(DERIVE) :]}
        if "pipeline/stages/sources.py" in files:
            return DERIVED_CLOUDS
        if "pipeline/stages/fit.py" in files or "tasks/models/lbs.py" in files:
            return DERIVED_VERTICES
        return DERIVED_OTHER
    if not frames & stage_funcs:
        for frame, category in IN_TASK_ENGINE:
            if frame in frames:
                return category
        return ENGINE_TASK
    if SOLVER in frames:
        return {"jacobian": SOLVER_JAC, "residual": SOLVER_RES}.get(evaluating, SOLVER_REST)
    for names, category in STAGE_RULES:
        if frames & names:
            return category
    files = {f for f, _ in stack}
    if ("tasks/capture/flow.py", "propagate_mesh") in frames:
        return FLOW_TRIANGULATION if "tasks/capture/triangulation.py" in files else FLOW_OTHER
    for file, category in FILE_RULES:
        if file in files:
            return category
    for names, category in FUNCTION_RULES:
        if frames & names:
            return category
    return STAGE_OTHER


# ------------------------------------------------------------------------------------------------ the sampler
class _State:
    """What the sampler reads besides the stack (set by the wrappers in the main thread)."""

    stage: str | None = None
    evaluating: str | None = None


class Probe:
    """The sampling profiler and the wrappers of one sampled run (`install`, run, `stop`, `result`)."""

    def __init__(self, interval_s: float):
        import totalcapture

        self.interval = interval_s
        self.package = str(Path(totalcapture.__file__).resolve().parent) + os.sep
        self.state = _State()
        self.target = threading.get_ident()
        self.weights: dict[tuple, float] = defaultdict(float)
        self.samples = 0
        self._classified: dict[tuple, tuple] = {}
        self._names: dict = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="profile-sampler", daemon=True)
        self.solver: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self._undo: list = []

    # -- wrappers
    def install(self) -> None:
        from totalcapture.pipeline.engine import graph as G
        from totalcapture.pipeline.stages import STAGES
        from totalcapture.tasks.capture import fitting, identity

        state, solver = self.state, self.solver
        run_task = G.run_task

        @functools.wraps(run_task)
        def named_run_task(spec, *args):
            state.stage = spec.stage
            try:
                return run_task(spec, *args)
            finally:
                state.stage = None

        def counted_solver(lm):
            @functools.wraps(lm)
            def solve(fn, x0, *args, **kwargs):
                figures = solver[state.stage or OUTSIDE]

                def evaluate(x, want_jac):
                    kind = "jacobian" if want_jac else "residual"
                    before, state.evaluating = state.evaluating, kind
                    t0 = time.perf_counter()
                    try:
                        return fn(x, want_jac)
                    finally:
                        state.evaluating = before
                        figures[f"{kind}_evaluations"] += 1
                        figures[f"{kind}_seconds"] += time.perf_counter() - t0

                t0 = time.perf_counter()
                res = lm(evaluate, x0, *args, **kwargs)
                figures["solves"] += 1
                figures["iterations"] += res.iterations
                figures["seconds"] += time.perf_counter() - t0
                return res

            return solve

        self._stage_funcs = set()
        for s in STAGES:
            func = getattr(s.func, "func", s.func)
            self._stage_funcs.add(self._name(func.__code__))
        self._patch(G, "run_task", named_run_task)
        for module in (fitting, identity):
            self._patch(module, "levenberg_marquardt", counted_solver(module.levenberg_marquardt))
        self._thread.start()

    def _patch(self, module, name: str, value) -> None:
        self._undo.append((module, name, getattr(module, name)))
        setattr(module, name, value)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        for module, name, value in reversed(self._undo):
            setattr(module, name, value)

    # -- sampling
    def _name(self, code) -> tuple[str, str]:
        hit = self._names.get(code)
        if hit is None:
            file = code.co_filename
            if file.startswith(self.package):
                file = file[len(self.package) :]
            elif "site-packages" in file:
                file = file.split("site-packages" + os.sep, 1)[1]
            else:
                file = os.path.basename(file)
            hit = self._names[code] = (file, code.co_qualname)
        return hit

    def _loop(self) -> None:
        frames_of = sys._current_frames
        last = time.perf_counter()
        while not self._stop.wait(self.interval):
            frame = frames_of().get(self.target)
            now = time.perf_counter()
            weight, last = now - last, now
            if frame is None:
                continue
            codes = []
            while frame is not None:
                codes.append(frame.f_code)
                frame = frame.f_back
            key = (self.state.stage, self.state.evaluating, tuple(codes))
            hit = self._classified.get(key)
            if hit is None:
                hit = self._classified[key] = self._classify(key)
            self.weights[hit] += weight
            self.samples += 1

    def _classify(self, key: tuple) -> tuple[str, str, str, str]:
        stage, evaluating, codes = key
        stack = [self._name(c) for c in reversed(codes)]
        category = classify(stack, stage, evaluating, self._stage_funcs)
        own = [f"{f}:{q}" for f, q in stack if f.startswith(OWN_FOLDERS)]
        leaf = f"{stack[-1][0]}:{stack[-1][1]}" if stack else "-"
        detail = own[-1] if own else leaf
        return stage or OUTSIDE, category, detail, leaf

    def result(self) -> dict:
        categories: dict = defaultdict(lambda: defaultdict(lambda: {"seconds": 0.0, "detail": defaultdict(float)}))
        leaves: dict = defaultdict(lambda: defaultdict(float))
        for (stage, category, detail, leaf), w in self.weights.items():
            c = categories[stage][category]
            c["seconds"] += w
            c["detail"][detail] += w
            leaves[stage][leaf] += w
        out = {}
        for stage, cats in categories.items():
            out[stage] = {
                "seconds": sum(c["seconds"] for c in cats.values()),
                "categories": {
                    name: {
                        "seconds": c["seconds"],
                        "detail": dict(sorted(c["detail"].items(), key=lambda kv: -kv[1])[:6]),
                    }
                    for name, c in sorted(cats.items(), key=lambda kv: -kv[1]["seconds"])
                },
                "self_top": dict(sorted(leaves[stage].items(), key=lambda kv: -kv[1])[:12]),
            }
        return {
            "samples": self.samples,
            "interval_ms": self.interval * 1000,
            "stages": out,
            "solver": {s: dict(v) for s, v in self.solver.items()},
        }


# ------------------------------------------------------------------------------------------------ one run
def one_run(seq: Path, work: Path, sampled: bool, interval_s: float) -> dict:
    """Run the pipeline on `seq` up to `UNTIL` into the fresh folder `work`, synchronously; records per stage."""
    from totalcapture.pipeline.commands.common import load_config
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine.runner import run_pipeline
    from totalcapture.pipeline.engine.store import DONE

    shutil.rmtree(work, ignore_errors=True)
    config = load_config(None).with_model("frankenstein")  # issue 26's model (bench_speedup's baseline fits it)
    probe = Probe(interval_s) if sampled else None
    load_start = list(os.getloadavg())
    if probe is not None:
        probe.install()
    t0 = time.perf_counter()
    try:
        result = run_pipeline(seq, str(work), config, "synchronous", None, until=UNTIL, progress=False)
    finally:
        wall = time.perf_counter() - t0
        if probe is not None:
            probe.stop()
    stages: dict[str, dict] = {}
    for name in result.plan.stage_names:
        recs = [r for r in result.summary.records if r.stage == name]
        stages[name] = {
            "tasks_seconds": sum(r.seconds for r in recs),
            "compute_seconds": sum(r.compute for r in recs),
            "done": sum(r.status == DONE for r in recs),
            "failed": sum(r.status == G.FAILED for r in recs),
            "skipped": sum(r.status == G.SKIPPED for r in recs),
            "kind": next(pi.stage.kind for pi in result.plan.instances if pi.name == name),
        }
    for (name, _), inst in result.instances.items():
        if name in stages and "iterations" in inst.array_names():
            done = inst.status() == DONE
            it = inst.read_all("iterations")[done].astype(np.int64)
            if it.size:
                stages[name]["iterations_per_frame"] = float(it.reshape(len(it), -1).sum(axis=1).mean())
    out = {
        "wall_seconds": wall,
        "run_seconds": result.summary.seconds,
        "ok": result.ok,
        "stages": stages,
        "load_average_1_5_15_min": {"start": load_start, "end": list(os.getloadavg())},
    }
    if probe is not None:
        out["profile"] = probe.result()
    return out


def _child(args) -> int:
    import totalcapture

    print(f"  totalcapture from {Path(totalcapture.__file__).parent}", flush=True)
    res = one_run(Path(args.child_seq), Path(args.child_work), args.child_sampled, args.interval_ms / 1000)
    Path(args.child_out).write_text(json.dumps(res, indent=1, default=float))
    return 0


def snapshot(commit: str, cache: Path) -> tuple[Path, str]:
    """A folder holding `totalcapture/` as `commit` of this repository has it (`git archive`, compiled), made once
    per commit under `cache`: the runs import that code, not this checkout's working tree (which others may be
    editing while the benchmark runs). Returns (the folder to put on PYTHONPATH, the full commit)."""
    git = ["git", "-C", str(ROOT)]
    sha = subprocess.run([*git, "rev-parse", commit], capture_output=True, text=True, check=True).stdout.strip()
    dest = cache / "code" / sha[:12]
    package = dest / "totalcapture"
    if not (package / "__init__.py").exists():
        partial = dest / "partial"
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        archive = subprocess.run([*git, "archive", sha], capture_output=True, check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(partial, filter="data")
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(partial)], check=True)
        partial.rename(package)
    return dest, sha


def run_in_process(seq: Path, work: Path, sampled: bool, interval_ms: float, code: Path | None) -> dict:
    """`one_run` in a fresh Python process (cold caches, as a `totalcapture run`), importing `totalcapture` from
    `code` (a `snapshot`; None: this checkout)."""
    out = work.with_suffix(".json")
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child-seq",
        str(seq),
        "--child-work",
        str(work),
        "--child-out",
        str(out),
        "--interval-ms",
        str(interval_ms),
    ] + (["--child-sampled"] if sampled else [])
    env = dict(os.environ)
    if code is not None:  # ahead of the editable install's finder, which comes after sys.path
        env["PYTHONPATH"] = os.pathsep.join([str(code), *filter(None, [env.get("PYTHONPATH")])])
    print(f"{'sampled' if sampled else 'plain'} run of {seq} ...", flush=True)
    subprocess.run(cmd, check=True, env=env)
    res = json.loads(out.read_text())
    print(f"  wall {res['wall_seconds']:.1f} s, ok {res['ok']}", flush=True)
    return res


# ------------------------------------------------------------------------------------------------ summary
def per_frame(run: dict, frames: int) -> dict:
    """Per stage: task and compute seconds per frame of the sequence, and the engine's share of the task time."""
    out = {}
    for name, s in run["stages"].items():
        out[name] = {
            "task_s_per_frame": s["tasks_seconds"] / frames,
            "compute_s_per_frame": s["compute_seconds"] / frames,
            "engine_fraction_of_task": 1 - s["compute_seconds"] / s["tasks_seconds"] if s["tasks_seconds"] else 0.0,
        }
        if "iterations_per_frame" in s:
            out[name]["lm_iterations_per_frame"] = s["iterations_per_frame"]
    tasks = sum(s["tasks_seconds"] for s in run["stages"].values())
    out[OUTSIDE] = {"task_s_per_frame": (run["wall_seconds"] - tasks) / frames}
    return out


def summarize_profile(sampled: dict, frames: int) -> dict:
    """Categories over the whole run and per stage (seconds per frame, share), the solver's counts per frame."""
    prof = sampled["profile"]
    total = sum(s["seconds"] for s in prof["stages"].values())
    whole: dict[str, float] = defaultdict(float)
    for s in prof["stages"].values():
        for name, c in s["categories"].items():
            whole[name] += c["seconds"]
    stages = {}
    for stage, s in prof["stages"].items():
        stages[stage] = {
            "sampled_s_per_frame": s["seconds"] / frames,
            "categories": {
                name: {
                    "s_per_frame": c["seconds"] / frames,
                    "share": c["seconds"] / s["seconds"],
                    "detail": {k: v / frames for k, v in c["detail"].items()},
                }
                for name, c in s["categories"].items()
            },
            "self_top_s_per_frame": {k: v / frames for k, v in s["self_top"].items()},
        }
    solver = {}
    for stage, f in prof["solver"].items():
        evals = f.get("jacobian_seconds", 0.0) + f.get("residual_seconds", 0.0)
        solver[stage] = {
            "solves_per_frame": f.get("solves", 0) / frames,
            "iterations_per_frame": f.get("iterations", 0) / frames,
            "jacobian_evaluations_per_frame": f.get("jacobian_evaluations", 0) / frames,
            "residual_evaluations_per_frame": f.get("residual_evaluations", 0) / frames,
            "solver_s_per_frame": f.get("seconds", 0.0) / frames,
            "jacobian_evaluation_s_per_frame": f.get("jacobian_seconds", 0.0) / frames,
            "residual_evaluation_s_per_frame": f.get("residual_seconds", 0.0) / frames,
            "evaluations_fraction_of_solver": evals / f["seconds"] if f.get("seconds") else 0.0,
        }
    engine = sum(v for k, v in whole.items() if k in ENGINE_CATEGORIES)
    return {
        "samples": prof["samples"],
        "interval_ms": prof["interval_ms"],
        "sampled_s_per_frame": total / frames,
        "engine_share": engine / total if total else 0.0,
        "categories": {
            k: {"s_per_frame": v / frames, "share": v / total} for k, v in sorted(whole.items(), key=lambda kv: -kv[1])
        },
        "stages": stages,
        "solver": solver,
    }


def profile_sequence(
    label: str, seq: Path, sim: dict, work_root: Path, interval_ms: float, plain: bool, code: Path | None
) -> dict:
    from totalcapture.pipeline.io.panoptic import discover_sequence

    man = discover_sequence(seq)
    frames = len(man.frames)
    entry = {
        "label": label,
        "sequence": str(seq.relative_to(ROOT) if seq.is_relative_to(ROOT) else seq),
        "simulation": sim,
        "frames": frames,
        "fitting_views": len(man.rig.fit_cameras),
    }
    if plain:
        run = run_in_process(seq, work_root / f"{label}_plain", False, interval_ms, code)
        entry["plain"] = {
            "wall_seconds": run["wall_seconds"],
            "ok": run["ok"],
            "stages": run["stages"],
            "per_frame": per_frame(run, frames),
            "load": run["load_average_1_5_15_min"],
        }
    run = run_in_process(seq, work_root / f"{label}_sampled", True, interval_ms, code)
    entry["sampled"] = {
        "wall_seconds": run["wall_seconds"],
        "ok": run["ok"],
        "stages": run["stages"],
        "per_frame": per_frame(run, frames),
        "load": run["load_average_1_5_15_min"],
        "profile": summarize_profile(run, frames),
    }
    if plain:
        entry["sampling_overhead"] = run["wall_seconds"] / entry["plain"]["wall_seconds"]
    return entry


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=str(CACHE), help="where the sequences are simulated (kept) and the runs work")
    ap.add_argument("--frames-demo", type=int, default=DEMO_SIMULATION["frames"], help="fewer: a quick check only")
    ap.add_argument("--frames-second", type=int, default=20, help="frames of the second sequence")
    ap.add_argument("--seed-second", type=int, default=1)
    ap.add_argument("--interval-ms", type=float, default=2.0, help="sampling interval")
    ap.add_argument("--sim-workers", type=int, default=2, help="workers that simulate the sequences (not profiled)")
    ap.add_argument("--no-plain", action="store_true", help="skip the unprofiled runs (timings then sampled only)")
    ap.add_argument("--code", default="HEAD", help="the commit whose code runs (a snapshot; 'worktree': this checkout)")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--child-seq", help=argparse.SUPPRESS)
    ap.add_argument("--child-work", help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    ap.add_argument("--child-sampled", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_seq:
        return _child(args)

    import cv2
    import open3d
    import scipy

    cache = Path(args.cache).resolve()
    load_start = list(os.getloadavg())
    t0 = time.perf_counter()
    demo = {**DEMO_SIMULATION, "frames": args.frames_demo}
    second = {**DEMO_SIMULATION, "frames": args.frames_second, "seed": args.seed_second}
    demo_dir = cache / ("demo" if demo == DEMO_SIMULATION else f"demo_{args.frames_demo}")
    sequences = [
        ("demo", ensure_sample(demo_dir, "local", args.sim_workers, False, **demo), demo),
        (
            f"seed{args.seed_second}",
            ensure_sample(
                cache / f"seed{args.seed_second}_{args.frames_second}", "local", args.sim_workers, False, **second
            ),
            second,
        ),
    ]
    simulate_s = time.perf_counter() - t0
    work_root = cache / "work"
    work_root.mkdir(parents=True, exist_ok=True)
    code, commit = (None, None) if args.code == "worktree" else snapshot(args.code, cache)
    entries = [
        profile_sequence(label, seq, sim, work_root, args.interval_ms, not args.no_plain, code)
        for label, seq, sim in sequences
    ]
    result = {
        "benchmark": "pipeline_profile",
        "until": UNTIL,
        "scheduler": "synchronous",
        "blas_threads": int(os.environ["OPENBLAS_NUM_THREADS"]),
        "code": {"commit": commit, "source": "working tree" if commit is None else "git archive of the commit"},
        "simulate_seconds_if_not_cached": simulate_s,
        "sequences": entries,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cores": os.cpu_count(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "opencv": cv2.__version__,
            "open3d": open3d.__version__,
            "load_average_1_5_15_min": {"start": load_start, "end": list(os.getloadavg())},
        },
    }
    write_result(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
