"""Frankenstein forward + keypoint Jacobian and forward + full-vertex Jacobian, median ms on one core.

Run: OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_models.py
Writes benchmarks/results/models.json. Models: a synthetic Frankenstein of realistic size, and the default
Frankenstein from assets/ when its file exists.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from tasks import lbs  # noqa: E402
from tasks.frankenstein import PartSpec, build_frankenstein  # noqa: E402
from tasks.synthetic_models import body_region_masks, make_body, make_face, make_hand  # noqa: E402

logger = logging.getLogger("bench_models")
ROOT = Path(__file__).resolve().parents[1]
TARGETS_MS = {"forward_keypoint_jacobian": 5.0, "forward_vertex_jacobian": 120.0}


def synthetic_frankenstein():
    """~20k internal vertices, ~60 joints, ~300 parameters."""
    masks = body_region_masks(resolution=4)
    body = make_body(resolution=4, num_identity=10)
    return build_frankenstein(
        body,
        PartSpec(make_face(resolution=10, num_identity=40, num_expression=52), masks["face"], "head"),
        PartSpec(make_hand("left", resolution=3), masks["hand_left"], "left_wrist"),
        PartSpec(make_hand("right", resolution=3), masks["hand_right"], "right_wrist"),
        name="synthetic_frankenstein",
    ).model


def anny_frankenstein():
    """The default Frankenstein stitched from the Anny parts in assets/, if they are there."""
    from pipeline.model_io import load_model

    a = ROOT / "assets"
    names = ("anny_body", "anny_face", "anny_hand_left", "anny_hand_right", "anny_regions")
    if not all((a / f"{n}.npz").is_file() for n in names):
        return None
    regions = np.load(a / "anny_regions.npz")
    body = load_model(a / "anny_body.npz")
    return build_frankenstein(
        body,
        PartSpec(load_model(a / "anny_face.npz"), regions["body_head"], "head"),
        PartSpec(load_model(a / "anny_hand_left.npz"), regions["body_hand_left"], "left_wrist"),
        PartSpec(load_model(a / "anny_hand_right.npz"), regions["body_hand_right"], "right_wrist"),
        name="anny_frankenstein",
    ).model


def _median_ms(fun, repeats):
    fun()  # warm-up (plans, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def bench(model, repeats=30):
    rng = np.random.default_rng(0)
    p = model.default_params() + rng.normal(size=model.num_params) * 0.1
    for s in ("hand_left_scale", "hand_right_scale"):
        p[model.param_slices[s]] = 1.0

    def kp():
        lbs.keypoint_jacobian(model, lbs.forward(model, p))

    def fv():
        lbs.vertex_jacobian(model, lbs.forward(model, p), sparse=True)

    return {
        "model": model.name,
        "internal_vertices": model.num_verts,
        "output_vertices": model.num_verts_out,
        "joints": model.num_joints,
        "params": model.num_params,
        "keypoints": model.num_keypoints,
        "forward_ms": _median_ms(lambda: lbs.forward(model, p), repeats),
        "forward_keypoint_jacobian_ms": _median_ms(kp, repeats),
        "forward_vertex_jacobian_ms": _median_ms(fv, max(5, repeats // 3)),
    }


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    models = [synthetic_frankenstein()]
    anny = anny_frankenstein()
    if anny is not None:
        models.append(anny)
    asset = ROOT / "assets" / "frankenstein.npz"
    if asset.is_file():
        from pipeline.model_io import load_frankenstein, load_model

        try:
            models.append(load_frankenstein(asset).model)
        except Exception:  # noqa: BLE001 - fall back to a plain model file
            models.append(load_model(asset))
    rows = [bench(m) for m in models]
    header = f"{'model':28s} {'V':>7s} {'J':>4s} {'P':>4s} {'fwd':>8s} {'fwd+kpJ':>8s} {'fwd+vJ':>8s}  (ms)"
    logger.info(header)
    for r in rows:
        logger.info(
            "%-28s %7d %4d %4d %8.2f %8.2f %8.2f",
            r["model"], r["internal_vertices"], r["joints"], r["params"], r["forward_ms"],
            r["forward_keypoint_jacobian_ms"], r["forward_vertex_jacobian_ms"],
        )  # fmt: skip
    out = ROOT / "benchmarks" / "results" / "models.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "targets_ms": TARGETS_MS,
                "machine": platform.processor() or platform.machine(),
                "threads": 1,
                "results": rows,
            },
            indent=2,
        )  # fmt: skip
    )
    logger.info("wrote %s", out)


if __name__ == "__main__":
    main()
