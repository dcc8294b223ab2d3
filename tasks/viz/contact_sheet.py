"""CPU raycast rendering of a posed mesh with per-vertex colours (open3d `RaycastingScene`), for model pictures.

Pure functions, no I/O. Camera: orthographic, looking along ``forward`` with ``up`` towards the top of the image;
pixel (u, v) has u to the right, v down, pixel centres at integer + 0.5. Shading: Lambert with a light at the
camera (``ambient + (1 - ambient) |n . l|``, two-sided), colours interpolated barycentrically over the hit
triangle. Units: metres for geometry, pixels in the image; colours are RGB floats in [0, 1], images uint8 RGB.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from totalcapture.tasks.geometry.mesh import cast_rays, raycasting_scene


@dataclasses.dataclass(frozen=True)
class OrthoView:
    """An orthographic camera."""

    centre: np.ndarray
    """(3,) metres: the world point at the image centre."""
    forward: np.ndarray
    """(3,) unit viewing direction (from the camera into the scene)."""
    up: np.ndarray
    """(3,) unit direction shown as image up (orthogonal to forward)."""
    metres_per_pixel: float
    width: int
    height: int

    @property
    def right(self) -> np.ndarray:
        """(3,) unit direction shown as image right."""
        return np.cross(self.forward, self.up)


def fit_view(points: np.ndarray, forward, up, width: int, height: int, margin: float = 0.06) -> OrthoView:
    """The orthographic view along `forward` that frames `points` (N, 3) in a width x height image."""
    f = np.asarray(forward, dtype=np.float64)
    f = f / np.linalg.norm(f)
    u = np.asarray(up, dtype=np.float64)
    u = u - f * (u @ f)
    if np.linalg.norm(u) < 1e-9:
        raise ValueError(f"up: {up} is parallel to forward {forward}; expected a direction across the view")
    u = u / np.linalg.norm(u)
    r = np.cross(f, u)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    x, y = pts @ r, pts @ u
    mid = 0.5 * (np.array([x.min(), y.min()]) + np.array([x.max(), y.max()]))
    depth = pts @ f
    centre = mid[0] * r + mid[1] * u + depth.min() * f
    span = max((x.max() - x.min()) / width, (y.max() - y.min()) / height, 1e-9)
    return OrthoView(centre, f, u, span * (1.0 + 2.0 * margin), int(width), int(height))


def project(points: np.ndarray, view: OrthoView) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depth along the view (N,) of world points (N, 3)."""
    d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - view.centre
    s = 1.0 / view.metres_per_pixel
    uv = np.stack([0.5 * view.width + s * (d @ view.right), 0.5 * view.height - s * (d @ view.up)], axis=1)
    return uv, d @ view.forward


def raycast(verts: np.ndarray, faces: np.ndarray, view: OrthoView) -> dict[str, np.ndarray]:
    """Ray hits of a mesh: "t" (H, W) depth (inf where missed), "tri" (H, W) triangle or -1, "bary" (H, W, 3),
    "normal" (H, W, 3) unit geometric normals.

    verts: (V, 3) metres; faces: (T, 3) vertex indices.
    """
    scene = raycasting_scene(verts, faces)
    h, w = view.height, view.width
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    s = view.metres_per_pixel
    origin = (
        view.centre
        + ((uu - 0.5 * w) * s)[..., None] * view.right
        - ((vv - 0.5 * h) * s)[..., None] * view.up
        - 10.0 * view.forward  # start well in front of the mesh
    )
    hit = cast_rays(scene, origin, view.forward)
    t = hit.t_hit.astype(np.float64) - 10.0
    tri = hit.triangle
    missed = ~np.isfinite(t)
    tri[missed] = -1
    uv = hit.uv.astype(np.float64)
    bary = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
    bary[missed] = 0.0
    return {"t": np.where(missed, np.inf, t), "tri": tri, "bary": bary, "normal": hit.normal}


