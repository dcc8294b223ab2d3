"""Optical-flow propagation: flow accuracy on a rendered pair against the true motion of visible vertices, the
forward-backward check on occlusion, the visibility test, and the triangulated propagated mesh."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.tasks.capture.flow import (
    crop_box,
    even_vertex_subset,
    propagate_mesh,
    sample_bilinear,
    track_points,
    visible_vertices,
)
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.geometry.mesh import raycasting_scene, vertex_normals
from totalcapture.tasks.models import lbs
from totalcapture.tasks.sim.render import background_image, cast_view, dome_cameras, random_appearance, shade_view


def _grey(rgb):
    return (rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)).round().astype(np.uint8)


@pytest.fixture(scope="module")
def rendered_pair():
    """The Frankenstein at two poses 1/30 s apart (the body turns and steps, an arm swings), rendered with the
    simulator's moving texture in 6 views at 640x360."""
    model, _ = get_model("frankenstein")
    ps = model.param_slices
    x_a = model.default_params()
    x_a[ps["global_rotation"]] = [np.pi, 0.0, 0.0]  # model y-up -> the simulator's y-down world
    x_b = x_a.copy()
    x_b[ps["global_rotation"]] = [np.pi, 0.03, 0.0]
    x_b[ps["translation"]] = [0.006, 0.0, 0.004]
    x_b[ps["body_pose"]][[48, 49, 50]] += [0.0, 0.0, 0.06]  # a shoulder
    v_a, v_b = lbs.forward(model, x_a).verts, lbs.forward(model, x_b).verts
    shift = np.array([0.0, -0.95, 0.0]) - v_a.mean(axis=0)
    v_a, v_b = v_a + shift, v_b + shift
    rng = np.random.default_rng(4)
    cams, _ = dome_cameras(6, 0, 640, 360, rng)
    rest = lbs.forward(model, model.default_params()).verts  # texture coordinates: the mean rest surface
    region = np.zeros(model.num_verts_out, np.int64)
    appearance = random_appearance(rng)
    images = {}
    for name, verts in (("a", v_a), ("b", v_b)):
        scene = raycasting_scene(verts, model.faces)
        normals = vertex_normals(verts, model.faces)
        views = []
        for v in range(cams.n_views):
            hits = cast_view(scene, cams.select(v))
            rgb = shade_view(
                hits,
                model.faces,
                normals,
                rest,
                region,
                appearance,
                background_image(640, 360, 100 + v),
                np.random.default_rng(v),
                1.0,
            )
            views.append(_grey(rgb))
        images[name] = views
    return model, cams, v_a, v_b, images


def test_flow_end_point_error_on_visible_vertices(rendered_pair):
    """DIS on the crop moves the visible vertices to their true projections in the next frame: end-point error
    against the simulator's ground-truth motion (median < 0.5 px, 90th percentile < 1.5 px at 640x360)."""
    model, cams, v_a, v_b, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 1500)
    vis = visible_vertices(v_a, model.faces, cams.centres_world, ids) & visible_vertices(
        v_b, model.faces, cams.centres_world, ids
    )
    uv_a = project_points(v_a[ids], cams.K, cams.dist, cams.R, cams.t).uv
    uv_b = project_points(v_b[ids], cams.K, cams.dist, cams.R, cams.t).uv
    errors, motion = [], []
    for v in range(cams.n_views):
        pts = np.where(vis[v][:, None], uv_a[v], np.nan)
        box = crop_box(np.concatenate([pts, uv_b[v]]), 640, 360, 16)
        moved, fb = track_points(images["a"][v], images["b"][v], pts, box, fb_threshold=1.0)
        ok = np.isfinite(moved).all(axis=1)
        assert ok.sum() > 0.7 * vis[v].sum()  # most visible vertices pass the consistency check
        errors.append(np.linalg.norm(moved[ok] - uv_b[v][ok], axis=1))
        motion.append(np.linalg.norm(uv_b[v][ok] - uv_a[v][ok], axis=1))
    err, mot = np.concatenate(errors), np.concatenate(motion)
    assert np.median(mot) > 1.0  # the pair really moves
    assert np.median(err) < 0.5 and np.percentile(err, 90) < 1.5, (np.median(err), np.percentile(err, 90))


