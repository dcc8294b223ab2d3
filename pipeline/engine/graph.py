"""Stage declarations turned into a dask graph; the "run only what is missing" rule lives here, once.

A `Stage` is data: name, kind (per-frame or reduction), the task function, its named inputs bound to upstream
artifacts (`"stage.artifact"`, optionally read over a stencil of frame offsets) or to run context values
(`"context.<name>"`), its outputs, its config section and code version. `plan()` checks the wiring and resolves
cache keys; `execute()` schedules one dask task per unfinished frame (or one per reduction).
"""

from __future__ import annotations

import inspect
import json
import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel
from threadpoolctl import threadpool_limits
from totalcapture.pipeline.engine.errors import FrameError, StoreError
from totalcapture.pipeline.engine.store import DONE, FAILED, MISSING, ArraySpec, ArtifactStore, Instance, instance_key
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.data_manifest import DataManifest
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)
SKIPPED = 3  # status reported (never stored) for frames whose upstream failed


@dataclass(frozen=True)
class Input:
    """A task argument bound to an upstream artifact, read at frame offsets (a stencil) or over all frames."""

    source: str
    """'stage.artifact' or 'context.<name>'."""
    offsets: tuple[int, ...] = (0,)
    """Frame offsets read for a per-frame stage: (0,) = the same frame; (-1, 0, 1) = a 3-frame stencil."""

    @property
    def stage(self) -> str:
        return self.source.split(".", 1)[0]

    @property
    def artifact(self) -> str:
        return self.source.split(".", 1)[1]


@dataclass(frozen=True)
class Stage:
    """One stage, declared once."""

    name: str
    func: Callable[..., dict[str, np.ndarray]]
    inputs: dict[str, Input]
    outputs: tuple[str, ...]
    config_section: str
    version: str
    dim_sizes: Callable[[RunContext, BaseModel], dict[str, int]]
    """(context, the stage's config) -> sizes of the dims its outputs use."""
    kind: Literal["frame", "reduction"] = "frame"
    summarize: Callable[[Instance, np.ndarray], dict[str, float]] | None = None
    """(instance, done-mask over frames) -> summary metrics, shown by `sweep` and `run`."""
    description: str = ""

    def upstream_stages(self) -> list[str]:
        return sorted({i.stage for i in self.inputs.values() if i.stage != "context"})


@dataclass(frozen=True)
class RunContext:
    """What every task may read besides artifacts: the sequence manifest and the store location."""

    manifest: SequenceManifest
    store_location: str

    def value(self, name: str, frame: int | None) -> Any:
        if name == "manifest":
            return self.manifest
        if name == "frame":
            return frame
        if name == "cameras":
            return self.manifest.rig.arrays(self.manifest.rig.fit_cameras)
        raise KeyError(f"unknown context input {name!r} (known: manifest, frame, cameras)")


@dataclass(frozen=True)
class PlannedStage:
    stage: Stage
    key: str
    config: BaseModel
    upstream: dict[str, str]
    arrays: tuple[ArraySpec, ...]


@dataclass
class Plan:
    stages: list[PlannedStage]
    context: RunContext
    frames: tuple[int, ...]
    """Frames (numbers) this run computes; instances cover every frame of the sequence."""

    def planned(self, name: str) -> PlannedStage:
        for p in self.stages:
            if p.stage.name == name:
                return p
        raise KeyError(name)


class WiringError(ValueError):
    """Stage declarations that do not fit together (names every offending piece)."""


