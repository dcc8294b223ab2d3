"""Run, resume, sweep, inspect and export: the operations behind the CLI."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from totalcapture import DATA_MANIFEST as DATA_MANIFEST_NAME
from totalcapture import resource_path
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.errors import CorruptChunkError, InputError, StoreError, StoreFullError
from totalcapture.pipeline.engine.scheduling import TaskFailure, compute, validate_scheduler
from totalcapture.pipeline.engine.store import (
    DONE,
    ArtifactStore,
    Instance,
    InstanceLocks,
    _store_write_error,
    describe_holder,
    lock_table,
)
from totalcapture.pipeline.engine.store import STATUS as G_STATUS
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence
from totalcapture.pipeline.stages import KEYPOINT_STAGES, STAGES
from totalcapture.schemas.config import ConfigError, PipelineConfig
from totalcapture.schemas.data_manifest import DataManifest
from totalcapture.schemas.dataset import DatasetManifest, is_dataset_file
from totalcapture.schemas.keypoints import TOTAL_137

log = logging.getLogger(__name__)
DATA_MANIFEST = resource_path(DATA_MANIFEST_NAME)


def load_data_manifest() -> DataManifest:
    return DataManifest.load(DATA_MANIFEST)


def store_location(work: str) -> str:
    return work.rstrip("/") + "/store.zarr"


@dataclass
class RunResult:
    summary: G.RunSummary
    plan: G.Plan
    instances: dict[str, Instance]
    metrics: dict[str, dict[str, float]]
    people: dict[str, dict] = dataclasses.field(default_factory=dict)
    """Per sequence, the people the run counted, fitted and reported (`stages.people_count.people_report`)."""

    @property
    def ok(self) -> bool:
        return not self.summary.failed


def parse_frames(spec: str | None, all_frames: tuple[int, ...]) -> tuple[int, ...] | None:
    """'A:B' selects frame numbers A <= f < B ('A:' and ':B' allowed); None = all."""
    if spec is None:
        return None
    a, sep, b = spec.partition(":")
    if not sep:
        raise ValueError(f"--frames {spec!r}: expected A:B (frame numbers, B exclusive)")
    try:
        lo = int(a) if a else all_frames[0]
        hi = int(b) if b else all_frames[-1] + 1
    except ValueError:
        raise ValueError(f"--frames {spec!r}: A and B must be integers") from None
    sel = tuple(f for f in all_frames if lo <= f < hi)
    if not sel:
        raise ValueError(
            f"--frames {spec!r} selects no frame; the sequence has frames {all_frames[0]}..{all_frames[-1]}"
        )
    return sel


def load_sequences(source: str | Path, location: str) -> list[G.RunContext]:
    """The sequences of a run: one sequence directory, or every sequence of a dataset file (in its order).

    Whole-sequence problems (missing calibration, unknown cameras, ...) stop here, before any compute."""
    if is_dataset_file(source):
        try:
            ds = DatasetManifest.load(source)
        except InputError:
            raise
        except ValueError as exc:  # the schema's messages name the file and the field
            raise InputError(str(exc)) from exc
        out = []
        for entry in ds.sequences:
            try:
                manifest = discover_sequence(entry.path)
            except InputError as exc:
                raise InputError(f"{source}: sequence {entry.display_name!r}: {exc}") from exc
            out.append(G.RunContext(manifest.model_copy(update={"name": entry.display_name}), location))
        return out
    return [G.RunContext(discover_sequence(source), location)]


def run_pipeline(
    seq: str | Path,
    work: str,
    config: PipelineConfig | None = None,
    scheduler: str = "local",
    workers: int | None = None,
    frames: str | tuple[int, ...] | None = None,
    until: str | None = None,
    progress: bool = True,
    stages: list[G.Stage] | None = None,
) -> RunResult:
    """Plan and run the graph for a sequence directory or a dataset file (every sequence in one graph); out-of-date
    frames are computed, finished frames of unchanged instances never are. Before computing, the finished frames
    the run delivers (its last stages': `--until`'s) are checked cheaply (`check_delivery`) and damaged ones are
    recomputed with a warning. frames: 'A:B', or the frame numbers themselves."""
    validate_scheduler(scheduler)
    config = config or PipelineConfig()
    location = store_location(work)
    contexts = load_sequences(seq, location)
    counts = {}
    if not config.people_resolved and until != "detect":
        # ingest.max_people: auto -> the participants found (a pre-pass; sequences needing the detector get it first)
        from totalcapture.pipeline.stages.people_count import resolve_people

        config, counts = resolve_people(
            config,
            contexts,
            lambda cfg: run_pipeline(seq, work, cfg, scheduler, workers, frames, "detect", progress, stages),
        )
    store = ArtifactStore(location)
    if frames is None or isinstance(frames, str):
        wanted = {c.manifest.name: parse_frames(frames, c.manifest.frames) for c in contexts}
    else:
        wanted = {c.manifest.name: tuple(sorted(int(f) for f in frames)) for c in contexts}
    plan = G.plan(stages or STAGES, config, contexts, until, wanted)
    warn_detection_source(plan, config)
    warn_offsets_resolution(plan, config)
    with InstanceLocks(location) as locks:
        # planning against the store is serialized (a short lock); writing holds one lock per stage instance
        locks.acquire([SETUP_LOCK], wait_s=SETUP_WAIT_S)
        try:
            instances = G.ensure_instances(plan, store)
        except OSError as exc:
            raise _store_write_error(f"{location}: creating stage instances", exc) from exc
        graph, keys, cached = _graph_with_verified_inputs(plan, instances)
        locks.acquire(_written_instances(plan, graph, keys))
        locks.release([SETUP_LOCK])
        t0 = time.perf_counter()
        raw = compute(graph, keys, scheduler, workers, progress=progress, affinity=G.frame_affinity(graph))
        records = _task_records(raw, graph, plan, store)
    summary = G.RunSummary(records=records, cached=cached)
    for pi in plan.instances:
        summary.instance_keys.setdefault(pi.name, {})[pi.sequence] = pi.key
    summary.seconds = time.perf_counter() - t0
    try:
        for inst in instances.values():
            inst.set_attrs(last_run=_now())
    except OSError as exc:
        log.warning("%s: last-run times not recorded (%s)", location, exc.strerror or exc)
    metrics = stage_metrics(plan, instances)
    people = _people_report(counts, instances, config)
    _write_run_log(work, summary, metrics, scheduler, people)
    full = [r for r in records if r.status == G.FAILED and "no space left" in r.error]
    if full:
        raise StoreFullError(full[0].error.splitlines()[0] + f" ({len(full)} task(s) could not be written)")
    return RunResult(summary, plan, instances, metrics, people)


def warn_detection_source(plan: G.Plan, config: PipelineConfig) -> str | None:
    """Warn (once, for this run) where the plan fits an Adam whose detection targets were learned from another
    detection source than its sequences' (OpenPose files against the built-in detector:
    `pipeline.io.detection_source`), or where its detection targets for the built-in detector were learned at
    another image height than the detector runs on here (`resolution_mismatch`); returns the warning(s), or None."""
    from totalcapture.pipeline.io import detection_source as D

    fitted = [p for p in plan.instances if p.name.startswith(("fit_", "identity", "flow_"))]
    if not fitted or config.fit_torso.model != "adam":  # every fit stage fits the same model (PipelineConfig)
        return None
    model_file = config.fit_torso.model_file
    try:
        from totalcapture.pipeline.io.models import adam_model

        metadata = adam_model(
            None if model_file is None else model_file.path, None if model_file is None else model_file.sha256
        ).model.metadata
    except (OSError, ValueError) as exc:  # the fit stages report an unreadable model themselves
        log.debug("detection source of the Adam model not checked (%s)", exc)
        return None
    fitted_sequences = {p.sequence for p in fitted}
    all_sources = {n: s for n, s in D.plan_sources(plan, config.detect).items() if n in fitted_sequences}
    covered = metadata.get(D.DETECTOR_TARGETS_SOURCE_KEY)  # the fits of that detector's detections match its targets
    sources = all_sources
    if covered:
        sources = {n: s for n, s in all_sources.items() if D.family(s) != D.family(str(covered))}
    message = D.source_mismatch(D.targets_source(metadata), sources)
    if message:
        log.warning("%s", message)
    height = metadata.get(D.DETECTOR_IMAGE_HEIGHT_KEY) if covered else None
    detected = {n for n, s in all_sources.items() if D.family(s) == D.BUILTIN}
    if height and detected:
        heights = {n: h for n, h in D.plan_image_heights(plan).items() if n in detected}
        resolution = D.resolution_mismatch(float(height), heights)
        if resolution:
            log.warning("%s", resolution)
            message = resolution if message is None else f"{message}; {resolution}"
    return message


def warn_offsets_resolution(plan: G.Plan, config: PipelineConfig) -> str | None:
    """Warn (once, for this run) where `triangulate` takes the built-in detector's learned offsets
    (`triangulate.detector_offsets`) off its detections of images more than 25 % taller or shorter than the ones
    the offsets were learned on (`pipeline.io.detection_source.resolution_mismatch`); returns the warning, or None."""
    from totalcapture.pipeline.io import detection_source as D

    if not config.triangulate.detector_offsets:
        return None
    triangulated = {p.sequence for p in plan.instances_of("triangulate")}
    detected = {p.sequence for p in plan.instances_of("detect")} & triangulated
    if not detected:
        return None
    from totalcapture.pipeline.io.detector_offsets import detector_offsets_path, load_detector_offsets

    path = detector_offsets_path(config.triangulate)
    try:
        height = load_detector_offsets(path)[1].get("image_height_px")
    except InputError as exc:  # the triangulate stage reports an unreadable file itself
        log.debug("the detector offsets' resolution not checked (%s)", exc)
        return None
    if not height:
        return None
    heights = {n: h for n, h in D.plan_image_heights(plan).items() if n in detected}
    message = D.resolution_mismatch(
        float(height),
        heights,
        subject=f"the built-in detector's hand offsets ({path})",
        remedy="learn them at this resolution (`python -m totalcapture.pipeline.build.detector_offsets`, "
        "docs/capture.md) and set `triangulate: {detector_offsets_file: FILE}`; or `triangulate: {detector_offsets: "
        "[]}`",
    )
    if message:
        log.warning("%s", message)
    return message


def _people_report(counts: dict, instances: dict, config: PipelineConfig) -> dict[str, dict]:
    """`people_report` (participants, bystanders reported and not fitted, person-frames with too few views),
    each sequence's bystanders also logged; {} for a single-person run."""
    from totalcapture.pipeline.stages.people_count import people_lines, people_report

    try:
        people = people_report(counts, instances, config)
    except (CorruptChunkError, StoreError) as exc:  # a damaged ingest chunk: the figures are left out
        log.warning("people figures left out (%s)", exc)
        return {}
    for line in people_lines(people):
        log.info("%s", line)
    return people