def test_forward_backward_check_drops_points_that_get_occluded():
    """A textured square slides 10 px over a textured background: background points it covers in the second image
    have no consistent flow and are dropped; points it leaves alone, and points on the square, are tracked."""
    import cv2

    rng = np.random.default_rng(0)

    def texture(h, w, blur):
        t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), blur)
        return ((t - t.min()) / (t.max() - t.min()) * 255).astype(np.uint8)

    bg, patch = texture(160, 240, 2.0), texture(60, 60, 1.5)
    a, b = bg.copy(), bg.copy()
    a[50:110, 60:120] = patch
    b[50:110, 70:130] = patch
    covered = np.array([[125.0, 70.0], [124.0, 80.0], [125.0, 90.0]])  # background in a, under the square in b
    free = np.array([[30.0, 30.0], [200.0, 40.0], [180.0, 140.0], [20.0, 130.0]])
    on_square = np.array([[80.0, 70.0], [100.0, 90.0]])
    uv = np.concatenate([covered, free, on_square])
    moved, fb = track_points(a, b, uv, (0, 0, 240, 160), fb_threshold=1.0)
    ok = np.isfinite(moved).all(axis=1)
    assert not ok[:3].any(), fb[:3]
    assert ok[3:].all(), fb[3:]
    np.testing.assert_allclose(moved[3:7], free, atol=0.2)
    np.testing.assert_allclose(moved[7:] - on_square, [[10.0, 0.0]] * 2, atol=0.2)


def test_visibility_agrees_with_the_rendered_depth_buffer(rendered_pair):
    """A vertex is visible when the ray test says so; the rendered depth map at its pixel agrees (within 1.5 cm) for
    over 90 % of the vertices the test calls visible and under 25 % of those it calls hidden; a large part of the body is hidden."""
    model, cams, v_a, _, _ = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 3000)
    for v in (0, 3):
        vis = visible_vertices(v_a, model.faces, cams.centres_world[v : v + 1], ids)[0]
        hits = cast_view(raycasting_scene(v_a, model.faces), cams.select(v))
        proj = project_points(v_a[ids], cams.K[v : v + 1], cams.dist[v : v + 1], cams.R[v : v + 1], cams.t[v : v + 1])
        px = proj.uv[0].round().astype(int)
        # the nearest depth-buffer match in the pixel's 3x3 neighbourhood (silhouettes and fingers are a pixel wide)
        diffs = [
            np.abs(hits.depth[np.clip(px[:, 1] + dy, 0, 359), np.clip(px[:, 0] + dx, 0, 639)] - proj.depth[0])
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
        ]
        near_ok = np.min(diffs, axis=0) < 0.015
        exact_ok = diffs[4] < 0.015
        assert near_ok[vis].mean() > 0.9 and exact_ok[~vis].mean() < 0.25, (near_ok[vis].mean(), exact_ok[~vis].mean())
        assert 0.2 < vis.mean() < 0.7


def test_sample_bilinear_is_exact_on_a_linear_field():
    yy, xx = np.mgrid[0:20, 0:30].astype(np.float64)
    field = np.stack([2 * xx + 1, -yy + 3 * xx], axis=-1)
    uv = np.array([[3.25, 4.5], [28.9, 18.1], [-1.0, 2.0], [np.nan, 1.0]])
    got = sample_bilinear(field, uv)
    np.testing.assert_allclose(got[:2], [[2 * 3.25 + 1, -4.5 + 3 * 3.25], [2 * 28.9 + 1, -18.1 + 3 * 28.9]])
    assert np.isnan(got[2:]).all()


