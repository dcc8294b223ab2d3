"""Pictures of a fit: the fitted mesh shaded over an input image, and silhouette agreement with a mask."""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.geometry.mesh import raycasting_scene, vertex_normals
from totalcapture.tasks.sim.render import cast_view, interpolate


def render_silhouette_and_shading(
    verts: np.ndarray, faces: np.ndarray, camera: CameraArrays
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a mesh into one camera (lens distortion included).

    Args:
        verts: (vertex, 3) metres, world; faces (triangle, 3); camera: one view with its image size.
    Returns (mask (height, width) bool, shading (height, width) float32 in [0, 1], headlight Lambert).
    """
    width, height = camera.image_size()
    R = camera.R[0]
    hits = cast_view(raycasting_scene(verts, faces), camera)
    mask = hits.mask
    shade = np.zeros((height, width), np.float32)
    if mask.any():
        normals = interpolate(vertex_normals(verts, faces), faces, hits.triangle[mask], hits.bary[mask])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        view_dir = R[2]  # camera's optical axis in world coordinates
        shade[mask] = np.clip(-(normals @ view_dir), 0.0, 1.0) * 0.8 + 0.2
    return mask, shade


def overlay(image: np.ndarray, mask: np.ndarray, shade: np.ndarray, colour=(80, 170, 255), alpha: float = 0.6,
            outline: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Blend a shaded silhouette over an RGB image (height, width, 3) uint8; `outline` (height, width) bool is
    drawn in yellow (e.g. the ground-truth silhouette's border)."""
    out = image.astype(np.float32).copy()
    col = np.asarray(colour, np.float32)[None] * shade[mask][:, None]
    out[mask] = (1 - alpha) * out[mask] + alpha * col
    if outline is not None:
        out[outline] = (255, 230, 0)
    return np.clip(out, 0, 255).astype(np.uint8)


def mask_border(mask: np.ndarray) -> np.ndarray:
    """(height, width) bool: pixels of `mask` with a 4-neighbour outside it."""
    m = np.pad(mask, 1)
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask & ~inner


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