SETUP_LOCK = "_planning"
SETUP_WAIT_S = 300.0
"""How long a run waits for another run's planning (seconds; planning takes well under that)."""


def _graph_with_verified_inputs(plan: G.Plan, instances: dict) -> tuple[dict, list[str], dict[str, int]]:
    """`G.build_graph`, after checking the finished frames the run delivers (`check_delivery`: checksums, not
    decoded) and decoding the cached frames its tasks will read: a damaged one (checksum mismatch, truncated,
    garbled or missing chunk) is marked not done with a warning, so this run recomputes it."""
    delivery_checked = False
    for _ in range(len(plan.instances) + 2):
        graph, keys, cached = G.build_graph(plan, instances)
        bad = 0
        if not delivery_checked:
            delivery_checked = True
            for (name, seq), index, reason in check_delivery(plan, instances, graph, keys):
                instances[(name, seq)].invalidate(index, f"damaged chunk ({reason})")
                bad += 1
            if bad:
                continue
        for (name, seq), indices in _cached_inputs(plan, graph, keys).items():
            inst = instances[(name, seq)]
            for index, reason in sorted(inst.verify(indices).items()):
                inst.invalidate(index, f"corrupt chunk ({reason})")
                bad += 1
        if not bad:
            return graph, keys, cached
    return graph, keys, cached


def delivered_instances(plan: G.Plan) -> list[G.PlannedInstance]:
    """The planned instances whose results the run is asked for: those no other planned instance reads (with
    `--until STAGE`, that stage's; without, the last stages: `flow_3`, `uncertainty`, ...)."""
    read: set[tuple[str, str | None]] = set()
    for pi in plan.instances:
        for inp in pi.stage.inputs.values():
            if inp.stage != "context":
                read |= {(up.name, up.sequence) for up in G._upstream_instances(plan, pi, inp)}
    return [pi for pi in plan.instances if (pi.name, pi.sequence) not in read]


