"""The Anny export against Anny itself (runs only where `anny` and `torch` are importable).

The posing here uses a small verification LBS written in this test (local rotation matrices in, vertices out),
checking the exported arrays independently of `tasks.models.lbs`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from optional import need
from totalcapture import ASSETS_DIR, resource_path

anny = need("anny")
torch = need("torch")

from totalcapture.pipeline.build import anny_export as ax  # noqa: E402
from totalcapture.pipeline.io.model_files import load_model, read_npz  # noqa: E402
from totalcapture.tasks.models import anny_parts as ap  # noqa: E402

ASSETS = resource_path(ASSETS_DIR)
PARTS = ("anny_groundtruth", "anny_body", "anny_face", "anny_hand_left", "anny_hand_right")
pytestmark = pytest.mark.anny


FLIP: np.ndarray | None = None
"""(822,) +-1: the sign of each identity coefficient in this Anny install relative to the one the committed assets
were built with. On some installs one nearly flat coefficient (#51, ~1e-5) comes out negated (the same sampled
identities give exactly the opposite value); every comparison with Anny here maps its coefficients through this."""


@pytest.fixture(scope="module")
def src():
    global FLIP
    source = ax.load_source()
    committed = read_npz(ASSETS / "anny_groundtruth.npz")["anny_coef_mean"].astype(np.float64)
    c = ax.sample_identity_coeffs(source, np.random.default_rng(0), ax.N_SAMPLES, ax.local_changes_for(source, "all"))
    mean = c.mean(axis=0)  # the build's own sample (`build_assets`, seed 0)
    negated = np.isclose(mean, -committed, rtol=1e-5, atol=1e-9) & ~np.isclose(mean, committed, rtol=1e-5, atol=1e-9)
    FLIP = np.where(negated, -1.0, 1.0)
    return source


@pytest.fixture(scope="module")
def models():
    return {n: load_model(ASSETS / f"{n}.npz") for n in PARTS}


@pytest.fixture(scope="module")
def extras():
    return {n: read_npz(ASSETS / f"{n}.npz") for n in PARTS}


def rotvec(r):
    th = np.linalg.norm(r)
    if th < 1e-12:
        return np.eye(3)
    k = r / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def chain(parents, local, joints_rest):
    """World rotations (J, 3, 3) and posed joints (J, 3) of local rotations in world-aligned rest axes."""
    g = np.zeros_like(local)
    p = np.zeros_like(joints_rest)
    for j, par in enumerate(parents):
        if par < 0:
            g[j], p[j] = local[j], joints_rest[j]
        else:
            g[j] = g[par] @ local[j]
            p[j] = p[par] + g[par] @ (joints_rest[j] - joints_rest[par])
    return g, p


def verify_lbs(model, local, beta, psi, trans=None):
    """Vertices (V, 3), world rotations, posed joints of `model` for local rotations (J, 3, 3)."""
    v = model.verts_template + model.shapedirs @ beta
    if model.num_expression:
        v = v + model.exprdirs @ psi
    j = model.joints_template + model.joint_shapedirs @ beta
    g, p = chain(model.parents, local, j)
    w = model.skinning_weights
    out = np.zeros_like(v)
    for jj in range(model.num_joints):
        col = w[:, [jj]].toarray().ravel()
        nz = col > 0
        out[nz] += col[nz, None] * ((v[nz] - j[jj]) @ g[jj].T + p[jj])
    return out + (0.0 if trans is None else trans), g, p


def anny_coeffs(src, id_coef, psi):
    c = np.zeros(src.model.blendshapes.shape[0])
    c[src.id_index] = id_coef * FLIP  # committed convention -> this install's
    c[src.expr_index] = psi
    return torch.as_tensor(c[None], dtype=torch.float64)


def anny_world_forward(src, id_coef, psi, g_bones, p_bones):
    """Anny's forward ('world' pose parameterization) for bone world rotations / heads in the model frame."""
    m = src.model
    c = anny_coeffs(src, id_coef, psi)
    with torch.no_grad():
        rest = m.get_rest_model(c)
        w = ap.anny_world_poses(rest["rest_bone_poses"][0].numpy(), g_bones, p_bones)
        out = anny.models.rigged_model.RiggedModelWithLinearBlendShapes.forward(
            m, torch.as_tensor(w[None]), c, pose_parameterization="world"
        )
    return ap.to_model(out["vertices"][0].numpy())