def shade(
    hits: dict[str, np.ndarray],
    faces: np.ndarray,
    vertex_colors: np.ndarray,
    view: OrthoView,
    background=(1.0, 1.0, 1.0),
    ambient: float = 0.35,
) -> np.ndarray:
    """(H, W, 3) float image in [0, 1]: Lambert-shaded interpolated vertex colours (V, 3) over the `hits`."""
    tri = hits["tri"]
    img = np.empty(tri.shape + (3,))
    img[:] = np.asarray(background, dtype=np.float64)
    mask = tri >= 0
    corners = np.asarray(faces, dtype=np.int64)[tri[mask]]  # (n, 3)
    col = np.einsum("nc,nck->nk", hits["bary"][mask], np.asarray(vertex_colors, dtype=np.float64)[corners])
    lam = np.abs(hits["normal"][mask] @ view.forward)  # light at the camera, two-sided
    img[mask] = np.clip(col * (ambient + (1.0 - ambient) * lam)[:, None], 0.0, 1.0)
    return img


def draw_markers(
    image: np.ndarray, uv: np.ndarray, colors: np.ndarray, radius: int = 3, visible: np.ndarray | None = None
) -> np.ndarray:
    """Filled circles at `uv` (N, 2) px in `colors` (N, 3) [0, 1] on a uint8 image (H, W, 3), in place; hidden
    ones (``visible`` False) as rings. Returns the image."""
    vis = np.ones(len(uv), bool) if visible is None else np.asarray(visible, bool)
    for (x, y), c, v in zip(np.asarray(uv), np.asarray(colors), vis):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        rgb = tuple(int(round(255 * float(k))) for k in c)
        cv2.circle(image, (int(round(x)), int(round(y))), radius, rgb, -1 if v else 1, lineType=cv2.LINE_AA)
    return image


def render_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    vertex_colors: np.ndarray,
    view: OrthoView,
    markers: np.ndarray | None = None,
    marker_colors: np.ndarray | None = None,
    marker_radius: int = 3,
    background=(1.0, 1.0, 1.0),
) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of the mesh (verts (V, 3), faces (T, 3), vertex_colors (V, 3) in [0, 1]) seen
    through `view`, with optional markers (N, 3) world points drawn on top (rings where the mesh hides them)."""
    hits = raycast(verts, faces, view)
    img = (255.0 * shade(hits, faces, vertex_colors, view, background)).round().astype(np.uint8)
    if markers is not None and len(markers):
        uv, depth = project(markers, view)
        px = np.clip(np.floor(uv).astype(np.int64), 0, [view.width - 1, view.height - 1])
        surface = hits["t"][px[:, 1], px[:, 0]]
        tol = 4.0 * view.metres_per_pixel + 0.01
        visible = depth <= surface + tol
        colors = np.tile([[1.0, 0.0, 0.0]], (len(markers), 1)) if marker_colors is None else marker_colors
        draw_markers(img, uv, colors, marker_radius, visible)
    return img


TITLE_BAR_PX = 22
"""Height of the title bar `titled` puts above an image, pixels."""


def titled(image: np.ndarray, text: str, bar_px: int = TITLE_BAR_PX) -> np.ndarray:
    """The uint8 RGB image (H, W, 3) with a white bar of `bar_px` rows above it holding `text` -> (H + bar_px, W, 3)."""
    bar = np.full((bar_px, image.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (5, bar_px - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def tile_grid(tiles: list[np.ndarray], columns: int, gap: int = 0, background: int = 255) -> np.ndarray:
    """Tiles (H, W, 3) uint8 of one size laid out row by row, `columns` per row, `gap` px apart; the last row is
    padded with `background`. Tile k's top-left corner is at row (k // columns) * (H + gap), column
    (k % columns) * (W + gap)."""
    if not tiles:
        raise ValueError("tiles: expected at least one image")
    h, w = tiles[0].shape[:2]
    if any(t.shape != tiles[0].shape for t in tiles):
        raise ValueError(f"tiles: expected one size, got {sorted({t.shape for t in tiles})}")
    columns = max(1, min(int(columns), len(tiles)))
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * h + (rows - 1) * gap, columns * w + (columns - 1) * gap, 3), background, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = t
    return sheet


__all__ = [
    "TITLE_BAR_PX",
    "OrthoView",
    "draw_markers",
    "fit_view",
    "project",
    "raycast",
    "render_mesh",
    "shade",
    "tile_grid",
    "titled",
]