def test_propagated_mesh_triangulates_onto_the_next_frame(rendered_pair):
    """Propagating frame a's mesh into frame b through 6 views: the triangulated vertices lie within a few mm of
    frame b's true vertices (median < 6 mm, where one pixel is about 7 mm at this resolution), and a view without images is skipped."""
    model, cams, v_a, v_b, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 1500)
    prop = propagate_mesh(
        v_a,
        model.faces,
        ids,
        cams,
        images["a"],
        images["b"],
        fb_threshold_px=2.0,
        inlier_threshold_px=8.0,
        reference_diagonal_px=float(np.hypot(640, 360)) * 2,
    )
    ok = np.isfinite(prop.xyz).all(axis=1)
    assert ok.mean() > 0.6, (ok.mean(), prop.visible.sum(0).mean(), prop.tracked.sum(0).mean())
    err = np.linalg.norm(prop.xyz[ok] - v_b[ids][ok], axis=1)
    moved = np.linalg.norm(v_b[ids][ok] - v_a[ids][ok], axis=1)
    assert np.median(err) < 0.006 and np.median(err) < 0.4 * np.median(moved), (np.median(err), np.median(moved))
    assert (prop.views[ok] >= 2).all() and (prop.tracked.sum(0)[ok] >= prop.views[ok]).all()
    no_view0 = [None] + images["b"][1:]
    prop2 = propagate_mesh(
        v_a, model.faces, ids, cams, images["a"], no_view0, fb_threshold_px=2.0, inlier_threshold_px=8.0
    )
    assert not prop2.tracked[0].any() and prop2.tracked[1:].any()


def test_visibility_by_occlusion_tests_equals_the_first_hit_definition(rendered_pair):
    """`visible_vertices` (occlusion tests of the facing vertices only) against the definition it replaces (the
    first hit of every ray from the camera lies within the tolerance of the vertex): the same answer in all 6 views
    but for float32 ties (at most 1 in 10,000); a precomputed `visible` is what `propagate_mesh` uses."""
    from totalcapture.tasks.geometry.mesh import cast_rays, segments_occluded

    model, cams, v_a, _, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 3000)
    centres = cams.centres_world
    vis = visible_vertices(v_a, model.faces, centres, ids, 0.01)
    dirs = v_a[ids][None] - centres[:, None]
    hits = cast_rays(raycasting_scene(v_a, model.faces), np.broadcast_to(centres[:, None], dirs.shape), dirs)
    facing = np.einsum("vma,ma->vm", dirs, vertex_normals(v_a, model.faces)[ids]) < 0
    first_hit = facing & (hits.t_hit >= 1.0 - 0.01 / np.linalg.norm(dirs, axis=2))
    assert (vis != first_hit).mean() <= 1e-4 and 0.2 < vis.mean() < 0.7
    scene = raycasting_scene(v_a, model.faces)
    seg = v_a[ids[:50]] - centres[0]
    assert segments_occluded(scene, centres[0], 0.5 * seg).sum() < segments_occluded(scene, centres[0], 2 * seg).sum()
    kw = dict(fb_threshold_px=2.0, inlier_threshold_px=8.0)
    a = propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], **kw)
    b = propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], visible=vis, **kw)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.visible, vis)


def test_both_propagations_between_two_frames_crop_alike_and_can_share_their_flows(rendered_pair):
    """Propagating a into b (b's mesh as the guess) and b into a (a's as the guess) crop every view on the same box,
    so the flows one computed are the other's (forward and backward swapped); given them, the propagation is the
    same bits as computing them."""
    from totalcapture.tasks.capture.flow import crop_flows

    model, cams, v_a, v_b, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 1500)
    kw = dict(fb_threshold_px=2.0, inlier_threshold_px=8.0)
    boxes = {}

    def recording(name, src, dst):
        def flows(v, box):
            boxes.setdefault(name, {})[v] = box
            return crop_flows(src[v], dst[v], box, "dis", "medium")

        return flows

    ab = propagate_mesh(
        v_a,
        model.faces,
        ids,
        cams,
        images["a"],
        images["b"],
        verts_dst_guess=v_b,
        flows=recording("ab", images["a"], images["b"]),
        **kw,
    )
    propagate_mesh(
        v_b,
        model.faces,
        ids,
        cams,
        images["b"],
        images["a"],
        verts_dst_guess=v_a,
        flows=recording("ba", images["b"], images["a"]),
        **kw,
    )
    assert boxes["ab"] == boxes["ba"] and len(boxes["ab"]) == cams.n_views
    plain = propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], verts_dst_guess=v_b, **kw)
    np.testing.assert_array_equal(ab.xyz, plain.xyz)
    v, box = next(iter(boxes["ab"].items()))
    fwd, bwd = crop_flows(images["b"][v], images["a"][v], box, "dis", "medium")
    uv = project_points(
        v_a[ids[:200]], cams.K[v : v + 1], cams.dist[v : v + 1], cams.R[v : v + 1], cams.t[v : v + 1]
    ).uv[0]
    shared = track_points(images["a"][v], images["b"][v], uv, box, 2.0, flows=(bwd, fwd))
    computed = track_points(images["a"][v], images["b"][v], uv, box, 2.0)
    np.testing.assert_array_equal(shared[0], computed[0])


