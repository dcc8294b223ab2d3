"""Where 2D detections come from: the source a run's sequences are detected by, and the source an Adam model's
learned detection targets belong to (paper §5.1: a target is a vertex regressor of one detector's keypoint
definition, so fitting it to another detector's keypoints biases the fit).

A source is a string whose first word is its family:

- ``builtin:mediapipe==0.10.14 holistic`` (or ``... people`` with ``detect.max_people`` > 1): the built-in detector
  (the `detect` stage), with the MediaPipe version installed;
- ``openpose-files``: OpenPose JSON files found with the sequence; on a simulated sequence the simulator wrote them,
  and the string says how (``openpose-files (simulator v2: keypoint_definition simulator, detector_noise
  detector)``);
- ``hand-made``: an Adam assembled with the base model's own keypoints (nothing learned);
- ``unknown``: a model file written before its source was recorded.

`adam build` writes the training population's source into the model's metadata (`TARGETS_SOURCE_KEY`, read back
with the model: `targets_source`); the runner compares it with the run's sources (`source_mismatch`) and warns once
per run where the families differ.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io import layout

log = logging.getLogger(__name__)

BUILTIN = "builtin:mediapipe"
"""Family of the built-in detector's detections."""
OPENPOSE_FILES = "openpose-files"
"""Family of detections read from OpenPose JSON files."""
HAND_MADE = "hand-made"
"""An Adam whose keypoints are the base model's own (no learned target)."""
UNKNOWN = "unknown"
"""A model file without a recorded source (written before it was recorded)."""
TARGETS_SOURCE_KEY = "targets_source"
"""Key of the source in an Adam model's metadata (the ``metadata_json`` of its file)."""
DETECTOR_TARGETS_SOURCE_KEY = "detector_targets_source"
"""Key of the source of an Adam's detection targets for the built-in detector (`Adam.detector_regressor`, written by
`totalcapture adam detector-targets`): the fits of that detector's detections match those targets."""
TARGETS_SOURCES_KEY = "targets_sources"
"""Key of {source: training sequences} in an Adam model's metadata (several where the population was mixed)."""
IMAGE_HEIGHT_KEY = "targets_image_height_px"
"""Key of the training population's image height (median over its sequences' fitting cameras, pixels) in an Adam
model's metadata: a detector's offsets from the body depend on the resolution it ran at (docs/adam.md)."""
DETECTOR_IMAGE_HEIGHT_KEY = "detector_targets_image_height_px"
"""The same for the detection targets for the built-in detector (`totalcapture adam detector-targets` copies the
source build's `IMAGE_HEIGHT_KEY`; after several such calls, the last one's)."""
RESOLUTION_TOLERANCE = 0.25
"""A run's image height may differ from the targets' by this fraction before `resolution_mismatch` warns."""


