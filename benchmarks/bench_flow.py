"""Optical-flow propagation on one core: the cost of one flow pass per frame, and crop versus full-frame flow.

1. One pass per frame: `flow_frame` (both neighbours propagated through every fitting view, triangulated, the
   model re-fitted with keypoints, ICP, seams, priors and the propagated vertices) on frames of a finished store,
   median over frames. Target: <= 1.5 s per frame for 16 views at 960x540.
2. Crop versus full frame, against ground truth: in every fitting view, the rendered (clothed) ground-truth mesh's
   vertices visible in both frames are moved by dense flow from frame t to t+1; end-point error (px) against their
   true projections, and the time per view, for flow computed on the crop around the person and on the whole image,
   with DIS (presets medium and fast) and Farnebäck. Target: the crop >= 3x faster at equal end-point error.

Run: `python benchmarks/bench_flow.py [--seq demo_work/sample --work demo_work]`. Without them it simulates a
4-frame 16-view 960x540 sequence and fits it up to `fit_icp_2` first (a few minutes). Writes
`benchmarks/results/flow.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io import layout

RESULTS = Path(__file__).resolve().parent / "results"


def _machine() -> dict:
    import cv2

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "load_average_1_5_15_min": list(os.getloadavg()),
    }


def _ensure_inputs(seq: Path | None, work: Path | None) -> tuple[Path, Path]:
    from totalcapture.pipeline.engine.runner import run_pipeline
    from totalcapture.pipeline.sim.simulate import simulate
    from totalcapture.schemas.simulation import SimulationConfig

    if seq is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_flow_"))
        seq = simulate(
            tmp / "seq", SimulationConfig(frames=4, views=16, eval_views=0), scheduler="threads", progress=False
        )
        work = tmp / "work"
    if work is None:
        work = seq.parent / "bench_flow_work"
    run_pipeline(seq, str(work), scheduler="threads", workers=2, until="fit_icp_2", progress=False)
    return seq, work


def time_flow_passes(seq: Path, work: Path, frames: int) -> dict:
    """Median seconds of `flow_frame` on up to `frames` interior frames (inputs read from fit_icp_2)."""
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, read_output, store_location
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.stages.temporal import flow_frame
    from totalcapture.schemas.config import PipelineConfig

    manifest = discover_sequence(seq)
    store = ArtifactStore(store_location(str(work)), create=False)
    fit = latest_instance(store, "fit_icp_2")
    tri = latest_instance(store, "triangulate")
    pc = latest_instance(store, "pointcloud")
    ident = latest_instance(store, "identity")
    config = PipelineConfig().flow
    idx = list(range(1, len(fit.frames) - 1))[:frames]
    times, supported = [], []
    for i in idx:
        f = fit.frames[i]
        args = {
            "params": [fit.read_frame("params", j) for j in (i - 1, i, i + 1)],
            "vertices": [read_output(fit, "vertices", j) for j in (i - 1, i, i + 1)],
            "keypoints3d": tri.read_frame("keypoints3d", i),
            "identity": ident.read_reduction("params"),
            "identity_fixed": ident.read_reduction("fixed"),
            "points": pc.read_frame("points", i),
            "normals": pc.read_frame("normals", i),
            "count": pc.read_frame("count", i),
        }
        t0 = time.perf_counter()
        out = flow_frame(**args, manifest=manifest, frame=f, config=config)
        times.append(time.perf_counter() - t0)
        supported.append(float((out["support"] > 0).mean()))
    return {
        "frames": idx,
        "seconds": times,
        "median_s": float(np.median(times)),
        "views": len(manifest.rig.fit_cameras),
        "propagated_fraction": float(np.mean(supported)),
    }


def crop_versus_full(seq: Path, pairs: int, methods: list[tuple[str, str]]) -> dict:
    """End-point error (px) and time per view of flow on the crop and on the full frame, per method."""
    import cv2
    from totalcapture.pipeline.io.meshes import read_mesh
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.tasks.capture.flow import crop_box, dense_flow, sample_bilinear, visible_vertices
    from totalcapture.tasks.geometry.camera import project_points

    manifest = discover_sequence(seq)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    frames = manifest.frames[: pairs + 1]
    out: dict = {}
    for method, preset in methods:
        for mode in ("crop", "full"):
            errs, secs = [], []
            for a, b in zip(frames[:-1], frames[1:]):
                va, faces = read_mesh(layout.gt_mesh_file(seq, a))
                vb, _ = read_mesh(layout.gt_mesh_file(seq, b))
                ids = np.arange(0, va.shape[0], max(1, va.shape[0] // 3000))
                vis = visible_vertices(va, faces, cams.centres_world, ids, nthreads=1)
                vis &= visible_vertices(vb, faces, cams.centres_world, ids, nthreads=1)
                uva = project_points(va[ids], cams.K, cams.dist, cams.R, cams.t).uv
                uvb = project_points(vb[ids], cams.K, cams.dist, cams.R, cams.t).uv
                for v, name in enumerate(manifest.rig.fit_cameras):
                    ia = cv2.imread(str(layout.image_file(seq, name, a)), cv2.IMREAD_GRAYSCALE)
                    ib = cv2.imread(str(layout.image_file(seq, name, b)), cv2.IMREAD_GRAYSCALE)
                    h, w = ia.shape
                    pts = np.where(vis[v][:, None], uva[v], np.nan)
                    if mode == "crop":
                        box = crop_box(np.concatenate([pts, uvb[v]]), w, h, 12)
                    else:
                        box = (0, 0, w, h)
                    if box is None:
                        continue
                    x0, y0, x1, y1 = box
                    t0 = time.perf_counter()
                    flow = dense_flow(
                        np.ascontiguousarray(ia[y0:y1, x0:x1]), np.ascontiguousarray(ib[y0:y1, x0:x1]), method, preset
                    )
                    secs.append(time.perf_counter() - t0)
                    moved = pts - [x0, y0] + sample_bilinear(flow, pts - [x0, y0]) + [x0, y0]
                    ok = np.isfinite(moved).all(axis=1)
                    errs.append(np.linalg.norm(moved[ok] - uvb[v][ok], axis=1))
            e = np.concatenate(errs)
            out[f"{method}-{preset}-{mode}"] = {
                "epe_median_px": float(np.median(e)),
                "epe_mean_px": float(e.mean()),
                "epe_p90_px": float(np.percentile(e, 90)),
                "ms_per_view": 1e3 * float(np.median(secs)),
                "points": int(e.size),
            }
    return out


def main(argv: list[str] | None = None) -> int:
    import cv2
    from threadpoolctl import threadpool_limits

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seq", type=Path, default=None, help="a simulated sequence (with gt/ meshes)")
    parser.add_argument("--work", type=Path, default=None, help="its work directory (fitted to fit_icp_2)")
    parser.add_argument("--frames", type=int, default=6, help="frames timed for the flow pass")
    parser.add_argument("--pairs", type=int, default=3, help="frame pairs for crop versus full frame")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    load_start = list(os.getloadavg())
    seq, work = _ensure_inputs(args.seq, args.work)
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        passes = time_flow_passes(seq, work, args.frames)
        flows = crop_versus_full(seq, args.pairs, [("dis", "ultrafast"), ("dis", "medium"), ("farneback", "default")])
    from totalcapture.schemas.config import FlowConfig

    default = FlowConfig()
    method = f"{default.method}-{default.dis_preset if default.method == 'dis' else 'default'}"
    crop, full = flows[f"{method}-crop"], flows[f"{method}-full"]
    report = {
        "sequence": str(seq),
        "method": method,
        "flow_pass": passes,
        "flow_methods": flows,
        "crop_speedup": full["ms_per_view"] / crop["ms_per_view"],
        "crop_epe_ratio": crop["epe_median_px"] / full["epe_median_px"],
        "targets": {"flow_pass_s_max": 1.5, "crop_speedup_min": 3.0},
        "machine": {**_machine(), "load_average_1_5_15_min": {"start": load_start, "end": list(os.getloadavg())}},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "flow.json").write_text(json.dumps(report, indent=1))
    print(
        f"flow pass: median {passes['median_s']:.2f} s/frame over {len(passes['frames'])} frames ({passes['views']} views)"
    )
    for k, r in flows.items():
        print(
            f"{k:<26} EPE median {r['epe_median_px']:.3f} px  p90 {r['epe_p90_px']:.3f}  {r['ms_per_view']:.1f} ms/view"
        )
    print(f"crop speed-up {report['crop_speedup']:.2f}x at EPE ratio {report['crop_epe_ratio']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