def test_sample_bilinear_and_crop_box_at_the_edges():
    """Bilinear samples against a per-point reference (interior, the last row and column, outside, NaN, inf, a
    one-pixel-wide field) and the crop box of points with NaN and inf rows."""
    rng = np.random.default_rng(8)
    for h, w in ((7, 9), (1, 5), (5, 1)):
        field = rng.random((h, w, 2))
        uv = np.column_stack([rng.uniform(-1, w, 40), rng.uniform(-1, h, 40)])
        uv[:5] = [[w - 1, h - 1], [0, 0], [np.nan, 1], [np.inf, 0], [w - 1, 0]]
        got = sample_bilinear(field, uv)
        for (x, y), g in zip(uv, got):
            if not (np.isfinite([x, y]).all() and 0 <= x <= w - 1 and 0 <= y <= h - 1):
                assert np.isnan(g).all()
                continue
            x0, y0 = min(int(np.floor(x)), max(w - 2, 0)), min(int(np.floor(y)), max(h - 2, 0))
            x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
            fx, fy = x - x0, y - y0
            ref = (
                field[y0, x0] * (1 - fx) * (1 - fy)
                + field[y0, x1] * fx * (1 - fy)
                + field[y1, x0] * (1 - fx) * fy
                + field[y1, x1] * fx * fy
            )
            np.testing.assert_allclose(g, ref, rtol=1e-12)
    pts = np.array([[10.2, 20.7], [np.nan, 5.0], [30.0, np.inf], [55.5, 40.1]])
    assert crop_box(pts, 50, 45, 4) == (6, 16, 50, 45)
    assert crop_box(np.full((3, 2), np.nan), 50, 45, 4) is None


def test_tracked_vertices_triangulate_as_the_robust_triangulation_does(rendered_pair):
    """`triangulate_tracks` (Gauss-Newton from the source vertices) against the keypoints' RANSAC triangulation on
    the same tracked 2D positions of a rendered pair: the same supported vertices and inlier views (but for a
    handful at the gate), the same points to a hundredth of a millimetre in the median; `propagate_mesh` uses it
    by default and keeps the robust one on request."""
    model, cams, v_a, v_b, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 1500)
    kw = dict(fb_threshold_px=2.0, inlier_threshold_px=8.0, reference_diagonal_px=float(np.hypot(640, 360)) * 2)
    robust = propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], triangulation="robust", **kw)
    tracks = propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], **kw)
    both = np.isfinite(robust.xyz).all(1) & np.isfinite(tracks.xyz).all(1)
    assert both.mean() > 0.6 and (np.isfinite(robust.xyz).all(1) != np.isfinite(tracks.xyz).all(1)).mean() < 0.005
    diff = np.linalg.norm(robust.xyz[both] - tracks.xyz[both], axis=1)
    assert np.median(diff) < 1e-5 and np.percentile(diff, 99) < 2e-4, (np.median(diff), diff.max())
    assert (robust.views != tracks.views).mean() < 0.005
    with pytest.raises(ValueError, match="unknown triangulation"):
        propagate_mesh(v_a, model.faces, ids, cams, images["a"], images["b"], triangulation="dlt", **kw)