def check_delivery(plan: G.Plan, instances: dict, graph: dict, keys: list[str]) -> list[tuple[tuple, int, str]]:
    """The damaged finished frames the run would deliver from the store: ((stage, sequence), index, what is
    wrong) for the requested frames of `delivered_instances` that the graph does not recompute anyway, checked
    with `Instance.check_chunks` (every chunk file exists, is long enough and matches its CRC-32C; nothing is
    decompressed)."""
    scheduled = _scheduled(plan, graph, keys)
    out = []
    t0, n = time.perf_counter(), 0
    for pi in delivered_instances(plan):
        k = (pi.name, pi.sequence)
        inst = instances[k]
        if pi.stage.kind == "reduction":
            want = np.ones(1, bool)
        else:
            frames = np.asarray(pi.context.manifest.frames)
            want = np.isin(frames, np.asarray(plan.requested[pi.sequence], dtype=frames.dtype))
        if k in scheduled:
            want &= ~scheduled[k]
        indices = np.flatnonzero(want)
        if indices.size:
            n += int(indices.size)
            out += [(k, index, reason) for index, reason in sorted(inst.check_chunks(indices).items())]
    log.debug("delivery check: %d finished frames checked in %.3f s, %d damaged", n, time.perf_counter() - t0, len(out))
    return out


def _scheduled(plan: G.Plan, graph: dict, keys: list[str]) -> dict[tuple[str, str | None], np.ndarray]:
    """(stage, sequence) -> (frame,) bool: the frames the graph's tasks compute ((1,) for a reduction)."""
    scheduled: dict[tuple[str, str | None], np.ndarray] = {}
    positions: dict[str | None, dict[int, int]] = {}  # sequence -> frame number -> index (built once per sequence)
    for spec in (graph[k][1] for k in keys):
        pi = plan.lookup(spec.stage, spec.sequence)
        n = 1 if spec.frames is None else len(pi.context.manifest.frames)
        mask = scheduled.setdefault((pi.name, pi.sequence), np.zeros(n, bool))
        if spec.frames is None:
            mask[0] = True
        elif len(spec.frames) == n:
            mask[:] = True
        else:
            if pi.sequence not in positions:
                positions[pi.sequence] = {f: i for i, f in enumerate(pi.context.manifest.frames)}
            index = positions[pi.sequence]
            mask[[index[f] for f in spec.frames]] = True
    return scheduled


def _cached_inputs(plan: G.Plan, graph: dict, keys: list[str]) -> dict[tuple[str, str | None], set[int]]:
    """(stage, sequence) -> indices of frames that scheduled tasks read without recomputing them."""
    scheduled = _scheduled(plan, graph, keys)
    reads: dict[tuple[str, str | None], np.ndarray] = {}
    for (name, seq), mask in scheduled.items():
        pi = plan.lookup(name, seq)
        for inp in pi.stage.inputs.values():
            if inp.stage == "context":
                continue
            for up in G._upstream_instances(plan, pi, inp):
                k = (up.name, up.sequence)
                un = 1 if up.stage.kind == "reduction" else len(up.context.manifest.frames)
                want = reads.setdefault(k, np.zeros(un, bool))
                if up.stage.kind == "reduction":
                    want[0] = True
                elif pi.stage.kind == "reduction":
                    want[:] = True
                else:
                    for off in inp.offsets:
                        want |= G._shifted(mask, off, False)
    out = {}
    for k, want in reads.items():
        own = scheduled.get(k)
        left = want & ~own if own is not None else want
        if left.any():
            out[k] = set(np.flatnonzero(left).tolist())
    return out


def _written_instances(plan: G.Plan, graph: dict, keys: list[str]) -> list[str]:
    """Lock names ('stage/key') of the instances the scheduled tasks write."""
    return sorted(
        {f"{spec.stage}/{plan.lookup(spec.stage, spec.sequence).key}" for spec in (graph[k][1] for k in keys)}
    )


def _task_records(raw: list, graph: dict, plan: G.Plan, store: ArtifactStore) -> list[G.TaskRecord]:
    """Task results as one record per frame; a task that never returned (its worker died: killed, out of memory)
    fails its frames that were not written yet (those it wrote are kept and counted done), and the tasks that
    depended on it are skipped."""
    out = []
    for item in raw:
        if not isinstance(item, TaskFailure):
            out.extend(item)
            continue
        spec = graph[item.key][1]
        frames = list(spec.frames) if spec.frames is not None else [None]
        culprit = getattr(item.error, "task", None)
        culprit = getattr(culprit, "key", culprit)
        if culprit is not None and str(culprit) != item.key:
            out += [
                G.TaskRecord(spec.stage, f, G.SKIPPED, 0.0, f"skipped: task {culprit} failed", spec.sequence)
                for f in frames
            ]
            continue
        text = (str(item.error).splitlines() or [""])[0][:300]
        pi = plan.lookup(spec.stage, spec.sequence)
        inst = store.instance(pi.name, pi.key)
        indices = [0] if spec.frames is None else [inst.frame_index(f) for f in spec.frames]
        status = inst.status()
        failed = []
        for f, i in zip(frames, indices):
            if status[i] == DONE:  # written before the worker died
                out.append(G.TaskRecord(spec.stage, f, DONE, 0.0, "", spec.sequence))
                continue
            where = spec.stage if f is None else f"{spec.stage}, frame {f}"
            if type(item.error).__name__ == "KilledWorker":
                message = (
                    f"{where}: the workers running this task died ({type(item.error).__name__}: {text}); "
                    "out of memory (see the workers' memory limit) or killed"
                )
            else:
                message = f"{where}: {type(item.error).__name__}: {text}"
            failed.append((i, message))
            out.append(G.TaskRecord(spec.stage, f, G.FAILED, 0.0, message, spec.sequence))
        if failed:
            inst.mark_failed_many([i for i, _ in failed], [m for _, m in failed])
            log.warning(
                "%s%s", failed[0][1], f" (and {len(failed) - 1} more frames of the block)" if len(failed) > 1 else ""
            )
    return out


def stage_metrics(plan: G.Plan, instances: dict) -> dict[str, dict[str, float]]:
    """Summary metrics per stage (of the first sequence's instance; per sequence as 'stage[seq]' in a dataset)."""
    out = {}
    several = len(plan.contexts) > 1
    for pi in plan.instances:
        if pi.stage.summarize is not None:
            inst = instances[(pi.name, pi.sequence)]
            name = f"{pi.name}[{pi.sequence}]" if several and pi.sequence else pi.name
            try:
                out[name] = pi.stage.summarize(inst, inst.status() == DONE)
            except CorruptChunkError as exc:  # a cached stage the run did not read: its figures are left out
                log.warning("%s: no summary figures (%s)", name, exc)
    if several:  # the plain stage name holds the first sequence's figures, as for a single sequence
        for pi in plan.instances:
            if f"{pi.name}[{pi.sequence}]" in out:
                out.setdefault(pi.name, out[f"{pi.name}[{pi.sequence}]"])
    return out


