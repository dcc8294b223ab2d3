"""The detection source of an Adam model's learned targets (issue 28 §1): recorded in the model file, read back
("unknown" for a file written before it was recorded), and one warning per run where a run fits the model on
detections of another source (the model's OpenPose files against the built-in detector, or the other way round)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
from optional import need
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.runner import (
    load_sequences,
    run_pipeline,
    warn_detection_source,
    warn_offsets_resolution,
)
from totalcapture.pipeline.io import detection_source as D
from totalcapture.pipeline.io.detector_offsets import bundled_detector_offsets, save_detector_offsets
from totalcapture.pipeline.io.model_files import load_adam, read_npz, save_adam
from totalcapture.pipeline.io.models import adam_model, resolve_model_parts
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.config import DetectConfig, PipelineConfig
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.schemas.triangulation import TriangulateConfig

SIM = SimulationConfig(views=4, eval_views=0, frames=2, width=320, height=180, clothing=False)
BUILTIN = "builtin:mediapipe==0.10.14 holistic"
FILES = "openpose-files (simulator v2: keypoint_definition simulator, detector_noise detector)"


# ------------------------------------------------------------------------------------------- the strings
@pytest.mark.parametrize(
    ("source", "family"),
    [
        (BUILTIN, D.BUILTIN),
        ("builtin:mediapipe==0.10.14 people", D.BUILTIN),
        (FILES, D.OPENPOSE_FILES),
        ("openpose-files", D.OPENPOSE_FILES),
        ("hand-made", D.HAND_MADE),
        ("unknown", D.UNKNOWN),
        ("", D.UNKNOWN),
        (f"mixed: {BUILTIN}; {FILES}", "mixed"),
    ],
)
def test_family_is_the_source_without_its_version(source, family):
    assert D.family(source) == family


def test_builtin_source_names_the_installed_version():
    need("mediapipe")
    from importlib.metadata import version

    assert D.builtin_source(1) == f"builtin:mediapipe=={version('mediapipe')} holistic"
    assert D.builtin_source(4).endswith(" people")


def test_targets_metadata_of_one_and_of_a_mixed_population():
    meta = D.targets_metadata({"a": BUILTIN, "b": BUILTIN})
    assert meta == {D.TARGETS_SOURCE_KEY: BUILTIN, D.TARGETS_SOURCES_KEY: {BUILTIN: 2}}
    mixed = D.targets_metadata({"a": BUILTIN, "b": FILES, "c": FILES})
    assert mixed[D.TARGETS_SOURCE_KEY] == f"mixed: {BUILTIN}; {FILES}"
    assert mixed[D.TARGETS_SOURCES_KEY] == {BUILTIN: 1, FILES: 2}
    assert D.targets_metadata({"a": BUILTIN}, learned=False)[D.TARGETS_SOURCE_KEY] == "hand-made"


def test_mismatch_names_both_sources_and_the_sequences():
    message = D.source_mismatch(BUILTIN, {"s1": FILES, "s2": FILES, "s3": BUILTIN})
    assert message is not None
    assert f"learned from {BUILTIN}, but this run fits detections from {FILES} (2 sequences: s1, s2)" in message
    assert "s3" not in message
    message = D.source_mismatch(FILES, {"s1": BUILTIN})
    assert f"learned from {FILES}, but this run fits detections from {BUILTIN} (1 sequence: s1)" in message


@pytest.mark.parametrize(
    ("model", "run"),
    [
        (BUILTIN, "builtin:mediapipe==0.10.9 people"),  # same detector family, another version or mode
        (FILES, "openpose-files"),  # a simulator's OpenPose files against a user's
        ("unknown", BUILTIN),  # a file from before the source was recorded
        ("hand-made", BUILTIN),  # nothing learned
    ],
)
def test_no_warning_within_a_family_or_without_a_known_source(model, run):
    assert D.source_mismatch(model, {"s": run}) is None


# ------------------------------------------------------------------------------------------- the model file
def _adam_with_source(source: str | None, detector_targets: bool = False, height: float | None = None):
    """The bundled Adam (its mesh and keypoints fit the default layout) with `source` in its metadata (None: left
    out, as in files written before it was recorded), with its detection targets for the built-in detector only
    where `detector_targets`, learned at image height `height` (None: not recorded)."""
    adam = adam_model()
    drop = (D.TARGETS_SOURCE_KEY, D.DETECTOR_TARGETS_SOURCE_KEY, D.DETECTOR_IMAGE_HEIGHT_KEY)
    meta = {k: v for k, v in adam.model.metadata.items() if k not in drop}
    if source is not None:
        meta[D.TARGETS_SOURCE_KEY] = source
    if detector_targets:
        meta[D.DETECTOR_TARGETS_SOURCE_KEY] = adam.model.metadata[D.DETECTOR_TARGETS_SOURCE_KEY]
    if height is not None:
        meta[D.DETECTOR_IMAGE_HEIGHT_KEY] = height
    return dataclasses.replace(
        adam,
        model=dataclasses.replace(adam.model, metadata=meta),
        detector_regressor=adam.detector_regressor if detector_targets else None,
    )


def test_the_source_survives_the_file_and_an_old_file_reads_unknown(tmp_path):
    path = save_adam(tmp_path / "det.npz", _adam_with_source(BUILTIN))
    assert D.targets_source(load_adam(path).model.metadata) == BUILTIN
    old = save_adam(tmp_path / "old.npz", _adam_with_source(None))
    assert "targets_source" not in str(read_npz(old)["metadata_json"])
    assert D.targets_source(load_adam(old).model.metadata) == "unknown"


# ------------------------------------------------------------------------------------------- the run's warning
@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    """A simulated sequence: OpenPose files (the simulator's) and images (the built-in detector can run)."""
    from totalcapture.pipeline.sim.simulate import simulate

    return simulate(tmp_path_factory.mktemp("source") / "sim", SIM, scheduler="synchronous", progress=False)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("models")
    return {
        name: save_adam(out / f"{name}.npz", _adam_with_source(source))
        for name, source in (("builtin", BUILTIN), ("files", FILES), ("old", None))
    } | {
        "files_and_detector": save_adam(out / "files_and_detector.npz", _adam_with_source(FILES, True)),
        "detector_at_1080": save_adam(out / "detector_at_1080.npz", _adam_with_source(FILES, True, 1080.0)),
        "detector_at_180": save_adam(out / "detector_at_180.npz", _adam_with_source(FILES, True, 180.0)),
    }


def _warning(seq, config: PipelineConfig, until="fit_icp_2"):
    plan = G.plan(STAGES, config, load_sequences(str(seq), ""), until=until)
    return warn_detection_source(plan, config)


def test_fitting_detector_targets_on_openpose_files_warns(simulated, models, caplog):
    need("mediapipe")  # mode "always" plans the detector, which checks that it is installed
    files_run = resolve_model_parts(PipelineConfig().with_model_file(models["builtin"]))
    with caplog.at_level(logging.WARNING):
        message = _warning(simulated, files_run)
    assert message is not None and f"learned from {BUILTIN}" in message
    assert "but this run fits detections from openpose-files (simulator v" in message
    assert [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING] == [message]
    detector_run = files_run.model_copy(update={"detect": DetectConfig(mode="always", max_people=1)})
    assert _warning(simulated, detector_run) is None  # detections replaced by the detector's: same family
    assert _warning(simulated, files_run, until="triangulate") is None  # no fit, nothing to warn about


def test_fitting_file_targets_on_the_detector_warns(simulated, models):
    need("mediapipe")
    config = resolve_model_parts(PipelineConfig().with_model_file(models["files"]))
    assert _warning(simulated, config) is None  # simulator's files against the simulator's files
    detector_run = config.model_copy(update={"detect": DetectConfig(mode="always", max_people=1)})
    message = _warning(simulated, detector_run)
    assert message is not None and f"learned from {FILES}" in message
    assert f"fits detections from {D.builtin_source(1)} (1 sequence: " in message
    both = resolve_model_parts(PipelineConfig().with_model_file(models["files_and_detector"]))
    assert _warning(simulated, both.model_copy(update={"detect": DetectConfig(mode="always", max_people=1)})) is None
    assert _warning(simulated, both) is None  # the detector's targets cover its detections, the files' theirs


def test_detection_targets_learned_at_another_resolution_warn(simulated, models):
    """Known answers: 1088 and 900 rows are within 25 % of 1080, 540 is not; a detector run on the 180-row
    simulated sequence warns with targets learned at 1080 rows, not with targets learned at 180, and a run on its
    OpenPose files (the detector's targets unused) never."""
    assert D.resolution_mismatch(1080.0, {"a": 1088.0, "b": 900.0}) is None
    message = D.resolution_mismatch(1080.0, {"a": 540.0, "b": 1080.0})
    assert "learned on 1080-row images" in message and "on 540-row images (1 sequence: a)" in message
    need("mediapipe")
    detector = DetectConfig(mode="always", max_people=1)
    at_1080 = resolve_model_parts(PipelineConfig().with_model_file(models["detector_at_1080"]))
    message = _warning(simulated, at_1080.model_copy(update={"detect": detector}))
    assert message is not None and "on 180-row images (1 sequence: " in message
    assert _warning(simulated, at_1080) is None  # fitted to the OpenPose files: the detection targets are not used
    at_180 = resolve_model_parts(PipelineConfig().with_model_file(models["detector_at_180"]))
    assert _warning(simulated, at_180.model_copy(update={"detect": detector})) is None
    plan = G.plan(STAGES, at_1080, load_sequences(str(simulated), ""), until="triangulate")
    assert list(D.plan_image_heights(plan).values()) == [180.0]
    meta = D.targets_metadata({"a": BUILTIN, "b": BUILTIN}, True, {"a": 1080.0, "b": 540.0, "c": 1080.0})
    assert meta[D.IMAGE_HEIGHT_KEY] == 1080.0
    assert D.IMAGE_HEIGHT_KEY not in D.targets_metadata({"a": BUILTIN}, False, {"a": 1080.0})  # nothing learned


def test_the_detectors_hand_offsets_learned_at_another_resolution_warn(simulated, tmp_path):
    """The bundled offsets were learned on 1080-row renders: a detector run on the 180-row sequence warns, naming
    the file and how to turn them off; without them, or on the OpenPose files (no offsets taken), it does not."""
    need("mediapipe")
    detector = PipelineConfig(detect=DetectConfig(mode="always", max_people=1))

    def warning(config, until="triangulate"):
        return warn_offsets_resolution(G.plan(STAGES, config, load_sequences(str(simulated), ""), until=until), config)

    message = warning(detector)
    assert message is not None and "detector_offsets.npz) were learned on 1080-row" in message
    assert "on 180-row images (1 sequence: " in message and "detector_offsets: []" in message
    assert "detector_offsets_file: FILE" in message  # where a file learned at this resolution goes
    assert (
        warning(
            detector.model_copy(
                update={"triangulate": detector.triangulate.model_copy(update={"detector_offsets": ()})}
            )
        )
        is None
    )
    assert warning(PipelineConfig()) is None  # the OpenPose files
    learned = tmp_path / "at_180.npz"  # learned at this resolution: no warning
    save_detector_offsets(learned, bundled_detector_offsets(), {"detector": "test", "image_height_px": 180})
    assert (
        warning(detector.model_copy(update={"triangulate": TriangulateConfig(detector_offsets_file=learned)})) is None
    )
    assert warning(detector, until="detect") is None  # nothing triangulated


def test_old_files_and_the_frankenstein_never_warn(simulated, models):
    need("mediapipe")
    detector = DetectConfig(mode="always", max_people=1)
    old = resolve_model_parts(PipelineConfig().with_model_file(models["old"]))
    assert _warning(simulated, old.model_copy(update={"detect": detector})) is None
    assert _warning(simulated, PipelineConfig(detect=detector).with_model("frankenstein")) is None
    bundled = _warning(simulated, PipelineConfig(detect=detector))  # its detection targets cover the detector...
    assert bundled is not None and "learned from" not in bundled  # ...learned on 1080-row images, not these 180
    assert "were learned on 1080-row images" in bundled


def test_a_run_logs_the_warning_once(simulated, models, tmp_path, caplog):
    """Through `run_pipeline` (to `fit_torso`, two frames): one warning for the run, naming both sources."""
    config = resolve_model_parts(PipelineConfig().with_model_file(models["builtin"]))
    with caplog.at_level(logging.WARNING):
        result = run_pipeline(simulated, str(tmp_path / "w"), config, "synchronous", until="fit_torso", progress=False)
    assert result.ok
    found = [r.getMessage() for r in caplog.records if "detection targets were learned from" in r.getMessage()]
    assert len(found) == 1 and BUILTIN in found[0] and "openpose-files (simulator v" in found[0]
    assert np.all(result.instances[("fit_torso", next(iter(result.plan.contexts)))].status() == 1)


def test_a_build_with_the_detector_learns_from_its_triangulated_detections(simulated, tmp_path):
    """With `detect: {mode: always}` the build's `adam_targets` reads the triangulation of the detector's
    detections (adam_targets <- triangulate <- ingest <- detect), and the source recorded is the detector's."""
    need("mediapipe")
    from totalcapture.schemas.adam import AdamConfig

    dataset = tmp_path / "dataset.yaml"
    dataset.write_text(f"name: pop\nsequences:\n- path: {simulated}\n  name: s0\n")
    config = PipelineConfig(adam=AdamConfig(build=True), detect=DetectConfig(mode="always", max_people=1))
    plan = G.plan(STAGES, config, load_sequences(str(dataset), ""), until="adam_targets")
    (targets,) = plan.instances_of("adam_targets")
    triangulate, ingest = plan.lookup("triangulate", "s0"), plan.lookup("ingest", "s0")
    assert targets.upstream["triangulate"] == {"s0": triangulate.key}
    assert triangulate.upstream["ingest"] == ingest.key
    assert ingest.upstream["detect"] == plan.lookup("detect", "s0").key
    assert D.plan_sources(plan, config.detect) == {"s0": D.builtin_source(1)}
    files = G.plan(
        STAGES, PipelineConfig(adam=AdamConfig(build=True)), load_sequences(str(dataset), ""), "adam_targets"
    )
    assert "detect" not in files.lookup("ingest", "s0").upstream
    assert D.plan_sources(files, PipelineConfig().detect)["s0"].startswith("openpose-files (simulator v")
