"""`totalcapture adam build`: run the Adam build over a dataset and write the model file (paper §5).

The build is the pipeline's own graph (`adam: {build: true}`): the Frankenstein fits of every training sequence, the
learned detection targets (`adam_targets`), the clothes-and-hair offsets (`adam_delta`) and the shape space
(`adam_shape`), all cached in the work folder (a rerun reuses them). The model is then assembled from those two
reductions (`tasks.models.adam.build_adam`, a second or two) and written with `pipeline.io.model_files.save_adam`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.store import DONE
from totalcapture.schemas.config import PipelineConfig

log = logging.getLogger(__name__)


def adam_from_instances(targets, shape, base_name: str, metadata: dict | None = None, learned_targets: bool = True):
    """The `tasks.models.adam.Adam` of finished `adam_targets` and `adam_shape` instances (store `Instance`s) built
    on the bundled model `base_name` (the fit stages' model); without `learned_targets` it keeps the base's
    hand-made keypoints (for measuring what the learned ones change)."""
    from totalcapture.pipeline.io.models import get_model
    from totalcapture.tasks.models.adam import build_adam, seam_loops_of

    for inst, name in ((targets, "adam_targets"), (shape, "adam_shape")):
        if inst is None or inst.status()[0] != DONE:
            raise ValueError(f"{name} has not finished: no Adam model to write (see the run summary)")
    base, fm = get_model(base_name)
    seams = seam_loops_of(fm) if fm is not None else {}
    info = {
        "subjects_used": int(np.count_nonzero(shape.read_reduction("sequence_meshes"))),
        "meshes": int(shape.read_reduction("sequence_meshes").sum()),
        "targets_key": targets.key,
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
        (targets.read_reduction("vertex_index"), targets.read_reduction("weight"), targets.read_reduction("learned"))
        if learned_targets
        else None,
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
):
    """Run the build over `dataset` (a dataset.yaml) in `work` and write the Adam model to `out`.

    `config` (default: the defaults) gets `adam.build` switched on, and fits `adam.model` (the Frankenstein, not the
    default Adam) in every fit stage. The model's metadata records the source of the
    detections its targets were learned from (`pipeline.io.detection_source.targets_metadata`: the built-in
    detector with its version where the build ran `detect`, e.g. with `detect: {mode: always}`, else the OpenPose
    files). Returns (path written, the `Adam`, the two run
    results). Raises ValueError when a build stage did not finish (its error is in the run summary)."""
    from totalcapture.pipeline.engine.runner import run_pipeline, with_value
    from totalcapture.pipeline.io.detection_source import TARGETS_SOURCE_KEY, plan_sources, targets_metadata
    from totalcapture.pipeline.io.model_files import save_adam

    config = config or PipelineConfig()
    if config.fit_icp.model != config.adam.model:
        config = config.with_model(config.adam.model)  # the build learns from fits of `adam.model` (the Frankenstein)
    config = with_value(config, "adam", "build", True)
    results = []
    for until in ("adam_targets", "adam_shape"):
        results.append(run_pipeline(dataset, work, config, scheduler, workers, until=until, progress=progress))
    targets = results[0].instances.get(("adam_targets", None))
    shape = results[1].instances.get(("adam_shape", None))
    meta = {
        "dataset": str(Path(dataset).resolve()),
        "components_config": config.adam.shape.components,
        **targets_metadata(plan_sources(results[0].plan, config.detect), learned_targets),
    }
    log.info("adam build: detection targets from %s", meta[TARGETS_SOURCE_KEY])
    adam = adam_from_instances(targets, shape, config.adam.model, meta, learned_targets)
    path = save_adam(out, adam)
    return path, adam, results


def adam_build_main(args) -> int:
    from totalcapture.pipeline.commands.common import EXIT_OK, load_config
    from totalcapture.pipeline.engine.runner import format_summary, with_value

    config = load_config(args.config)
    if args.components is not None:
        config = with_value(config, "adam", "shape.components", args.components)
    path, adam, results = build_adam_file(
        args.dataset, args.work, args.out, config, args.scheduler, args.workers, not args.no_progress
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
    take = detector_rows(adam.model.keypoint_names, rows)
    meta = {
        D.DETECTOR_TARGETS_SOURCE_KEY: learned_from,
        "detector_targets_file": f"{Path(source_path).name} sha256 {file_sha256(Path(source_path))[:16]}",
        "detector_targets_rows": rows,
    }
    path = save_adam(out, with_detector_targets(adam, source.model.keypoint_regressor, take, meta))
    print(f"wrote {path}: {int(take.sum())} detection targets for {learned_from} (rows {rows}) from {source_path}")
    return EXIT_OK