def _write_run_log(work: str, summary: G.RunSummary, metrics: dict, scheduler: str, people: dict | None = None) -> None:
    if "://" in work:
        return
    runs = Path(work) / "runs"
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    payload = {"scheduler": scheduler, **summary.to_json(), "metrics": metrics}
    if people:
        payload["people"] = people
    try:
        runs.mkdir(parents=True, exist_ok=True)
        (runs / f"run_{stamp}.json").write_text(json.dumps(payload, indent=1, default=float))
    except OSError as exc:  # a full or read-only disk: the store holds the results; the log is a convenience
        log.warning("%s: run log not written (%s)", runs, exc.strerror or exc)


def latest_run_log(work: str | Path | None) -> tuple[dict | None, str]:
    """The newest readable run log of a work folder (`_write_run_log`'s `runs/run_*.json`) and its file name, or
    (None, "") where there is none."""
    runs = None if work is None else Path(work) / "runs"
    if runs is None or not runs.is_dir():
        return None, ""
    for path in sorted(runs.glob("run_*.json"), reverse=True):
        try:
            return json.loads(path.read_text()), path.name
        except (OSError, ValueError):
            continue
    return None, ""


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def format_summary(result: RunResult) -> str:
    s = result.summary
    several = len(result.plan.contexts) > 1
    lines = [f"{'stage':<14} {'cached':>7} {'computed':>9} {'failed':>7} {'skipped':>8}  key"]
    for n in result.plan.stage_names:
        keys = sorted(set(s.instance_keys.get(n, {}).values()))
        key = keys[0] if len(keys) == 1 else f"{len(keys)} instances"
        lines.append(
            f"{n:<14} {s.cached.get(n, 0):>7} {s.count(n, DONE):>9} {s.count(n, G.FAILED):>7} "
            f"{s.count(n, G.SKIPPED):>8}  {key}"
        )
    for stage, m in result.metrics.items():
        if several and "[" not in stage:
            continue
        lines.append(f"{stage}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in m.items()))
    if result.people:
        from totalcapture.pipeline.stages.people_count import people_lines

        lines += people_lines(result.people)
    fails = [r for r in s.records if r.status == G.FAILED]
    if fails:
        lines.append(f"{len(fails)} task(s) failed:")
        lines += [f"  {r.error.splitlines()[0]}" for r in fails[:20]]
        if len(fails) > 20:
            lines.append(f"  ... and {len(fails) - 20} more (see `totalcapture status`)")
    lines.append(f"wall time {s.seconds:.1f} s")
    return "\n".join(lines)


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


# ------------------------------------------------------------------------------------------------ outputs
def _stage_named(name: str) -> G.Stage:
    for s in STAGES:
        if s.name == name:
            return s
    raise StoreError(f"no stage named {name!r} (stages: {[s.name for s in STAGES]})")


def has_output(inst: Instance, name: str) -> bool:
    """Whether frames of `inst` can give `name`: stored, or derived from what is stored."""
    if name in inst.stored_names:
        return True
    try:
        return name in _stage_named(inst.stage).derived
    except StoreError:
        return False


def read_output(inst: Instance, name: str, index: int) -> np.ndarray:
    """Finished frame `index` of output `name` of a stage instance: read, or derived (a fit's vertices from its
    parameters, a point cloud from its file) when the instance does not store it."""
    if name in inst.stored_names:
        return inst.read_frame(name, index)
    stage = _stage_named(inst.stage)
    if name not in stage.derived:
        raise StoreError(f"{inst.path}: no array {name!r} (arrays: {inst.array_names()})")
    config = type(getattr(PipelineConfig(), stage.config_section)).model_validate(inst.attrs["config"])
    context = None
    if stage.files is not None:  # derived from the sequence's files: find them where the run read them
        context = _sequence_context(inst.attrs.get("sequence"), inst.store.location)
    return G.derive_frame(stage, inst, index, context, config, lambda n: inst.read_frame(n, index))[name]


def _sequence_context(root, location: str) -> G.RunContext:
    key = (str(root), location)
    if key not in _CONTEXTS:
        try:
            _CONTEXTS[key] = G.RunContext(discover_sequence(root), location)
        except Exception as exc:
            raise StoreError(
                f"{root}: the sequence this stage read cannot be opened ({exc}); its derived outputs "
                "are recomputed from its files"
            ) from exc
    return _CONTEXTS[key]


_CONTEXTS: dict[tuple[str, str], G.RunContext] = {}


# ------------------------------------------------------------------------------------------------ damage on read
READ_REPAIRS = 4
"""How many damaged instances one read (`recovering`) recomputes before it gives up and names the repair."""


def recovering(fn, *args, **kwargs):
    """`fn(*args, **kwargs)` (an export, an evaluation, a report), recomputing damaged chunks it meets: on a
    `CorruptChunkError` that names its damage (`Damage`: a finished frame's chunk truncated, garbled or deleted),
    the frames are recomputed from their inputs in the store where they are all there (`recompute_damaged`, with
    warnings that say so) and `fn` is called again; otherwise the error is raised, naming the stage, instance,
    frames and array, why they were not recomputed here, and the repair commands."""
    done: set[tuple] = set()
    while True:
        try:
            return fn(*args, **kwargs)
        except CorruptChunkError as exc:
            damage = getattr(exc, "damage", None)
            if damage is None:
                raise
            what = (damage.stage, damage.key, damage.array, damage.frames)
            why = "it was recomputed once already" if what in done else None
            if why is None and len(done) >= READ_REPAIRS:
                why = f"{READ_REPAIRS} damaged instances were recomputed already"
            if why is None:
                why = recompute_damaged(damage)
            if why is not None:
                err = CorruptChunkError(damage.message(note=f"not recomputed here ({why})"))
                err.damage = damage  # type: ignore[attr-defined]
                raise err from exc
            done.add(what)


def recompute_damaged(damage) -> str | None:
    """Recompute the damaged frames of `damage` (a `Damage`) in place when what they were computed from is in the
    store: the sequence they were computed from is still readable, the run's options rebuild from the instances'
    own config sections to the same instance key, and every other frame they need is finished and up to date.
    Returns None when they were recomputed (logged), else why not."""
    from totalcapture.pipeline.engine.store import Damage

    assert isinstance(damage, Damage)
    if damage.sequence is None:
        return "a dataset's stage"
    try:
        store = ArtifactStore(damage.location)  # writable: the recomputed frames are written in place
        inst = store.instance(damage.stage, damage.key)
        config = _config_of_instance(store, inst)
        contexts = load_sequences(damage.sequence, damage.location)
    except (InputError, StoreError, ValueError, OSError) as exc:
        return f"its inputs cannot be read: {str(exc).splitlines()[0][:200]}"
    if len(contexts) != 1 or contexts[0].manifest.name != (damage.sequence_name or contexts[0].manifest.name):
        return f"{damage.sequence} is not the sequence it was computed from"
    name = contexts[0].manifest.name
    bad = inst.check_chunks() | dict(damage.bad)  # every damaged frame of the instance, recomputed at once
    frames = None if inst.is_reduction else tuple(int(inst.frames[i]) for i in sorted(bad))
    try:
        plan = G.plan(STAGES, config, contexts, damage.stage, None if frames is None else {name: frames})
    except (ValueError, InputError) as exc:
        return f"its stage cannot be planned again ({str(exc).splitlines()[0][:200]})"
    if plan.lookup(damage.stage, name).key != damage.key:
        return "the options of the run that computed it cannot be rebuilt from the store"
    missing = [pi.name for pi in plan.instances if not store.has_instance(pi.name, pi.key)]
    if missing:
        return f"its inputs are not in the store (no instance of {', '.join(missing)})"
    instances = {(pi.name, pi.sequence): store.instance(pi.name, pi.key) for pi in plan.instances}
    _, keys, _ = G.build_graph(plan, instances)
    if keys:  # with the damaged frames still marked done, nothing may be out of date
        return f"{len(keys)} other task(s) of its inputs are out of date or missing (the sequence changed?)"
    t0 = time.perf_counter()
    try:
        for index, reason in sorted(bad.items()):
            inst.invalidate(index, f"damaged chunk ({reason}) found when read")
        result = run_pipeline(
            damage.sequence, damage.work, config, "synchronous", frames=frames, until=damage.stage, progress=False
        )
    except (StoreError, InputError, ValueError, OSError) as exc:
        return f"the recomputation failed: {str(exc).splitlines()[0][:200]}"
    if not result.ok:
        return f"the recomputation failed: {result.summary.failed[0].error.splitlines()[0][:200]}"
    log.warning(
        "%s/%s: recomputed %s from its inputs in the store (%.1f s)",
        damage.location,
        inst.path,
        dataclasses.replace(damage, frames=frames or ()).what,
        time.perf_counter() - t0,
    )
    return None


def raise_damage(inst: Instance, indices=None, names: list[str] | None = None) -> None:
    """Raise the `CorruptChunkError` (with its `Damage`) of the first array of `inst` whose finished frames among
    `indices` (default: all) have a damaged chunk (`Instance.check_chunks`); nothing when there is none."""
    bad = inst.check_chunks(indices, names)
    if bad:
        array = next(iter(bad.values())).split(":", 1)[0]
        raise inst.damaged(array, {i: r for i, r in bad.items() if r.startswith(array + ":")})


def _config_of_instance(store: ArtifactStore, inst: Instance) -> PipelineConfig:
    """The pipeline config of the run that computed `inst`, as far as its cache key goes: the config section of
    every instance it was computed from (each instance keeps its own in its attributes)."""
    sections: dict[str, dict] = {}
    todo, seen = [inst], set()
    while todo:
        i = todo.pop()
        if i.path in seen:
            continue
        seen.add(i.path)
        sections[_stage_named(i.stage).config_section] = i.attrs.get("config", {})
        for up, key in (i.attrs.get("upstream") or {}).items():
            if up != "sequence" and isinstance(key, str) and store.has_instance(up, key):
                todo.append(store.instance(up, key))
    try:
        return PipelineConfig.model_validate(sections)
    except Exception as exc:  # pydantic's ValidationError: the stored sections do not form a config
        raise ValueError(f"the stored config sections do not validate ({str(exc).splitlines()[0]})") from exc


# ------------------------------------------------------------------------------------------------ status
def status_table(work: str) -> str:
    location = store_location(work)
    if "://" not in location and not Path(location).exists():
        raise StoreError(f"{location}: no artifact store here (run `totalcapture run` first)")
    if "://" not in location and not (Path(location) / "zarr.json").exists():
        return f"{location}: (no stage instances: a run was stopped before it created the store)"
    store = ArtifactStore(location, create=False)
    lines = [
        f"{'stage':<14} {'sequence':<16} {'key':<17} {'frames':>6} {'done':>6} {'failed':>6} {'missing':>7}  "
        "last run / config"
    ]
    for inst in store.instances():
        st = G.frames_status(inst)
        attrs = inst.attrs
        cfg = json.dumps(attrs.get("config", {}), separators=(",", ":"))
        seq = attrs.get("sequence_name") or ("(dataset)" if isinstance(attrs.get("sequence"), list) else "-")
        size = "reduce" if inst.is_reduction else len(inst.frames)
        lines.append(
            f"{inst.stage:<14} {seq:<16} {inst.key:<17} {size:>6} {st['done']:>6} {st['failed']:>6} "
            f"{st['missing']:>7}  {attrs.get('last_run', '-')} {cfg[:80]}"
        )
        for frame, err in list(inst.errors().items())[:5]:
            lines.append(f"    failed frame {frame}: {err.splitlines()[0][:150]}")
    if len(lines) == 1:
        lines.append("(no stage instances)")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ verify
def verify_store(work: str, repair: bool = False) -> tuple[str, int]:
    """Decode every chunk of every finished frame (checksums), list locks; `repair` marks corrupt frames not done
    (the next run recomputes them) and removes locks of dead runs. Returns (report, number of corrupt frames)."""
    location = store_location(work)
    if "://" not in location and not Path(location).exists():
        raise StoreError(f"{location}: no artifact store here (run `totalcapture run` first)")
    store = ArtifactStore(location, create=repair, check_writable=repair)
    lines, n_bad, n_frames = [], 0, 0
    for inst in store.instances():
        try:
            bad = inst.verify()
            n_frames += int((inst.status() == DONE).sum())
        except StoreError as exc:  # the status itself is unreadable
            lines.append(f"CORRUPT {inst.path}: {exc}")
            n_bad += 1
            if repair:
                inst.group[G_STATUS][:] = 0
                lines.append(f"  repaired: every frame of {inst.path} will be recomputed")
            continue
        for index, reason in sorted(bad.items()):
            frame = "reduction" if inst.is_reduction else f"frame {inst.frames[index]}"
            lines.append(f"CORRUPT {inst.path} {frame}: {reason}")
            if repair:
                inst.invalidate(index, f"corrupt chunk ({reason})")
        n_bad += len(bad)
    for name, info, alive in lock_table(location):
        lines.append(f"LOCK {name}: {'held by' if alive else 'stale, of a dead'} {describe_holder(info)}")
        if repair and not alive:
            InstanceLocks(location).files.remove(name)
            lines.append(f"  removed the stale lock {name}")
    verdict = "ok" if not n_bad else ("repaired" if repair else "CORRUPT (run `totalcapture verify WORK --repair`)")
    lines.append(
        f"{location}: {len(store.instances())} stage instances, {n_frames} finished frames checked, "
        f"{n_bad} corrupt: {verdict}"
    )
    return "\n".join(lines), n_bad


# ------------------------------------------------------------------------------------------------ sweep
def parse_set(spec: str, config: PipelineConfig) -> tuple[str, str, list]:
    """'stage.param=v1,v2' (param may be nested: 'fit_icp.weights.sigma_icp') -> (stage, param, values), every
    value validated against the config model before anything runs."""
    path, sep, values = spec.partition("=")
    stage, dot, param = path.partition(".")
    if not sep or not dot or not values:
        raise ConfigError(f"--set {spec!r}: expected stage.param=v1,v2,...")
    if stage not in PipelineConfig.model_fields:
        raise ConfigError(f"--set {spec!r}: unknown stage {stage!r}; stages: {list(PipelineConfig.model_fields)}")
    section = getattr(config, stage)
    walked = stage
    for name in param.split("."):
        fields = type(section).model_fields if hasattr(type(section), "model_fields") else {}
        if name not in fields:
            raise ConfigError(f"--set {spec!r}: {walked} has no parameter {name!r}; known: {list(fields)}")
        section, walked = getattr(section, name), f"{walked}.{name}"
    import yaml

    parsed = [yaml.safe_load(v) for v in values.split(",")]
    for v in parsed:
        with_value(config, stage, param, v)
    return stage, param, parsed


def with_value(config: PipelineConfig, stage: str, param: str, value) -> PipelineConfig:
    from pydantic import ValidationError

    data = config.model_dump(mode="json")
    node = data[stage]
    *parents, leaf = param.split(".")
    for name in parents:
        node = node[name]
    node[leaf] = value
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"--set {stage}.{param}={value!r}: {exc.errors()[0]['msg']}") from exc


