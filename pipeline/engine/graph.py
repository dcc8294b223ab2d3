"""Stage declarations turned into a dask graph; the "run only what is missing" rule lives here, once.

A `Stage` is data: name, kind, the task function, its named inputs bound to upstream artifacts (`"stage.artifact"`)
or to run context values (`"context.<name>"`), its outputs, its config section and code version. Kinds:

- `frame`: one task per frame. An input from another per-frame stage is read at frame offsets (`offsets=(-1, 0, 1)`
  is a t-1, t, t+1 stencil; frames outside the sequence arrive as None); an input from a reduction is *broadcast*
  (the same value for every frame).
- `reduction`: one task per sequence (`over="frames"`) or per dataset (`over="dataset"`), writing arrays with dims
  of its own (no frame axis). A per-frame input arrives as `FrameSeries` (values over all frames + done mask); in a
  dataset reduction, every input is a dict sequence name -> value.

A stage with `active` runs only where its config says so (e.g. `track`, with several people); otherwise it is left
out of the plan and inputs bound to it arrive as None, without entering their consumers' keys or stamps.

`plan()` checks the wiring and resolves cache keys per (stage, sequence) instance, then the frames each instance must
provide (the requested frames plus the halo its stencil readers need, clamped at the sequence ends; every frame for
a reduction's inputs) and which of them are out of date. A frame is up to date when it is done and its stored
*stamp* equals what it would be computed from now: the stamps of the upstream frames it reads, or the fingerprint
of the files a source stage reads. An edited input file therefore reruns exactly that frame and what depends on it.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel
from totalcapture.pipeline.engine.errors import FrameError, FrameSkipped, StoreError
from totalcapture.pipeline.engine.store import DONE, FAILED, MISSING, ArraySpec, ArtifactStore, Instance, instance_key
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.data_manifest import DataManifest
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)
SKIPPED = 3  # status reported (never stored) for frames whose upstream failed
EDGE = "edge"  # stamp of a stencil neighbour outside the sequence
CONTEXT_INPUTS = ("manifest", "frame", "cameras")


@dataclass(frozen=True)
class Input:
    """A task argument bound to an upstream artifact ('stage.artifact') or a context value ('context.<name>')."""

    source: str
    offsets: tuple[int, ...] = (0,)
    """Frame offsets read from a per-frame upstream: (0,) = the same frame; (-1, 0, 1) = a 3-frame stencil."""
    lazy: bool = False
    """For a reduction reading a per-frame artifact: `FrameSeries.values` is a `LazyFrames` that reads a frame when
    indexed (for large per-frame arrays of which the reduction uses a few frames, e.g. point clouds)."""
    optional: bool = False
    """An upstream frame (or reduction) that failed or was skipped arrives as None instead of skipping this task
    (for stages that fill gaps, e.g. the flow passes); frames outside the sequence are None either way."""

    @property
    def stage(self) -> str:
        return self.source.split(".", 1)[0]

    @property
    def artifact(self) -> str:
        return self.source.split(".", 1)[1]


class LazyFrames:
    """A per-frame artifact of one instance, read frame by frame: ``values[i]`` is frame index i (finished only)."""

    def __init__(self, inst: Instance, name: str):
        self.inst, self.name = inst, name

    def __len__(self) -> int:
        return len(self.inst.frames)

    def __getitem__(self, index) -> np.ndarray:
        return self.inst.read_frame(self.name, int(index))


class FrameSeries(NamedTuple):
    """A per-frame artifact as a reduction sees it."""

    values: np.ndarray | LazyFrames
    """(frame, ...) every frame of the sequence (unfinished frames hold the fill value), or `LazyFrames` for a
    `lazy` input."""
    done: np.ndarray
    """(frame,) bool, frames that finished."""
    frames: tuple[int, ...]
    """frame numbers."""


@dataclass(frozen=True)
class Stage:
    """One stage, declared once."""

    name: str
    func: Callable[..., dict[str, np.ndarray]]
    inputs: dict[str, Input]
    outputs: tuple[str, ...]
    config_section: str
    version: str
    dim_sizes: Callable[[Any, BaseModel], dict[str, int]]
    """(context, the stage's config) -> sizes of the dims its outputs use (context: `RunContext`, or
    `DatasetContext` for a dataset reduction)."""
    kind: Literal["frame", "reduction"] = "frame"
    over: Literal["frames", "dataset"] = "frames"
    """What a reduction reduces: the frames of one sequence, or every sequence of the dataset."""
    summarize: Callable[[Instance, np.ndarray], dict[str, float]] | None = None
    """(instance, done-mask over frames) -> summary metrics, shown by `sweep` and `run`."""
    files: Callable[[SequenceManifest, int, BaseModel], list[Path]] | None = None
    """(manifest, frame, config) -> the input files a frame reads; their fingerprint is part of the frame's stamp."""
    keypoints_artifact: str | None = None
    """The output holding 3D keypoints in the TOTAL_137 layout, if any (exported, evaluated)."""
    key_extra: Callable[[BaseModel], str] | None = None
    """(config) -> extra text for the cache key, evaluated when planning (e.g. a fingerprint of model files)."""
    description: str = ""
    active: Callable[[BaseModel], bool] | None = None
    """(the stage's config) -> whether the stage runs at all (e.g. tracking only with several people); an inactive
    stage is left out of the plan, and an input bound to it arrives as None (its consumers behave as without it:
    their cache keys and stamps do not mention it)."""

    def upstream_stages(self) -> list[str]:
        return sorted({i.stage for i in self.inputs.values() if i.stage != "context"})

    @property
    def per_dataset(self) -> bool:
        return self.kind == "reduction" and self.over == "dataset"


