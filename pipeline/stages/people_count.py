"""`ingest.max_people: auto` (issue 25): the number of people of a run, found before planning.

`graph.plan` sizes the person axis of every array from `config.max_people`, so auto must be a number before the
graph exists. `resolve_people` is that pre-pass: for each sequence it associates the people of (a sample of) its
frames across views (`tasks.capture.association`), links them over time (`tasks.capture.tracking.count_people`)
and counts the tracks supported by enough views over enough frames; the run's number is the largest count (at
least 1). On a sequence with images and no OpenPose files the detector runs first (through the graph, until
`detect`: its instance is then the one the full run reads, so nothing is detected twice).

One person resolves to exactly the config of `max_people: 1` (the single-person pipeline, with its cache keys);
several to that number with `ingest.fit_min_views`, so that a person seen by too few views (a bystander at the edge
of two cameras) is reported and not fitted. No stage imports this module: it is not part of any stage's code lock.
"""

from __future__ import annotations

import logging

import numpy as np
from totalcapture.pipeline.engine.store import Instance
from totalcapture.pipeline.io.panoptic import read_frame_people
from totalcapture.schemas.config import IngestConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import TrackingConfig
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)


def count_sequence_people(
    manifest: SequenceManifest, config: IngestConfig, tracking: TrackingConfig, detect_instance: Instance | None = None
):
    """Count the participants of one sequence (`tasks.capture.tracking.count_people`) from at most
    `config.people.max_frames` frames spread evenly over it: their detections (OpenPose files, or the `detect`
    stage's `detect_instance`) associated across views (`config.association`), the 3D persons tracked (the
    frame rate and gate follow the spacing of the frames read). Returns the `PeopleCount`."""
    from totalcapture.tasks.capture.association import associate
    from totalcapture.tasks.capture.tracking import count_people

    people = config.people
    all_frames = np.asarray(manifest.frames)
    stride = max(1, int(np.ceil(len(all_frames) / people.max_frames)))
    frames = all_frames[::stride]
    cams = manifest.rig.fit_cameras
    per_frame = []
    if detect_instance is not None:
        done = detect_instance.status() == 1
        index = {f: i for i, f in enumerate(detect_instance.frames)}
        for f in frames:
            i = index.get(int(f))
            if i is None or not done[i]:
                per_frame.append(np.zeros((len(cams), 0, len(TOTAL_137), 3), np.float32))
            else:
                per_frame.append(np.asarray(detect_instance.read_frame("keypoints2d", i), np.float32))
    else:
        from totalcapture.pipeline.engine.errors import FrameError

        for f in frames:
            try:
                det, _ = read_frame_people(manifest, int(f), cams, False, config.max_detections_per_view)
            except FrameError as exc:
                log.warning("counting people, frame %d: %s (left out)", f, exc)
                det = np.zeros((len(cams), 0, len(TOTAL_137), 3), np.float32)
            per_frame.append(det)
    n_d = max(1, max(d.shape[1] for d in per_frame))
    det = np.full((len(frames), len(cams), n_d, len(TOTAL_137), 3), np.nan)
    det[..., 2] = 0.0
    for i, d in enumerate(per_frame):
        det[i, :, : d.shape[1]] = d
    assoc = associate(det, manifest.rig.arrays(cams), config.association)
    fps = float(manifest.fps) / stride
    gate = tracking.gate_m + tracking.max_speed_m_s * 0.5 * (stride - 1) / float(manifest.fps)
    cfg = tracking.model_copy(update={"fps": fps, "gate_m": gate})
    count = count_people(
        assoc.body_world, assoc.n_views, cfg, people.min_views, people.min_frame_fraction, people.max_people
    )
    return count


def describe_count(name: str, count) -> str:
    """One line on what `count_sequence_people` found in sequence `name`."""
    parts = [f"{name}: {count.people} participant(s) over {count.n_frames} frames read"]
    for k in count.participants:
        parts.append(f"person {k}: {count.frames_supported[k]} frames with enough views, up to {count.max_views[k]}")
    if count.over.size:
        parts.append(f"{count.over.size} more left out (more than people.max_people)")
    if count.bystanders.size:
        views = ", ".join(str(count.max_views[k]) for k in count.bystanders)
        parts.append(f"{count.bystanders.size} bystander(s) seen by at most {views} views: reported, not fitted")
    return "; ".join(parts)