def run_sweep(
    seq, work, spec: str, config: PipelineConfig | None = None, until: str | None = None, **run_kwargs
) -> tuple[str, list[RunResult]]:
    """Run the graph once per value, up to `until` (default: the last stage configured by the swept section that
    writes keypoints, else its last stage); the table shows `until`'s summary metrics."""
    config = config or PipelineConfig()
    section, param, values = parse_set(spec, config)
    of_section = [s.name for s in STAGES if s.config_section == section]
    fits = [s for s in of_section if s in KEYPOINT_STAGES]  # `flow`: flow_3, not joint_uncertainty (same section)
    stage = until or (fits or of_section)[-1]
    results = []
    for v in values:
        results.append(run_pipeline(seq, work, with_value(config, section, param, v), until=stage, **run_kwargs))
    metric_names: list[str] = []
    for r in results:
        for k in r.metrics.get(stage, {}):
            if k not in metric_names:
                metric_names.append(k)
    head = f"{param:<20} {'key':<17} {'computed':>8} {'failed':>6} " + " ".join(f"{m:>14}" for m in metric_names)
    lines = [head]
    for v, r in zip(values, results):
        m = r.metrics.get(stage, {})
        s = r.summary
        lines.append(
            f"{v!s:<20} {s.keys[stage]:<17} {sum(s.count(n, DONE) for n in s.keys):>8} {len(s.failed):>6} "
            + " ".join(f"{_fmt(m.get(k, float('nan'))):>14}" for k in metric_names)
        )
    return "\n".join(lines), results