# ------------------------------------------------------------------------------------------------ checking
def check_wiring(stages: list[Stage], manifest: DataManifest) -> list[Stage]:
    """Check inputs bind to signatures, artifacts are declared and have one producer, no cycles; return topo order."""
    problems: list[str] = []
    producers: dict[str, str] = {}
    by_name = {}
    for s in stages:
        if s.name in by_name:
            problems.append(f"stage {s.name!r} declared twice")
        by_name[s.name] = s
        for out in s.outputs:
            full = f"{s.name}.{out}"
            if full in producers:
                problems.append(f"artifact {full} has two producers")
            producers[full] = s.name
            if out not in manifest.artifacts.get(s.name, {}):
                problems.append(f"artifact {full} is not declared in data_manifest.yaml")
        for out in manifest.artifacts.get(s.name, {}):
            if out not in s.outputs:
                problems.append(f"data_manifest.yaml declares {s.name}.{out} but stage {s.name!r} does not write it")
        params = inspect.signature(s.func).parameters
        expected = set(s.inputs) | {"config"}
        missing = sorted(expected - set(params))
        extra = sorted(p for p, v in params.items() if p not in expected and v.default is inspect.Parameter.empty)
        if missing:
            problems.append(f"stage {s.name!r}: inputs {missing} are not parameters of {s.func.__qualname__}")
        if extra:
            problems.append(f"stage {s.name!r}: {s.func.__qualname__} needs {extra}, which no input provides")
    for s in stages:
        for arg, inp in s.inputs.items():
            if inp.stage == "context":
                continue
            if inp.source not in producers:
                problems.append(f"stage {s.name!r} input {arg!r} reads {inp.source}, which no stage produces")
            if s.kind == "reduction" and inp.offsets != (0,):
                problems.append(f"stage {s.name!r}: a reduction reads whole artifacts; offsets make no sense")
    if problems:
        raise WiringError("invalid stage wiring:\n  " + "\n  ".join(problems))
    order, state = [], {}

    def visit(name: str, chain: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise WiringError(f"stage dependency cycle: {' -> '.join(chain + [name])}")
        state[name] = 1
        for up in by_name[name].upstream_stages():
            visit(up, chain + [name])
        state[name] = 2
        order.append(by_name[name])

    for s in stages:
        visit(s.name, [])
    return order


# ------------------------------------------------------------------------------------------------ planning
def _canonical(config: BaseModel) -> str:
    return json.dumps(config.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))


def plan(
    stages: list[Stage],
    config: PipelineConfig,
    context: RunContext,
    data_manifest: DataManifest,
    until: str | None = None,
    frames: tuple[int, ...] | None = None,
) -> Plan:
    """Resolve the stages to run (up to and including `until`), their configs, cache keys and array specs."""
    order = check_wiring(stages, data_manifest)
    names = [s.name for s in order]
    if until is not None:
        if until not in names:
            raise WiringError(f"--until {until!r}: unknown stage; stages: {names}")
        needed, todo = set(), [until]
        by_name = {s.name: s for s in order}
        while todo:
            n = todo.pop()
            if n not in needed:
                needed.add(n)
                todo += by_name[n].upstream_stages()
        order = [s for s in order if s.name in needed]
    all_frames = context.manifest.frames
    if frames is None:
        frames = all_frames
    unknown = sorted(set(frames) - set(all_frames))
    if unknown:
        raise WiringError(f"frames {unknown[:10]} are not in the sequence (frames {all_frames[0]}..{all_frames[-1]})")
    keys: dict[str, str] = {}
    planned = []
    manifest_json = context.manifest.model_dump_json(exclude={"root", "modalities"})
    for s in order:
        cfg = getattr(config, s.config_section)
        upstream = {u: keys[u] for u in s.upstream_stages()}
        if not upstream:  # a source stage: its identity is the sequence it reads
            upstream = {"sequence": _hash(manifest_json)}
        key = instance_key(s.name, s.version, _canonical(cfg), upstream)
        keys[s.name] = key
        sizes = {"frame": len(all_frames), "person": 1, "xyz": 3, "uv": 2, "xyc": 3, "xyzc": 4}
        sizes.update(s.dim_sizes(context, cfg))
        specs = []
        for out in s.outputs:
            decl = data_manifest.array(s.name, out)
            try:
                shape = tuple(sizes[d] for d in decl.dims)
            except KeyError as exc:
                raise WiringError(f"stage {s.name!r} gives no size for dim {exc.args[0]!r} of {out}") from None
            if s.kind == "reduction":
                shape = (1,) + shape[1:]
            specs.append(ArraySpec(out, decl, shape))
        planned.append(PlannedStage(s, key, cfg, upstream, tuple(specs)))
    return Plan(planned, context, tuple(sorted(frames)))


