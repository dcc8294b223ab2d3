"""Benchmark: multi-person association, triangulation and tracking on simulated crowds (issue 15 targets).

Two parts, single thread (BLAS and OpenMP pinned to 1), in one process:

- **speed**: `tasks.capture.association.associate` (affinities, clustering, verification triangulation, claims,
  hand checks) and `triangulate_persons` (137 keypoints per person) on a 4-person, 16-view, `--speed-frames`
  sequence of `tasks.sim.crowd` (detector-like noise, ghosts, mix-ups); best and median of `--repeats` runs,
  ms per frame. Target: association <= 20 ms per frame.
- **accuracy**: 3 people, 16 views, 60 frames (default `CrowdConfig`: detector-like noise, limb swaps, occlusion
  by nearer people, ghosts 0.15 per view, hand mix-ups), for the dev seeds (used while tuning) and the test seeds
  (reported), and a harder crowd on the test seeds (`STRESS`): association -> triangulation -> tracking. Per true person: the fraction of the frames where they are
  reported in >= 3 views in which an associated person holds them (target >= 98 %); identity switches of the
  track ids over the frames they are found (target 0); body keypoint error (mean over frames and BODY_25
  keypoints, metres) against the ground truth, and the same for the *oracle*: the same detections grouped by the
  true labels and triangulated with the same settings (the single-person figure; target: within 20 %).

A true person is "held" by the associated person whose detections are mostly theirs. Prints a table and writes
`benchmarks/results/association.json`.

Run: `.venv/bin/python benchmarks/bench_association.py`
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import AssociationConfig, CrowdConfig, TrackingConfig
from totalcapture.tasks.capture.association import associate, triangulate_persons
from totalcapture.tasks.capture.tracking import track_persons
from totalcapture.tasks.capture.triangulation import triangulate
from totalcapture.tasks.sim.crowd import CrowdSequence, simulate_crowd
from totalcapture.tasks.sim.render import dome_cameras

RESULTS = Path(__file__).resolve().parent / "results" / "association.json"
DEV_SEEDS = (1, 2, 3, 4)
TEST_SEEDS = (101, 102, 103, 104, 105)
STRESS = {"people": 4, "noise_scale": 1.5, "false_per_view": 0.5, "mixup_probability": 0.5}
"""A harder crowd, run on the test seeds as well: 4 people, 1.5 x the detector noise, 0.5 ghosts per view."""
VIEWS = 16
DOME_RADIUS_M = (3.0, 3.4)
HANDS = np.r_[TOTAL_137.slices["hand_left"], TOTAL_137.slices["hand_right"]]


def make_sequence(seed: int, people: int, frames: int, **crowd):
    """Cameras (a 16-view 1920x1080 dome) and a simulated crowd of one seed (`crowd`: CrowdConfig overrides)."""
    cams, _ = dome_cameras(VIEWS, 0, 1920, 1080, np.random.default_rng([seed, 0]), radius_m=DOME_RADIUS_M)
    config = CrowdConfig(people=people, frames=frames, **crowd)
    seq = simulate_crowd(cams, config, np.random.default_rng([seed, 1]))
    return cams, seq


def true_person_of(seq: CrowdSequence, detection: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frame, person) majority true person of each associated person (-1: mostly false detections; -2 padding)
    and (frame, person) the fraction of its detections that are that person's."""
    n_f, n_p, n_v = detection.shape
    f = np.arange(n_f)[:, None, None]
    v = np.arange(n_v)[None, None, :]
    label = np.where(detection >= 0, seq.person[f, v, np.maximum(detection, 0)], -3)  # (frame, person, view)
    k = seq.present.shape[1]
    counts = np.stack([(label == p).sum(axis=-1) for p in range(-1, k)], axis=-1)  # (frame, person, 1 + k)
    n = (detection >= 0).sum(axis=-1)
    who = np.where(n > 0, np.argmax(counts, axis=-1) - 1, -2)
    purity = np.where(n > 0, counts.max(axis=-1) / np.maximum(n, 1), np.nan)
    return who, purity