def project(src, ex, c):
    """Projection of Anny identity coefficients c onto an exported basis: (beta, projected coefficients)."""
    mean, dirs = ex["anny_coef_mean"].astype(np.float64), ex["anny_coef_dirs"].astype(np.float64)
    b = src.id_dirs.reshape(len(src.id_dirs), -1) * FLIP[:, None]
    idx = None
    if "full_index" in ex:
        idx = ex["full_index"]
        b = src.id_dirs[:, idx].reshape(len(src.id_dirs), -1) * FLIP[:, None]
    comps = dirs @ b  # (K, D)
    beta = np.linalg.lstsq(comps.T, (c - mean) @ b, rcond=None)[0]
    return beta, mean + beta @ dirs


def random_identity(src, rng, n):
    """(n, 822) sampled identities in the committed coefficient convention."""
    return ax.sample_identity_coeffs(src, rng, n, ax.local_changes_for(src, "all")) * FLIP


def test_groundtruth_matches_anny_native_pose(src, models, extras):
    """20 samples of (phenotype, local changes, pose, facial actions) with Anny's own local-ref pose."""
    model, ex = models["anny_groundtruth"], extras["anny_groundtruth"]
    m = src.model
    rng = np.random.default_rng(1)
    ids = random_identity(src, rng, 20)
    errs, trunc = [], []
    for s in range(20):
        beta, c_proj = project(src, ex, ids[s])
        psi = rng.uniform(0, 1, 52) * (rng.uniform(size=52) < 0.3)
        rv = rng.normal(scale=0.25, size=(len(m.bone_labels), 3))
        d = np.tile(np.eye(4), (len(rv), 1, 1))
        d[:, :3, :3] = [rotvec(r) for r in rv]
        d[0, :3, 3] = rng.normal(scale=0.2, size=3)
        c = anny_coeffs(src, c_proj, psi)
        with torch.no_grad():
            rest = m.get_rest_model(c)
            out = anny.models.rigged_model.RiggedModelWithLinearBlendShapes.forward(m, torch.as_tensor(d[None]), c)
            full = m.get_rest_vertices(anny_coeffs(src, ids[s], psi))[0].numpy()
        trunc.append(np.linalg.norm(ap.to_model(full) - ap.to_model(rest["rest_vertices"][0].numpy()), axis=1))
        # pose of the exported model from Anny's bone poses: T = W P^-1, G_model = M G M^T
        w_, p_ = out["bone_poses"][0].numpy(), rest["rest_bone_poses"][0].numpy()
        g = np.einsum(
            "ij,bjk,lk->bil",
            ap.M_ANNY_TO_MODEL,
            w_[:, :3, :3] @ np.transpose(p_[:, :3, :3], (0, 2, 1)),
            ap.M_ANNY_TO_MODEL,
        )
        local = g.copy()
        local[1:] = np.transpose(g[model.parents[1:]], (0, 2, 1)) @ g[1:]
        joints = model.joints_template + model.joint_shapedirs @ beta
        trans = ap.to_model(w_[0, :3, 3]) - joints[0]
        ours, _, _ = verify_lbs(model, local, beta, psi, trans)
        errs.append(np.linalg.norm(ours - ap.to_model(out["vertices"][0].numpy()), axis=1))
    e, t = np.concatenate(errs) * 1e3, np.concatenate(trunc) * 1e3
    print(
        f"groundtruth vs Anny: max {e.max():.4f} mm mean {e.mean():.5f} mm; "
        f"PCA truncation mean {t.mean():.2f} mm max {t.max():.2f} mm"
    )
    assert e.max() <= 0.1


def _merged_pose(src, model, rng, scale, free):
    """Local rotations of `model` (free joints random) and the induced Anny bone world rotations / heads."""
    local = np.tile(np.eye(3), (model.num_joints, 1, 1))
    for j in free:
        local[j] = rotvec(rng.normal(scale=scale, size=3))
    return local