# ------------------------------------------------------------------------------------------------ export
def latest_instance(store: ArtifactStore, stage: str, key: str | None = None, sequence: str | None = None) -> Instance:
    """The most recently run instance of `stage` (of `sequence`, in a dataset store)."""
    insts = store.instances(stage)
    if key is not None:
        insts = [i for i in insts if i.key == key]
    if sequence is not None:
        insts = [i for i in insts if i.attrs.get("sequence_name") == sequence]
    else:
        names = sorted({i.attrs.get("sequence_name") for i in insts if i.attrs.get("sequence_name")})
        if len(names) > 1:
            raise StoreError(
                f"{store.location}: stage {stage!r} has instances for several sequences {names}; choose one with "
                "--sequence NAME"
            )
    if not insts:
        what = f" with key {key}" if key else ""
        what += f" for sequence {sequence!r}" if sequence else ""
        raise StoreError(f"{store.location}: no instance of stage {stage!r}{what}")
    return max(insts, key=lambda i: (i.attrs.get("last_run") or "", i.attrs.get("created") or ""))


def resolve_stage_name(name: str) -> str:
    """'fit_icp' -> its last pass ('fit_icp_2'); 'fit_icp:1' -> 'fit_icp_1'; other names unchanged."""
    base, _, number = name.partition(":")
    passes = sorted(s.name for s in STAGES if s.name.startswith(base + "_") and s.name[len(base) + 1 :].isdigit())
    if number:
        chosen = f"{base}_{number}"
        if chosen not in passes:
            raise ValueError(f"--stage {name!r}: no pass {number}; passes: {passes or 'none'}")
        return chosen
    if base not in {s.name for s in STAGES} and passes:
        return passes[-1]
    return base


EXPORT_FORMATS = ("ply", "obj", "glb", "bvh", "trc", "c3d", "easymocap", "params")
"""`totalcapture export --format` choices: ply / obj = keypoints3d.npz + one mesh per frame (the default);
glb = animated skinned glTF; bvh = skeleton motion; trc / c3d = marker trajectories; easymocap = EasyMocap
keypoints3d (+ params for fit stages) JSON; params = per-frame model parameters (.npz)."""
MODEL_FORMATS = ("glb", "bvh", "params")
"""Formats that need a fitted model (a fit stage's params)."""