@dataclass(frozen=True)
class RunContext:
    """What every task of one sequence may read besides artifacts: the sequence manifest and the store location."""

    manifest: SequenceManifest
    store_location: str

    def value(self, name: str, frame: int | None) -> Any:
        if name == "manifest":
            return self.manifest
        if name == "frame":
            return frame
        if name == "cameras":
            return self.manifest.rig.arrays(self.manifest.rig.fit_cameras)
        raise KeyError(f"unknown context input {name!r} (known: {', '.join(CONTEXT_INPUTS)})")


@dataclass(frozen=True)
class DatasetContext:
    """The context of a dataset-wide reduction: every sequence of the run."""

    manifests: tuple[SequenceManifest, ...]
    store_location: str


@dataclass(frozen=True)
class PlannedInstance:
    """One stage instance: a stage applied to one sequence (or to the dataset, for a dataset reduction)."""

    stage: Stage
    sequence: str | None
    """Sequence name; None for a dataset reduction."""
    key: str
    config: BaseModel
    upstream: dict[str, Any]
    """Input stage -> its instance key (a dataset reduction: sequence -> key per input stage)."""
    arrays: tuple[ArraySpec, ...]
    context: RunContext | DatasetContext

    @property
    def name(self) -> str:
        return self.stage.name

    @property
    def frames(self) -> tuple[int, ...] | None:
        """All frame numbers of the instance's sequence; None for a reduction."""
        return None if self.stage.kind == "reduction" else self.context.manifest.frames


@dataclass
class Plan:
    instances: list[PlannedInstance]
    contexts: dict[str, RunContext]
    """Sequence name -> its context, in dataset order."""
    requested: dict[str, tuple[int, ...]]
    """Sequence name -> frame numbers this run was asked for (before halos)."""
    inactive: frozenset[str] = frozenset()
    """Stages left out because their `active` says so under this config (inputs bound to them arrive as None)."""

    def __post_init__(self):
        self._by_key = {(p.name, p.sequence): p for p in self.instances}

    @property
    def stage_names(self) -> list[str]:
        return list(dict.fromkeys(p.name for p in self.instances))

    def instances_of(self, name: str) -> list[PlannedInstance]:
        return [p for p in self.instances if p.name == name]

    def lookup(self, name: str, sequence: str | None) -> PlannedInstance:
        """The instance of `name` a consumer in `sequence` reads (a dataset reduction serves every sequence)."""
        found = self._by_key.get((name, sequence)) or self._by_key.get((name, None))
        if found is None:
            raise KeyError(f"{name} of {sequence}")
        return found


class WiringError(ValueError):
    """Stage declarations that do not fit together (names every offending piece)."""