def _bone_world(src, model, groups, g, p, joints, id_coef):
    heads = src.heads_template + np.einsum("c,cbx->bx", id_coef, src.heads_id_dirs)
    gb = np.tile(np.eye(3), (len(src.bone_labels), 1, 1))
    pb = heads.copy()
    for b in range(len(src.bone_labels)):
        j = groups[b]
        gb[b] = g[j]
        pb[b] = p[j] + g[j] @ (heads[b] - joints[j])
    return gb, pb


@pytest.mark.parametrize("name", ["anny_body", "anny_face", "anny_hand_left", "anny_hand_right"])
def test_part_matches_anny(src, models, extras, name):
    """Each part posed by the verification LBS against Anny's forward at the same identity, pose and expression."""
    model, ex = models[name], extras[name]
    labels = src.bone_labels
    rng = np.random.default_rng(2)
    meta_groups = {
        "anny_body": [g for _, _, g, _ in ap.BODY_JOINTS],
        "anny_face": [["neck01", "neck02", "neck03"], ["head"], ["eye.L"], ["eye.R"]],
    }
    if name.startswith("anny_hand"):
        s = "L" if name.endswith("left") else "R"
        groups_list = [[f"wrist.{s}"] + [f"metacarpal{k}.{s}" for k in range(1, 5)]]
        groups_list += [[f"finger{f}-{k}.{s}"] for f in range(1, 6) for k in range(1, 4)]
    else:
        groups_list = meta_groups[name]
    groups = np.zeros(len(labels), dtype=np.int64)
    for j, gl in enumerate(groups_list):
        for b in gl:
            groups[labels.index(b)] = j
    free = [j for j in range(model.num_joints) if not model.joint_names[j].endswith(("_foot", "_hand"))]
    interp = None
    if "interp_indptr" in ex:
        import scipy.sparse as sp

        interp = sp.csr_array(
            (ex["interp_data"].astype(np.float64), ex["interp_indices"], ex["interp_indptr"]),
            shape=tuple(ex["interp_shape"]),
        )
    errs, trunc = [], []
    ids = random_identity(src, rng, 20)
    for s_ in range(20):
        beta, c_proj = project(src, ex, ids[s_])
        psi = rng.uniform(0, 1, 52) * (rng.uniform(size=52) < 0.3) if model.num_expression else np.zeros(52)
        local = _merged_pose(src, model, rng, 0.3, free)
        ours, g, p = verify_lbs(model, local, beta, psi[: model.num_expression])
        joints = model.joints_template + model.joint_shapedirs @ beta
        gb, pb = _bone_world(src, model, groups, g, p, joints, c_proj)
        # bones outside the part follow its root rigidly
        ref = anny_world_forward(src, c_proj, psi, gb, pb)
        c_full = anny_coeffs(src, ids[s_], psi)
        with torch.no_grad():
            full_rest = ap.to_model(src.model.get_rest_vertices(c_full)[0].numpy())
            proj_rest = ap.to_model(src.model.get_rest_vertices(anny_coeffs(src, c_proj, psi))[0].numpy())
        if interp is not None:
            ref, full_rest, proj_rest = interp @ ref, interp @ full_rest, interp @ proj_rest
        else:
            ref, full_rest, proj_rest = ref[ex["full_index"]], full_rest[ex["full_index"]], proj_rest[ex["full_index"]]
        errs.append(np.linalg.norm(ours - ref, axis=1))
        trunc.append(np.linalg.norm(full_rest - proj_rest, axis=1))
    e, t = np.concatenate(errs) * 1e3, np.concatenate(trunc) * 1e3
    print(
        f"{name} vs Anny: max {e.max():.4f} mm mean {e.mean():.5f} mm; "
        f"PCA truncation (arbitrary identities) mean {t.mean():.2f} mm max {t.max():.2f} mm"
    )
    # the body part interpolates skinning weights across the decimated triangles (not exact under pose)
    assert e.max() <= (5.0 if interp is not None else 0.1)
    if interp is not None:
        assert e.mean() <= 0.5