def parse_formats(spec: str | None) -> tuple[str, ...]:
    """'glb,bvh' -> ('glb', 'bvh'); None -> ('ply',). Errors list the choices."""
    names = tuple(dict.fromkeys(x.strip() for x in (spec or "ply").split(",") if x.strip()))
    bad = [n for n in names if n not in EXPORT_FORMATS]
    if bad or not names:
        raise ValueError(
            f"--format {spec!r}: unknown {bad or 'empty'}; choose from {', '.join(EXPORT_FORMATS)} "
            "(comma-separated for several)"
        )
    if "ply" in names and "obj" in names:
        raise ValueError("--format: choose one mesh format, ply or obj")
    return names


def _sequence_fps(inst: Instance) -> float | None:
    seq = inst.attrs.get("sequence")
    if not seq:
        return None
    try:
        return float(discover_sequence(seq).fps)
    except Exception as exc:  # the sequence may have moved since the run
        log.warning("%s: frame rate unavailable (%s); using 30 fps (set --fps)", seq, exc)
        return None


def export_stage(
    work: str,
    stage: str,
    out: str | Path | None = None,
    key: str | None = None,
    mesh_format: str | None = "ply",
    sequence: str | None = None,
    *,
    force: bool = False,
    frames: str | None = None,
    fps: float | None = None,
    person: str | int | None = None,
) -> dict[str, Path]:
    """`_export_stage` (the formats, below), `recovering` from damaged chunks: the exported frames' chunks are
    checked first (`Instance.check_chunks`), and damaged frames are recomputed from their inputs, or named with the
    repair commands, before anything is written."""
    return recovering(
        _export_stage, work, stage, out, key, mesh_format, sequence, force=force, frames=frames, fps=fps, person=person
    )


def _export_stage(
    work: str,
    stage: str,
    out: str | Path | None = None,
    key: str | None = None,
    mesh_format: str | None = "ply",
    sequence: str | None = None,
    *,
    force: bool = False,
    frames: str | None = None,
    fps: float | None = None,
    person: str | int | None = None,
) -> dict[str, Path]:
    """Write a stage's results in `mesh_format` (one of `EXPORT_FORMATS`, or several comma-separated).

    ply / obj (the default): `keypoints3d.npz` (docs/formats.md#export-formats: frames, body25, hand_left, hand_right, face70;
    metres, world frame, NaN = missing) and, for fit stages, `meshes/mesh_<frame:08d>.<ply|obj>` (rewritten on
    every export, as `totalcapture demo` does). The other formats never overwrite a file without `force`:
    `<stage>.glb`, `<stage>.bvh`, `keypoints3d.trc`, `keypoints3d.c3d`, `easymocap/`, `params.npz`.
    frames: 'A:B' selects frame numbers A <= f < B; fps: frame rate (default: the sequence's, else 30).
    Default `out`: WORK/results/<stage>. Returns the written paths by kind.

    Several person slots (`ingest.max_people` > 1): `person` 'all' / None exports every slot holding a person in
    an exported frame (empty slots are skipped with a log line), an int only that slot. `keypoints3d.npz` then has
    a person axis ((frame, person, keypoint, 3), `persons` (person,) the slot numbers) and every other file is
    written per person under `person_<k>/` (kinds `<kind>_person<k>`). One slot: `person` may be 0 or 'all'.
    """
    from totalcapture.pipeline.io.export_people import person_dir_name, select_persons
    from totalcapture.pipeline.io.params import ExportError

    stage = resolve_stage_name(stage)
    if stage not in KEYPOINT_STAGES:
        raise ValueError(f"--stage {stage!r} produces no 3D keypoints or meshes; exportable: {sorted(KEYPOINT_STAGES)}")
    formats = parse_formats(mesh_format) if mesh_format is not None else ()
    store = ArtifactStore(store_location(work), create=False)
    inst = latest_instance(store, stage, key, sequence)
    done = inst.status() == DONE
    if not done.any():
        raise StoreError(f"{inst.path}: no finished frame to export")
    all_frames = np.asarray(inst.frames)
    if frames is not None:
        chosen = parse_frames(frames, tuple(int(f) for f in all_frames))
        done &= np.isin(all_frames, chosen)
        if not done.any():
            raise ExportError(f"--frames {frames!r}: no finished frame of {inst.path} in that range")
    idx = np.flatnonzero(done)
    raise_damage(inst, idx)
    frame_numbers = all_frames[idx]
    kp_people = inst.read_all(KEYPOINT_STAGES[stage])[idx]  # (frame, person, keypoint, xyz[c])
    std_people = joint_std_of(store, inst, frame_numbers)  # (frame, person, keypoint, 3) or None
    persons = select_persons(kp_people, person, str(inst.path))
    several = kp_people.shape[1] > 1
    has_model = "params" in inst.array_names() and has_output(inst, "vertices")
    if any(f in MODEL_FORMATS for f in formats) and not has_model:
        need = [f for f in formats if f in MODEL_FORMATS]
        raise ExportError(
            f"--stage {stage!r} has no meshes or model parameters; --format {','.join(need)} "
            f"needs a fit stage ({', '.join(s for s in KEYPOINT_STAGES if s != 'triangulate')})"
        )
    default = Path(work) / "results" / stage if sequence is None else Path(work) / "results" / sequence / stage
    out = Path(out) if out is not None else default
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    if several and any(f in ("ply", "obj") for f in formats):
        written["keypoints"] = _write_keypoints_npz(
            out / "keypoints3d.npz",
            kp_people[:, persons],
            frame_numbers,
            persons,
            None if std_people is None else std_people[:, persons],
        )
    for k in persons:
        files = _export_person(
            inst,
            stage,
            out / person_dir_name(k) if several else out,
            formats,
            kp_people[:, k],
            idx,
            frame_numbers,
            k,
            has_model,
            fps,
            force,
            write_npz=not several,
            std=None if std_people is None else std_people[:, k],
        )
        written.update({f"{kind}_person{k}" if several else kind: path for kind, path in files.items()})
    return written


