"""Benchmark: export time and file size per format for a finished stage (the 60-frame demo by default).

Each format is exported alone into a fresh temporary directory with `runner.export_stage` (what
`totalcapture export` calls), single thread; the time includes reading the stage from the store and, for the
model formats, re-posing the model. For `glb` it also re-poses the file from its own data (skin + animation
sampled at each frame, `tests/gltf_sampling.py`) and reports the distance to the model's mesh of that frame
(percentiles over all vertices and frames, mm). Prints a table and writes `benchmarks/results/export.json`.

Run: `.venv/bin/python benchmarks/bench_export.py WORK [--stage flow_3] [--formats glb,bvh,...]`
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from totalcapture.pipeline.engine.runner import (
    EXPORT_FORMATS,
    ArtifactStore,
    export_stage,
    latest_instance,
    resolve_stage_name,
    store_location,
)
from totalcapture.pipeline.io.params import WORLD_TO_YUP, motion_of_instance
from totalcapture.tasks.models.lbs import forward

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test suite's glTF sampler
from gltf_sampling import pose_glb

RESULTS = Path(__file__).parent / "results" / "export.json"


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def glb_repose_error_mm(path: Path, work: str, stage: str) -> dict:
    """Distances (mm) between the glb re-posed at each frame's time and the model's mesh of that frame."""
    motion = motion_of_instance(latest_instance(ArtifactStore(store_location(work), create=False), stage))
    errors = []
    for i in range(motion.num_frames):
        expected = forward(motion.model, motion.params[i]).verts @ WORLD_TO_YUP.T
        errors.append(np.linalg.norm(pose_glb(path, i / motion.fps) - expected, axis=1))
    err = np.concatenate(errors) * 1e3
    return {
        "frames": motion.num_frames,
        "vertices": int(errors[0].size),
        "p50": float(np.percentile(err, 50)),
        "p99": float(np.percentile(err, 99)),
        "p99.9": float(np.percentile(err, 99.9)),
        "max": float(err.max()),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", help="a work directory with a finished run (e.g. demo_work)")
    ap.add_argument("--stage", default="flow_3")
    ap.add_argument("--formats", default=",".join(EXPORT_FORMATS))
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    stage = resolve_stage_name(args.stage)
    rows = []
    for fmt in args.formats.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            written = export_stage(args.work, args.stage, Path(tmp) / "out", mesh_format=fmt)
            seconds = time.perf_counter() - t0
            files = {kind: _size(path) for kind, path in written.items()}
            n_files = sum(1 if p.is_file() else sum(1 for f in p.rglob("*") if f.is_file()) for p in written.values())
            row = {
                "format": fmt,
                "seconds": round(seconds, 3),
                "bytes": sum(files.values()),
                "files": n_files,
                "by_kind": files,
            }
            if fmt == "glb":
                row["repose_error_mm"] = glb_repose_error_mm(written["glb"], args.work, stage)
        rows.append(row)
        print(
            f"{fmt:10s} {seconds:7.2f} s  {sum(files.values()) / 1e6:8.2f} MB  {n_files:5d} files"
            + (f"  re-posed: {row['repose_error_mm']}" if "repose_error_mm" in row else "")
        )
    result = {
        "stage": stage,
        "work": str(args.work),
        "rows": rows,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
