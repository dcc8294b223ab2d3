"""The silhouette term: distance fields, the projection and its Jacobian, the term inside the fit's problem, and a
sphere and a body whose size is recovered from silhouettes alone."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import FitIcpConfig, FitWeightsConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import FitModel, FitPhase, _Problem, attach_silhouettes, fit_frame
from totalcapture.tasks.capture.silhouette import MASK_NONE, SilhouetteTargets, mesh_edges, signed_distance
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.models import lbs
from totalcapture.tasks.viz.overlay import render_silhouette_and_shading


def ring_cameras(
    n: int, width: int, height: int, radius: float = 3.0, centre=(0.0, 0.0, 0.0), dist=None, y_down: bool = False
) -> CameraArrays:
    """`n` cameras on a horizontal circle looking at `centre` (world y up, or down with `y_down`)."""
    centre = np.asarray(centre, float)
    Ks, Rs, ts = [], [], []
    up = np.array([0.0, -1.0 if y_down else 1.0, 0.0])
    for k in range(n):
        a = 2 * np.pi * k / n + 0.3
        c = centre + radius * np.array([np.cos(a), 0.15 * (k % 2), np.sin(a)])
        z = (centre - c) / np.linalg.norm(centre - c)
        x = np.cross(z, -up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        Ks.append([[1.1 * width, 0, width / 2], [0, 1.1 * width, height / 2], [0, 0, 1]])
        Rs.append(R)
        ts.append(-R @ c)
    d = np.zeros((n, 5)) if dist is None else np.tile(dist, (n, 1))
    return CameraArrays(K=np.array(Ks), dist=d, R=np.array(Rs), t=np.array(ts), size=np.tile([width, height], (n, 1)))


def icosphere(level: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: (V, 3) vertices and (F, 3) outward-oriented triangles."""
    t = (1 + 5**0.5) / 2
    v = [
        (-1, t, 0),
        (1, t, 0),
        (-1, -t, 0),
        (1, -t, 0),
        (0, -1, t),
        (0, 1, t),
        (0, -1, -t),
        (0, 1, -t),
        (t, 0, -1),
        (t, 0, 1),
        (-t, 0, -1),
        (-t, 0, 1),
    ]
    f = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(level):
        cache: dict = {}

        def mid(i, j, verts=verts, cache=cache):
            key = (min(i, j), max(i, j))
            if key not in cache:
                p = verts[i] + verts[j]
                verts.append(p / np.linalg.norm(p))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(verts), np.array(faces, np.int64)


def render_masks(verts, faces, cameras: CameraArrays, reduction: int = 1) -> np.ndarray:
    """(V, h, w) uint8 masks of a mesh (0 / 1), reduced by `reduction` (a pixel is foreground when most of it is)."""
    out = []
    for v in range(cameras.n_views):
        m, _ = render_silhouette_and_shading(verts, faces, cameras.select(v))
        h, w = m.shape
        m = m[: h - h % reduction, : w - w % reduction].reshape(h // reduction, reduction, w // reduction, reduction)
        out.append((m.mean(axis=(1, 3)) > 0.5).astype(np.uint8))
    return np.stack(out)


def test_signed_distance_is_negative_inside_and_half_a_pixel_at_the_contour():
    mask = np.zeros((40, 50), bool)
    mask[10:30, 15:35] = True
    d = signed_distance(mask)
    assert d[20, 25] < -9 and d[0, 0] > 10
    assert d[10, 25] == -0.5 and d[9, 25] == 0.5
    np.testing.assert_allclose(d[20, 5], 9.5)
    assert np.isinf(signed_distance(np.zeros((4, 4), bool))).all()


def test_mesh_edges_of_a_closed_mesh_have_two_triangles_each():
    verts, faces = icosphere(1)
    edges, tri = mesh_edges(faces)
    assert edges.shape[0] == 3 * faces.shape[0] // 2  # closed: every edge shared by two triangles
    for (a, b), (f0, f1) in zip(edges[:20], tri[:20]):
        assert {a, b} <= set(faces[f0]) and {a, b} <= set(faces[f1]) and f0 != f1


def _disk_targets(dist=None, reduction=2):
    cams = ring_cameras(3, 160, 120, dist=dist)
    verts, faces = icosphere(3)
    masks = render_masks(0.4 * verts, faces, cams, reduction)
    return SilhouetteTargets.from_masks(masks, cams, faces), cams, verts, faces


def test_projection_and_its_jacobian_with_distortion():
    targets, cams, _, _ = _disk_targets(dist=[-0.2, 0.05, 0.003, -0.002, 0.01])
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 0.4, (30, 3))
    view = rng.integers(0, 3, 30)
    uv, z, jac = targets.project(pts, view, True)
    ref = project_points(pts, cams.K, cams.dist, cams.R, cams.t).uv  # (view, point, 2)
    np.testing.assert_allclose(uv, ref[view, np.arange(30)], rtol=1e-12)
    h = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (targets.project(pts + e, view)[0] - targets.project(pts - e, view)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, :, a], fd, rtol=1e-6, atol=1e-4)