def mediapipe_version() -> str:
    """The installed MediaPipe version ("not-installed" without it); read from the package metadata, without
    importing MediaPipe."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mediapipe")
    except PackageNotFoundError:
        return "not-installed"


def builtin_source(max_people: int) -> str:
    """The source string of the built-in detector under `detect.max_people` (1: Holistic on the whole image;
    more: the person detector with one Holistic pipeline per person)."""
    return f"{BUILTIN}=={mediapipe_version()} {'holistic' if max_people == 1 else 'people'}"


def openpose_files_source(root: str | Path) -> str:
    """The source string of a sequence's OpenPose files; a simulated sequence (its gt/simulation.json) says which
    keypoint definition and noise model the simulator wrote them with."""
    path = layout.gt_simulation_file(root)
    if not path.is_file():
        return OPENPOSE_FILES
    try:
        sim = json.loads(path.read_text())
        config = sim.get("config", {})
        return (
            f"{OPENPOSE_FILES} (simulator v{sim.get('simulator_version', '?')}: keypoint_definition "
            f"{config.get('keypoint_definition', '?')}, detector_noise {config.get('detector_noise', '?')})"
        )
    except (OSError, ValueError, AttributeError) as exc:
        log.debug("%s: simulation record not read (%s)", path, exc)
        return OPENPOSE_FILES


def family(source: str) -> str:
    """The family of a source string: its first word without a version (`BUILTIN`, `OPENPOSE_FILES`, `HAND_MADE`,
    `UNKNOWN`, or a mixed population's "mixed")."""
    word = source.strip().split(" ", 1)[0] if source.strip() else UNKNOWN
    return word.split("==", 1)[0].rstrip(":")


def combined(sources: Iterable[str]) -> str:
    """One source string for several sequences: the source itself when they agree, else "mixed: a; b"."""
    unique = sorted(set(sources))
    if not unique:
        return UNKNOWN
    return unique[0] if len(unique) == 1 else "mixed: " + "; ".join(unique)


def plan_sources(plan, detect_config) -> dict[str, str]:
    """Sequence name -> the source of its detections in a planned run (`pipeline.engine.graph.Plan`): the built-in
    detector where the plan runs `detect` on it, else its OpenPose files."""
    detected = {p.sequence for p in plan.instances_of("detect")}
    return {
        name: builtin_source(detect_config.max_people)
        if name in detected
        else openpose_files_source(context.manifest.root)
        for name, context in plan.contexts.items()
    }


def plan_image_heights(plan) -> dict[str, float]:
    """Sequence name -> the median image height of its fitting cameras (pixels) in a planned run; sequences whose
    cameras give no image size are left out."""
    out = {}
    for name, context in plan.contexts.items():
        rig = context.manifest.rig
        sizes = rig.arrays(rig.fit_cameras).size
        if sizes is not None and len(sizes):
            out[name] = float(np.median(sizes[:, 1]))
    return out


def targets_metadata(
    sources: Mapping[str, str], learned: bool = True, heights: Mapping[str, float] | None = None
) -> dict:
    """The metadata an Adam build records: `TARGETS_SOURCE_KEY` (the population's source, `HAND_MADE` without
    learned targets), `TARGETS_SOURCES_KEY` ({source: sequences}) and, with `heights` (sequence -> image height,
    `plan_image_heights`), `IMAGE_HEIGHT_KEY` (their median)."""
    counts = dict(sorted(Counter(sources.values()).items()))
    meta = {TARGETS_SOURCE_KEY: combined(sources.values()) if learned else HAND_MADE, TARGETS_SOURCES_KEY: counts}
    if learned and heights:
        meta[IMAGE_HEIGHT_KEY] = float(np.median(list(heights.values())))
    return meta


def plan_targets_metadata(plan, detect_config, learned: bool = True) -> dict:
    """`targets_metadata` of a planned build run: its sequences' sources (`plan_sources`) and image heights
    (`plan_image_heights`)."""
    return targets_metadata(plan_sources(plan, detect_config), learned, plan_image_heights(plan))


ADAM_TARGETS = "the Adam model's detection targets for the built-in detector"
ADAM_TARGETS_REMEDY = (
    "build detection targets at this resolution: `totalcapture adam build ... --anchor truth` and `adam "
    "detector-targets`, docs/adam.md"
)


def resolution_mismatch(
    targets_height: float,
    run_heights: Mapping[str, float],
    subject: str = ADAM_TARGETS,
    remedy: str = ADAM_TARGETS_REMEDY,
) -> str | None:
    """The warning for using `subject` (what was learned from the built-in detector at `targets_height` pixels:
    an Adam's detection targets, the detector's hand offsets) on its detections of sequences of other image heights
    (`run_heights`: sequence -> height; more than `RESOLUTION_TOLERANCE` apart), with `remedy`, or None."""
    other = {
        n: h for n, h in run_heights.items() if abs(h - targets_height) > RESOLUTION_TOLERANCE * float(targets_height)
    }
    if not other:
        return None
    names = sorted(other)
    heights = sorted({int(round(h)) for h in other.values()})
    return (
        f"{subject} were learned on {int(round(targets_height))}-row "
        f"images, but this run detects on {'/'.join(map(str, heights))}-row images ({len(names)} sequence"
        f"{'s' if len(names) > 1 else ''}: {', '.join(names[:3])}{', ...' if len(names) > 3 else ''}): the detector's "
        f"offsets from the body change with the resolution, expect a less accurate fit ({remedy})"
    )


def targets_source(metadata: Mapping) -> str:
    """The source an Adam model's targets were learned from (its metadata); `UNKNOWN` for a file written before it
    was recorded."""
    value = metadata.get(TARGETS_SOURCE_KEY)
    return str(value) if value else UNKNOWN


def source_mismatch(model_source: str, run_sources: Mapping[str, str]) -> str | None:
    """The warning for fitting targets learned from `model_source` to detections of `run_sources` (sequence ->
    source) from another family, or None (same family, or the model's source is unknown or hand-made)."""
    model_family = family(model_source)
    if model_family in (UNKNOWN, HAND_MADE):
        return None
    other = {name: src for name, src in run_sources.items() if family(src) != model_family}
    if not other:
        return None
    by_source: dict[str, list[str]] = {}
    for name, src in other.items():
        by_source.setdefault(src, []).append(name)
    detected = "; ".join(
        f"{src} ({len(names)} sequence{'s' if len(names) > 1 else ''}: {', '.join(sorted(names)[:3])}"
        f"{', ...' if len(names) > 3 else ''})"
        for src, names in sorted(by_source.items())
    )
    return (
        f"the Adam model's detection targets were learned from {model_source}, but this run fits detections from "
        f"{detected}: the keypoint definitions differ, expect a biased fit (build an Adam on detections of the same "
        "source with `totalcapture adam build`, or fit with the detector its targets belong to)"
    )


__all__ = [
    "BUILTIN",
    "DETECTOR_IMAGE_HEIGHT_KEY",
    "DETECTOR_TARGETS_SOURCE_KEY",
    "HAND_MADE",
    "IMAGE_HEIGHT_KEY",
    "OPENPOSE_FILES",
    "RESOLUTION_TOLERANCE",
    "TARGETS_SOURCES_KEY",
    "TARGETS_SOURCE_KEY",
    "UNKNOWN",
    "builtin_source",
    "combined",
    "family",
    "mediapipe_version",
    "openpose_files_source",
    "plan_image_heights",
    "plan_sources",
    "plan_targets_metadata",
    "resolution_mismatch",
    "source_mismatch",
    "targets_metadata",
    "targets_source",
]
