"""Benchmark: everyone in the room, from video (issue 25) — the built-in multi-person detector on a rendered crowd.

A crowd of `--people` participants walking and gesturing among each other plus `--bystanders` people standing
outside the arena where only one or two cameras see them is rendered into `--views` cameras
(`pipeline.sim.crowd_render`, ground truth for everyone), and a single person the same way (the K = 1
reference). Then:

- **detector**: per image, MediaPipe Holistic's one pass (the detector before issue 25, `detect.max_people: 1`)
  against the multi-person detector (`pipeline.detect.people.PeopleDetector`, the `detect` stage's default), and
  the multi-person detector without each of its aids (3D proposals, masked re-detection, tiles): milliseconds per
  image (one thread; the load average says how busy the machine was), people found per view against the people
  in the image (`recall_in_image`) and against those not more than half hidden behind a nearer person
  (`recall_unoccluded`), `precision` (detections that are one of the true people), per-group median 2D error of the
  matched detections against the projected true keypoints (the simulator's keypoint definitions: a constant offset
  of the detector's landmark conventions is part of it) and the fraction of those keypoints detected, per person;
- **pipeline**: `ingest.max_people: auto` resolved (`pipeline.stages.people_count.resolve_people`, the detector
  run first), then `totalcapture run` through `--until`: people counted, bystanders reported, per-person 3D errors
  (median and mean over the body / hands / face keypoints of the matched slot, metres), people found per frame
  (slot within 0.15 m median of the true body), identity switches (a true person's slot changing between frames
  where they are found), bystanders in slots; the run's seconds per frame against the single-person sequence's.

Writes `benchmarks/results/detect_people.json` (or `--out`).
Run: `.venv/bin/python benchmarks/bench_detect_people.py [--work DIR] [--people 3] [--bystanders 1] [--frames 20]
[--views 8] [--width 1280 --height 720] [--until triangulate]`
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
from scipy.optimize import linear_sum_assignment
from totalcapture.pipeline.io import layout
from totalcapture.schemas.keypoints import TOTAL_137

RESULTS = Path(__file__).resolve().parent / "results" / "detect_people.json"
GROUPS = ("body25", "hand_left", "hand_right", "face70")


def truth(seq: Path, manifest, with_bystanders: bool = True):
    """gt keypoints (frame, person, 137, 3) (bystanders last), the number of participants, and per (frame, view,
    person): uv (.., 137, 2) (NaN outside the image), in_image (>= 8 body keypoints inside), unoccluded (in the
    image and not half covered by the body box of a nearer person)."""
    from totalcapture.tasks.geometry.camera import project_points

    gt = np.load(layout.gt_keypoints_file(seq))
    kp = np.concatenate([gt[g] for g in GROUPS], axis=2)
    n_part = kp.shape[1]
    if with_bystanders:
        kp = np.concatenate([kp, np.load(seq / "gt" / "bystanders.npz")["keypoints"]], axis=1)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    n_f, n_p = kp.shape[:2]
    proj = project_points(np.nan_to_num(kp.reshape(-1, 137, 3)), cams.K, cams.dist, cams.R, cams.t)
    uv = proj.uv.reshape(cams.n_views, n_f, n_p, 137, 2).transpose(1, 0, 2, 3, 4)
    depth = proj.depth.reshape(cams.n_views, n_f, n_p, 137).transpose(1, 0, 2, 3)
    w, h = cams.image_size(0)
    ok = np.isfinite(kp[:, None, :, :, 0]) & (depth > 0.1)
    ok &= (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    uv = np.where(ok[..., None], uv, np.nan)
    in_image = ok[..., :25].sum(axis=-1) >= 8
    body = np.where(ok[..., :25, None], uv[..., :25, :], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanmin(body, axis=-2), np.nanmax(body, axis=-2)  # (frame, view, person, 2)
        near = np.nanmedian(np.where(ok[..., :25], depth[..., :25], np.nan), axis=-1)  # (frame, view, person)
    ov = np.clip(np.minimum(hi[:, :, :, None], hi[:, :, None]) - np.maximum(lo[:, :, :, None], lo[:, :, None]), 0, None)
    area = np.prod(hi - lo, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cover = np.nan_to_num(ov[..., 0] * ov[..., 1] / area[..., None], nan=0.0)  # (f, v, p, q) q's box over p's
    nearer = near[:, :, None, :] < near[:, :, :, None] - 0.1
    hidden = np.any(nearer & (cover >= 0.5) & in_image[:, :, None, :], axis=-1)
    return kp, n_part, uv, in_image, in_image & ~hidden


def match_views(det: np.ndarray, uv: np.ndarray, present: np.ndarray, gate_px: float) -> np.ndarray:
    """(frame, view, person) index of the detection matched to each true person (-1 none): Hungarian on the median
    body distance per view, gated."""
    n_f, n_v = det.shape[:2]
    out = np.full(present.shape, -1, np.int64)
    for f in range(n_f):
        for v in range(n_v):
            real = np.flatnonzero(np.any(det[f, v, :, :25, 2] > 0, axis=-1))
            who = np.flatnonzero(present[f, v])
            if not real.size or not who.size:
                continue
            d = np.linalg.norm(det[f, v, real][:, None, :25, :2] - uv[f, v, who][None, :, :25], axis=-1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                cost = np.nanmedian(np.where(det[f, v, real][:, None, :25, 2] > 0, d, np.nan), axis=-1)
            cost = np.nan_to_num(cost, nan=1e9)
            r, c = linear_sum_assignment(cost)
            ok = cost[r, c] < gate_px
            out[f, v, who[c[ok]]] = real[r[ok]]
    return out


def quality(det: np.ndarray, uv, in_image, unoccluded, n_part: int, gate_px: float) -> dict:
    m = match_views(det, uv, in_image, gate_px)
    found = m >= 0
    n_det = int(np.any(det[..., :25, 2] > 0, axis=-1).sum())
    part = np.arange(in_image.shape[2]) < n_part
    out = {
        "recall_in_image": float(found[..., part][in_image[..., part]].mean()),
        "recall_unoccluded": float(found[..., part][unoccluded[..., part]].mean()),
        "precision": float(found.sum() / max(n_det, 1)),
        "detections": n_det,
        "people_in_images": int(in_image[..., part].sum()),
        "per_person_recall_in_image": [
            float(found[..., p][in_image[..., p]].mean()) if in_image[..., p].any() else None
            for p in range(in_image.shape[2])
        ],
    }
    if (~part).any():
        out["bystander_found_in_their_views"] = float(found[..., ~part][in_image[..., ~part]].mean())
    f_i, v_i, p_i = np.nonzero(found)
    got = det[f_i, v_i, m[f_i, v_i, p_i]]
    err = np.linalg.norm(got[..., :2] - uv[f_i, v_i, p_i], axis=-1)
    groups = {}
    for g in GROUPS:
        sl = TOTAL_137.slices[g]
        e = err[:, sl]
        want = np.isfinite(uv[f_i, v_i, p_i][:, sl, 0])
        groups[g] = {
            "median_px": float(np.nanmedian(e)) if np.isfinite(e).any() else None,
            "detected": float(np.isfinite(e)[want].mean()) if want.any() else None,
        }
    out["groups"] = groups
    return out


def run_detectors(manifest, variants: dict[str, dict]) -> dict[str, dict]:
    """Holistic's one pass (one tracker per camera, label "holistic_one_pass") and the multi-person detector with
    each of `variants` (name -> `PeopleSettings` fields), interleaved frame by frame on the same images so that a
    busy machine slows them alike. Per detector: keypoints (frame, view, person, 137, 3), seconds per image over
    all frames and without the first (models loaded, trackers started), 3D proposals."""
    from totalcapture.pipeline.detect.holistic import HolisticDetector
    from totalcapture.pipeline.detect.people import PeopleDetector, PeopleSettings
    from totalcapture.pipeline.io.panoptic import read_image

    cams = manifest.rig.fit_cameras
    arrays = manifest.rig.arrays(cams)
    n_f, n_v = len(manifest.frames), len(cams)
    holistic = [HolisticDetector() for _ in cams]
    people = {name: PeopleDetector(n_v, PeopleSettings(**kw), arrays) for name, kw in variants.items()}
    names = ["holistic_one_pass", *people]
    kp = {"holistic_one_pass": np.full((n_f, n_v, 1, 137, 3), np.nan, np.float32)}
    kp["holistic_one_pass"][..., 2] = 0
    seconds = {n: np.zeros(n_f) for n in names}
    for i, f in enumerate(manifest.frames):
        images = [read_image(manifest.root, c, f) for c in cams]
        t0 = time.perf_counter()
        for v, img in enumerate(images):
            found = holistic[v].detect(img)
            if found is not None:
                kp["holistic_one_pass"][i, v, 0] = found
        seconds["holistic_one_pass"][i] = time.perf_counter() - t0
        for name, det in people.items():
            t0 = time.perf_counter()
            k, _ = det.detect(images, f)
            seconds[name][i] = time.perf_counter() - t0
            kp.setdefault(name, []).append(k)
    out = {}
    for name in names:
        k = kp[name] if name == "holistic_one_pass" else np.stack(kp[name])
        out[name] = {
            "keypoints": k,
            "ms_per_image": 1000 * seconds[name].sum() / (n_f * n_v),
            "ms_per_image_after_first_frame": 1000 * seconds[name][1:].sum() / max((n_f - 1) * n_v, 1),
            "proposals_3d": people[name].proposed if name in people else None,
        }
    for h in holistic:
        h.__exit__(None, None, None)
    for det in people.values():
        det.close()
    return out


def pipeline(seq: Path, work: Path, until: str, kp_gt: np.ndarray, n_part: int) -> dict:
    """auto resolved, the run through `until`, per-person 3D figures."""
    from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
    from totalcapture.pipeline.stages.people_count import describe_count, resolve_people
    from totalcapture.schemas.config import PipelineConfig

    config = PipelineConfig()
    t0 = time.perf_counter()

    def run_detect(cfg):
        return run_pipeline(str(seq), str(work), cfg, "synchronous", until="detect", progress=False)

    resolved, counts = resolve_people(config, load_sequences(str(seq), ""), run_detect)
    t_detect = time.perf_counter() - t0
    res = run_pipeline(str(seq), str(work), resolved, "synchronous", until=until, progress=False)
    t_all = time.perf_counter() - t0
    name = next(iter(res.plan.contexts))
    stage = until if until not in ("detect", "ingest", "track") else "triangulate"
    inst = res.instances[(stage, name)]
    art = "keypoints3d" if stage in ("triangulate", "uncertainty") else "keypoints"
    kp = np.asarray(inst.read_all(art))[..., :3].astype(np.float64)  # (frame, slot, 137, 3)
    n_f, n_s = kp.shape[:2]
    ing = res.instances[("ingest", name)]
    out = {
        "resolved_max_people": resolved.ingest.max_people,
        "count": describe_count(name, counts[name]),
        "bystanders_reported": int(counts[name].bystanders.size),
        "persons_few_views_per_frame": ing.read_all("persons_few_views").tolist(),
        "seconds_detect_and_count": t_detect,
        "seconds_total": t_all,
        "seconds_per_frame": t_all / n_f,
        "stage_evaluated": stage,
        "failed": len(res.summary.failed),
    }
    n_gt = kp_gt.shape[1]
    slot = np.full((n_f, n_gt), -1)
    for f in range(n_f):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            d = np.nanmedian(np.linalg.norm(kp[f][:, None, :25] - kp_gt[f][None, :, :25], axis=-1), axis=-1)
        d = np.nan_to_num(d, nan=1e3)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < 0.15
        slot[f, c[ok]] = r[ok]
    part = np.arange(n_gt) < n_part
    present = np.isfinite(kp_gt[:, :, 8, 0])
    out["people_found_per_frame"] = (slot[:, part] >= 0).sum(axis=1).tolist()
    out["participants_present_per_frame"] = present[:, part].sum(axis=1).tolist()
    out["found_fraction"] = float((slot[:, part] >= 0)[present[:, part]].mean())
    out["bystander_in_a_slot_frames"] = int((slot[:, ~part] >= 0).sum())
    switches = 0
    for p in np.flatnonzero(part):
        s = slot[:, p][slot[:, p] >= 0]
        switches += int((s[1:] != s[:-1]).sum())
    out["identity_switches"] = switches
    per = []
    for p in np.flatnonzero(part):
        f_i = np.flatnonzero(slot[:, p] >= 0)
        row = {"person": int(p), "frames_found": int(f_i.size)}
        if f_i.size:
            e = np.linalg.norm(kp[f_i, slot[f_i, p]] - kp_gt[f_i, p], axis=-1)  # (n, 137)
            for g in GROUPS:
                eg = e[:, TOTAL_137.slices[g]]
                row[f"{g}_median_m"] = float(np.nanmedian(eg)) if np.isfinite(eg).any() else None
                row[f"{g}_mean_m"] = float(np.nanmean(eg)) if np.isfinite(eg).any() else None
                row[f"{g}_triangulated"] = float(np.isfinite(eg).mean())
        per.append(row)
    out["per_person"] = per
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", help="folder for the sequences and stores (default: a temporary one)")
    ap.add_argument("--people", type=int, default=3)
    ap.add_argument("--bystanders", type=int, default=1)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rig", default="dome", choices=("dome", "arc"))
    ap.add_argument("--until", default="triangulate", help="last stage of the pipeline run")
    ap.add_argument("--skip-ablations", action="store_true", help="only the default multi-person detector")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.sim.crowd_render import write_crowd_images

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_detect_people_"))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    common = {
        "frames": args.frames,
        "views": args.views,
        "width": args.width,
        "height": args.height,
        "seed": args.seed,
        "rig": args.rig,
    }
    crowd = work / "crowd"
    if not (crowd / "sequence.yaml").exists():
        write_crowd_images(crowd, people=args.people, bystanders=args.bystanders, **common)
    single = work / "single"
    if not (single / "sequence.yaml").exists():
        write_crowd_images(single, people=1, **common)
    t_render = time.perf_counter() - t0
    gate = 0.08 * args.width
    result = {
        "command": "python benchmarks/bench_detect_people.py "
        + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("work", "out", "skip_ablations")
        ),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": 1},
        "load_average_before": list(load0),
        "scene": {**common, "people": args.people, "bystanders": args.bystanders, "render_seconds": t_render},
        "match_gate_px": gate,
    }
    detector = {}
    for label, seq in (("crowd", crowd), ("single", single)):
        man = discover_sequence(seq)
        kp_gt, n_part, uv, in_image, unocc = truth(seq, man, with_bystanders=label == "crowd")
        variants = {"people": {}}
        if label == "crowd" and not args.skip_ablations:
            variants.update(
                {
                    "people_no_3d": {"from_3d": False},
                    "people_no_mask": {"mask_rounds": 0},
                    "people_no_tiles": {"tiles": False},
                }
            )
        rows = {}
        for name, r in run_detectors(man, variants).items():
            kp = r.pop("keypoints")
            rows[name] = {"settings": variants.get(name), **r, **quality(kp, uv, in_image, unocc, n_part, gate)}
        rows["people_over_holistic_time"] = (
            rows["people"]["ms_per_image_after_first_frame"]
            / rows["holistic_one_pass"]["ms_per_image_after_first_frame"]
        )
        detector[label] = rows
        print(
            label,
            {
                k: (round(v["ms_per_image"]), round(v["recall_unoccluded"], 3), round(v["precision"], 3))
                for k, v in rows.items()
                if isinstance(v, dict)
            },
        )
    detector["people_ms_per_image_crowd_over_single"] = (
        detector["crowd"]["people"]["ms_per_image_after_first_frame"]
        / detector["single"]["people"]["ms_per_image_after_first_frame"]
    )
    result["detector"] = detector
    runs = {}
    for label, seq in (("crowd", crowd), ("single", single)):
        man = discover_sequence(seq)
        kp_gt, n_part, *_ = truth(seq, man, with_bystanders=label == "crowd")
        runs[label] = pipeline(seq, work / f"store_{label}", args.until, kp_gt, n_part)
        print(
            label,
            {
                k: runs[label][k]
                for k in (
                    "resolved_max_people",
                    "found_fraction",
                    "identity_switches",
                    "bystander_in_a_slot_frames",
                    "seconds_per_frame",
                )
            },
        )
    runs["crowd_over_single_seconds_per_frame"] = (
        runs["crowd"]["seconds_per_frame"] / runs["single"]["seconds_per_frame"]
    )
    result["pipeline"] = runs
    result["load_average_after"] = list(os.getloadavg())
    result["wall_s"] = time.perf_counter() - t0
    write_result(result, args.out)


if __name__ == "__main__":
    main()
