"""Speed of the Adam building blocks (`tasks.adam`) on the bundled Frankenstein's mesh, one core.

Run: `.venv/bin/python benchmarks/bench_adam_blocks.py` (sets the BLAS thread variables to 1 itself). Writes
`benchmarks/results/adam_blocks.json`.

Mesh: `pipeline.io.models.default_frankenstein()` (12,209 output vertices, 24,220 triangles, 137 keypoints).
Timed (median over repeats unless said):

- ``laplacian_ms``: `clothing.cotangent_laplacian` of the posed mesh;
- ``normal_offsets_ms``: one frame of `clothing.fit_normal_offsets` (eq. 11) of the posed mesh against a cloud of
  `CLOUD_POINTS` points on the mesh moved 1 cm out along the normals plus 2 mm noise, face and hands masked;
  ``normal_offsets_error_mm`` its mean |delta - 10 mm| on the unmasked, matched vertices (``_unsmoothed``:
  smoothing_length 0; ``_scalar_smoothing``: ``smooth_scalar=True``, same cloud);
- ``unpose_ms``: `unpose.vertex_transforms` + `unpose.unpose_surface` of one frame;
- ``regressor_s``: `regressor.learn_keypoint_regressor` for the 137 keypoints from `REG_SAMPLES` posed meshes of
  random identities and poses (targets: the model's own keypoints moved by a fixed 2 cm offset each plus 3 mm
  noise), timed once; ``regressor_heldout_mm`` / ``model_regressor_heldout_mm`` the RMS keypoint error of the
  learned and of the model's own regressor on 50 held-out samples;
- ``pca_s``: `shape_space.fit_shape_space` with K = 40 of `PCA_MESHES` rest meshes of random identities, once.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
import numpy as np
from totalcapture.pipeline.io.models import default_frankenstein
from totalcapture.tasks.adam.clothing import cotangent_laplacian, fit_normal_offsets
from totalcapture.tasks.adam.regressor import learn_keypoint_regressor, regressor_error
from totalcapture.tasks.adam.shape_space import fit_shape_space
from totalcapture.tasks.adam.unpose import unpose_surface, vertex_transforms
from totalcapture.tasks.geometry.mesh import vertex_normals
from totalcapture.tasks.models.lbs import forward

ROOT = Path(__file__).resolve().parents[1]
CLOUD_POINTS = 40000
REG_SAMPLES = 100
PCA_MESHES = 350
REPEATS = 5


def _median_ms(fun, repeats=REPEATS):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _random_params(model, rng, pose_scale=0.2):
    p = model.default_params()
    sl = model.param_slices
    for name in ("body_pose", "hand_left_pose", "hand_right_pose", "global_rotation"):
        p[sl[name]] = rng.normal(0, pose_scale, sl[name].stop - sl[name].start)
    for name in ("body_identity", "face_identity"):
        p[sl[name]] = rng.normal(0, 1.0, sl[name].stop - sl[name].start)
    p[sl["translation"]] = rng.uniform(-1, 1, 3)
    return p


def main() -> None:
    load_start = os.getloadavg()
    fm = default_frankenstein()
    model = fm.model
    rng = np.random.default_rng(0)
    out = forward(model, _random_params(model, rng))
    verts, faces = out.verts, model.faces
    res: dict = {"mesh_vertices": int(verts.shape[0]), "mesh_triangles": int(faces.shape[0])}

    res["laplacian_ms"] = _median_ms(lambda: cotangent_laplacian(verts, faces))
    normals = vertex_normals(verts, faces)
    tri = rng.integers(0, faces.shape[0], CLOUD_POINTS)
    bary = rng.dirichlet(np.ones(3), CLOUD_POINTS)
    on_surface = np.einsum("nk,nka->na", bary, (verts + 0.01 * normals)[faces[tri]])
    cloud = on_surface + rng.normal(0, 2e-3, on_surface.shape)
    keep = np.isin(model.vertex_part, [1, 2, 3])  # face and hands
    fit = fit_normal_offsets(verts, faces, cloud, keep_mask=keep)
    res["normal_offsets_ms"] = _median_ms(lambda: fit_normal_offsets(verts, faces, cloud, keep_mask=keep))
    free = fit.matched & ~keep
    res["normal_offsets_error_mm"] = 1e3 * float(np.abs(fit.offsets[free] - 0.01).mean())
    res["normal_offsets_matched_fraction"] = float(fit.matched.mean())
    for label, kwargs in (("unsmoothed", {"smoothing_length": 0.0}), ("scalar_smoothing", {"smooth_scalar": True})):
        other = fit_normal_offsets(verts, faces, cloud, keep_mask=keep, **kwargs)
        res[f"normal_offsets_error_mm_{label}"] = 1e3 * float(np.abs(other.offsets[free] - 0.01).mean())
    res["unpose_ms"] = _median_ms(lambda: unpose_surface(vertex_transforms(model, out), fit.verts_displaced))

    # regressor: targets are the model's keypoints shifted by a fixed per-keypoint offset (a detector's bias)
    bias = rng.normal(0, 0.02 / np.sqrt(3), (model.num_keypoints, 3))

    def samples(n):
        outs = [forward(model, _random_params(model, rng)) for _ in range(n)]
        v = np.stack([o.verts for o in outs])
        # the bias rotates with the root so that it stays attached to the body
        root = np.stack([o.joint_transforms[0, :3, :3] for o in outs])
        clean = np.stack([o.keypoints for o in outs])
        kps = clean + np.einsum("sab,kb->ska", root, bias) + rng.normal(0, 3e-3 / np.sqrt(3), clean.shape)
        return v, kps, np.ones(kps.shape[:2], dtype=bool), clean

    v_train, k_train, val_train, _ = samples(REG_SAMPLES)
    t0 = time.perf_counter()
    reg = learn_keypoint_regressor(v_train, k_train, val_train, radius=0.2, keypoint_names=model.keypoint_names)
    res["regressor_s"] = time.perf_counter() - t0
    res["regressor_max_support"] = int(np.diff(reg.indptr).max())
    v_test, k_test, val_test, clean_test = samples(50)
    res["regressor_heldout_mm"] = 1e3 * regressor_error(reg, v_test, k_test, val_test)
    res["model_regressor_heldout_mm"] = 1e3 * float(np.sqrt(((clean_test - k_test) ** 2).sum(axis=2).mean()))

    # PCA
    sl = model.param_slices
    meshes = np.empty((PCA_MESHES, model.num_verts_out, 3))
    for i in range(PCA_MESHES):
        p = model.default_params()
        p[sl["body_identity"]] = rng.normal(0, 1, sl["body_identity"].stop - sl["body_identity"].start)
        p[sl["face_identity"]] = rng.normal(0, 1, sl["face_identity"].stop - sl["face_identity"].start)
        meshes[i] = model.blend @ forward(model, p).verts_rest
    meshes += rng.normal(0, 1e-3, meshes.shape)  # clothing-like detail beyond the model's own basis
    t0 = time.perf_counter()
    space = fit_shape_space(meshes, 40)
    res["pca_s"] = time.perf_counter() - t0
    res["pca_explained_variance_40"] = float(space.explained_variance_ratio.sum())

    res["load_average_1min_start_end"] = [load_start[0], os.getloadavg()[0]]
    res["machine"] = f"{platform.machine()} {os.cpu_count()} cores, one thread (BLAS threads = 1)"
    path = ROOT / "benchmarks" / "results" / "adam_blocks.json"
    path.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
