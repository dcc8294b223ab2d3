"""Learn the built-in detector's hand and face offsets (`tasks.capture.detector_offsets`) from benchmark runs.

    python -m totalcapture.pipeline.build.detector_offsets OUT [OUT ...] --out assets/detector_offsets.npz

Each OUT is a `totalcapture benchmark` folder whose runs detected with the built-in detector and triangulated with
the offsets off, e.g. `totalcapture benchmark OUT --split dev --seeds 11,12,13,14 --noise realistic --config C
--until triangulate --width 1920 --height 1080` with C = `{detect: {mode: always, max_people: 1}, ingest:
{max_people: 1}, triangulate: {detector_offsets: []}}`. Train on seeds that are neither the suite's dev nor its
test seeds. For every sequence the newest run's `triangulate` keypoints (person 0) are paired with the truth
(`sequences/<name>/gt/keypoints3d.npz`). A run uses a file learned here with `triangulate: {detector_offsets_file:
FILE}` (`schemas.triangulation.TriangulateConfig`).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.engine.runner import latest_run_log
from totalcapture.pipeline.engine.store import DONE, ArtifactStore
from totalcapture.pipeline.io.detector_offsets import save_detector_offsets
from totalcapture.pipeline.io.panoptic import discover_sequence
from totalcapture.pipeline.report.evaluate_people import load_gt_people
from totalcapture.tasks.capture.detector_offsets import DetectorOffsets, learn_offsets


def newest_run_keys(work: Path) -> dict[str, str]:
    """{stage: instance key} of the newest run record in a sequence's work folder."""
    record, _ = latest_run_log(work)
    if record is None or "keys" not in record:
        raise InputError(f"{work / 'runs'}: no run record (run `totalcapture benchmark` first)")
    return record["keys"]


def sequence_samples(seq_dir: Path, work: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """(frame, 137, 3) triangulated keypoints and truth of one benchmark sequence (person 0, finished frames),
    metres, and the fitting cameras' median image height (pixels)."""
    keys = newest_run_keys(work)
    if "detect" not in keys or "triangulate" not in keys:
        raise InputError(
            f"{work}: the newest run has no {'detect' if 'detect' not in keys else 'triangulate'} stage; learn from "
            "runs of the built-in detector (`detect: {mode: always}`)"
        )
    store = ArtifactStore(str(work / "store.zarr"), create=False, check_writable=False)
    inst = store.instance("triangulate", keys["triangulate"])
    if inst.attrs.get("config", {}).get("detector_offsets", False):
        raise InputError(
            f"{work}: its triangulation already took the detector offsets off; rerun with "
            "`triangulate: {detector_offsets: []}` to learn them"
        )
    done = np.flatnonzero(inst.status() == DONE)
    xyz = inst.read_all("keypoints3d")[done, 0, :, :3].astype(np.float64)
    frames, gt = load_gt_people(seq_dir / "gt")
    at = np.searchsorted(frames, np.asarray(inst.frames)[done])
    man = discover_sequence(seq_dir)
    height = int(np.median(man.rig.arrays(man.rig.fit_cameras).image_sizes()[:, 1]))
    return xyz, gt[at, 0], height


def learn_from_benchmarks(outs: list[Path]) -> tuple[DetectorOffsets, dict]:
    """The offsets learned from every sequence of the benchmark folders `outs`, and their metadata."""
    detected, truth, heights, names = [], [], [], []
    for out in outs:
        seqs = (
            sorted(p for p in (out / "sequences").iterdir() if (p / "gt").is_dir())
            if (out / "sequences").is_dir()
            else []
        )
        if not seqs:
            raise InputError(f"{out}: no benchmark sequences (expected {out / 'sequences'}/<name>/gt)")
        for seq_dir in seqs:
            xyz, gt, height = sequence_samples(seq_dir, out / "work" / seq_dir.name)
            detected.append(xyz)
            truth.append(gt)
            heights.append(height)
            names.append(f"{out.name}/{seq_dir.name}")
    offsets = learn_offsets(np.concatenate(detected), np.concatenate(truth))
    try:
        from importlib.metadata import version

        detector = f"mediapipe=={version('mediapipe')} Holistic"
    except Exception:  # noqa: BLE001 - the version is a label; learning works without the package's metadata
        detector = "mediapipe Holistic"
    metadata = {
        "detector": detector,
        "image_height_px": int(np.median(heights)),
        "sequences": names,
        "samples": int(sum(len(d) for d in detected)),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    return offsets, metadata


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path, help="`totalcapture benchmark` output folders")
    ap.add_argument("--out", type=Path, required=True, help="the offsets file to write (.npz)")
    args = ap.parse_args(argv)
    try:
        offsets, metadata = learn_from_benchmarks(args.outs)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.out.exists():
        print(f"note: replacing {args.out}", file=sys.stderr)
    save_detector_offsets(args.out, offsets, metadata)
    hand = np.linalg.norm(offsets.hand, axis=1) * 1e3
    face = np.linalg.norm(offsets.face, axis=1) * 1e3
    print(
        f"{args.out}: from {metadata['samples']} frames of {len(metadata['sequences'])} sequences at "
        f"{metadata['image_height_px']} rows; hand offsets {hand.min():.1f}-{hand.max():.1f} mm (mean {hand.mean():.1f}), "
        f"face {face.min():.1f}-{face.max():.1f} mm (mean {face.mean():.1f}); a run takes them off with "
        f"`triangulate: {{detector_offsets_file: {args.out}}}` in its config"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
