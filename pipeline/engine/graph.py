"""Stage declarations turned into a dask graph; the "run only what is missing" rule lives here, once.

A `Stage` is data: name, kind, the task function, its named inputs bound to upstream artifacts (`"stage.artifact"`)
or to run context values (`"context.<name>"`), its outputs (each an `ArrayDecl`: dims, dtype, chunks, compressor,
description; `output()` builds one), its config section and code version. The stage table
(`totalcapture.pipeline.stages.STAGES`) is the one place arrays are declared: `data_manifest.yaml`'s `artifacts` are
generated from it (`totalcapture stages --write-manifest`). Kinds:

- `frame`: the function computes one frame; the engine runs it as one task per *block* of frames (`Stage.block`
  frames, `engine.block_frames` overrides; one file per array per block), and keeps status, stamps and
  failures per frame: a failing frame does not fail its neighbours, and a killed block keeps the frames it wrote
  (a block writes what it finished every `FLUSH_S` seconds and at its end). An input from another per-frame stage
  is read at frame offsets (`offsets=(-1, 0, 1)` is a t-1, t, t+1 stencil, read across block edges; frames outside
  the sequence arrive as None), one read per block; an input from a reduction is *broadcast* (the same value for
  every frame).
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

import dataclasses
import hashlib
import inspect
import json
import logging
import os
import time
import traceback
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel
from totalcapture.pipeline.engine.errors import FrameError, FrameSkipped, InputError, StoreError
from totalcapture.pipeline.engine.store import DONE, FAILED, MISSING, ArraySpec, ArtifactStore, Instance, instance_key
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.data_manifest import ArrayDecl
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)
SKIPPED = 3  # status reported (never stored) for frames whose upstream failed
FLUSH_S = 2.0
"""A block task writes the frames it finished at least this often (seconds): what a kill can lose of a block."""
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
    """A per-frame artifact of one instance, read frame by frame: ``values[i]`` is frame index i (finished only);
    a derived artifact that is not stored is derived from the frame's stored outputs."""

    def __init__(self, inst: Instance, name: str, planned: PlannedInstance | None = None):
        self.inst, self.name, self.planned = inst, name, planned

    def __len__(self) -> int:
        return len(self.inst.frames)

    def __getitem__(self, index) -> np.ndarray:
        index = int(index)
        if self.name in self.inst.stored_names or self.planned is None:
            return self.inst.read_frame(self.name, index)
        pi = self.planned
        return derive_frame(
            pi.stage, self.inst, index, pi.context, pi.config, lambda n: self.inst.read_frame(n, index)
        )[self.name]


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
    outputs: dict[str, ArrayDecl]
    """Array name -> declaration (`output(...)`): what the stage writes, in this order."""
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
    block: int = 16
    """Frames per block (one task, one file per array) for a long sequence; a short one gets smaller blocks
    (`engine.min_blocks`). Cheap stages want large blocks (the engine's cost per task is milliseconds), slow ones
    small blocks (parallelism)."""
    derived: tuple[str, ...] = ()
    """Outputs recomputed when read (a fit's vertices from its parameters, a point cloud from its file) instead of
    stored, unless `engine.store_derived` names the stage (fixed when an instance is created). Readers see no
    difference: a stage input, `LazyFrames`, `FrameSeries` and `runner.read_output` derive them (bit-identical)."""
    derive: Callable[[dict[str, np.ndarray], RunContext | None, int, BaseModel], dict[str, np.ndarray]] | None = None
    """(one frame's stored outputs, context (None when read outside a run and the stage reads no files), frame
    number, the stage's config) -> that frame's `derived` outputs. For a stage with `files`, the files must be the
    ones the frame was computed from (checked with its stamp)."""
    active_for: Callable[[RunContext, BaseModel], bool] | None = None
    """(a sequence's context, the stage's config) -> whether the stage runs on that sequence (e.g. the built-in
    detector, only on a sequence without detection files); where it does not, an input bound to it arrives as None,
    as for an inactive stage."""
    block_state: Callable[[RunContext, BaseModel], AbstractContextManager] | None = None
    """(context, config) -> a context manager whose value the stage's `func` receives as `state`, one per block,
    the block's frames in order (a detector that tracks from frame to frame). Results then depend on where blocks
    start, so such a stage needs `block_of`."""
    block_of: Callable[[BaseModel], int] | None = None
    """(config) -> the stage's block, a setting of its own (part of its key), not the engine's layout choice."""

    def upstream_stages(self) -> list[str]:
        return sorted({i.stage for i in self.inputs.values() if i.stage != "context"})

    @property
    def per_dataset(self) -> bool:
        return self.kind == "reduction" and self.over == "dataset"