def test_tracked_vertex_triangulation_drops_outlier_views_and_unsupported_points():
    """Exact projections of points 2 cm from their start in 8 distorted views: recovered to 10 micrometres in three steps; a view
    moved 40 px off is not an inlier and does not move the point; a point seen by one view, or by two views along
    nearly the same ray, is unsupported (NaN, 0 views)."""
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.tasks.capture.flow import triangulate_tracks

    rng = np.random.default_rng(2)
    cams, _ = dome_cameras(8, 0, 640, 360, rng)
    cams = CameraArrays(
        K=cams.K, dist=np.tile([-0.1, 0.02, 0.001, -0.001, 0.0], (8, 1)), R=cams.R, t=cams.t, size=cams.size
    )
    truth = rng.normal([0.0, -1.0, 0.0], 0.3, (200, 3))
    start = truth + rng.normal(0.0, 0.02, truth.shape)
    uv = project_points(truth, cams.K, cams.dist, cams.R, cams.t).uv  # (view, M, 2)
    uv[:, 5:, :][rng.random((8, 195)) < 0.3] = np.nan  # not tracked
    uv[3, :5] += 40.0  # an outlier view for the first five
    uv[:, 190] = np.nan
    uv[0, 190] = project_points(truth[190:191], cams.K[:1], cams.dist[:1], cams.R[:1], cams.t[:1]).uv[0, 0]
    xyz, views = triangulate_tracks(uv, cams, start, np.full(8, 4.0))
    ok = np.isfinite(xyz).all(1)
    assert not ok[190] and views[190] == 0
    tracked = np.isfinite(uv).all(2).sum(0)
    good = ok & (tracked >= 2)
    assert good.sum() > 180
    np.testing.assert_allclose(xyz[good], truth[good], atol=1e-5)
    assert (views[:5] == 7).all()
    np.testing.assert_array_equal(views[5:190][good[5:190]], tracked[5:190][good[5:190]])
    # two views along nearly the same ray: a degenerate depth
    near = CameraArrays(
        K=cams.K[:2],
        dist=cams.dist[:2],
        R=np.stack([cams.R[0]] * 2),
        t=np.stack([cams.t[0], cams.t[0] + [0.01, 0.0, 0.0]]),
        size=cams.size[:2],
    )
    uv2 = project_points(truth[:3], near.K, near.dist, near.R, near.t).uv
    xyz2, views2 = triangulate_tracks(uv2, near, truth[:3] + 0.001, np.full(2, 4.0))
    assert np.isnan(xyz2).all() and (views2 == 0).all()


def test_on_the_crop_grid_a_later_pass_asks_for_the_same_crops(rendered_pair):
    """The passes move a mesh by a pixel or so: with the crops' edges on a 16 px grid (`crop_grid_px`) the
    propagation of both meshes moved by 2 mm asks for the same crop in every view (so the flows of the first pass
    serve the later ones: `stages.temporal._cached_flows`), where the exact boxes move; the grid's box holds the
    exact one and lies on the grid or the image's edge."""
    from totalcapture.tasks.capture.flow import crop_flows

    model, cams, v_a, v_b, images = rendered_pair
    ids = even_vertex_subset(model.num_verts_out, 1500)
    kw = dict(fb_threshold_px=2.0, inlier_threshold_px=8.0)

    def boxes(shift, grid):
        got = {}

        def flows(v, box):
            got[v] = box
            return crop_flows(images["a"][v], images["b"][v], box, "dis", "ultrafast")

        propagate_mesh(
            v_a + shift,
            model.faces,
            ids,
            cams,
            images["a"],
            images["b"],
            verts_dst_guess=v_b + shift,
            flows=flows,
            crop_grid_px=grid,
            **kw,
        )
        return got

    shift = np.array([0.002, 0.0, 0.0])
    assert boxes(0.0, 16) == boxes(shift, 16)
    exact, moved = boxes(0.0, 1), boxes(shift, 1)
    assert exact != moved
    for v, (x0, y0, x1, y1) in boxes(0.0, 16).items():
        e = exact[v]
        assert x0 <= e[0] and y0 <= e[1] and x1 >= e[2] and y1 >= e[3]
        assert x0 % 16 == 0 and y0 % 16 == 0 and (x1 % 16 == 0 or x1 == 640) and (y1 % 16 == 0 or y1 == 360)
    assert crop_box(np.array([[3.0, 5.0], [40.2, 30.7]]), 50, 40, 2, 16) == (0, 0, 48, 40)
    assert crop_box(np.array([[20.0, 17.0], [40.2, 30.7]]), 100, 100, 2, 16) == (16, 0, 48, 48)
