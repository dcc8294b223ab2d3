"""A simulated multi-person sequence on disk (issue 15): `tasks.sim.crowd` written in the Panoptic layout.

    calibration_crowd.json      Panoptic calibration, centimetres (a 1920x1080 dome by default)
    openpose/<cam>/<cam>_<frame:08d>_keypoints.json   every reported person of the view (true people, ghosts),
                                in the simulator's shuffled order
    sequence.yaml               units: cm, fps
    gt/keypoints3d.npz          frames, body25 / hand_left / hand_right / face70: (frame, person, keypoint, 3) metres
                                (the single-person simulator's layout with a person axis), present (frame, person),
                                height_m (person,)
    gt/detections.npz           per file entry: person (frame, view, entry) true person (-1 = ghost or padding),
                                false_detection, hand_from (frame, view, entry, 2)
    gt/README.md

Run it with `totalcapture run SEQ --work W --config C` where C sets `ingest: {max_people: N}` (written next to the
sequence as `crowd_config.yaml`). No images and no point clouds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.io.panoptic import openpose_path, write_calibration, write_openpose
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.schemas.sequence import UNIT_TO_METRES
from totalcapture.tasks.sim.crowd import CrowdSequence, simulate_crowd
from totalcapture.tasks.sim.render import dome_cameras

UNITS = "cm"
SEQUENCE_NAME = "crowd"
DOME_RADIUS_M = (3.0, 3.4)
"""Camera distances of the dome (the people walk within 1.2 m of its axis), metres."""

_README = """\
Ground truth of a simulated crowd ({people} people, {frames} frames, {views} views, seed {seed}).

keypoints3d.npz: frames (frame,), body25 / hand_left / hand_right / face70 (frame, person, keypoint, 3) in metres,
in the calibration's world frame (y points down, floor at y = 0), NaN where the person is absent; present
(frame, person) bool; height_m (person,). The sequence on disk is in centimetres (`units: cm`).

detections.npz: for entry e of openpose/<cam>/<cam>_<frame>_keypoints.json (cam = cameras[view]):
person[frame, view, e] is the true person (-1: a ghost detection, or no such entry), false_detection[frame, view,
e] marks ghosts, hand_from[frame, view, e, 0/1] whose left / right hand the entry holds (-1 none; differs from
person for a hand mix-up).
"""


def write_crowd(
    out: str | Path,
    people: int = 3,
    frames: int = 60,
    views: int = 16,
    width: int = 1920,
    height: int = 1080,
    seed: int = 0,
    **crowd,
) -> tuple[Path, CrowdSequence]:
    """Simulate a crowd (`crowd`: further `CrowdConfig` fields) and write it under `out` (module docstring).

    Returns the sequence directory and the simulated `CrowdSequence` (detections in the order written).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cams, _ = dome_cameras(views, 0, width, height, np.random.default_rng([seed, 0]), radius_m=DOME_RADIUS_M)
    config = CrowdConfig(people=people, frames=frames, **crowd)
    seq = simulate_crowd(cams, config, np.random.default_rng([seed, 1]))
    names = [f"00_{i:02d}" for i in range(views)]
    cameras = cams.to_cameras(names)
    write_calibration(out / f"calibration_{SEQUENCE_NAME}.json", cameras, UNIT_TO_METRES[UNITS],
                      source="totalcapture simulate-crowd")  # fmt: skip
    det = seq.detections
    real = np.any(det[..., 2] > 0, axis=-1)  # (frame, view, detection): not padding
    n_e = max(1, int(real.sum(axis=-1).max()))
    person = np.full(real.shape[:2] + (n_e,), -1, np.int64)
    false_det = np.zeros(person.shape, bool)
    hand_from = np.full(person.shape + (2,), -1, np.int64)
    for f in range(frames):
        for v, cam in enumerate(names):
            keep = np.flatnonzero(real[f, v])
            write_openpose(openpose_path(out, cam, f), list(det[f, v, keep]))
            person[f, v, : keep.size] = seq.person[f, v, keep]
            false_det[f, v, : keep.size] = seq.false_detection[f, v, keep]
            hand_from[f, v, : keep.size] = seq.hand_from[f, v, keep]
    (out / "sequence.yaml").write_text(yaml.safe_dump({"units": UNITS, "fps": config.fps}, sort_keys=False))
    (out / "crowd_config.yaml").write_text(yaml.safe_dump({"ingest": {"max_people": people}}, sort_keys=False))
    gt = out / "gt"
    gt.mkdir(exist_ok=True)
    arrays = {"frames": np.arange(frames), "present": seq.present, "height_m": seq.height_m}
    for part, sl in TOTAL_137.slices.items():
        arrays[part] = seq.keypoints_world[:, :, sl]
    np.savez_compressed(gt / "keypoints3d.npz", **arrays)
    np.savez_compressed(gt / "detections.npz", cameras=np.array(names), person=person, false_detection=false_det,
                        hand_from=hand_from)  # fmt: skip
    (gt / "README.md").write_text(_README.format(people=people, frames=frames, views=views, seed=seed))
    (gt / "simulation.json").write_text(json.dumps(
        {"people": people, "frames": frames, "views": views, "width": width, "height": height, "seed": seed,
         "crowd": config.model_dump(mode="json")}, indent=1))  # fmt: skip
    return out, seq


def simulate_crowd_main(args) -> int:
    """`totalcapture simulate-crowd OUT --people --frames --views ...`."""
    out, seq = write_crowd(args.out, args.people, args.frames, args.views, args.width, args.height, args.seed,
                           noise_scale=args.noise_scale)  # fmt: skip
    found = seq.views_detected >= 3
    print(f"wrote {out}: {args.people} people, {args.frames} frames, {args.views} views; "
          f"{int(seq.false_detection.sum())} false detections, person-frames seen in >= 3 views: "
          f"{int(found.sum())} of {int(seq.present.sum())}")  # fmt: skip
    print(f"run it: totalcapture run {out} --work WORK --config {out / 'crowd_config.yaml'}")
    return 0
