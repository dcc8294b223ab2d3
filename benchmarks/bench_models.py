"""Body-model speed: forward, rest shape and analytic Jacobians (`tasks.models.lbs`), median ms on one core.

Run: `.venv/bin/python benchmarks/bench_models.py` (one BLAS thread: `benchmarks/_prologue.py`)
(add `--no-torch` to skip the torch reference). Writes `benchmarks/results/models.json`.

Models: a synthetic Frankenstein of realistic size (`tasks.models.synthetic`), and the default Anny Frankenstein
(`pipeline.io.models.default_frankenstein()`, the one the fitter uses) when the assets are there.

What is timed (each a median over repeats; the parameter vector changes at every call so that no cache can
serve a repeated input):

- ``rest_shape_ms`` / ``forward_ms`` / ``forward_keypoint_jacobian_ms``: *pose-only* changes (identity and
  expression fixed, as in tracking): the rest-shape memo of `tasks.models.lbs` is hit;
- the same with ``_cold``: identity and expression also change at every call (the memo never hits);
- ``forward_vertex_jacobian_ms``: `lbs.forward` + `lbs.vertex_jacobian(sparse=True)` of all output vertices
  (CSR (3 V_out, P); the plan of all vertices is cached per model, as in use); ``vertex_jacobian_nnz`` its size;
- ``icp_jacobian_ms``: `lbs.map_jacobian(sparse=True)` of 2,500 evenly spaced output vertices at a fixed state
  (plan built beforehand, as `tasks.capture.fitting` does); ``icp_projected_ms`` the same with ``project=normals``
  (dense (M, P) point-to-plane rows); ``icp_plan_ms`` building that plan.

Torch reference (if `torch` and `anny` import): Anny's own model (`anny.Anny`, all 874 blendshapes, 104 bones,
13,718 vertices, float64, ``torch.set_num_threads(1)``), `RiggedModelWithLinearBlendShapes.forward` with the
default "local-ref" pose parameterisation, as a function of P = 427 parameters: translation (3), a rotation
vector per bone (312, via `roma.rotvec_to_rotmat`) and 112 blendshape coefficients (the first 60 identity ones and
the 52 facial actions; the others 0). Timed: the forward under `torch.no_grad`; `torch.func.jacrev` of 137
keypoints (fixed barycentric combinations of 3 random vertices each); `torch.func.jacfwd` of all vertices. The
Jacobians take seconds, so each is timed once (after a forward warm-up). The ratio columns divide the torch time
by ours on the Anny Frankenstein; the models differ (Anny's full mesh, a dense blendshape product over all 874
shapes, versus our 12k-vertex Frankenstein with compact bases), so the ratio is an order of magnitude, not a
like-for-like comparison.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
import scipy.sparse as sp
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.frankenstein import PartSpec, build_frankenstein
from totalcapture.tasks.models.synthetic import body_region_masks, make_body, make_face, make_hand

logger = logging.getLogger("bench_models")
ROOT = Path(__file__).resolve().parents[1]
TARGETS_MS = {"forward_keypoint_jacobian": 5.0, "forward_vertex_jacobian": 120.0}
ICP_VERTICES = 2500


def synthetic_frankenstein():
    """~20k internal vertices, ~50 joints, ~340 parameters."""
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
    """The default Frankenstein (`pipeline.io.models.default_frankenstein`), or None without the assets."""
    try:
        from totalcapture.pipeline.io.models import default_frankenstein

        return default_frankenstein().model
    except FileNotFoundError as err:
        logger.info("no Anny Frankenstein: %s", err)
        return None


def _median_ms(fun, repeats: int, warmup: bool = True) -> float:
    if warmup:
        fun(-1)  # plans, caches
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fun(i)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _param_sequence(model, n: int, cold: bool, seed: int = 0) -> list[np.ndarray]:
    """n + 1 parameter vectors: random pose (0.1 rad), unit scales; identity/expression fixed unless `cold`."""
    rng = np.random.default_rng(seed)
    base = model.default_params()
    sl = model.param_slices
    shape_cols = np.arange(sl["body_identity"].start, sl["face_expression"].stop)
    base[shape_cols] = rng.normal(size=shape_cols.size) * 0.5
    out = []
    for _ in range(n + 1):
        p = base.copy()
        pose = np.arange(0, sl["hand_left_scale"].start)
        p[pose] += rng.normal(size=pose.size) * 0.1
        if cold:
            p[shape_cols] = rng.normal(size=shape_cols.size) * 0.5
        out.append(p)
    return out


def bench(model, repeats: int = 30, lbs_module=lbs) -> dict:
    """Medians (ms) of the quantities in the module docstring for one model."""
    m = lbs_module
    hot, cold = _param_sequence(model, repeats, False), _param_sequence(model, repeats, True, seed=1)
    row = {
        "model": model.name,
        "internal_vertices": model.num_verts,
        "output_vertices": model.num_verts_out,
        "joints": model.num_joints,
        "params": model.num_params,
        "keypoints": model.num_keypoints,
    }
    for suffix, seq in (("", hot), ("_cold", cold)):
        row["rest_shape" + suffix + "_ms"] = _median_ms(lambda i, s=seq: m.rest_shape(model, s[i]), repeats)
        row["forward" + suffix + "_ms"] = _median_ms(lambda i, s=seq: m.forward(model, s[i]), repeats)
        row["forward_keypoint_jacobian" + suffix + "_ms"] = _median_ms(
            lambda i, s=seq: m.keypoint_jacobian(model, m.forward(model, s[i])), repeats
        )
    n_v = max(5, repeats // 3)
    row["forward_vertex_jacobian_ms"] = _median_ms(
        lambda i: m.vertex_jacobian(model, m.forward(model, hot[i]), sparse=True), n_v
    )
    row["vertex_jacobian_nnz"] = int(m.vertex_jacobian(model, m.forward(model, hot[0]), sparse=True).nnz)
    ids = np.linspace(0, model.num_verts_out - 1, min(ICP_VERTICES, model.num_verts_out)).round().astype(np.int64)
    n_ext = model.num_verts_out + model.num_joints
    select = sp.csr_array((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n_ext))
    row["icp_plan_ms"] = _median_ms(lambda i: m.make_map_plan(model, select, "output"), 5)
    plan = m.make_map_plan(model, select, "output")
    out = m.forward(model, hot[0])
    row["icp_jacobian_ms"] = _median_ms(lambda i: m.map_jacobian(model, out, plan, sparse=True), repeats)
    normals = np.random.default_rng(2).normal(size=(ids.size, 3))
    try:
        row["icp_projected_ms"] = _median_ms(lambda i: m.map_jacobian(model, out, plan, project=normals), repeats)
    except TypeError:  # an lbs without `project`
        row["icp_projected_ms"] = None
    return row


def torch_reference(n_keypoints: int = 137) -> dict | None:
    """Anny's own forward and torch.func Jacobians (see the module docstring), or None without torch/anny."""
    try:
        import roma
        import torch
        from anny.models.rigged_model import RiggedModelWithLinearBlendShapes
        from totalcapture.pipeline.build.anny_export import load_anny_model
    except ImportError as err:
        logger.info("no torch reference: %s", err)
        return None
    torch.set_num_threads(1)
    m = load_anny_model()
    n_shapes, n_bones, n_v = m.blendshapes.shape[0], len(m.bone_labels), m.template_vertices.shape[0]
    labels = list(m.blendshape_labels)
    expr = [i for i, x in enumerate(labels) if x.startswith("facial_action:")]
    ident = [i for i, x in enumerate(labels) if not x.startswith("facial_action:")][:60]
    idx = torch.as_tensor(ident + expr)
    rng = np.random.default_rng(0)
    kp_ids = torch.as_tensor(rng.choice(n_v, (n_keypoints, 3)))
    kp_w = torch.as_tensor(rng.dirichlet(np.ones(3), n_keypoints))
    bottom = torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=torch.float64).expand(n_bones, 1, 4)

    def verts(x):
        t, rotvec, c_sub = x[:3], x[3 : 3 + 3 * n_bones].reshape(n_bones, 3), x[3 + 3 * n_bones :]
        coeffs = torch.zeros(n_shapes, dtype=x.dtype).index_add(0, idx, c_sub)
        rot = roma.rotvec_to_rotmat(rotvec)  # (B, 3, 3)
        pose = torch.cat([torch.cat([rot, torch.zeros(n_bones, 3, 1, dtype=x.dtype)], 2), bottom], 1)
        return RiggedModelWithLinearBlendShapes.forward(m, pose[None], coeffs[None])["vertices"][0] + t

    def keypoints(x):
        return (verts(x)[kp_ids] * kp_w[..., None]).sum(1).reshape(-1)

    n_p = 3 + 3 * n_bones + idx.numel()
    x = torch.as_tensor(rng.normal(size=n_p) * 0.1, dtype=torch.float64)
    with torch.no_grad():
        fwd = _median_ms(lambda i: verts(x), 10)
    kp_ms = _median_ms(lambda i: torch.func.jacrev(keypoints)(x), 1, warmup=False)
    vj_ms = _median_ms(lambda i: torch.func.jacfwd(lambda y: verts(y).reshape(-1))(x), 1, warmup=False)
    return {
        "model": "anny (torch)",
        "vertices": int(n_v),
        "bones": int(n_bones),
        "blendshapes": int(n_shapes),
        "params": int(n_p),
        "keypoints": n_keypoints,
        "torch": torch.__version__,
        "forward_ms": fwd,
        "forward_keypoint_jacobian_ms": kp_ms,
        "forward_vertex_jacobian_ms": vj_ms,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--no-torch", action="store_true", help="skip the torch.autograd reference on Anny")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    models = [synthetic_frankenstein()]
    anny = anny_frankenstein()
    if anny is not None:
        models.append(anny)
    rows = [bench(mdl, args.repeats) for mdl in models]
    keys = (
        "rest_shape_ms",
        "rest_shape_cold_ms",
        "forward_ms",
        "forward_cold_ms",
        "forward_keypoint_jacobian_ms",
        "forward_keypoint_jacobian_cold_ms",
        "forward_vertex_jacobian_ms",
        "icp_jacobian_ms",
        "icp_projected_ms",
        "icp_plan_ms",
    )
    logger.info("%-24s %7s %4s %4s  %s  (ms)", "model", "V", "J", "P", " ".join(f"{k[:-3]:>10.10s}" for k in keys))
    for r in rows:
        vals = " ".join(f"{r[k]:10.2f}" if r[k] is not None else f"{'-':>10s}" for k in keys)
        logger.info("%-24s %7d %4d %4d  %s", r["model"], r["internal_vertices"], r["joints"], r["params"], vals)
    ref = None if args.no_torch else torch_reference()
    ratios = None
    if ref is not None:
        logger.info(
            "torch Anny: forward %.1f ms, keypoint jacrev %.0f ms, vertex jacfwd %.0f ms",
            ref["forward_ms"],
            ref["forward_keypoint_jacobian_ms"],
            ref["forward_vertex_jacobian_ms"],
        )
        if anny is not None:
            ours = rows[-1]
            ratios = {
                k: ref[k] / ours[k]
                for k in ("forward_ms", "forward_keypoint_jacobian_ms", "forward_vertex_jacobian_ms")
            }
            logger.info("torch / ours: %s", ", ".join(f"{k[:-3]} {v:.0f}x" for k, v in ratios.items()))
    out = ROOT / "benchmarks" / "results" / "models.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "targets_ms": TARGETS_MS,
        "machine": platform.processor() or platform.machine(),
        "threads": 1,
        "results": rows,
        "torch_reference": ref,
        "torch_over_ours": ratios,
    }
    out.write_text(json.dumps(payload, indent=2) + "\n")
    logger.info("wrote %s", out)


if __name__ == "__main__":
    main()