def _hash(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()[:16]


def ensure_instances(p: Plan, store: ArtifactStore) -> dict[str, Instance]:
    out = {}
    for ps in p.stages:
        frames = p.context.manifest.frames if ps.stage.kind == "frame" else (-1,)
        attrs = {
            "stage": ps.stage.name,
            "version": ps.stage.version,
            "config": ps.config.model_dump(mode="json"),
            "upstream": ps.upstream,
            "sequence": p.context.manifest.root,
            "reduces_frames": list(p.context.manifest.frames) if ps.stage.kind == "reduction" else None,
        }
        out[ps.stage.name] = store.ensure_instance(ps.stage.name, ps.key, attrs, tuple(frames), list(ps.arrays))
    return out


# ------------------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class TaskSpec:
    """Everything a worker needs to run one frame of one stage (picklable)."""

    stage: Stage
    key: str
    upstream: dict[str, str]
    config_json: str
    config_cls: type
    context: RunContext
    frame: int | None
    """Frame number for a per-frame stage; None for a reduction."""


@dataclass
class TaskRecord:
    stage: str
    frame: int | None
    status: int
    seconds: float
    error: str = ""


def run_task(spec: TaskSpec, *_deps: Any) -> TaskRecord:
    """Read inputs, call the stage function, write outputs and mark the frame; never raises for bad data."""
    t0 = time.perf_counter()
    store = ArtifactStore.cached(spec.context.store_location)
    inst = store.instance(spec.stage.name, spec.key)
    index = 0 if spec.frame is None else inst.frame_index(spec.frame)
    where = f"{spec.stage.name}, frame {spec.frame}" if spec.frame is not None else spec.stage.name
    try:
        kwargs = _read_inputs(spec, store)
    except _UpstreamNotDone as exc:
        return TaskRecord(spec.stage.name, spec.frame, SKIPPED, time.perf_counter() - t0, str(exc))
    except StoreError as exc:  # a cached input that cannot be read: this frame fails, the run goes on
        message = f"{where}: reading inputs: {exc}"
        inst.mark_failed(index, message)
        return TaskRecord(spec.stage.name, spec.frame, FAILED, time.perf_counter() - t0, message)
    config = spec.config_cls.model_validate_json(spec.config_json)
    try:
        # one task per core: a multithreaded BLAS inside a task only oversubscribes the machine
        with threadpool_limits(limits=1):
            outputs = spec.stage.func(config=config, **kwargs)
        missing = sorted(set(spec.stage.outputs) - set(outputs))
        if missing:
            raise StoreError(f"stage {spec.stage.name!r} returned no {missing}")
        inst.write_frame(index, {k: outputs[k] for k in spec.stage.outputs})
    except Exception as exc:  # recorded per frame; the run goes on
        if isinstance(exc, (FrameError, StoreError, ValueError)):
            message = f"{where}: {exc}"
        else:
            message = f"{where}: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
        log.warning("%s", message.splitlines()[0])
        inst.mark_failed(index, message)
        return TaskRecord(spec.stage.name, spec.frame, FAILED, time.perf_counter() - t0, message)
    return TaskRecord(spec.stage.name, spec.frame, DONE, time.perf_counter() - t0)


class _UpstreamNotDone(Exception):
    pass


def _read_inputs(spec: TaskSpec, store: ArtifactStore) -> dict[str, Any]:
    frames = spec.context.manifest.frames
    kwargs: dict[str, Any] = {}
    for arg, inp in spec.stage.inputs.items():
        if inp.stage == "context":
            kwargs[arg] = spec.context.value(inp.artifact, spec.frame)
            continue
        up = store.instance(inp.stage, spec.upstream[inp.stage])
        if spec.frame is None:  # reduction: every frame, with its done mask
            st = up.status()
            kwargs[arg] = (up.read_all(inp.artifact), st == DONE)
            continue
        t = frames.index(spec.frame)
        values = []
        for off in inp.offsets:
            j = t + off
            if not 0 <= j < len(frames):
                values.append(None)  # outside the sequence: the stage decides what to do at the boundary
                continue
            if not up.frame_done(j):
                raise _UpstreamNotDone(f"skipped: upstream {inp.stage} has no result for frame {frames[j]}")
            values.append(up.read_frame(inp.artifact, j))
        kwargs[arg] = values[0] if inp.offsets == (0,) else values
    return kwargs


# ------------------------------------------------------------------------------------------------ graph
@dataclass
class RunSummary:
    records: list[TaskRecord] = field(default_factory=list)
    cached: dict[str, int] = field(default_factory=dict)
    keys: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, stage: str, status: int) -> int:
        return sum(1 for r in self.records if r.stage == stage and r.status == status)

    @property
    def failed(self) -> list[TaskRecord]:
        return [r for r in self.records if r.status in (FAILED, SKIPPED)]

    def to_json(self) -> dict:
        return {
            "seconds": round(self.seconds, 3),
            "keys": self.keys,
            "cached": self.cached,
            "computed": {s: self.count(s, DONE) for s in self.keys},
            "failed": [r.__dict__ for r in self.records if r.status == FAILED],
            "skipped": [r.__dict__ for r in self.records if r.status == SKIPPED],
            "task_seconds": {s: sum(r.seconds for r in self.records if r.stage == s) for s in self.keys},
        }