def joint_std_of(store: ArtifactStore, inst: Instance, frame_numbers: np.ndarray) -> np.ndarray | None:
    """The `joint_uncertainty` stage's per-axis std (frame, person, 137, 3) metres of the fit instance `inst` at
    `frame_numbers` (NaN where that frame is not done), or None when `inst` is not of the fit stage it reads
    (`flow_3`) or no instance of it was computed from `inst`. The most recently run such instance is used."""
    fit_stage = next(s.inputs["params"].stage for s in STAGES if s.name == "joint_uncertainty")
    if inst.stage != fit_stage:
        return None
    found = [
        i for i in store.instances("joint_uncertainty") if (i.attrs.get("upstream") or {}).get(inst.stage) == inst.key
    ]
    if not found:
        return None
    unc = max(found, key=lambda i: (i.attrs.get("last_run") or "", i.attrs.get("created") or ""))
    done = unc.status() == DONE
    if not done.any():
        return None
    rows = {int(f): r for r, f in enumerate(unc.frames)}
    std_all = unc.read_all("std")
    out = np.full((len(frame_numbers), *std_all.shape[1:]), np.nan, np.float32)
    for i, f in enumerate(frame_numbers):
        r = rows.get(int(f))
        if r is not None and done[r]:
            out[i] = std_all[r]
    log.info("export: per-axis joint std from %s", unc.path)
    return out


def _write_keypoints_npz(
    path: Path,
    kp: np.ndarray,
    frame_numbers: np.ndarray,
    persons: list[int] | None = None,
    std: np.ndarray | None = None,
) -> Path:
    """keypoints3d.npz of kp (frame, [person,] 137, xyz[c]); with `persons`, the arrays keep the person axis; with
    `std` (frame, [person,] 137, 3) metres, `<group>_std` arrays beside each group (per-axis std, world frame)."""
    arrays = {"frames": frame_numbers.astype(np.int64)}
    if persons is not None:
        arrays["persons"] = np.asarray(persons, np.int64)
    for name, sl in TOTAL_137.slices.items():
        arrays[name] = kp[..., sl, :3].astype(np.float64)
        if kp.shape[-1] == 4:
            arrays[f"{name}_confidence"] = kp[..., sl, 3].astype(np.float32)
        if std is not None:
            arrays[f"{name}_std"] = std[..., sl, :].astype(np.float32)
    np.savez_compressed(path, **arrays)
    return path


def _export_person(
    inst,
    stage: str,
    out: Path,
    formats: tuple[str, ...],
    kp_all: np.ndarray,
    idx: np.ndarray,
    frame_numbers: np.ndarray,
    person: int,
    has_model: bool,
    fps: float | None,
    force: bool,
    write_npz: bool,
    std: np.ndarray | None = None,
) -> dict[str, Path]:
    """The files of one person slot under `out`: kp_all (frame, 137, xyz[c]) of the exported frames `idx`; `std`
    (frame, 137, 3) metres, the joints' per-axis std (`joint_std_of`), goes into keypoints3d.npz, the glb's
    extras and `keypoints3d_std.trc`."""
    confidence = kp_all[:, :, 3].astype(np.float64) if kp_all.shape[-1] == 4 else None
    keypoints = kp_all[:, :, :3].astype(np.float64)
    rate = fps or _sequence_fps(inst)
    written: dict[str, Path] = {}
    out.mkdir(parents=True, exist_ok=True)
    motion = None
    if has_model and any(f in MODEL_FORMATS or f == "easymocap" for f in formats):
        from totalcapture.pipeline.io.params import Motion, motion_of_instance

        full = motion_of_instance(inst, rate, person)
        keep = np.isin(full.frames, frame_numbers)
        motion = Motion(full.model, full.frames[keep], full.params[keep], full.fps, full.model_config)
    rate = rate or 30.0
    for fmt in formats:
        t0 = time.perf_counter()
        if fmt in ("ply", "obj"):
            if write_npz:
                written["keypoints"] = _write_keypoints_npz(out / "keypoints3d.npz", kp_all, frame_numbers, std=std)
            if has_model:
                from totalcapture.pipeline.io.meshes import write_mesh
                from totalcapture.pipeline.io.models import model_of_config

                model, _ = model_of_config(inst.attrs["config"])
                mesh_dir = out / "meshes"
                mesh_dir.mkdir(exist_ok=True)
                for i, f in zip(idx, frame_numbers):
                    verts = read_output(inst, "vertices", int(i))[person]
                    if write_npz or np.isfinite(verts).all():  # several people: no mesh where the slot is empty
                        write_mesh(mesh_dir / layout.mesh_file_name(f, fmt), verts, model.faces)
                written["meshes"] = mesh_dir
        elif fmt == "glb":
            from totalcapture.pipeline.io.export_gltf import write_glb

            motion_std = None
            if std is not None:  # the motion's frames are the exported frames with parameters
                motion_std = std[np.searchsorted(frame_numbers, motion.frames)]
            written["glb"] = write_glb(out / f"{stage}.glb", motion, force=force, keypoint_std=motion_std).path
        elif fmt == "bvh":
            from totalcapture.pipeline.io.export_bvh import write_bvh

            written["bvh"] = write_bvh(out / f"{stage}.bvh", motion, force=force)
        elif fmt == "params":
            from totalcapture.pipeline.io.params import write_params_npz

            written["params"] = write_params_npz(out / "params.npz", motion, force=force)
        elif fmt == "trc":
            from totalcapture.pipeline.io.export_mocap import write_trc

            written["trc"] = write_trc(out / "keypoints3d.trc", keypoints, frame_numbers, rate, force=force)
            if std is not None:
                from totalcapture.pipeline.io.export_mocap import write_trc_std

                written["trc_std"] = write_trc_std(out / "keypoints3d_std.trc", std, frame_numbers, rate, force=force)
        elif fmt == "c3d":
            from totalcapture.pipeline.io.export_mocap import write_c3d

            written["c3d"] = write_c3d(out / "keypoints3d.c3d", keypoints, frame_numbers, rate, force=force)
        elif fmt == "easymocap":
            from totalcapture.pipeline.io.export_mocap import write_easymocap

            written.update(write_easymocap(out / "easymocap", keypoints, frame_numbers, confidence, motion, force))
        log.info("export %s%s: %.2f s", fmt, f" (person {person})" if not write_npz else "", time.perf_counter() - t0)
    return written


def check_sequence(seq: str | Path) -> str:
    if is_dataset_file(seq):
        return "\n".join(_check_one(c.manifest) for c in load_sequences(seq, ""))
    return _check_one(discover_sequence(seq))


def _check_one(m) -> str:
    return (
        f"{m.name}: {len(m.frames)} frames ({m.frames[0]}..{m.frames[-1]}), {len(m.rig.fit_cameras)} fitting and "
        f"{len(m.rig.eval_cameras)} evaluation cameras, units {m.units}, {m.detection_files} OpenPose files "
        f"({m.missing_detection_files} missing)"
    )