def oracle_triangulation(seq: CrowdSequence, cams, config: AssociationConfig) -> np.ndarray:
    """(frame, true person, 137, 3) triangulation of each person's own detections (true labels)."""
    n_f, n_v, _ = seq.person.shape
    k = seq.present.shape[1]
    per = np.full((n_f, k, n_v, 137, 3), np.nan)
    per[..., 2] = 0.0
    f, v, d = np.nonzero(seq.person >= 0)
    per[f, seq.person[f, v, d], v] = seq.detections[f, v, d]
    tri = triangulate(per.reshape(n_f * k, n_v, 137, 3), cams, TOTAL_137.group, config.triangulate)
    return tri.xyz.reshape(n_f, k, 137, 3)


def _mean_error(xyz: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Mean keypoint error (metres) over finite keypoints, and the fraction of true keypoints estimated."""
    e = np.linalg.norm(xyz - truth, axis=-1)
    valid = np.isfinite(truth[..., 0])
    return float(np.nanmean(np.where(valid, e, np.nan))), float(np.isfinite(e[valid]).mean())


def evaluate(seed: int, people: int = 3, frames: int = 60, **crowd) -> dict:
    cams, seq = make_sequence(seed, people, frames, **crowd)
    config = AssociationConfig()
    assoc = associate(seq.detections, cams, config)
    persons = triangulate_persons(seq.detections, assoc, cams, config)
    tracks = track_persons(persons.xyz, assoc.n_views, TrackingConfig(max_people=max(4, people)))
    oracle = oracle_triangulation(seq, cams, config)
    who, purity = true_person_of(seq, assoc.detection)
    visible = seq.views_detected >= 3  # (frame, true person)
    out = {"seed": seed, "people": []}
    n_f = frames
    for p in range(people):
        held = who == p  # (frame, person)
        found = held.any(axis=1)
        first = np.argmax(held, axis=1)  # the first associated person holding p (when found)
        xyz = np.where(found[:, None, None], persons.xyz[np.arange(n_f), first], np.nan)  # (frame, 137, 3)
        ids = tracks.id_of_person[np.arange(n_f), first][found]
        ids = ids[ids >= 0]
        body, body_cov = _mean_error(xyz[:, :25], seq.keypoints_world[:, p, :25])
        body_o, body_cov_o = _mean_error(oracle[:, p, :25], seq.keypoints_world[:, p, :25])
        hand, _ = _mean_error(xyz[:, HANDS], seq.keypoints_world[:, p, HANDS])
        hand_o, _ = _mean_error(oracle[:, p, HANDS], seq.keypoints_world[:, p, HANDS])
        out["people"].append(
            {
                "frames_visible_3_views": int(visible[:, p].sum()),
                "found_fraction": float((found & visible[:, p]).sum() / max(visible[:, p].sum(), 1)),
                "duplicates": int((held.sum(axis=1) > 1).sum()),
                "identity_switches": int(np.sum(ids[1:] != ids[:-1])),
                "distinct_ids": int(np.unique(ids).size),
                "body_error_mm": 1000 * body,
                "body_error_oracle_mm": 1000 * body_o,
                "body_error_ratio": body / body_o,
                "body_coverage": body_cov,
                "body_coverage_oracle": body_cov_o,
                "hand_error_mm": 1000 * hand,
                "hand_error_oracle_mm": 1000 * hand_o,
            }
        )
    real = who >= 0
    out["false_persons"] = int((who == -1).sum())
    out["impure_persons"] = int((real & (purity < 1)).sum())
    out["mean_purity"] = float(np.nanmean(np.where(real, purity, np.nan)))
    out["false_detections"] = int(seq.false_detection.sum())
    out["hand_mixups"] = int(((seq.hand_from >= 0) & (seq.hand_from != seq.person[..., None])).sum())
    out["hands_dropped"] = int(assoc.n_hands_dropped.sum())
    out["track_ids"] = int(tracks.n_ids)
    out["dropped_over_max_people"] = int(tracks.dropped.sum())
    return out


def speed(frames: int, repeats: int, seed: int = 7) -> dict:
    cams, seq = make_sequence(seed, 4, frames)
    config = AssociationConfig()
    associate(seq.detections[:2], cams, config)  # warm-up
    t_assoc, t_tri = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        assoc = associate(seq.detections, cams, config)
        t1 = time.perf_counter()
        triangulate_persons(seq.detections, assoc, cams, config)
        t2 = time.perf_counter()
        t_assoc.append((t1 - t0) / frames)
        t_tri.append((t2 - t1) / frames)
    return {
        "people": 4,
        "views": VIEWS,
        "frames": frames,
        "detections_per_view_mean": float((seq.detections[..., 2] > 0).any(axis=-1).sum() / (frames * VIEWS)),
        "persons_found_mean": float(assoc.n_persons.mean()),
        "association_ms_per_frame": 1000 * min(t_assoc),
        "association_ms_per_frame_median": 1000 * float(np.median(t_assoc)),
        "triangulation_ms_per_frame": 1000 * min(t_tri),
        "triangulation_ms_per_frame_median": 1000 * float(np.median(t_tri)),
    }


def summarize(runs: list[dict]) -> dict:
    people = [p for r in runs for p in r["people"]]
    ratio = np.array([p["body_error_ratio"] for p in people])
    return {
        "sequences": len(runs),
        "person_sequences": len(people),
        "found_fraction_min": min(p["found_fraction"] for p in people),
        "found_fraction_mean": float(np.mean([p["found_fraction"] for p in people])),
        "identity_switches_total": int(sum(p["identity_switches"] for p in people)),
        "duplicates_total": int(sum(p["duplicates"] for p in people)),
        "false_persons_total": int(sum(r["false_persons"] for r in runs)),
        "dropped_over_max_people_total": int(sum(r["dropped_over_max_people"] for r in runs)),
        "impure_persons_total": int(sum(r["impure_persons"] for r in runs)),
        "body_error_mm_mean": float(np.mean([p["body_error_mm"] for p in people])),
        "body_error_oracle_mm_mean": float(np.mean([p["body_error_oracle_mm"] for p in people])),
        "body_error_ratio_max": float(ratio.max()),
        "body_error_ratio_mean": float(ratio.mean()),
        "hand_error_mm_mean": float(np.mean([p["hand_error_mm"] for p in people])),
        "hand_error_oracle_mm_mean": float(np.mean([p["hand_error_oracle_mm"] for p in people])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed-frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    logging.getLogger("totalcapture.tasks.capture.tracking").setLevel(logging.ERROR)  # counted in the JSON instead
    load_before = os.getloadavg()
    sp = speed(args.speed_frames, args.repeats)
    dev = [evaluate(s) for s in DEV_SEEDS]
    test = [evaluate(s) for s in TEST_SEEDS]
    stress = [evaluate(s, **STRESS) for s in TEST_SEEDS]
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1},
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "crowd_config": CrowdConfig(people=3, frames=60).model_dump(),
        "association_config": AssociationConfig().model_dump(),
        "tracking_config": TrackingConfig(max_people=4).model_dump(),
        "dome": {"views": VIEWS, "image": [1920, 1080], "radius_m": DOME_RADIUS_M},
        "speed": sp,
        "dev_seeds": list(DEV_SEEDS),
        "test_seeds": list(TEST_SEEDS),
        "dev": {"summary": summarize(dev), "runs": dev},
        "test": {"summary": summarize(test), "runs": test},
        "stress_config": STRESS,
        "stress_test": {"summary": summarize(stress), "runs": stress},
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"speed (4 people x {VIEWS} views, {sp['frames']} frames, 1 thread): association "
        f"{sp['association_ms_per_frame']:.1f} ms/frame (median {sp['association_ms_per_frame_median']:.1f}), "
        f"triangulation {sp['triangulation_ms_per_frame']:.1f} ms/frame"
    )
    for name, runs in (("dev", dev), ("test", test), ("stress (test seeds)", stress)):
        s = summarize(runs)
        print(
            f"{name} seeds: found >= {s['found_fraction_min']:.3f} (mean {s['found_fraction_mean']:.4f}), "
            f"id switches {s['identity_switches_total']}, duplicates {s['duplicates_total']}, false persons "
            f"{s['false_persons_total']}, impure {s['impure_persons_total']}; body error {s['body_error_mm_mean']:.1f}"
            f" mm vs oracle {s['body_error_oracle_mm_mean']:.1f} mm (ratio mean {s['body_error_ratio_mean']:.3f},"
            f" max {s['body_error_ratio_max']:.3f}); hands {s['hand_error_mm_mean']:.1f} mm vs oracle "
            f"{s['hand_error_oracle_mm_mean']:.1f} mm"
        )
    print(f"load average before {load_before}, after {os.getloadavg()}; wrote {RESULTS}")


if __name__ == "__main__":
    main()
