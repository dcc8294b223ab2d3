"""`totalcapture adam build`: run the Adam build over a dataset and write the model file (paper §5).

The build is the pipeline's own graph (`adam: {build: true}`): the Frankenstein fits of every training sequence, the
learned detection targets (`adam_targets`), the clothes-and-hair offsets (`adam_delta`) and the shape space
(`adam_shape`), all cached in the work folder (a rerun reuses them). The model is then assembled from those two
reductions (`tasks.models.adam.build_adam`, a second or two) and written with `pipeline.io.model_files.save_adam`.

With `anchor="truth"` (`--anchor truth`, a simulated population) the meshes the targets are learned on come from fits
of the population's truth (`pipeline.sim.truth_detections`: its keypoints projected exactly, in `WORK/truth`), and
the detections from the build's own config (e.g. the built-in detector) triangulated: fits of a detector's own
detections follow its offsets (hands 5-17 mm short along each bone under MediaPipe), so targets learned on them
learn little of those offsets. The shape space then comes from the truth fits too.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.store import DONE
from totalcapture.schemas.config import PipelineConfig

log = logging.getLogger(__name__)


def adam_from_instances(targets, shape, base_name: str, metadata: dict | None = None, learned_targets: bool = True):
    """The `tasks.models.adam.Adam` of finished `adam_targets` (a store `Instance`, or `anchored_targets`' arrays)
    and `adam_shape` instances (store `Instance`s) built
    on the bundled model `base_name` (the fit stages' model); without `learned_targets` it keeps the base's
    hand-made keypoints (for measuring what the learned ones change)."""
    from totalcapture.pipeline.io.models import get_model
    from totalcapture.tasks.models.adam import build_adam, seam_loops_of

    for inst, name in ((targets, "adam_targets"), (shape, "adam_shape")):
        if not isinstance(inst, dict) and (inst is None or inst.status()[0] != DONE):
            raise ValueError(f"{name} has not finished: no Adam model to write (see the run summary)")
    read, targets_key = (
        (targets.__getitem__, targets["key"]) if isinstance(targets, dict) else (targets.read_reduction, targets.key)
    )
    base, fm = get_model(base_name)
    seams = seam_loops_of(fm) if fm is not None else {}
    info = {
        "subjects_used": int(np.count_nonzero(shape.read_reduction("sequence_meshes"))),
        "meshes": int(shape.read_reduction("sequence_meshes").sum()),
        "targets_key": targets_key,
        "shape_key": shape.key,
        **(metadata or {}),
    }
    return build_adam(
        base,
        seams,
        shape.read_reduction("mean"),
        shape.read_reduction("components"),
        shape.read_reduction("stddev"),
        shape.read_reduction("explained_variance_ratio"),
        (read("vertex_index"), read("weight"), read("learned")) if learned_targets else None,
        metadata=info,
    )


def build_adam_file(
    dataset: str | Path,
    work: str,
    out: str | Path,
    config: PipelineConfig | None = None,
    scheduler: str = "local",
    workers: int | None = None,
    progress: bool = True,
    learned_targets: bool = True,
    anchor: str = "fits",
):
    """Run the build over `dataset` (a dataset.yaml) in `work` and write the Adam model to `out`.

    `anchor`: "fits" learns the targets on the build's own fits; "truth" on fits of the population's truth
    (`_build_anchored`; every sequence needs `gt/keypoints3d.npz`, as `simulate-dataset` writes).

    `config` (default: the defaults) gets `adam.build` switched on, and fits `adam.model` (the Frankenstein, not the
    default Adam) in every fit stage. The model's metadata records the source of the
    detections its targets were learned from (`pipeline.io.detection_source.targets_metadata`: the built-in
    detector with its version where the build ran `detect`, e.g. with `detect: {mode: always}`, else the OpenPose
    files). Returns (path written, the `Adam`, the two run
    results). Raises ValueError when a build stage did not finish (its error is in the run summary)."""
    from totalcapture.pipeline.engine.runner import run_pipeline, with_value
    from totalcapture.pipeline.io.detection_source import TARGETS_SOURCE_KEY, plan_targets_metadata
    from totalcapture.pipeline.io.model_files import save_adam

    config = config or PipelineConfig()
    if config.fit_icp.model != config.adam.model:
        config = config.with_model(config.adam.model)  # the build learns from fits of `adam.model` (the Frankenstein)
    config = with_value(config, "adam", "build", True)
    if anchor == "truth":
        return _build_anchored(dataset, work, out, config, scheduler, workers, progress, learned_targets)
    if anchor != "fits":
        raise ValueError(f"anchor: {anchor!r}; expected 'fits' or 'truth'")
    results = []
    for until in ("adam_targets", "adam_shape"):
        results.append(run_pipeline(dataset, work, config, scheduler, workers, until=until, progress=progress))
    targets = results[0].instances.get(("adam_targets", None))
    shape = results[1].instances.get(("adam_shape", None))
    meta = {
        "dataset": str(Path(dataset).resolve()),
        "components_config": config.adam.shape.components,
        **plan_targets_metadata(results[0].plan, config.detect, learned_targets),
    }
    log.info("adam build: detection targets from %s", meta[TARGETS_SOURCE_KEY])
    adam = adam_from_instances(targets, shape, config.adam.model, meta, learned_targets)
    path = save_adam(out, adam)
    return path, adam, results


def anchored_targets(truth, detections, config) -> dict:
    """`adam_targets`' arrays learned on the truth run's `fit_icp_2` meshes against the detection run's
    triangulations (both `RunResult`s over the same sequence names and frames). A frame is used where the truth
    fit finished within `adam.targets.max_fit_error_m` (median body keypoint) of its own (truth) triangulation;
    the detector's offsets from it, however large, are what is learned."""
    from totalcapture.pipeline.engine.graph import FrameSeries, read_series
    from totalcapture.pipeline.stages.adam import targets_reduce
    from totalcapture.schemas.keypoints import GROUP_BODY, TOTAL_137
    from totalcapture.tasks.adam.targets import fit_keypoint_error

    def series(result, stage: str, name: str, artifact: str):
        planned = result.plan.lookup(stage, name)
        return read_series(result.instances[(planned.name, planned.sequence)].store, planned, artifact)

    body = TOTAL_137.group == GROUP_BODY
    verts, fit_kp, det_kp = {}, {}, {}
    for name in truth.plan.contexts:
        v, fk = series(truth, "fit_icp_2", name, "vertices"), series(truth, "fit_icp_2", name, "keypoints")
        own = series(truth, "triangulate", name, "keypoints3d")
        if name not in detections.plan.contexts:
            raise ValueError(f"sequence {name!r} of the truth run is not in the detection run")
        det = series(detections, "triangulate", name, "keypoints3d")
        if det.frames != v.frames:
            raise ValueError(
                f"sequence {name!r}: the detection run has frames {det.frames[:3]}..., the truth run "
                f"{v.frames[:3]}...: not the same population"
            )
        fkv, ownv = np.asarray(fk.values), np.asarray(own.values)
        err = fit_keypoint_error(
            fkv.reshape(-1, *fkv.shape[2:]), ownv.reshape(-1, *ownv.shape[2:])[..., :3], body
        ).reshape(fkv.shape[:2])
        with np.errstate(invalid="ignore"):
            good = (err <= config.adam.targets.max_fit_error_m).any(axis=1)
        done = np.asarray(v.done) & np.asarray(fk.done) & good
        verts[name], fit_kp[name] = v._replace(done=done), fk._replace(done=done)
        det_kp[name] = FrameSeries(det.values, np.asarray(det.done) & done, det.frames)
    cfg = config.adam.model_copy(
        update={"targets": config.adam.targets.model_copy(update={"max_fit_error_m": np.inf})}
    )  # gated above, against the truth
    arrays = targets_reduce(verts, fit_kp, det_kp, cfg)
    return {**arrays, "key": "anchored:truth"}


def _build_anchored(dataset, work, out, config, scheduler, workers, progress, learned_targets):
    """`build_adam_file` with `anchor="truth"`: the truth copy of `dataset` (`WORK/truth`) run to `adam_shape` with
    its OpenPose files (the built-in detector off), `dataset` itself to `triangulate` under `config`, the targets
    learned across the two (`anchored_targets`)."""
    from totalcapture.pipeline.engine.runner import run_pipeline, with_value
    from totalcapture.pipeline.io.detection_source import TARGETS_SOURCE_KEY, plan_targets_metadata
    from totalcapture.pipeline.io.model_files import save_adam
    from totalcapture.pipeline.sim.truth_detections import write_truth_dataset

    truth_work = str(Path(work) / "truth")
    truth_dataset = write_truth_dataset(dataset, Path(truth_work) / "dataset")
    truth_config = with_value(config, "detect", "mode", "off")
    results = [
        run_pipeline(
            truth_dataset, truth_work, truth_config, scheduler, workers, until="adam_shape", progress=progress
        ),
        run_pipeline(dataset, work, config, scheduler, workers, until="triangulate", progress=progress),
    ]
    targets = anchored_targets(results[0], results[1], config)
    shape = results[0].instances.get(("adam_shape", None))
    meta = {
        "dataset": str(Path(dataset).resolve()),
        "components_config": config.adam.shape.components,
        **plan_targets_metadata(results[1].plan, config.detect, learned_targets),
        "targets_anchor": "truth (fits of the population's truth keypoints; pipeline.sim.truth_detections)",
    }
    log.info("adam build: detection targets from %s, learned on fits of the truth", meta[TARGETS_SOURCE_KEY])
    adam = adam_from_instances(targets, shape, config.adam.model, meta, learned_targets)
    return save_adam(out, adam), adam, results


def adam_build_main(args) -> int:
    from totalcapture.pipeline.commands.common import EXIT_OK, load_config
    from totalcapture.pipeline.engine.runner import format_summary, with_value

    config = load_config(args.config)
    if args.components is not None:
        config = with_value(config, "adam", "shape.components", args.components)
    path, adam, results = build_adam_file(
        args.dataset,
        args.work,
        args.out,
        config,
        args.scheduler,
        args.workers,
        not args.no_progress,
        anchor=getattr(args, "anchor", "fits"),
    )
    for r in results[1:]:
        print(format_summary(r))
    m = adam.model
    print(
        f"wrote {path}: Adam with {m.num_verts} vertices, {m.faces.shape[0]} triangles, {m.num_joints} joints, "
        f"{m.num_identity} shape components, {m.num_expression} expressions, "
        f"{m.metadata.get('keypoints_learned', 0)} learned keypoints, targets from "
        f"{m.metadata.get('targets_source', 'unknown')}"
    )
    return EXIT_OK


def detector_targets_main(model_path: str, source_path: str, out: str, rows: str = "body") -> int:
    """`totalcapture adam detector-targets MODEL SOURCE --out OUT`: MODEL with SOURCE's keypoint regressor (rows
    `rows`, `tasks.adam.retarget.detector_rows`) as its detection targets for the built-in detector; SOURCE must be
    an Adam on the same mesh whose targets were learned from that detector. Errors name the file and the problem."""
    from totalcapture.pipeline.commands.common import EXIT_OK
    from totalcapture.pipeline.io import detection_source as D
    from totalcapture.pipeline.io.model_files import ModelFileError, load_adam, save_adam
    from totalcapture.pipeline.io.models import file_sha256
    from totalcapture.tasks.adam.retarget import detector_rows, with_detector_targets

    adam, source = load_adam(model_path), load_adam(source_path)
    learned_from = D.targets_source(source.model.metadata)
    if D.family(learned_from) != D.BUILTIN:
        raise ModelFileError(
            f"{source_path}: its targets were learned from {learned_from}, not the built-in detector; build it with "
            "`totalcapture adam build ... --config` and `detect: {mode: always, max_people: 1}`"
        )
    same = (
        source.model.num_verts == adam.model.num_verts
        and np.array_equal(source.source_vertex, adam.source_vertex)
        and list(source.model.keypoint_names) == list(adam.model.keypoint_names)
    )
    if not same:
        raise ModelFileError(
            f"{source_path}: not on the mesh of {model_path} (other vertices or keypoints); its targets must come "
            "from a build on the same base model (`tasks.adam.retarget.adam_with_targets` moves them)"
        )
    try:
        take = detector_rows(adam.model.keypoint_names, rows)
    except ValueError as exc:
        raise ModelFileError(f"--rows: {exc}") from None
    this = f"{Path(source_path).name} sha256 {file_sha256(Path(source_path))[:16]} (rows {rows})"
    earlier = adam.model.metadata.get("detector_targets_file") if adam.detector_regressor is not None else None
    meta = {
        D.DETECTOR_TARGETS_SOURCE_KEY: learned_from,
        "detector_targets_file": f"{earlier}; then {this}" if earlier else this,
        "detector_targets_rows": rows,
    }
    anchor = source.model.metadata.get("targets_anchor")
    if anchor:
        meta["detector_targets_anchor"] = anchor
    height = source.model.metadata.get(D.IMAGE_HEIGHT_KEY)
    if height:
        meta[D.DETECTOR_IMAGE_HEIGHT_KEY] = height
    path = save_adam(out, with_detector_targets(adam, source.model.keypoint_regressor, take, meta))
    print(f"wrote {path}: {int(take.sum())} detection targets for {learned_from} (rows {rows}) from {source_path}")
    return EXIT_OK