def resolve_people(config, contexts, run_detect=None):
    """`ingest.max_people: auto` resolved to a number before planning: the most participants of any sequence of the
    run (`count_sequence_people`; at least 1), with `ingest.fit_min_views` = `people.min_views` when several (so
    bystanders are reported, not fitted). A given number is returned unchanged. One person gives exactly the
    config of `max_people: 1`, so a single-person sequence runs the single-person pipeline with its cache keys.

    Args:
        config: the run's `PipelineConfig`.
        contexts: the run's `RunContext`s.
        run_detect: for sequences the `detect` stage runs on: a callable taking a config and running the graph
            until `detect` (e.g. `run_pipeline(..., until="detect")`), returning its `RunResult`; called once with
            `config.with_people(1)` (the detector's key does not depend on ingest).
    Returns:
        (the resolved config, {sequence name: PeopleCount}).
    """
    from totalcapture.pipeline.stages.detect import detect_active_for

    if config.people_resolved:
        return config, {}
    detected = {c.manifest.name: c for c in contexts if detect_active_for(c, config.detect)}
    instances = {}
    if detected:
        if run_detect is None:
            raise ValueError(
                f"ingest.max_people auto: sequences {sorted(detected)} need the detector's results first (run_detect)"
            )
        result = run_detect(config.with_people(1))
        for name in detected:
            instances[name] = result.instances[("detect", name)]
    counts = {}
    for c in contexts:
        name = c.manifest.name
        counts[name] = count_sequence_people(c.manifest, config.ingest, config.track, instances.get(name))
        log.info("max_people auto: %s", describe_count(name, counts[name]))
        if counts[name].over.size:
            log.warning(
                "%s: %d participants beyond people.max_people = %d left out (the most supported kept)",
                name,
                counts[name].over.size,
                config.ingest.people.max_people,
            )
        if counts[name].bystanders.size:
            log.warning(
                "%s: %d bystander(s) seen by fewer than %d views: reported, not fitted",
                name,
                counts[name].bystanders.size,
                config.ingest.people.min_views,
            )
    n = max([1] + [c.people for c in counts.values()])
    return config.with_people(n, config.ingest.people.min_views if n > 1 else None), counts


def people_report(counts: dict, instances: dict, config) -> dict[str, dict]:
    """What a run says about its people, per sequence (JSON-able; `totalcapture run` prints it, the run log and
    the HTML report hold it): for sequences counted by `max_people: auto` (`counts`: {name: PeopleCount}) the
    participants fitted, the bystanders reported and not fitted (tracks never seen by `people.min_views` views,
    with the most views each had), the participants left out beyond `people.max_people`; and, where ingest
    associated several people, the person-frames left out for too few views (ingest's `persons_few_views`, summed
    over the done frames), with the `fit_min_views` that applied.

    Args:
        counts: the `PeopleCount` of each sequence (`resolve_people`'s; {} when `max_people` was given).
        instances: the run's {(stage, sequence): Instance}.
        config: the resolved `PipelineConfig`.
    """
    out: dict[str, dict] = {}
    for name, count in counts.items():
        out[name] = {
            "participants": int(count.people),
            "bystanders": int(count.bystanders.size),
            "bystander_max_views": [int(count.max_views[k]) for k in count.bystanders],
            "left_out_over_max_people": int(count.over.size),
            "frames_counted": int(count.n_frames),
            "min_views": int(config.ingest.people.min_views),
            "description": describe_count(name, count),
        }
    # "auto" stays unresolved where the run plans no ingest (e.g. `--until detect`): no person-frames to count
    if isinstance(config.ingest.max_people, int) and config.ingest.max_people > 1:
        for (stage, name), inst in instances.items():
            if stage != "ingest":
                continue
            done = inst.status() == 1
            few = np.asarray(inst.read_all("persons_few_views"), np.int64)[done]
            row = out.setdefault(name, {})
            row["person_frames_few_views"] = int(few[few > 0].sum())
            row["fit_min_views"] = config.ingest.fit_min_views
    return out


def people_lines(report: dict[str, dict]) -> list[str]:
    """`people_report` as the lines `totalcapture run` prints, one per sequence."""
    lines = []
    for name, r in report.items():
        parts = []
        if "participants" in r:
            parts.append(f"{r['participants']} participant(s) fitted")
            if r["bystanders"]:
                views = ", ".join(str(v) for v in r["bystander_max_views"])
                parts.append(
                    f"{r['bystanders']} bystander(s) reported, not fitted (seen by at most {views} of the "
                    f"{r['min_views']} views needed)"
                )
            else:
                parts.append("no bystanders")
            if r["left_out_over_max_people"]:
                parts.append(f"{r['left_out_over_max_people']} more left out (beyond ingest.people.max_people)")
        if "person_frames_few_views" in r:
            parts.append(
                f"{r['person_frames_few_views']} person-frame(s) seen by fewer than "
                f"{r['fit_min_views'] if r['fit_min_views'] is not None else '?'} views left out "
                "(ingest persons_few_views)"
                if r["fit_min_views"] is not None
                else "fit_min_views not set: every associated person kept"
            )
        lines.append(f"people[{name}]: " + "; ".join(parts))
    return lines