# ------------------------------------------------------------------------------------------------ checking
def check_wiring(stages: list[Stage], manifest: DataManifest) -> list[Stage]:
    """Check inputs bind to signatures, artifacts are declared (with the right kind of dims) and have one producer,
    stencils read per-frame stages, no cycles; return the stages in dependency order."""
    problems: list[str] = []
    producers: dict[str, Stage] = {}
    by_name: dict[str, Stage] = {}
    for s in stages:
        if s.name in by_name:
            problems.append(f"stage {s.name!r} declared twice")
        by_name[s.name] = s
        declared = manifest.artifacts.get(s.name, {})
        for out in s.outputs:
            full = f"{s.name}.{out}"
            if full in producers:
                problems.append(f"artifact {full} has two producers")
            producers[full] = s
            if out not in declared:
                problems.append(f"artifact {full} is not declared in data_manifest.yaml")
                continue
            dims = declared[out].dims
            if s.kind == "frame" and dims[0] != "frame":
                problems.append(f"artifact {full}: a per-frame stage's arrays start with dim 'frame', got {dims}")
            if s.kind == "reduction" and "frame" in dims[:1]:
                problems.append(f"artifact {full}: a reduction's arrays have dims of their own, not 'frame' {dims}")
        for out in declared:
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
                if inp.artifact not in CONTEXT_INPUTS:
                    problems.append(f"stage {s.name!r} input {arg!r}: unknown context value {inp.artifact!r}")
                elif s.per_dataset:
                    problems.append(f"stage {s.name!r} input {arg!r}: a dataset reduction has no per-sequence context")
                continue
            up = producers.get(inp.source)
            if up is None:
                problems.append(f"stage {s.name!r} input {arg!r} reads {inp.source}, which no stage produces")
                continue
            if inp.offsets != (0,) and (s.kind != "frame" or up.kind != "frame"):
                problems.append(
                    f"stage {s.name!r} input {arg!r}: offsets {inp.offsets} need a per-frame stage reading a "
                    f"per-frame stage ({s.name} is a {s.kind}, {up.name} a {up.kind})"
                )
            if 0 not in inp.offsets and s.kind == "frame":
                problems.append(f"stage {s.name!r} input {arg!r}: a stencil must include offset 0, got {inp.offsets}")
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


def _hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sequence_fingerprint(manifest: SequenceManifest) -> str:
    """Identity of a sequence for cache keys (cameras, frames, units; not where it lies on disk)."""
    return _hash(manifest.model_dump_json(exclude={"root", "modalities"}))