def test_residual_gradient_matches_finite_differences():
    """The distance at projected points and its analytic gradient (bilinear interpolant x projection Jacobian)
    against central differences, away from the interpolation grid's cell edges."""
    targets, cams, verts, _ = _disk_targets(dist=[-0.1, 0.02, 0.001, 0.001, 0.0])
    rng = np.random.default_rng(1)
    pts = 0.4 * verts[rng.choice(len(verts), 200)] * rng.uniform(0.8, 1.2, (200, 1))
    view = rng.integers(0, 3, 200)
    r, g = targets.residuals(pts, view, True)
    assert (r > 0).sum() > 20 and (r < 0).sum() > 20
    h = 1e-7
    fd = np.empty((200, 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd[:, a] = (targets.residuals(pts + e, view)[0] - targets.residuals(pts - e, view)[0]) / (2 * h)
    # points whose +-h step crosses a grid-cell edge have a kinked interpolant: leave them out
    uv, _, _ = targets.project(pts, view)
    q = (uv + 0.5) * targets.scale[view, None] - 0.5
    frac = q - np.floor(q)
    interior = ((frac > 0.01) & (frac < 0.99)).all(axis=1)
    assert interior.sum() > 150
    np.testing.assert_allclose(g[interior], fd[interior], rtol=1e-5, atol=1e-3)


def test_views_without_a_silhouette_are_left_out():
    cams = ring_cameras(3, 80, 60)
    masks = np.zeros((3, 60, 80), np.uint8)
    masks[0, 20:40, 30:50] = 1
    masks[1] = MASK_NONE
    verts, faces = icosphere(1)
    t = SilhouetteTargets.from_masks(masks, cams, faces)
    assert t.n_views == 1 and t.scale[0] == 1.0
    assert SilhouetteTargets.from_masks(np.zeros((3, 60, 80), np.uint8), cams, faces) is None


def test_a_sphere_s_size_and_position_are_recovered_from_silhouettes_alone():
    """Gauss-Newton on (radius, centre) of a sphere mesh with only the silhouette residuals of 4 views (masks at
    half resolution): from 25 % too small and 5 cm off to within 3 mm (a third of an image pixel there: the
    distance field of a pixel mask is exact to a fraction of its pixels)."""
    cams = ring_cameras(4, 320, 240)
    unit, faces = icosphere(3)
    true_r, true_c = 0.3, np.array([0.02, -0.03, 0.01])
    targets = SilhouetteTargets.from_masks(
        render_masks(true_c + true_r * unit, faces, cams, 2), cams, faces, max_inside_px=1e9
    )
    p = np.array([0.225, 0.05, 0.02, -0.03])  # radius, centre
    for _ in range(15):
        verts = p[1:] + p[0] * unit
        view, vert, w = targets.select(verts)
        r, g = targets.residuals(verts[vert], view, True)
        jac = np.concatenate([np.einsum("na,na->n", g, unit[vert])[:, None], g], axis=1) * w[:, None]
        p = p + np.linalg.lstsq(jac, -r * w, rcond=None)[0]
    assert abs(p[0] - true_r) < 0.003, p
    assert np.linalg.norm(p[1:] - true_c) < 0.003, p


@pytest.fixture(scope="module")
def fm():
    model, frank = get_model("frankenstein")
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, frank.icp_mask, frank.seam_map(), 400)


def _body(fm, identity):
    model = fm.model
    x = model.default_params()
    ps = model.param_slices
    x[ps["global_rotation"]] = [np.pi, 0.4, 0.1]  # a y-down world, as in Panoptic data
    x[ps["translation"]] = [0.0, -1.0, 0.0]
    x[ps["body_pose"]] += np.random.default_rng(3).normal(0, 0.1, x[ps["body_pose"]].size)
    x[ps["body_identity"]] = identity
    return x


def _body_scene(fm, x, views=4, size=(320, 240)):
    out = lbs.forward(fm.model, x)
    centre = out.verts.mean(axis=0)
    cams = ring_cameras(views, *size, radius=3.5, centre=centre, y_down=True)
    masks = render_masks(out.verts, fm.model.faces, cams, 2)
    return cams, masks, out


def test_silhouette_term_in_the_problem_matches_finite_differences_and_the_structured_path(fm):
    model = fm.model
    rng = np.random.default_rng(4)
    x_true = _body(fm, rng.normal(0, 1, model.param_slices["body_identity"].stop - 258))
    cams, masks, _ = _body_scene(fm, x_true)
    targets = SilhouetteTargets.from_masks(masks, cams, model.faces)
    x = x_true.copy()
    x[model.param_slices["body_identity"]] += 0.5
    x[model.param_slices["body_pose"]] += rng.normal(0, 0.03, 72)
    out = lbs.forward(model, x)
    tg = out.keypoints + 0.01
    scale = np.full(model.num_keypoints, 30.0)
    problems = []
    for structured in (False, True):
        prob = _Problem(fm, FitWeightsConfig(), tg, scale, structured=structured)
        n = attach_silhouettes(prob, out.verts, targets)
        problems.append(prob)
    assert n > 200 and np.unique(problems[0].sil_view).size == 4
    r, jac = problems[0].residuals(x, True)
    sil = problems[0].residuals(x, False, split=True)[1]["silhouette"]
    assert sil.size == n and np.abs(sil).max() > 0.5
    h = 1e-6
    for c in np.r_[0:6, rng.choice(np.arange(6, 78), 10, replace=False), 258:262]:
        e = np.zeros_like(x)
        e[c] = h
        fd = (problems[0].residuals(x + e, False)[0] - problems[0].residuals(x - e, False)[0]) / (2 * h)
        # a few residuals step across a distance-grid cell edge (a kink of the bilinear interpolant)
        bad = np.abs(jac[:, c] - fd) > 1e-3 * max(np.abs(fd).max(), 1.0)
        assert bad.mean() < 0.02, (c, bad.sum())
    (r_ref, ne_ref), (r2, ne) = (p.normal_equations(x, True) for p in problems)
    np.testing.assert_array_equal(r2, r_ref)
    np.testing.assert_allclose(ne.jtj, ne_ref.jtj, rtol=1e-10, atol=1e-10 * np.abs(ne_ref.jtj).max())
    np.testing.assert_allclose(ne.jtr, ne_ref.jtr, rtol=1e-10, atol=1e-10 * np.abs(ne_ref.jtr).max())


def test_silhouettes_recover_the_body_shape_that_keypoints_leave_open(fm):
    """Keypoints on the body joints only say little about girth: a fit from a wrong identity with keypoints alone
    keeps its surface error, the silhouettes of 4 views take off more than 15 % of it."""
    model = fm.model
    ps = model.param_slices
    n_id = ps["body_identity"].stop - ps["body_identity"].start
    true_id = np.zeros(n_id)
    true_id[:3] = [1.5, -1.2, 1.0]
    x_true = _body(fm, true_id)
    cams, masks, out_true = _body_scene(fm, x_true)
    targets = SilhouetteTargets.from_masks(masks, cams, model.faces, sigma_px=4.0)
    tg = np.full((len(TOTAL_137), 4), np.nan)
    tg[fm.keypoint_target_index, :3] = out_true.keypoints
    tg[:, 3] = 0.9
    x0 = x_true.copy()
    x0[ps["body_identity"]] = 0.0
    phase = FitPhase.icp(FitIcpConfig(model="frankenstein"))
    errors = {}
    for name, sil in (("keypoints", None), ("silhouettes", targets)):
        x = x0
        for _ in range(2):
            x = fit_frame(fm, tg, TOTAL_137.names, x, phase, silhouettes=sil).params
        verts = lbs.forward(model, x).verts
        errors[name] = float(np.linalg.norm(verts - out_true.verts, axis=1).mean())
    assert errors["silhouettes"] < 0.85 * errors["keypoints"], errors


def test_solves_with_the_term_use_its_own_iterations_and_ftol(fm):
    """The silhouette phases stop at the term's `max_iterations` / `ftol` (the pairs are re-selected each round, so
    converging a round to the section's ftol bought little); without the term the phase's settings stay."""
    import dataclasses

    from totalcapture.pipeline.stages.fit import silhouette_targets
    from totalcapture.schemas.silhouettes import SilhouetteTermConfig
    from totalcapture.tasks.capture.solver import LMSettings, levenberg_marquardt

    x = _body(fm, np.zeros(fm.model.param_slices["body_identity"].stop - fm.model.param_slices["body_identity"].start))
    cams, masks, out = _body_scene(fm, x)
    config = SilhouetteTermConfig(max_iterations=4, ftol=1e-2, rounds=2)
    targets = silhouette_targets(fm, masks, cams, config)
    assert (targets.max_iterations, targets.ftol, targets.rounds) == (4, 1e-2, 2)
    assert targets.solver_settings(LMSettings(max_iterations=30, ftol=1e-5)) == LMSettings(max_iterations=4, ftol=1e-2)
    plain = dataclasses.replace(targets, max_iterations=None, ftol=None)
    assert plain.solver_settings(LMSettings(max_iterations=30, ftol=1e-5)) == LMSettings(max_iterations=30, ftol=1e-5)
    tg = np.full((len(TOTAL_137), 4), np.nan)
    tg[fm.keypoint_target_index, :3] = out.keypoints
    tg[:, 3] = 0.9
    seen = []

    def spy(fn, x0, settings, free):
        seen.append((settings.max_iterations, settings.ftol))
        return levenberg_marquardt(fn, x0, settings, free)

    phase = FitPhase.icp(FitIcpConfig(model="frankenstein"))
    res = fit_frame(fm, tg, TOTAL_137.names, x, phase, silhouettes=targets, solve=spy)
    assert seen == [(4, 1e-2)] * 2 and res.iterations <= 8
    seen.clear()
    fit_frame(fm, tg, TOTAL_137.names, x, phase, solve=spy)
    assert seen == [(phase.settings.max_iterations, phase.settings.ftol)]


def test_signed_distance_is_the_exact_euclidean_transform():
    """Against scipy's exact EDT on blobs touching the image edge, the same on every call, and a view with no
    contour at all."""
    from scipy import ndimage

    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[:90, :120]
    for _ in range(3):
        cy, cx, ry, rx = rng.uniform(0, 90), rng.uniform(0, 120), rng.uniform(5, 40), rng.uniform(5, 40)
        mask = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        mask[rng.integers(0, 90, 5), rng.integers(0, 120, 5)] ^= True  # specks inside and out
        ref = np.where(mask, 0.5 - ndimage.distance_transform_edt(mask), ndimage.distance_transform_edt(~mask) - 0.5)
        np.testing.assert_array_equal(signed_distance(mask), ref.astype(np.float32))  # the same bits
        strided = mask[::2, ::3]
        first = signed_distance(strided)
        for _ in range(3):  # OpenCV's own answer varies between calls; this one must not
            np.testing.assert_array_equal(signed_distance(strided), first)
            np.testing.assert_array_equal(signed_distance(strided.copy()), first)
    assert np.isinf(signed_distance(np.ones((4, 4), bool))).all()  # the person fills the view: no contour
