"""Adam against the Frankenstein it was built from: forward + keypoint Jacobian, and the ICP vertex Jacobian, one core.

Run: `.venv/bin/python benchmarks/bench_adam_model.py ADAM.npz` (a build of `totalcapture adam build`, e.g. the one
`benchmarks/bench_table1.py --keep DIR` leaves in DIR/adam.npz). Writes `benchmarks/results/adam_model.json`.

Both models are timed in the same process with the same code (`tasks.models.lbs`), median ms over `--repeats`
calls, the two models alternating call by call (a change of machine load hits both alike); the pose parameters
change at every call (identity and expression fixed, as in tracking, so the rest-shape
memo of `lbs` serves both alike):

- ``forward_keypoint_jacobian_ms``: `lbs.forward` + `lbs.keypoint_jacobian` (the keypoint term of every fit);
- ``forward_icp_jacobian_ms``: `lbs.forward` + `lbs.map_jacobian(sparse=True)` of 2,500 evenly spaced body vertices
  (the ICP term; plan built beforehand, as `tasks.capture.fitting` does).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
import scipy.sparse as sp
from _results import write_result
from totalcapture.pipeline.io.model_files import load_adam
from totalcapture.pipeline.io.models import default_frankenstein
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import PART_BODY

ROOT = Path(__file__).resolve().parents[1]
ICP_VERTICES = 2500


def _setup(model):
    body = np.flatnonzero(model.vertex_part == PART_BODY)
    ids = body[np.linspace(0, body.size - 1, ICP_VERTICES).round().astype(np.int64)]
    plan = lbs.make_map_plan(
        model, sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, model.num_verts_out))
    )
    pose = np.r_[
        model.param_slices["global_rotation"],
        model.param_slices["body_pose"],
        model.param_slices["hand_left_pose"],
        model.param_slices["hand_right_pose"],
    ]
    return {
        "forward_keypoint_jacobian_ms": lambda o: lbs.keypoint_jacobian(model, o),
        "forward_icp_jacobian_ms": lambda o: lbs.map_jacobian(model, o, plan, sparse=True),
    }, pose


def _time(models: dict, repeats: int, seed: int) -> dict[str, dict[str, float]]:
    """Median ms per model and measurement; the models alternate call by call (load changes hit both alike)."""
    rng = np.random.default_rng(seed)
    setups = {name: _setup(m) for name, m in models.items()}
    times = {name: {k: [] for k in setups[name][0]} for name in models}
    for r in range(repeats + 3):
        for key in ("forward_keypoint_jacobian_ms", "forward_icp_jacobian_ms"):
            for name, model in models.items():
                funs, pose = setups[name]
                p = model.default_params()
                p[pose] = rng.normal(scale=0.2, size=pose.size)
                t0 = time.perf_counter()
                funs[key](lbs.forward(model, p))
                if r >= 3:  # warm-up: plans and caches
                    times[name][key].append(time.perf_counter() - t0)
    return {n: {k: round(float(np.median(v)) * 1000, 3) for k, v in t.items()} for n, t in times.items()}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("adam", help="an Adam model file")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "adam_model.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    adam = load_adam(args.adam).model
    frank = default_frankenstein().model
    models = {"frankenstein": frank, "adam": adam}
    timed = _time(models, args.repeats, 0)
    rows = {n: {"vertices": m.num_verts_out, "params": m.num_params, **timed[n]} for n, m in models.items()}
    for key in ("forward_keypoint_jacobian_ms", "forward_icp_jacobian_ms"):
        rows[f"adam_over_frankenstein_{key[:-3]}"] = round(rows["adam"][key] / rows["frankenstein"][key], 3)
    result = {
        "command": f"benchmarks/bench_adam_model.py {args.adam} --repeats {args.repeats}",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (one thread)",
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        **rows,
    }
    write_result(result, args.out, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