def plan(
    stages: list[Stage],
    config: PipelineConfig,
    contexts: RunContext | list[RunContext],
    data_manifest: DataManifest,
    until: str | None = None,
    frames: tuple[int, ...] | dict[str, tuple[int, ...]] | None = None,
) -> Plan:
    """Resolve the stages to run (up to and including `until`), their configs, cache keys and array specs, for one
    sequence or every sequence of a dataset (`contexts` in dataset order). `frames`: the frame numbers asked for
    (for every sequence, or per sequence name); None = all."""
    contexts = [contexts] if isinstance(contexts, RunContext) else list(contexts)
    names_seen: dict[str, str] = {}
    for c in contexts:
        if c.manifest.name in names_seen:
            raise WiringError(
                f"two sequences are both named {c.manifest.name!r} ({names_seen[c.manifest.name]} and "
                f"{c.manifest.root}); sequence names must be unique within a dataset"
            )
        names_seen[c.manifest.name] = c.manifest.root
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
    inactive = frozenset(
        s.name for s in order if s.active is not None and not s.active(getattr(config, s.config_section))
    )
    order = [s for s in order if s.name not in inactive]
    requested: dict[str, tuple[int, ...]] = {}
    for c in contexts:
        all_frames = c.manifest.frames
        want = frames.get(c.manifest.name) if isinstance(frames, dict) else frames
        want = all_frames if want is None else tuple(sorted(want))
        unknown = sorted(set(want) - set(all_frames))
        if unknown:
            raise WiringError(
                f"{c.manifest.name}: frames {unknown[:10]} are not in the sequence "
                f"(frames {all_frames[0]}..{all_frames[-1]})"
            )
        requested[c.manifest.name] = want
    location = contexts[0].store_location
    dataset_ctx = DatasetContext(tuple(c.manifest for c in contexts), location)
    keys: dict[tuple[str, str | None], str] = {}
    instances: list[PlannedInstance] = []
    for s in order:
        cfg = getattr(config, s.config_section)
        extra = s.key_extra(cfg) if s.key_extra is not None else ""
        version = f"{s.version}+{extra}" if extra else s.version
        targets: list[RunContext | None] = [None] if s.per_dataset else list(contexts)
        for c in targets:
            seq = None if c is None else c.manifest.name
            upstream: dict[str, Any] = {}
            for u in s.upstream_stages():
                if u in inactive:
                    continue
                if seq is None:
                    upstream[u] = {k[1]: v for k, v in keys.items() if k[0] == u and k[1] is not None} or keys[
                        (u, None)
                    ]
                else:
                    upstream[u] = keys.get((u, seq), keys.get((u, None)))
            if not upstream:  # a source stage: its identity is the sequence it reads
                upstream = {"sequence": sequence_fingerprint(c.manifest)} if c is not None else {}
            key = instance_key(s.name, version, _canonical(cfg), upstream)
            keys[(s.name, seq)] = key
            ctx = dataset_ctx if c is None else c
            sizes = {"person": config.max_people, "xyz": 3, "uv": 2, "xyc": 3, "xyzc": 4, "sequence": len(contexts)}
            if c is not None:
                sizes["frame"] = len(c.manifest.frames)
            sizes.update(s.dim_sizes(ctx, cfg))
            specs = []
            for out in s.outputs:
                decl = data_manifest.array(s.name, out)
                try:
                    shape = tuple(sizes[d] for d in decl.dims)
                except KeyError as exc:
                    raise WiringError(f"stage {s.name!r} gives no size for dim {exc.args[0]!r} of {out}") from None
                specs.append(ArraySpec(out, decl, shape))
            instances.append(PlannedInstance(s, seq, key, cfg, upstream, tuple(specs), ctx))
    return Plan(instances, {c.manifest.name: c for c in contexts}, requested, inactive)


def ensure_instances(p: Plan, store: ArtifactStore) -> dict[tuple[str, str | None], Instance]:
    """Create (or open and check) every planned instance; keyed by (stage, sequence)."""
    out = {}
    for pi in p.instances:
        if pi.sequence is None:
            sequence: Any = [c.manifest.root for c in p.contexts.values()]
        else:
            sequence = pi.context.manifest.root
        attrs = {
            "stage": pi.name,
            "version": pi.stage.version,
            "config": pi.config.model_dump(mode="json"),
            "upstream": pi.upstream,
            "sequence": sequence,
            "sequence_name": pi.sequence,
        }
        out[(pi.name, pi.sequence)] = store.ensure_instance(pi.name, pi.key, attrs, pi.frames, list(pi.arrays))
    return out


# ------------------------------------------------------------------------------------------------ stamps
def file_fingerprint(paths: list[Path]) -> str:
    """Hash of (name, size, modification time in ns) of each file; a missing file counts as 'missing'."""
    parts = []
    for path in paths:
        try:
            st = os.stat(path)
            parts.append(f"{Path(path).name}:{st.st_size}:{st.st_mtime_ns}")
        except OSError:
            parts.append(f"{Path(path).name}:missing")
    return _hash("|".join(parts))


def _combine(parts: list[str]) -> str:
    return _hash("|".join(parts))


class _Stamper:
    """Stored stamps and statuses of upstream instances; at planning they are read once per instance, inside a
    task only the entries the frame reads."""

    def __init__(self, plan: Plan, instances: dict[tuple[str, str | None], Instance] | None = None,
                 store: ArtifactStore | None = None):  # fmt: skip
        self.plan, self.instances, self.store = plan, instances, store
        self._stored: dict[tuple[str, str | None], np.ndarray] = {}
        self._status: dict[tuple[str, str | None], np.ndarray] = {}

    def _inst(self, pi: PlannedInstance) -> Instance:
        if self.instances is not None:
            return self.instances[(pi.name, pi.sequence)]
        return self.store.instance(pi.name, pi.key)

    def stored(self, pi: PlannedInstance) -> np.ndarray:
        """(frame,) stamps of an instance (cached)."""
        k = (pi.name, pi.sequence)
        if k not in self._stored:
            self._stored[k] = self._inst(pi).stamps()
        return self._stored[k]

    def status(self, pi: PlannedInstance) -> np.ndarray:
        k = (pi.name, pi.sequence)
        if k not in self._status:
            self._status[k] = self._inst(pi).status()
        return self._status[k]

    def stamp_at(self, pi: PlannedInstance, index: int) -> str:
        if self.instances is not None:
            return str(self.stored(pi)[index])
        return self._inst(pi).stamp_at(index)