def build_graph(p: Plan, instances: dict[str, Instance]) -> tuple[dict, list[str], dict[str, int]]:
    """A dask task graph (dict form): one task per unfinished frame per stage, dependencies along the stencils.

    Returns (graph, output task keys, number of cached frames per stage).
    """
    graph: dict = {}
    outputs: list[str] = []
    cached: dict[str, int] = {}
    all_frames = p.context.manifest.frames
    scheduled: dict[tuple[str, int | None], str] = {}
    for ps in p.stages:
        inst = instances[ps.stage.name]
        status = inst.status()
        config_json = ps.config.model_dump_json()
        if ps.stage.kind == "reduction":
            todo: list[int | None] = [None] if status[0] != DONE or _any_upstream_scheduled(ps, scheduled) else []
            cached[ps.stage.name] = 0 if todo else 1
        else:
            todo = [f for f in p.frames if status[all_frames.index(f)] != DONE]
            cached[ps.stage.name] = len(p.frames) - len(todo)
        for f in todo:
            deps = []
            for inp in ps.stage.inputs.values():
                if inp.stage == "context":
                    continue
                if f is None:
                    deps += [k for (s, _), k in scheduled.items() if s == inp.stage]
                    continue
                t = all_frames.index(f)
                for off in inp.offsets:
                    if 0 <= t + off < len(all_frames):
                        k = scheduled.get((inp.stage, all_frames[t + off]))
                        if k is not None:
                            deps.append(k)
            task_key = f"{ps.stage.name}-{ps.key}-{'all' if f is None else f}"
            spec = TaskSpec(ps.stage, ps.key, ps.upstream, config_json, type(ps.config), p.context, f)
            graph[task_key] = (run_task, spec, *sorted(set(deps)))
            scheduled[(ps.stage.name, f)] = task_key
            outputs.append(task_key)
    return graph, outputs, cached


def _any_upstream_scheduled(ps: PlannedStage, scheduled: dict) -> bool:
    ups = set(ps.stage.upstream_stages())
    return any(s in ups for s, _ in scheduled)


def frames_status(inst: Instance) -> dict[str, int]:
    st = inst.status()
    return {"done": int((st == DONE).sum()), "failed": int((st == FAILED).sum()), "missing": int((st == MISSING).sum())}
