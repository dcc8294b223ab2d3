"""Benchmark: the whole capture of a rendered group from its images (issue 25 §4, "Verification").

A group of `--people` participants walking and gesturing among each other, plus `--bystanders` people standing
outside the arena where only one or two cameras see them, is rendered into `--views` cameras with the scene's
point clouds (`pipeline.sim.crowd_render.write_crowd_images(..., clouds=True)`: ground truth for everyone), and one
participant alone on the same rig (the single-person reference). Each is captured as a user would: the built-in
detector (`detect`, no OpenPose files), `ingest.max_people: auto` resolved first
(`pipeline.stages.people_count.resolve_people`), then `run_pipeline` through `--until` (default `flow_3`).

Reported, per participant and stage (`--stages`): body / hands / face keypoint error (mm, `totalcapture evaluate`'s
per-person rows: ground-truth persons matched to slots once per sequence) and the surface error on every
`--surface-every`-th frame; identity switches (`evaluate`'s frames where another true person is nearer a matched
slot, and the per-frame slot changes of each true person); participants found per frame (a slot within 0.15 m
median body distance, per-frame assignment); the count (`describe_count`), the bystanders reported (tracks never
seen by `ingest.people.min_views` views), ingest's `persons_few_views` per frame, and the frames a bystander holds a
slot (it must be none); the track summary (merged and split frames) and, per frame still merged, what the views
hold (`merge_evidence`); seconds per frame of the whole run (detection and count included) and per stage, against
the single-person run.

Run it on a snapshot of a commit (`PYTHONPATH=<snapshot>`, as `bench_pipeline_profile.snapshot` makes them) when
others edit the checkout: the result's `code` says which ran. Seeds: 1 is the development seed (used to try the script, not reported); the reported figures are `--seed 2`.
Writes `benchmarks/results/crowd_capture.json` (or `--out`).
Run: `nice -n 10 .venv/bin/python benchmarks/bench_crowd_capture.py --seed 2 [--people 2 --bystanders 1 --views 10
--frames 20 --width 960 --height 540 --until flow_3]`
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import tempfile
import time
import warnings
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from _results import write_result
from bench_detect_people import match_views, truth
from scipy.optimize import linear_sum_assignment

RESULTS = Path(__file__).resolve().parent / "results" / "crowd_capture.json"
STAGES = ("triangulate", "fit_keypoints", "fit_icp_2", "flow_3")
METRICS = ("body_mm", "hands_mm", "face_mm", "surface_mean_mm", "coverage_body", "coverage_hands", "coverage_face")
FOUND_M = 0.15


def frame_slots(kp: np.ndarray, kp_gt: np.ndarray) -> np.ndarray:
    """(frame, gt person) the slot of each true person per frame (-1: none within `FOUND_M` median body distance),
    by a per-frame assignment. kp: (frame, slot, 137, 3); kp_gt: (frame, person, 137, 3), metres."""
    n_f, n_g = kp.shape[0], kp_gt.shape[1]
    slot = np.full((n_f, n_g), -1)
    for f in range(n_f):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            d = np.nanmedian(np.linalg.norm(kp[f][:, None, :25] - kp_gt[f][None, :, :25], axis=-1), axis=-1)
        d = np.nan_to_num(d, nan=1e3)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < FOUND_M
        slot[f, c[ok]] = r[ok]
    return slot


def slot_changes(slot: np.ndarray) -> list[int]:
    """Per true person: the frames where their slot differs from the one of the last frame they were found."""
    out = []
    for p in range(slot.shape[1]):
        s = slot[:, p][slot[:, p] >= 0]
        out.append(int((s[1:] != s[:-1]).sum()))
    return out


def merge_evidence(raw: np.ndarray, merged_with: np.ndarray, kp: np.ndarray, kp_gt, uv, unhidden, gate_px: float):
    """What the views hold where a track merged into another (two people seen as one): per merged (frame, slot),
    the two true people nearest to the absorbing slot's body (the pair) and their pelvises' distance (m), the
    views with two or more usable detections (at least 6 confident body keypoints), the views where both of the
    pair have a detection of their own (`match_views`, median body distance below `gate_px`), the views where
    each of them has one (in views of its own, as the track stage's split needs), and the views where
    neither is half hidden behind the other's box (`truth`: a box 0.1 m nearer covering half of it). raw: (frame, view, detection, 137, xyc) the detector's output; merged_with: (frame, slot);
    kp: (frame, slot, 137, 3) triangulated; kp_gt: (frame, person, 137, 3); uv, unhidden: of `truth`."""
    usable = (np.nan_to_num(raw[..., :25, 2]) > 0).sum(axis=-1) >= 6  # (frame, view, detection)
    out = []
    for f, s in zip(*np.nonzero(merged_with >= 0)):
        into = int(merged_with[f, s])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            d = np.nanmedian(np.linalg.norm(kp_gt[f, :, :25] - kp[f, into, None, :25], axis=-1), axis=-1)
        pair = np.argsort(np.nan_to_num(d, nan=1e3))[:2]
        present = np.zeros(unhidden.shape[1:], bool)  # (view, person)
        present[:, pair] = True
        m = match_views(raw[f : f + 1], uv[f : f + 1], present[None], gate_px)[0]  # (view, person)
        out.append(
            {
                "frame": int(f),
                "slot": int(s),
                "into": into,
                "pair": pair.tolist(),
                "pair_pelvis_distance_m": float(np.linalg.norm(kp_gt[f, pair[0], 8] - kp_gt[f, pair[1], 8])),
                "views_with_two_or_more_detections": int((usable[f].sum(axis=-1) >= 2).sum()),
                "views_both_detected": int(((m[:, pair[0]] >= 0) & (m[:, pair[1]] >= 0)).sum()),
                "views_each_detected": [int((m[:, p] >= 0).sum()) for p in pair],
                "views_both_unhidden": int((unhidden[f, :, pair[0]] & unhidden[f, :, pair[1]]).sum()),
            }
        )
    return out


def capture(
    seq: Path, work: Path, until: str, stages: tuple[str, ...], surface_every: int, config_path: str | None = None
) -> dict:
    """auto resolved (the detector run first), the run through `until` (with the pipeline config of `config_path`,
    default the defaults), the evaluation and the slot figures."""
    from totalcapture.pipeline.commands.common import load_config
    from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.report.evaluate import evaluate
    from totalcapture.pipeline.stages import KEYPOINT_STAGES
    from totalcapture.pipeline.stages.people_count import describe_count, resolve_people

    config = load_config(config_path)
    t0 = time.perf_counter()
    detect_runs = []

    def run_detect(cfg):
        r = run_pipeline(str(seq), str(work), cfg, "synchronous", until="detect", progress=False)
        detect_runs.append(r)
        return r

    resolved, counts = resolve_people(config, load_sequences(str(seq), ""), run_detect)
    t_count = time.perf_counter() - t0
    res = run_pipeline(str(seq), str(work), resolved, "synchronous", until=until, progress=False)
    t_all = time.perf_counter() - t0
    name = next(iter(res.plan.contexts))
    n_f = len(res.plan.contexts[name].manifest.frames)
    secs = {}
    for r in [*detect_runs, res]:
        for s, v in r.summary.to_json()["task_seconds"].items():
            secs[s] = secs.get(s, 0.0) + v
    count = counts[name]
    out = {
        "resolved_max_people": resolved.ingest.max_people,
        "fit_min_views": resolved.ingest.fit_min_views,
        "count": describe_count(name, count),
        "bystanders_reported": int(count.bystanders.size),
        "bystanders_max_views": [int(count.max_views[k]) for k in count.bystanders],
        "failed_frames": [f"{r.stage} {r.frame}: {(r.error or '?').splitlines()[0]}" for r in res.summary.failed][:20],
        "seconds_detect_and_count": t_count,
        "seconds_total": t_all,
        "seconds_per_frame": t_all / n_f,
        "task_seconds": secs,
        "task_seconds_per_frame": {s: v / n_f for s, v in secs.items()},
    }
    ing = res.instances[("ingest", name)]
    out["persons_few_views_per_frame"] = np.asarray(ing.read_all("persons_few_views")).tolist()
    if ("track", name) in res.instances:
        from totalcapture.pipeline.stages.people import summarize_track

        tr = res.instances[("track", name)]
        out["track_summary"] = summarize_track(tr, tr.status() == 1)
    rows = evaluate(str(work), gt_dir=str(seq / "gt"), stages=stages, surface_every=surface_every)
    man = discover_sequence(seq)
    kp_all, n_part, *_ = truth(seq, man, with_bystanders=True)
    part = np.arange(kp_all.shape[1]) < n_part
    per_stage = {}
    for stage in stages:
        if stage not in rows or (stage, name) not in res.instances:
            continue
        r = rows[stage]
        kp = np.asarray(res.instances[(stage, name)].read_all(KEYPOINT_STAGES[stage]))[..., :3].astype(np.float64)
        slot = frame_slots(kp, kp_all)
        persons = r.get("persons") or [{**r, "person": 0, "slot": 0}]
        per_stage[stage] = {
            "mean": {k: r.get(k) for k in METRICS},
            "persons": [{"person": p["person"], "slot": p["slot"], **{k: p.get(k) for k in METRICS}} for p in persons],
            "identity_switch_frames": r.get("identity_switches", 0),
            "person_match": r.get("person_match"),
            "slot_changes": slot_changes(slot[:, part]),
            "people_found_per_frame": (slot[:, part] >= 0).sum(axis=1).tolist(),
            "found_fraction": float((slot[:, part] >= 0).mean()),
            "bystander_in_a_slot_frames": int((slot[:, ~part] >= 0).sum()),
        }
    out["stages"] = per_stage
    if ("track", name) in res.instances and ("triangulate", name) in res.instances:
        merged = np.asarray(res.instances[("track", name)].read_reduction("merged_with"))
        if (merged >= 0).any() and ("detect", name) in res.instances:
            from totalcapture.schemas.config import IngestConfig

            raw = np.asarray(res.instances[("detect", name)].read_all("keypoints2d"), np.float64)
            kp = np.asarray(res.instances[("triangulate", name)].read_all("keypoints3d"))[..., :3].astype(np.float64)
            _, _, uv, _, unhidden = truth(seq, man, with_bystanders=True)
            width = man.rig.arrays(man.rig.fit_cameras).image_sizes()[0, 0]
            gate = IngestConfig().association.attach_gate_px * width / 1920.0
            out["merges"] = merge_evidence(raw, merged, kp, kp_all, uv, unhidden, gate)
    return out


def code_info() -> dict:
    """Which code ran: the `totalcapture` package imported, and its commit (a `bench_pipeline_profile.snapshot`
    folder is named by it; the checkout's HEAD, with `dirty` when tracked files differ from it)."""
    import subprocess

    import totalcapture

    pkg = Path(totalcapture.__file__).resolve().parent
    git = ["git", "-C", str(pkg)]
    head = subprocess.run([*git, "rev-parse", "--show-toplevel", "HEAD"], capture_output=True, text=True)
    if head.returncode or Path(head.stdout.split()[0]).resolve() != pkg:  # not a checkout: a snapshot
        return {"package": str(pkg), "commit": pkg.parent.name, "source": "git archive of the commit"}
    head = head.stdout.split()[1]
    dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    return {"package": str(pkg), "commit": head, "source": "working tree", "dirty": bool(dirty.stdout.strip())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", help="folder for the sequences and stores (default: a temporary one)")
    ap.add_argument("--people", type=int, default=2)
    ap.add_argument("--bystanders", type=int, default=1)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--rig", default="arc", choices=("dome", "arc"), help="arc: a lab's cameras on 200 degrees")
    ap.add_argument("--until", default="flow_3", help="last stage of the runs")
    ap.add_argument("--stages", nargs="+", default=list(STAGES), help="stages evaluated")
    ap.add_argument("--surface-every", type=int, default=5)
    ap.add_argument("--arena-radius", type=float, help="the participants' paths within this radius, m (CrowdConfig)")
    ap.add_argument("--min-separation", type=float, help="between pelvises at every frame, m (CrowdConfig)")
    ap.add_argument("--no-single", action="store_true", help="no single-person reference run")
    ap.add_argument("--config", help="pipeline config YAML of every run (default: the defaults), to compare a setting")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from totalcapture.pipeline.sim.crowd_render import write_crowd_images

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_crowd_capture_"))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    common = {
        "frames": args.frames,
        "views": args.views,
        "width": args.width,
        "height": args.height,
        "seed": args.seed,
        "rig": args.rig,
        "clouds": True,
    }
    crowd_kw = {}
    if args.arena_radius is not None:
        crowd_kw["arena_radius_m"] = args.arena_radius
    if args.min_separation is not None:
        crowd_kw["min_separation_m"] = args.min_separation
    seqs = {"crowd": work / "crowd"} if args.no_single else {"crowd": work / "crowd", "single": work / "single"}
    render_s = {}
    for label, seq in seqs.items():
        t1 = time.perf_counter()
        if not (seq / "sequence.yaml").exists():
            if label == "crowd":
                write_crowd_images(seq, people=args.people, bystanders=args.bystanders, **common, **crowd_kw)
            else:
                write_crowd_images(seq, people=1, **common, **crowd_kw)
        render_s[label] = time.perf_counter() - t1
        print(f"rendered {label} in {render_s[label]:.0f} s", flush=True)
    result = {
        "command": "nice -n 10 .venv/bin/python benchmarks/bench_crowd_capture.py "
        + " ".join(
            f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
            for k, v in vars(args).items()
            if k not in ("work", "out", "no_single") and v is not None
        )
        + (" --no-single" if args.no_single else ""),
        "code": code_info(),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1, "scheduler": "synchronous"},
        "load_average_before": list(load0),
        "scene": {
            **common,
            **crowd_kw,
            "people": args.people,
            "bystanders": args.bystanders,
            "render_seconds": render_s,
        },
        "found_gate_m": FOUND_M,
    }
    import json

    by = json.loads((seqs["crowd"] / "gt" / "simulation.json").read_text())
    result["scene"]["bystander_views"] = by.get("bystander_views")
    runs = {}
    for label, seq in seqs.items():
        runs[label] = capture(
            seq, work / f"store_{label}", args.until, tuple(args.stages), args.surface_every, args.config
        )
        last = runs[label]["stages"].get(args.stages[-1], {})
        print(
            label,
            runs[label]["count"],
            {k: last.get(k) for k in ("mean", "identity_switch_frames", "slot_changes", "found_fraction")},
            f"{runs[label]['seconds_per_frame']:.2f} s/frame",
            flush=True,
        )
    if "single" in runs:
        runs["crowd_over_single_seconds_per_frame"] = (
            runs["crowd"]["seconds_per_frame"] / runs["single"]["seconds_per_frame"]
        )
    result["runs"] = runs
    result["load_average_after"] = list(os.getloadavg())
    result["wall_s"] = time.perf_counter() - t0
    write_result(result, args.out)


if __name__ == "__main__":
    main()