def expected_stamp(pi: PlannedInstance, index: int, plan: Plan, stamps: _Stamper) -> str:
    """The stamp a frame (index into its sequence; 0 for a reduction) gets when computed from the upstream state
    `stamps` sees (the store at planning, and the same store inside the task)."""
    s = pi.stage
    parts = []
    if s.files is not None:
        frame = pi.context.manifest.frames[index]
        parts.append("files:" + file_fingerprint(s.files(pi.context.manifest, frame, pi.config)))
    for arg, inp in sorted(s.inputs.items()):
        if inp.stage == "context":
            continue
        for up in _upstream_instances(plan, pi, inp):
            if up.stage.kind == "reduction":  # broadcast (or a reduction read by a reduction)
                done = not inp.optional or stamps.status(up)[0] == DONE
                parts.append(f"{arg}:{stamps.stamp_at(up, 0) if done else '-'}")
            elif s.kind == "reduction":  # every frame, with its done mask
                done = stamps.status(up) == DONE
                parts.append(f"{arg}:{_combine([st if d else '-' for st, d in zip(stamps.stored(up), done)])}")
            else:
                n = len(up.context.manifest.frames)
                status = stamps.status(up) if inp.optional else None
                for off in inp.offsets:
                    j = index + off
                    if not 0 <= j < n:
                        parts.append(f"{arg}{off:+d}:{EDGE}")
                    elif status is not None and status[j] != DONE:  # an optional input that is absent
                        parts.append(f"{arg}{off:+d}:-")
                    else:
                        parts.append(f"{arg}{off:+d}:{stamps.stamp_at(up, j)}")
    return _combine(parts)


def _upstream_instances(plan: Plan, pi: PlannedInstance, inp: Input) -> list[PlannedInstance]:
    """The instances an input reads: the same sequence's, or every sequence's for a dataset reduction; none for an
    inactive stage."""
    if inp.stage in plan.inactive:
        return []
    if pi.sequence is None:
        return plan.instances_of(inp.stage)
    return [plan.lookup(inp.stage, pi.sequence)]


# ------------------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class TaskSpec:
    """Which task to run: the rest (stage, key, config, store) is the plan's instance (picklable)."""

    stage: str
    sequence: str | None
    frame: int | None
    """Frame number for a per-frame stage; None for a reduction."""


@dataclass
class TaskRecord:
    stage: str
    frame: int | None
    status: int
    seconds: float
    error: str = ""
    sequence: str | None = None


def run_task(spec: TaskSpec, plan: Plan, *_deps: Any) -> TaskRecord:
    """Read inputs, call the stage function, write outputs, stamp and mark the frame; never raises for bad data.

    `plan` is one graph key shared by every task (sent once per worker, not once per task)."""
    t0 = time.perf_counter()
    pi = plan.lookup(spec.stage, spec.sequence)
    stage = pi.stage
    store = ArtifactStore.cached(pi.context.store_location)
    inst = store.instance(stage.name, pi.key)
    index = 0 if spec.frame is None else inst.frame_index(spec.frame)
    where = stage.name if spec.frame is None else f"{stage.name}, frame {spec.frame}"
    if spec.sequence is not None and len(plan.contexts) > 1:
        where = f"{spec.sequence}: {where}"

    def record(status: int, error: str = "") -> TaskRecord:
        return TaskRecord(stage.name, spec.frame, status, time.perf_counter() - t0, error, spec.sequence)

    try:
        kwargs = _read_inputs(plan, pi, spec.frame, store)
        stamp = expected_stamp(pi, index, plan, _Stamper(plan, store=store))
    except _UpstreamNotDone as exc:
        return record(SKIPPED, str(exc))
    except StoreError as exc:  # a cached input that cannot be read: this frame fails, the run goes on
        message = f"{where}: reading inputs: {exc}"
        inst.mark_failed(index, message)
        return record(FAILED, message)
    try:
        try:
            outputs = stage.func(config=pi.config, **kwargs)
        except FrameSkipped as exc:
            return record(SKIPPED, f"{where}: skipped: {exc}")
        missing = sorted(set(stage.outputs) - set(outputs))
        if missing:
            raise StoreError(f"stage {stage.name!r} returned no {missing}")
        inst.write_frame(index, {k: outputs[k] for k in stage.outputs}, stamp)
    except Exception as exc:  # recorded per frame; the run goes on
        if isinstance(exc, (FrameError, StoreError, ValueError)):
            message = f"{where}: {exc}"
        else:
            message = f"{where}: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
        log.warning("%s", message.splitlines()[0])
        inst.mark_failed(index, message)
        return record(FAILED, message)
    return record(DONE)