def test_assets_fast_subset(src, extras):
    """The PCA of the ground truth (first stage of the build) reproduces the committed basis."""
    rng = np.random.default_rng(0)
    c = ax.sample_identity_coeffs(src, rng, ax.N_SAMPLES, ax.local_changes_for(src, "all"))
    pca = ap.pca_in_coeff_space(src.id_dirs.reshape(len(src.id_dirs), -1), c, ax.N_ID_GROUNDTRUTH)
    ex = extras["anny_groundtruth"]
    assert (FLIP < 0).sum() <= 1, f"coefficients negated in this Anny install: {np.flatnonzero(FLIP < 0)}"
    np.testing.assert_allclose((pca.coef_dirs * FLIP).astype(np.float32), ex["anny_coef_dirs"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose((pca.coef_mean * FLIP).astype(np.float32), ex["anny_coef_mean"], rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_rebuild_reproduces_committed(tmp_path):
    """A full rebuild gives the committed models: the same geometry everywhere, the same arrays (float32 storage)
    where this platform's quadric decimation gives the committed body mesh.

    open3d's decimation is not reproducible across CPUs: on some machines it yields the same 7,008-vertex body with
    another face order and vertex numbering, and the sparse regressors built on it pick slightly different support.
    The models must then still agree geometrically: keypoints within 0.2 mm, surfaces within 1 mm.
    """
    from totalcapture.tasks.geometry.mesh import point_to_surface
    from totalcapture.tasks.models import lbs

    ax.build_assets(tmp_path, seed=0)
    same_topology = np.array_equal(
        read_npz(tmp_path / "anny_body.npz")["faces"], read_npz(ASSETS / "anny_body.npz")["faces"]
    )
    rng = np.random.default_rng(0)
    for name in PARTS:
        new, old = load_model(tmp_path / f"{name}.npz"), load_model(ASSETS / f"{name}.npz")
        assert (new.num_verts, new.num_params, new.num_joints) == (old.num_verts, old.num_params, old.num_joints), name
        for trial in range(3):
            x = old.default_params() + (0.1 * rng.standard_normal(old.num_params) if trial else 0.0)
            a, b = lbs.forward(new, x), lbs.forward(old, x)
            ka, kb = np.asarray(a.keypoints), np.asarray(b.keypoints)
            np.testing.assert_array_equal(np.isfinite(ka), np.isfinite(kb), err_msg=name)
            ok = np.isfinite(kb[:, 0])
            assert np.linalg.norm(ka[ok] - kb[ok], axis=1).max() < 2e-4, f"{name}: keypoints moved"
            va, vb = np.asarray(a.verts), np.asarray(b.verts)
            if np.array_equal(new.faces, old.faces):
                assert np.abs(va - vb).max() < 1e-5, f"{name}: vertices moved"
            else:
                assert point_to_surface(va, vb, old.faces).max() < 1e-3, f"{name}: surface moved"
                assert point_to_surface(vb, va, new.faces).max() < 1e-3, f"{name}: surface moved"
    for name in ax.ASSET_FILES:
        new, old = read_npz(tmp_path / name), read_npz(ASSETS / name)
        assert sorted(new) == sorted(old), name
        if not same_topology:
            continue
        for k in old:
            if old[k].dtype.kind == "f":
                np.testing.assert_allclose(new[k], old[k], rtol=1e-5, atol=1e-6, err_msg=f"{name}:{k}")
            elif k == "metadata_json":  # numbers in it (explained variance) carry BLAS rounding in the last digits
                _assert_close_json(json.loads(str(new[k])), json.loads(str(old[k])), f"{name}:{k}")
            else:
                np.testing.assert_array_equal(new[k], old[k], err_msg=f"{name}:{k}")


def _assert_close_json(a, b, where: str) -> None:
    """Equal JSON values, floats compared to 1e-9 relative."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert sorted(a) == sorted(b), where
        for key in a:
            _assert_close_json(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close_json(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert np.isclose(a, b, rtol=1e-9, atol=1e-15), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"
