"""The silhouette term of the fits (issue 28 §2): the model's occluding contour held to each view's person mask.

A rig without multiview stereo has no point cloud for the ICP term; the person's silhouette in every fitting view is
the surface cue there. Per view, the mask (foreground = the person) becomes a signed distance field ``D`` (image
pixels, negative inside the mask, zero on its contour: `signed_distance`). For every vertex on the model's contour
generator in that view (a vertex of an edge between a front- and a back-facing triangle) the residual is
``D(pi(v)) / sigma_px``: a contour vertex outside the mask is pulled in, one inside pushed out to the mask's contour.
Contour vertices deeper inside the mask than `max_inside_px` are taken for interior contours (an arm in front of the
torso) and dropped, like ICP's distance gate; a Cauchy weight (`robust_px`) tames mask errors. The selection and
the weights are fixed per solve (as ICP's correspondences are); the residual is re-evaluated at every step.

The Jacobian is analytic: ``dr/dtheta = grad D^T  J_pi  dv/dtheta / sigma`` with ``grad D`` the derivative of the
bilinear interpolant of the distance image (finite differences of its four neighbouring pixels), ``J_pi`` (2, 3)
the projection's Jacobian with Brown-Conrady distortion, and ``dv/dtheta`` the model's sparse vertex Jacobian; the
fit assembles ``g g^T`` per row with the ICP term's projected Gram products (`tasks.capture.fitting`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.geometry.camera import project_with_jacobian

MASK_NONE = 255
"""Mask value of a view without a silhouette (no image, no source): the view is left out of the term."""


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """(h, w) float32 signed Euclidean distance to the contour of `mask` (h, w) bool, pixels: the contour runs along
    the pixel edges between foreground and background, ``-0.5`` at a foreground pixel next to the background,
    ``+0.5`` at a background pixel next to the foreground, negative inside."""

    m = np.asarray(mask, bool)
    if not m.any() or m.all():  # no contour in the view
        return np.full(m.shape, np.inf, np.float32)
    u8 = np.ascontiguousarray(m).view(np.uint8)
    inside = _exact_distance(u8)
    outside = _exact_distance(1 - u8)
    return np.where(m, 0.5 - inside, outside - 0.5).astype(np.float32)


def _exact_distance(nonzero: np.ndarray) -> np.ndarray:
    """(h, w) float64 Euclidean distance of each nonzero pixel of `nonzero` (h, w) uint8 to the nearest zero one.

    OpenCV's exact transform (`DIST_MASK_PRECISE`) takes a sixth of scipy's `distance_transform_edt` time, but its
    float32 answer varies from call to call by a few 1e-6 px (it reads memory it did not write). An exact distance is
    the root of an integer (dx² + dy²), so the integer is recovered by rounding the square: the same bits as scipy's
    on every call, for distances up to about 1,500 px (beyond, the float32 square may round to a neighbour)."""
    import cv2

    d = cv2.distanceTransform(nonzero, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
    return np.sqrt(np.rint(d * d))


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The manifold edges of a triangle mesh: (edges (E, 2) vertex pairs, their two triangles (E, 2)); edges with
    one triangle (open boundaries) or more than two are left out."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2)
    tri = np.tile(np.arange(f.shape[0]), 3)
    e = np.sort(e, axis=1)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, e, tri = key[order], e[order], tri[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, key.size])
    two = start[count == 2]
    return e[two], np.stack([tri[two], tri[two + 1]], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class SilhouetteTargets:
    """One frame's silhouettes for the fit: a signed distance field per view and the views' cameras."""

    distance: np.ndarray
    """(V, h, w) float32 signed distance to the mask's contour, image pixels (negative inside), sampled on the
    mask's reduced grid."""
    scale: np.ndarray
    """(V,) float64 mask pixels per image pixel (the masks' reduction)."""
    K: np.ndarray
    """(V, 3, 3) intrinsics, image pixels."""
    dist: np.ndarray
    """(V, 5) distortion (k1, k2, p1, p2, k3)."""
    R: np.ndarray
    """(V, 3, 3) world-to-camera rotations."""
    t: np.ndarray
    """(V, 3) world-to-camera translations, metres."""
    edges: np.ndarray
    """(E, 2) manifold edges of the fitted mesh (`mesh_edges`)."""
    edge_faces: np.ndarray
    """(E, 2) their triangles."""
    faces: np.ndarray
    """(F, 3) the fitted mesh's triangles (output vertices)."""
    sigma_px: float = 2.0
    """Image pixels: a contour vertex this far from the mask's contour is one standard deviation."""
    max_inside_px: float = 15.0
    """Contour vertices deeper inside the mask than this (image pixels) are interior contours: dropped."""
    robust_px: float = 10.0
    """Cauchy scale of the weights (image pixels), fixed per solve."""
    max_pairs_per_view: int = 400
    """At most this many contour vertices per view (an even subset), so that the term's cost stays bounded."""
    rounds: int = 3
    """Solves of a fit phase with the silhouette term, each with fresh pairs (the contour moves with the pose)."""
    max_iterations: int | None = None
    """Levenberg-Marquardt iterations per solve with the term; None: the phase's."""
    ftol: float | None = None
    """Relative cost decrease that ends a solve with the term; None: the phase's."""

    def solver_settings(self, settings):
        """`settings` (`tasks.capture.solver.LMSettings`) with this term's `max_iterations` and `ftol` where set."""
        change = {k: v for k, v in (("max_iterations", self.max_iterations), ("ftol", self.ftol)) if v is not None}
        return dataclasses.replace(settings, **change) if change else settings

    @property
    def n_views(self) -> int:
        return int(self.distance.shape[0])

    @staticmethod
    def from_masks(masks: np.ndarray, cameras: CameraArrays, faces: np.ndarray, **settings) -> SilhouetteTargets | None:
        """Targets from person masks (V, h, w) uint8 (0 background, 1 person, `MASK_NONE` = no silhouette in that
        view) on the grid of the largest image reduced by an integer factor (`cameras.size`; a smaller
        image's mask is padded). Views without a silhouette, with an empty mask or one the person fills (no contour in
        the view) are left out;
        None when none is left. `settings`: the dataclass's tuning fields."""
        masks = np.asarray(masks)
        if masks.ndim != 3 or masks.shape[0] != cameras.n_views:
            raise ValueError(f"masks: expected ({cameras.n_views}, h, w), got {masks.shape}")
        size = cameras.image_sizes().astype(np.float64)  # (V, 2) width, height
        person = masks == 1
        keep = [
            v
            for v in range(masks.shape[0])
            if not (masks[v] == MASK_NONE).any() and 0 < person[v].sum() < person[v].size
        ]
        if not keep:
            return None
        reduction = max(1, int(round(size[:, 0].max() / masks.shape[2])))  # the grid is ceil(width / reduction)
        scale = np.full(len(keep), 1.0 / reduction)
        dist = np.stack([signed_distance(person[v]) / np.float32(s) for v, s in zip(keep, scale)])
        edges, edge_faces = mesh_edges(faces)
        return SilhouetteTargets(
            dist,
            scale,
            cameras.K[keep],
            cameras.dist[keep],
            cameras.R[keep],
            cameras.t[keep],
            edges,
            edge_faces,
            np.asarray(faces, np.int64),
            **settings,
        )

    def project(self, points: np.ndarray, view: np.ndarray, want_jac: bool = False):
        """Pixels (n, 2) of `points` (n, 3) world metres in views `view` (n,), depth (n,) metres and, with
        `want_jac`, the Jacobian (n, 2, 3) of the pixels with respect to the points (distortion included)."""
        return project_with_jacobian(points, self.K[view], self.dist[view], self.R[view], self.t[view], want_jac)

    def sample(self, uv: np.ndarray, view: np.ndarray, want_grad: bool = False):
        """The distance field at pixels `uv` (n, 2) of views `view` (n,), bilinear: values (n,) image pixels,
        inside (n,) bool (on the grid), and with `want_grad` the gradient (n, 2) per image pixel of the
        interpolant (finite differences of the four neighbouring grid values). Off the grid the value is the
        clamped point's plus the distance to the grid (so that leaving the image never lowers the cost)."""
        _, h, w = self.distance.shape
        s = self.scale[view]
        q = (uv + 0.5) * s[:, None] - 0.5  # grid coordinates, pixel centres at integers
        inside = np.isfinite(q).all(axis=1) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        qn = np.nan_to_num(q)
        qx, qy = np.clip(qn[:, 0], 0, w - 1), np.clip(qn[:, 1], 0, h - 1)
        excess = qn - np.stack([qx, qy], axis=1)  # off the grid: the distance grows with the distance to it
        far = np.linalg.norm(excess, axis=1)
        x0 = np.minimum(np.floor(qx).astype(np.int64), w - 2)
        y0 = np.minimum(np.floor(qy).astype(np.int64), h - 2)
        fx, fy = qx - x0, qy - y0
        d = self.distance
        d00, d01 = d[view, y0, x0].astype(np.float64), d[view, y0, x0 + 1].astype(np.float64)
        d10, d11 = d[view, y0 + 1, x0].astype(np.float64), d[view, y0 + 1, x0 + 1].astype(np.float64)
        val = (1 - fy) * ((1 - fx) * d00 + fx * d01) + fy * ((1 - fx) * d10 + fx * d11) + far / s
        if not want_grad:
            return val, inside, None
        gx = np.where(excess[:, 0] != 0, 0.0, (1 - fy) * (d01 - d00) + fy * (d11 - d10))
        gy = np.where(excess[:, 1] != 0, 0.0, (1 - fx) * (d10 - d00) + fx * (d11 - d01))
        with np.errstate(all="ignore"):
            off = np.where(far[:, None] > 0, excess / far[:, None], 0.0)
        return val, inside, np.stack([gx, gy], axis=1) * s[:, None] + off

    def contour(self, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The contour-generator vertices of the mesh `verts` (V_out, 3) in every view: (views (n,), vertices (n,)),
        the vertices of the edges whose two triangles face opposite ways as seen from the view's centre."""
        tri = verts[self.faces]  # (F, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        centre = tri.mean(axis=1)
        cams = -np.einsum("vba,vb->va", self.R, self.t)  # (V, 3) camera centres
        facing = np.einsum("fa,vfa->vf", normal, cams[:, None, :] - centre[None]) > 0  # (V, F)
        vv, ee = np.nonzero(facing[:, self.edge_faces[:, 0]] != facing[:, self.edge_faces[:, 1]])
        n_v = verts.shape[0]
        pair = np.unique(np.concatenate([vv * n_v + self.edges[ee, 0], vv * n_v + self.edges[ee, 1]]))
        return pair // n_v, pair % n_v

    def outer(self, verts: np.ndarray, view: np.ndarray, vert: np.ndarray, eps_px: float = 0.5) -> np.ndarray:
        """(n,) bool: the contour vertices `vert` of views `view` lie on the mesh's outer silhouette — the line of
        sight through a point `eps_px` image pixels outside the vertex (along its normal, across the line of
        sight) meets the mesh nowhere. Interior contours (an arm in front of the torso) fail the test."""
        from totalcapture.tasks.geometry.mesh import raycasting_scene, segments_occluded, vertex_normals

        cams = -np.einsum("vba,vb->va", self.R, self.t)[view]  # (n, 3)
        p = verts[vert]
        ray = p - cams
        depth = np.linalg.norm(ray, axis=1)
        ray /= depth[:, None]
        nrm = vertex_normals(verts, self.faces)[vert]
        side = nrm - np.einsum("na,na->n", nrm, ray)[:, None] * ray
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
        q = p + side * (eps_px * depth / self.K[view, 0, 0])[:, None]
        scene = raycasting_scene(verts, self.faces)
        return ~segments_occluded(scene, cams, 3.0 * (q - cams), nthreads=1)

    def select(self, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairs of one solve at the mesh `verts` (V_out, 3): (views (n,), vertices (n,), weights (n,)) — contour
        vertices on the outer silhouette (`outer`), in front of the camera, on the grid, not deeper inside the mask
        than `max_inside_px`, at most `max_pairs_per_view` per view (an even subset), with Cauchy weights of their
        distances."""
        view, vert = self.contour(verts)
        uv, z, _ = self.project(verts[vert], view)
        val, on_grid, _ = self.sample(uv, view)
        ok = on_grid & (z > 0) & np.isfinite(val) & (val > -self.max_inside_px)
        view, vert, val = view[ok], vert[ok], val[ok]
        ok = self.outer(verts, view, vert)
        view, vert, val = view[ok], vert[ok], val[ok]
        if view.size:
            _, first, count = np.unique(view, return_index=True, return_counts=True)
            rank = np.arange(view.size) - np.repeat(first, count)
            stride = np.repeat(np.maximum(1, -(-count // self.max_pairs_per_view)), count)
            keep = rank % stride == 0
            view, vert, val = view[keep], vert[keep], val[keep]
        weight = 1.0 / np.sqrt(1.0 + (val / self.robust_px) ** 2)
        return view, vert, weight

    def residuals(self, points: np.ndarray, view: np.ndarray, want_jac: bool = False):
        """Distances (n,) image pixels of the contour points `points` (n, 3) in views `view` (n,) (0 off the
        grid or behind the camera) and, with `want_jac`, their gradient (n, 3) with respect to the points."""
        uv, z, jac = self.project(points, view, want_jac)
        val, on_grid, grad = self.sample(uv, view, want_jac)
        ok = on_grid & (z > 0) & np.isfinite(val)
        val = np.where(ok, val, 0.0)
        if not want_jac:
            return val, None
        g = np.einsum("na,nab->nb", np.where(ok[:, None], grad, 0.0), np.nan_to_num(jac))
        return val, g