def _instance(store: ArtifactStore, pi: PlannedInstance) -> Instance:
    return store.instance(pi.name, pi.key)


class _UpstreamNotDone(Exception):
    pass


def _read_inputs(plan: Plan, pi: PlannedInstance, frame: int | None, store: ArtifactStore) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for arg, inp in pi.stage.inputs.items():
        if inp.stage == "context":
            kwargs[arg] = pi.context.value(inp.artifact, frame)
            continue
        ups = _upstream_instances(plan, pi, inp)
        if not ups:  # an inactive stage
            kwargs[arg] = None
        elif pi.sequence is None and ups[0].sequence is not None:  # a dataset reduction reading per-sequence stages
            kwargs[arg] = {up.sequence: _read_one(store, up, inp, None) for up in ups}
        else:
            kwargs[arg] = _read_one(store, ups[0], inp, frame)
    return kwargs


def _read_one(store: ArtifactStore, up: PlannedInstance, inp: Input, frame: int | None) -> Any:
    inst = _instance(store, up)
    if up.stage.kind == "reduction":  # broadcast: one value for every frame
        if not inst.frame_done(0):
            if inp.optional:
                return None
            raise _UpstreamNotDone(f"skipped: reduction {up.name} has no result")
        return inst.read_reduction(inp.artifact)
    if frame is None:  # a reduction reads every frame, with its done mask
        values = LazyFrames(inst, inp.artifact) if inp.lazy else inst.read_all(inp.artifact)
        return FrameSeries(values, inst.status() == DONE, tuple(inst.frames))
    frames = up.context.manifest.frames
    t = frames.index(frame)
    values = []
    for off in inp.offsets:
        j = t + off
        if not 0 <= j < len(frames):
            values.append(None)  # outside the sequence: the stage decides what to do at the boundary
            continue
        if not inst.frame_done(j):
            if inp.optional:
                values.append(None)
                continue
            raise _UpstreamNotDone(f"skipped: upstream {up.name} has no result for frame {frames[j]}")
        values.append(inst.read_frame(inp.artifact, j))
    return values[0] if inp.offsets == (0,) else values


# ------------------------------------------------------------------------------------------------ graph
@dataclass
class RunSummary:
    records: list[TaskRecord] = field(default_factory=list)
    cached: dict[str, int] = field(default_factory=dict)
    instance_keys: dict[str, dict[str | None, str]] = field(default_factory=dict)
    """Stage -> sequence (None for a dataset reduction) -> instance key, in plan order."""
    seconds: float = 0.0

    @property
    def keys(self) -> dict[str, str]:
        """Stage -> instance key (the first sequence's, for a dataset)."""
        return {s: next(iter(v.values())) for s, v in self.instance_keys.items()}

    def count(self, stage: str, status: int) -> int:
        return sum(1 for r in self.records if r.stage == stage and r.status == status)

    @property
    def failed(self) -> list[TaskRecord]:
        return [r for r in self.records if r.status in (FAILED, SKIPPED)]

    def to_json(self) -> dict:
        return {
            "seconds": round(self.seconds, 3),
            "keys": self.keys,
            "instance_keys": {s: {str(q): k for q, k in v.items()} for s, v in self.instance_keys.items()},
            "cached": self.cached,
            "computed": {s: self.count(s, DONE) for s in self.keys},
            "failed": [r.__dict__ for r in self.records if r.status == FAILED],
            "skipped": [r.__dict__ for r in self.records if r.status == SKIPPED],
            "task_seconds": {s: sum(r.seconds for r in self.records if r.stage == s) for s in self.keys},
        }


