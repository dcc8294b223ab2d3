"""What the report's per-camera sheets add: seconds of `write_camera_sheets` (K frames of every camera) against the
existing `write_overlays` (two cameras at full size + silhouette IoU over every frame) on the same run.

    python benchmarks/bench_camera_sheets.py SEQ WORK [--stage fit_keypoints] [--frames 3] [--repeats 3]

SEQ/WORK: a sequence and a run of it (e.g. the demo's sample: `totalcapture simulate SEQ --frames 60 --views 16
--eval-views 5 --width 960 --height 540 --seed 0`, then `totalcapture run SEQ --work WORK --until fit_keypoints`;
the sheets' cost depends on the cameras, image size and mesh, not on the stage). Writes
benchmarks/results/camera_sheets.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from totalcapture.pipeline.report.camera_sheets import write_camera_sheets
from totalcapture.pipeline.report.overlays import write_overlays


def _median_seconds(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("seq")
    ap.add_argument("work")
    ap.add_argument("--stage", default="fit_keypoints")
    ap.add_argument("--frames", type=int, default=3, help="frames per camera in the sheets")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "camera_sheets.json"))
    args = ap.parse_args(argv)
    load_start = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        base, base_all = _median_seconds(
            lambda: write_overlays(args.work, args.seq, args.stage, Path(tmp) / "a"), args.repeats
        )
        listing = {}

        def sheets():
            listing.update(write_camera_sheets(args.work, args.seq, args.stage, Path(tmp) / "b", args.frames))

        new, new_all = _median_seconds(sheets, args.repeats)
        sizes = [os.path.getsize(Path(tmp) / "b" / s["path"]) for s in listing["sheets"]]
    result = {
        "command": "python benchmarks/bench_camera_sheets.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "stage": args.stage,
        "cameras": len(listing["sheets"]),
        "skipped": listing["skipped"],
        "frames_per_camera": args.frames,
        "tile_size": listing["tile_size"],
        "sheet_bytes_total": int(sum(sizes)),
        "write_camera_sheets_s": new,
        "write_camera_sheets_runs_s": new_all,
        "baseline_write_overlays_s": base,
        "baseline_write_overlays_runs_s": base_all,
        "ratio_to_baseline": new / base,
        "load_average_at_start": load_start,
        "load_average_at_end": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
    }
    print(
        f"camera sheets: {result['cameras']} cameras x {args.frames} frames in {new:.2f} s (median of "
        f"{args.repeats}; {sum(sizes) / 1e6:.1f} MB of PNG); existing two-camera overlays + IoU: {base:.2f} s "
        f"({new / base:.2f} x)"
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