def output(
    dims: str, dtype: str, doc: str = "", chunks: tuple[int, ...] | None = None, compressor: str = "zstd"
) -> ArrayDecl:
    """One output array of a stage: named dims, space-separated (a per-frame stage's start with `frame`), dtype,
    description. `chunks` default: one frame per chunk along `frame`, the whole dim elsewhere (-1)."""
    names = tuple(dims.split())
    if chunks is None:
        chunks = tuple(1 if d == "frame" else -1 for d in names)
    return ArrayDecl(dims=names, dtype=dtype, chunks=chunks, compressor=compressor, description=doc)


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
    block: int = 1
    """Frames per block of a new instance (an existing one keeps its own: `Instance.block`)."""
    derived_arrays: tuple[ArraySpec, ...] = ()
    """The outputs this instance derives when read instead of storing them (`Stage.derived`)."""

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
    absent: frozenset[tuple[str, str]] = frozenset()
    """(stage, sequence) left out because the stage's `active_for` says so for that sequence (likewise None)."""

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
def check_wiring(stages: list[Stage]) -> list[Stage]:
    """Check inputs bind to signatures, artifacts have the right kind of dims and one producer, stencils read
    per-frame stages, no cycles; return the stages in dependency order."""
    problems: list[str] = []
    producers: dict[str, Stage] = {}
    by_name: dict[str, Stage] = {}
    for s in stages:
        if s.name in by_name:
            problems.append(f"stage {s.name!r} declared twice")
        by_name[s.name] = s
        if not isinstance(s.outputs, dict):
            problems.append(
                f"stage {s.name!r}: outputs must map names to output(...) declarations, got {type(s.outputs).__name__}"
            )
            continue
        for out, decl in s.outputs.items():
            full = f"{s.name}.{out}"
            if full in producers:
                problems.append(f"artifact {full} has two producers")
            producers[full] = s
            if not isinstance(decl, ArrayDecl):
                problems.append(f"artifact {full}: declare it with output(...), got {type(decl).__name__}")
                continue
            dims = decl.dims
            if s.kind == "frame" and dims[0] != "frame":
                problems.append(f"artifact {full}: a per-frame stage's arrays start with dim 'frame', got {dims}")
            if s.kind == "reduction" and "frame" in dims[:1]:
                problems.append(f"artifact {full}: a reduction's arrays have dims of their own, not 'frame' {dims}")
        if set(s.derived) - set(s.outputs) or (s.derived and s.derive is None) or s.kind != "frame" and s.derived:
            problems.append(
                f"stage {s.name!r}: derived outputs {s.derived} must be outputs of a per-frame stage "
                "with a `derive` function"
            )
        params = inspect.signature(s.func).parameters
        expected = set(s.inputs) | {"config"} | ({"state"} if s.block_state is not None else set())
        if s.block_state is not None and s.block_of is None:
            problems.append(f"stage {s.name!r}: a `block_state` makes results depend on block starts: give `block_of`")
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
    order = check_wiring(stages)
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
    unknown = sorted(set(config.engine.block_frames) - set(names)) + sorted(
        set(config.engine.store_derived) - set(names)
    )
    if unknown:
        raise WiringError(f"engine.block_frames / engine.store_derived name unknown stages {unknown}; stages: {names}")
    fixed = sorted(s.name for s in stages if s.name in config.engine.block_frames and s.block_of is not None)
    if fixed:
        raise WiringError(f"engine.block_frames: the block of {fixed} is a setting of the stage's own config section")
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
    absent: set[tuple[str, str]] = set()
    for s in order:
        cfg = getattr(config, s.config_section)
        extra = s.key_extra(cfg) if s.key_extra is not None else ""
        version = f"{s.version}+{extra}" if extra else s.version
        targets: list[RunContext | None] = [None] if s.per_dataset else list(contexts)
        if s.active_for is not None:
            skip = [c for c in targets if c is not None and not s.active_for(c, cfg)]
            absent |= {(s.name, c.manifest.name) for c in skip}
            targets = [c for c in targets if c not in skip]
        for c in targets:
            seq = None if c is None else c.manifest.name
            upstream: dict[str, Any] = {}
            for u in s.upstream_stages():
                if u in inactive or (u, seq) in absent:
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
            specs, derived = [], []
            for out, decl in s.outputs.items():
                try:
                    shape = tuple(sizes[d] for d in decl.dims)
                except KeyError as exc:
                    raise WiringError(f"stage {s.name!r} gives no size for dim {exc.args[0]!r} of {out}") from None
                is_derived = out in s.derived and s.name not in config.engine.store_derived
                (derived if is_derived else specs).append(ArraySpec(out, decl, shape))
            block = 1
            if c is not None and s.kind == "frame" and s.block_of is not None:
                block = s.block_of(cfg)
            elif c is not None and s.kind == "frame":
                n = len(c.manifest.frames)
                block = config.engine.block_frames.get(s.name) or min(s.block, max(1, n // config.engine.min_blocks))
            instances.append(PlannedInstance(s, seq, key, cfg, upstream, tuple(specs), ctx, block, tuple(derived)))
    return Plan(instances, {c.manifest.name: c for c in contexts}, requested, inactive, frozenset(absent))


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
        out[(pi.name, pi.sequence)] = store.ensure_instance(
            pi.name, pi.key, attrs, pi.frames, list(pi.arrays), pi.block, pi.stage.derived
        )
    return out


# ------------------------------------------------------------------------------------------------ stamps
def file_fingerprint(paths: list[str | Path]) -> str:
    """Hash of (name, size, modification time in ns) of each file; a missing file counts as 'missing'."""
    parts = []
    for path in paths:
        try:
            st = os.stat(path)
            parts.append(f"{os.path.basename(path)}:{st.st_size}:{st.st_mtime_ns}")
        except OSError:
            parts.append(f"{os.path.basename(path)}:missing")
    return _hash("|".join(parts))


def _combine(parts: list[str]) -> str:
    return _hash("|".join(parts))


class _Stamper:
    """Stored stamps and statuses of upstream instances. At planning (`instances` given) each instance's arrays are
    read whole, once; inside a task (`store` given) one block-sized span at a time, kept for the task."""

    def __init__(
        self,
        plan: Plan,
        instances: dict[tuple[str, str | None], Instance] | None = None,
        store: ArtifactStore | None = None,
    ):
        self.plan, self.instances, self.store = plan, instances, store
        self._stored: dict[tuple[str, str | None], np.ndarray] = {}
        self._status: dict[tuple[str, str | None], np.ndarray] = {}
        self._spans: dict[tuple, np.ndarray] = {}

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

    def _at(self, pi: PlannedInstance, kind: str, index: int):
        if self.instances is not None:
            return (self.stored(pi) if kind == "stamp" else self.status(pi))[index]
        inst = self._inst(pi)
        per = inst.block
        b = index // per
        k = (pi.name, pi.sequence, kind, b)
        if k not in self._spans:
            lo, hi = b * per, min((b + 1) * per, 1 if inst.is_reduction else len(inst.frames))
            self._spans[k] = inst.stamp_span(lo, hi) if kind == "stamp" else inst.status_span(lo, hi)
        return self._spans[k][index - b * per]

    def stamp_at(self, pi: PlannedInstance, index: int) -> str:
        return str(self._at(pi, "stamp", index))

    def status_at(self, pi: PlannedInstance, index: int) -> int:
        return int(self._at(pi, "status", index))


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
                done = not inp.optional or stamps.status_at(up, 0) == DONE
                parts.append(f"{arg}:{stamps.stamp_at(up, 0) if done else '-'}")
            elif s.kind == "reduction":  # every frame, with its done mask
                done = stamps.status(up) == DONE
                parts.append(f"{arg}:{_combine([st if d else '-' for st, d in zip(stamps.stored(up), done)])}")
            else:
                n = len(up.context.manifest.frames)
                for off in inp.offsets:
                    j = index + off
                    if not 0 <= j < n:
                        parts.append(f"{arg}{off:+d}:{EDGE}")
                    elif inp.optional and stamps.status_at(up, j) != DONE:  # an optional input that is absent
                        parts.append(f"{arg}{off:+d}:-")
                    else:
                        parts.append(f"{arg}{off:+d}:{stamps.stamp_at(up, j)}")
    return _combine(parts)


def derive_frame(
    stage: Stage,
    inst: Instance,
    index: int,
    context: RunContext | None,
    config: BaseModel,
    read: Callable[[str], np.ndarray],
    stamp: Callable[[], str] | None = None,
) -> dict[str, np.ndarray]:
    """The derived outputs of finished frame `index` of `inst`, recomputed from its stored outputs (`read(name)`
    reads one) and, for a stage with `files`, the files (which must be those it was computed from: its stamp,
    `stamp()` when given, e.g. from one read of a block's stamps, else read here)."""
    frame = inst.frames[index]
    if stage.files is not None:
        files = stage.files(context.manifest, frame, config)
        if (stamp() if stamp is not None else inst.stamp_at(index)) != _combine(["files:" + file_fingerprint(files)]):
            raise StoreError(
                f"{inst.path}: frame {frame}: {', '.join(str(f) for f in files) or 'its input files'} changed since "
                f"stage {stage.name!r} read them; rerun to update the frame"
            )
    stored = {n: read(n) for n in stage.outputs if n not in stage.derived or n in inst.stored_names}
    return stage.derive(stored, context, frame, config)


def _upstream_instances(plan: Plan, pi: PlannedInstance, inp: Input) -> list[PlannedInstance]:
    """The instances an input reads: the same sequence's, or every sequence's for a dataset reduction; none for an
    inactive stage."""
    if inp.stage in plan.inactive or (inp.stage, pi.sequence) in plan.absent:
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
    frames: tuple[int, ...] | None
    """Frame numbers (of one block) for a per-frame stage; None for a reduction."""


@dataclass(slots=True)
class TaskRecord:
    stage: str
    frame: int | None
    status: int
    seconds: float
    """The frame's share of its task: reading inputs, the stage function, checking, writing (a block's write split
    over its frames)."""
    error: str = ""
    sequence: str | None = None
    compute: float = 0.0
    """Seconds inside the stage function alone (`seconds` minus this is the engine's cost for the frame)."""


def run_task(spec: TaskSpec, plan: Plan, *_deps: Any) -> list[TaskRecord]:
    """Run one task (a reduction, or frames of one block): read inputs, call the stage function per frame, write
    outputs, stamp and mark each frame; never raises for bad data. One record per frame.

    `plan` is one graph key shared by every task (sent once per worker, not once per task)."""
    pi = plan.lookup(spec.stage, spec.sequence)
    store = ArtifactStore.cached(pi.context.store_location)
    inst = store.instance(pi.stage.name, pi.key)
    if spec.frames is None:
        return _BlockTask(plan, pi, inst, store, [0], [None]).run()
    return _BlockTask(plan, pi, inst, store, [inst.frame_index(f) for f in spec.frames], list(spec.frames)).run()


class _BlockTask:
    """The frames of one task, computed one by one and written together every `FLUSH_S` seconds and at the end."""

    def __init__(
        self,
        plan: Plan,
        pi: PlannedInstance,
        inst: Instance,
        store: ArtifactStore,
        indices: list[int],
        frames: list[int | None],
    ):
        self.plan, self.pi, self.inst, self.store = plan, pi, inst, store
        self.indices, self.frames = indices, frames
        self.inputs = _BlockInputs(plan, pi, indices, store)
        self.stamper = _Stamper(plan, store=store)
        self.records: list[TaskRecord] = []
        self._done: list[tuple[int, dict, str, TaskRecord]] = []
        self._failed: list[tuple[int, str]] = []

    def _where(self, frame: int | None) -> str:
        where = self.pi.name if frame is None else f"{self.pi.name}, frame {frame}"
        if self.pi.sequence is not None and len(self.plan.contexts) > 1:
            where = f"{self.pi.sequence}: {where}"
        return where

    def run(self) -> list[TaskRecord]:
        make_state = self.pi.stage.block_state
        t0 = time.perf_counter()
        try:
            state = make_state(self.pi.context, self.pi.config) if make_state is not None else nullcontext()
            self._state = state.__enter__()
        except Exception as exc:  # no state (a detector that cannot start): every frame of the block fails
            message = f"{self._where(None)}: {exc if isinstance(exc, (FrameError, InputError)) else repr(exc)}"
            log.warning("%s", message)
            for index, frame in zip(self.indices, self.frames):
                self._fail(index, frame, t0, message)
            self._flush()
            return self.records
        try:
            last = time.perf_counter()
            for index, frame in zip(self.indices, self.frames):
                self._frame(index, frame)
                if time.perf_counter() - last >= FLUSH_S:
                    self._flush()
                    last = time.perf_counter()
        finally:
            state.__exit__(None, None, None)
        self._flush()
        return self.records

    def _record(self, frame: int | None, status: int, t0: float, error: str = "") -> TaskRecord:
        rec = TaskRecord(self.pi.name, frame, status, time.perf_counter() - t0, error, self.pi.sequence)
        self.records.append(rec)
        return rec

    def _fail(self, index: int, frame: int | None, t0: float, message: str) -> None:
        self._failed.append((index, message))
        self._record(frame, FAILED, t0, message)

    def _frame(self, index: int, frame: int | None) -> None:
        t0 = time.perf_counter()
        stage, where = self.pi.stage, self._where(frame)
        try:
            kwargs = self.inputs.read(index, frame)
            stamp = expected_stamp(self.pi, index, self.plan, self.stamper)
        except _UpstreamNotDone as exc:
            self._record(frame, SKIPPED, t0, str(exc))
            return
        except StoreError as exc:  # a cached input that cannot be read: this frame fails, the run goes on
            self._fail(index, frame, t0, f"{where}: reading inputs: {exc}")
            return
        try:
            try:
                if stage.block_state is not None:
                    kwargs["state"] = self._state
                t_call = time.perf_counter()
                outputs = stage.func(config=self.pi.config, **kwargs)
                compute = time.perf_counter() - t_call
            except FrameSkipped as exc:
                self._record(frame, SKIPPED, t0, f"{where}: skipped: {exc}")
                return
            missing = sorted(set(stage.outputs) - set(outputs))
            if missing:
                raise StoreError(f"stage {stage.name!r} returned no {missing}")
            checked = self.inst.check_frame({k: outputs[k] for k in stage.outputs})
        except Exception as exc:  # recorded per frame; the run goes on
            if isinstance(exc, (FrameError, StoreError, ValueError)):
                message = f"{where}: {exc}"
            else:
                message = f"{where}: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
            log.warning("%s", message.splitlines()[0])
            self._fail(index, frame, t0, message)
            return
        rec = self._record(frame, DONE, t0)
        rec.compute = compute
        self._done.append((index, checked, stamp, rec))

    def _flush(self) -> None:
        """Write the finished frames (one write per array), then record the failed ones."""
        if self._done:
            t0 = time.perf_counter()
            done, self._done = self._done, []
            try:
                self.inst.write_frames([d[0] for d in done], [d[1] for d in done], [d[2] for d in done])
            except Exception as exc:  # a full or read-only store, or a write that failed: these frames fail
                text = str(exc) if isinstance(exc, StoreError) else f"{type(exc).__name__}: {exc}"
                log.warning("%s: writing %d frame(s): %s", self.pi.name, len(done), text)
                for index, _, _, rec in done:
                    rec.status, rec.error = FAILED, f"{self._where(rec.frame)}: {text}"
                    self._failed.append((index, rec.error))
            share = (time.perf_counter() - t0) / len(done)
            for *_, rec in done:
                rec.seconds += share
        if self._failed:
            failed, self._failed = self._failed, []
            self.inst.mark_failed_many([f[0] for f in failed], [f[1] for f in failed])


class _UpstreamNotDone(Exception):
    pass


_PER_FRAME = object()
"""A span that could not be read in one piece (a corrupt or missing chunk): its frames are read one by one."""


class _BlockInputs:
    """The inputs of one task's frames: each upstream per-frame artifact is read once for the block and its
    stencil halo (across block edges), each broadcast value once."""

    def __init__(self, plan: Plan, pi: PlannedInstance, indices: list[int], store: ArtifactStore):
        self.plan, self.pi, self.store = plan, pi, store
        self.lo, self.hi = min(indices), max(indices)
        self._status: dict[tuple, np.ndarray] = {}
        self._stamps: dict[tuple, np.ndarray] = {}
        self._spans: dict[tuple, Any] = {}
        self._broadcast: dict[tuple, Any] = {}
        self._derived: dict[tuple, dict[str, np.ndarray]] = {}
        self._context: dict[str, Any] = {}

    def read(self, index: int, frame: int | None) -> dict[str, Any]:
        pi, kwargs = self.pi, {}
        for arg, inp in pi.stage.inputs.items():
            if inp.stage == "context":
                if inp.artifact == "frame":
                    kwargs[arg] = frame
                else:  # the same for every frame: built once per block
                    if inp.artifact not in self._context:
                        self._context[inp.artifact] = pi.context.value(inp.artifact, frame)
                    kwargs[arg] = self._context[inp.artifact]
                continue
            ups = _upstream_instances(self.plan, pi, inp)
            if not ups:  # an inactive stage
                kwargs[arg] = None
            elif pi.sequence is None and ups[0].sequence is not None:  # a dataset reduction reading sequences
                kwargs[arg] = {up.sequence: _read_one(self.store, up, inp, None) for up in ups}
            elif pi.stage.kind == "reduction" or ups[0].stage.kind == "reduction":
                k = (ups[0].name, ups[0].sequence, inp.artifact, inp.optional)
                if k not in self._broadcast:
                    try:
                        self._broadcast[k] = _read_one(self.store, ups[0], inp, None)
                    except _UpstreamNotDone as exc:
                        self._broadcast[k] = exc
                value = self._broadcast[k]
                if isinstance(value, _UpstreamNotDone):
                    raise value
                kwargs[arg] = value
            else:
                kwargs[arg] = self._stencil(ups[0], inp, index)
        return kwargs

    def _stencil(self, up: PlannedInstance, inp: Input, index: int) -> Any:
        inst = self.store.instance(up.name, up.key)
        frames = up.context.manifest.frames
        n = len(frames)
        lo, hi = max(0, self.lo + min(inp.offsets)), min(n, self.hi + max(inp.offsets) + 1)
        sk = (up.name, up.sequence, lo, hi)
        if sk not in self._status:
            self._status[sk] = inst.status_span(lo, hi)
        status = self._status[sk]
        values = []
        for off in inp.offsets:
            j = index + off
            if not 0 <= j < n:
                values.append(None)  # outside the sequence: the stage decides what to do at the boundary
                continue
            if status[j - lo] != DONE:
                if inp.optional:
                    values.append(None)
                    continue
                raise _UpstreamNotDone(f"skipped: upstream {up.name} has no result for frame {frames[j]}")
            if inp.artifact in inst.stored_names:
                values.append(self._frame(up, inst, inp.artifact, j, lo, hi, status))
                continue
            dk = (up.name, up.sequence, j)
            if dk not in self._derived:  # derived once per frame for every input and offset that reads it
                read = lambda n, j=j: self._frame(up, inst, n, j, lo, hi, status)  # noqa: E731
                stamp = lambda j=j: self._stamp(inst, sk, j - lo)  # noqa: E731
                self._derived[dk] = derive_frame(up.stage, inst, j, up.context, up.config, read, stamp)
            values.append(self._derived[dk][inp.artifact].copy())
        return values[0] if inp.offsets == (0,) else values

    def _stamp(self, inst: Instance, sk: tuple, i: int) -> str:
        """The stamp of frame lo + i of the span `sk` (name, sequence, lo, hi), from one read of the span's stamps
        (a stamp read alone costs a zarr read per frame)."""
        if sk not in self._stamps:
            self._stamps[sk] = inst.stamp_span(sk[2], sk[3])
        return str(self._stamps[sk][i])

    def _frame(
        self, up: PlannedInstance, inst: Instance, name: str, j: int, lo: int, hi: int, status: np.ndarray
    ) -> np.ndarray:
        """Stored frame j of `name`, from one read of the span lo..hi-1."""
        k = (up.name, up.sequence, name, lo, hi)
        if k not in self._spans:
            try:
                self._spans[k] = inst.read_span(name, lo, hi, status == DONE)
            except StoreError:  # read frame by frame: only the frames that read a bad chunk fail
                self._spans[k] = _PER_FRAME
        span = self._spans[k]
        return inst.read_frame(name, j) if span is _PER_FRAME else span[j - lo].copy()


def _read_one(store: ArtifactStore, up: PlannedInstance, inp: Input, frame: int | None) -> Any:
    """A reduction's value (broadcast), or every frame of a per-frame artifact (for a reduction)."""
    inst = store.instance(up.name, up.key)
    if up.stage.kind == "reduction":  # broadcast: one value for every frame
        if not inst.frame_done(0):
            if inp.optional:
                return None
            raise _UpstreamNotDone(f"skipped: reduction {up.name} has no result")
        return inst.read_reduction(inp.artifact)
    done = inst.status() == DONE
    if inp.lazy:
        values = LazyFrames(inst, inp.artifact, up)
    elif inp.artifact in inst.stored_names:
        values = inst.read_all(inp.artifact)
    else:  # a derived artifact, every finished frame derived
        lazy = LazyFrames(inst, inp.artifact, up)
        (spec,) = (a for a in up.derived_arrays if a.name == inp.artifact)
        dtype = np.dtype(spec.decl.dtype)
        values = np.full((len(done), *spec.shape[1:]), np.nan if dtype.kind == "f" else 0, dtype)
        for i in np.flatnonzero(done):
            values[i] = lazy[int(i)]
    return FrameSeries(values, done, tuple(inst.frames))


def read_series(store: ArtifactStore, planned: PlannedInstance, artifact: str) -> FrameSeries:
    """Every frame of the per-frame artifact `artifact` of a planned instance (stored or derived), as a reduction of
    the same run would read it: for builds that combine two runs' results (`pipeline.build.adam_build`)."""
    return _read_one(store, planned, Input(f"{planned.name}.{artifact}"), None)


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
            "failed": [dataclasses.asdict(r) for r in self.records if r.status == FAILED],
            "skipped": [dataclasses.asdict(r) for r in self.records if r.status == SKIPPED],
            "task_seconds": {s: sum(r.seconds for r in self.records if r.stage == s) for s in self.keys},
            "compute_seconds": {s: sum(r.compute for r in self.records if r.stage == s) for s in self.keys},
        }


def needed_frames(p: Plan) -> dict[tuple[str, str | None], np.ndarray]:
    """(frame,) bool per per-frame instance: the frames it must provide: the requested frames, plus the halo its
    stencil readers need (clamped at the sequence ends), plus every frame for a reduction's inputs. A reduction
    maps to [True]."""
    need: dict[tuple[str, str | None], np.ndarray] = {}
    for pi in p.instances:
        if pi.stage.kind == "reduction":
            need[(pi.name, pi.sequence)] = np.ones(1, bool)
        else:
            frames = np.asarray(pi.context.manifest.frames)
            need[(pi.name, pi.sequence)] = np.isin(frames, np.asarray(p.requested[pi.sequence], dtype=frames.dtype))
    for pi in reversed(p.instances):
        mine = need[(pi.name, pi.sequence)]
        for inp in pi.stage.inputs.values():
            if inp.stage == "context":
                continue
            for up in _upstream_instances(p, pi, inp):
                if up.stage.kind == "reduction":
                    continue
                k = (up.name, up.sequence)
                if pi.stage.kind == "reduction":
                    need[k][:] = True
                else:
                    for off in inp.offsets:  # frame i reads upstream frame i + off
                        need[k] |= _shifted(mine, off, False)
    return need


def _shifted(values: np.ndarray, off: int, fill) -> np.ndarray:
    """out[j] = values[j - off] (fill where j - off is outside)."""
    out = np.full_like(values, fill)
    n = len(values)
    if abs(off) < n:
        if off >= 0:
            out[off:] = values[: n - off]
        else:
            out[: n + off] = values[-off:]
    return out


def build_graph(p: Plan, instances: dict[tuple[str, str | None], Instance]) -> tuple[dict, list[str], dict[str, int]]:
    """A dask task graph (dict form): one task per block holding out-of-date needed frames per per-frame instance
    (one per reduction), dependencies along the stencils (across block edges), broadcasts and reductions.

    Returns (graph, output task keys, number of up-to-date needed frames per stage).
    """
    graph: dict = {}
    outputs: list[str] = []
    cached: dict[str, int] = {}
    stamper = _Stamper(p, instances)
    need = needed_frames(p)
    plan_key = f"plan-{_hash(repr([(q.name, q.sequence, q.key) for q in p.instances]))}"
    graph[plan_key] = p
    task_of: dict[tuple[str, str | None], np.ndarray] = {}
    """Instance -> (frame,) number of the task computing the frame in this run (-1: none)."""
    for pi in p.instances:
        k = (pi.name, pi.sequence)
        mask = need[k]
        n = len(mask)
        broadcast: set[int] = set()
        stencils: list[np.ndarray] = []
        for inp in pi.stage.inputs.values():
            if inp.stage == "context":
                continue
            for up in _upstream_instances(p, pi, inp):
                tasks = task_of[(up.name, up.sequence)]
                if up.stage.kind == "reduction" or pi.stage.kind == "reduction":
                    broadcast |= set(np.unique(tasks[tasks >= 0]).tolist())
                else:
                    stencils += [_shifted(tasks, -off, -1) for off in inp.offsets]  # [i] = task of frame i + off
        has_dep = np.full(n, bool(broadcast))
        for tasks in stencils:
            has_dep |= tasks >= 0
        todo = mask & (has_dep | (stamper.status(pi) != DONE))
        check = np.flatnonzero(mask & ~todo)
        if check.size:
            stored = stamper.stored(pi)
            for i in check:
                if stored[i] != expected_stamp(pi, int(i), p, stamper):
                    todo[i] = True
        cached[pi.name] = cached.get(pi.name, 0) + int(mask.sum() - todo.sum())
        mine = np.full(n, -1, np.int64)
        idx = np.flatnonzero(todo)
        if pi.stage.kind == "reduction":
            groups = [idx] if idx.size else []
        else:
            block = instances[k].block
            groups = np.split(idx, np.flatnonzero(np.diff(idx // block)) + 1) if idx.size else []
        for group in groups:
            deps = set(broadcast)
            for tasks in stencils:
                d = tasks[group]
                deps.update(d[d >= 0].tolist())
            if pi.stage.kind == "reduction":
                frames, label = None, "all"
            else:
                frames = tuple(int(pi.context.manifest.frames[i]) for i in group)
                label = str(frames[0]) if len(frames) == 1 else f"{frames[0]}..{frames[-1]}"
            task_key = f"{pi.name}-{pi.key}-{label}"
            graph[task_key] = (
                run_task,
                TaskSpec(pi.name, pi.sequence, frames),
                plan_key,
                *sorted(outputs[d] for d in deps),
            )
            mine[group] = len(outputs)
            outputs.append(task_key)
        task_of[k] = mine
    return graph, outputs, cached


def frame_affinity(graph: dict) -> dict[str, float]:
    """Per block task of `build_graph`'s graph that depends on other tasks: where its first frame lies in its
    sequence's frames in this run, in [0, 1). A scheduler that places the tasks of a stretch of frames on one worker
    (every later stage's blocks of that stretch) lets the worker's caches (decoded images, dense flows, prepared
    clouds) serve all the passes over those frames (`scheduling.compute`). Tasks without upstream tasks (the first
    stages, reductions) get none: distributed queues those on the scheduler until a worker is free, where a
    placement would hand them all to their workers at once, and a worker that dies (out of memory) counts against
    every task it holds."""
    firsts: dict[str | None, set[int]] = {}
    specs: dict[str, TaskSpec] = {}
    for key, value in graph.items():
        if isinstance(value, tuple) and len(value) > 1 and isinstance(value[1], TaskSpec) and value[1].frames:
            firsts.setdefault(value[1].sequence, set()).update(value[1].frames)
            if len(value) > 3:  # (run_task, spec, plan, *upstream tasks)
                specs[key] = value[1]
    rank = {seq: {f: i / len(fs) for i, f in enumerate(sorted(fs))} for seq, fs in firsts.items()}
    return {key: rank[spec.sequence][spec.frames[0]] for key, spec in specs.items()}


def frames_status(inst: Instance) -> dict[str, int]:
    st = inst.status()
    return {"done": int((st == DONE).sum()), "failed": int((st == FAILED).sum()), "missing": int((st == MISSING).sum())}