def needed_frames(p: Plan) -> dict[tuple[str, str | None], set[int]]:
    """Frame indices each per-frame instance must provide: the requested frames, plus the halo its stencil readers
    need (clamped at the sequence ends), plus every frame for a reduction's inputs. Reductions map to {0}."""
    need: dict[tuple[str, str | None], set[int]] = {}
    for pi in p.instances:
        if pi.stage.kind == "reduction":
            need[(pi.name, pi.sequence)] = {0}
        else:
            frames = pi.context.manifest.frames
            req = set(p.requested[pi.sequence])
            need[(pi.name, pi.sequence)] = {i for i, f in enumerate(frames) if f in req}
    for pi in reversed(p.instances):
        mine = need[(pi.name, pi.sequence)]
        for inp in pi.stage.inputs.values():
            if inp.stage == "context":
                continue
            for up in _upstream_instances(p, pi, inp):
                k = (up.name, up.sequence)
                if up.stage.kind == "reduction":
                    continue
                n = len(up.context.manifest.frames)
                if pi.stage.kind == "reduction":
                    need[k] |= set(range(n))
                else:
                    need[k] |= {i + off for i in mine for off in inp.offsets if 0 <= i + off < n}
    return need


def build_graph(p: Plan, instances: dict[tuple[str, str | None], Instance]) -> tuple[dict, list[str], dict[str, int]]:
    """A dask task graph (dict form): one task per out-of-date needed frame per instance, dependencies along the
    stencils, broadcasts and reductions.

    Returns (graph, output task keys, number of up-to-date needed frames per stage).
    """
    graph: dict = {}
    outputs: list[str] = []
    cached: dict[str, int] = {}
    stamper = _Stamper(p, instances)
    need = needed_frames(p)
    plan_key = f"plan-{_hash(repr([(q.name, q.sequence, q.key) for q in p.instances]))}"
    graph[plan_key] = p
    scheduled: dict[tuple[str, str | None, int], str] = {}
    for pi in p.instances:
        k = (pi.name, pi.sequence)
        status = stamper.status(pi)
        stored = stamper.stored(pi)
        todo = []
        for i in sorted(need[k]):
            deps = _dependencies(p, pi, i, scheduled)
            if deps or status[i] != DONE:
                todo.append((i, deps))
                continue
            if stored[i] != expected_stamp(pi, i, p, stamper):
                todo.append((i, deps))
        cached[pi.name] = cached.get(pi.name, 0) + len(need[k]) - len(todo)
        for i, deps in todo:
            frame = None if pi.stage.kind == "reduction" else pi.context.manifest.frames[i]
            task_key = f"{pi.name}-{pi.key}-{'all' if frame is None else frame}"
            graph[task_key] = (run_task, TaskSpec(pi.name, pi.sequence, frame), plan_key, *sorted(set(deps)))
            scheduled[(pi.name, pi.sequence, i)] = task_key
            outputs.append(task_key)
    return graph, outputs, cached


def _dependencies(p: Plan, pi: PlannedInstance, index: int, scheduled: dict) -> list[str]:
    """Task keys scheduled in this run that frame `index` of `pi` reads."""
    deps = []
    for inp in pi.stage.inputs.values():
        if inp.stage == "context":
            continue
        for up in _upstream_instances(p, pi, inp):
            if up.stage.kind == "reduction":
                key = scheduled.get((up.name, up.sequence, 0))
                deps += [key] if key else []
            elif pi.stage.kind == "reduction":
                deps += [v for (s, sq, _), v in scheduled.items() if s == up.name and sq == up.sequence]
            else:
                n = len(up.context.manifest.frames)
                for off in inp.offsets:
                    if 0 <= index + off < n:
                        key = scheduled.get((up.name, up.sequence, index + off))
                        deps += [key] if key else []
    return deps


def frames_status(inst: Instance) -> dict[str, int]:
    st = inst.status()
    return {"done": int((st == DONE).sum()), "failed": int((st == FAILED).sum()), "missing": int((st == MISSING).sum())}
