"""Pictures of a fit: the fitted mesh shaded over an input image, and silhouette agreement with a mask."""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.geometry.camera import scaled_cameras
from totalcapture.tasks.geometry.mesh import raycasting_scene, stack_meshes, vertex_normals
from totalcapture.tasks.sim.render import cast_view, interpolate, mesh_roi


def scaled_camera(camera: CameraArrays, scale: float) -> CameraArrays:
    """One camera (view = 1) seen at `scale` times its image size (for pictures smaller than the image);
    `tasks.geometry.camera.scaled_cameras`."""
    if not scale > 0:
        raise ValueError(f"scale: expected > 0, got {scale}")
    return scaled_cameras(camera, scale)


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


def overlay(
    image: np.ndarray,
    mask: np.ndarray,
    shade: np.ndarray,
    colour=(80, 170, 255),
    alpha: float = 0.6,
    outline: np.ndarray | None = None,
) -> np.ndarray:
    """Blend a shaded silhouette over an RGB image (height, width, 3) uint8; `outline` (height, width) bool is
    drawn in yellow (e.g. the ground-truth silhouette's border)."""
    out = image.astype(np.float32).copy()
    col = np.asarray(colour, np.float32)[None] * shade[mask][:, None]
    out[mask] = (1 - alpha) * out[mask] + alpha * col
    if outline is not None:
        out[outline] = (255, 230, 0)
    return np.clip(out, 0, 255).astype(np.uint8)


PERSON_PALETTE = (
    (80, 170, 255),
    (255, 110, 80),
    (90, 210, 110),
    (200, 110, 230),
    (240, 200, 60),
    (60, 210, 210),
    (230, 90, 160),
    (160, 160, 160),
)
"""RGB colour of person slot k (k modulo its length) in the overlays; the first is the single-person colour."""


def render_people(
    verts: np.ndarray, faces: np.ndarray, camera: CameraArrays, crop: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast several people's meshes into one camera together (each pixel shows the nearest surface).

    Args:
        verts: (person, vertex, 3) metres, world (a person with a non-finite vertex is left out); faces
            (triangle, 3) of the shared topology; camera: one view with its image size.
        crop: cast rays only inside the meshes' projected bounding box (`mesh_roi`, 3 px margin) when every
            vertex is in front of the camera: the same picture for a fraction of the rays.
    Returns (person (height, width) int16, the slot seen, -1 background; shading (height, width) float32 in
    [0, 1], headlight Lambert as `render_silhouette_and_shading`).
    """
    verts = np.asarray(verts, np.float64)
    finite = np.isfinite(verts).all(axis=(1, 2))  # (person,)
    shown = np.flatnonzero(finite)
    width, height = camera.image_size()
    label = np.full((height, width), -1, np.int16)
    shade = np.zeros((height, width), np.float32)
    if shown.size == 0:
        return label, shade
    n_t = len(faces)
    all_verts, all_faces, _ = stack_meshes(verts, faces, finite)
    roi = None
    if crop and ((all_verts @ camera.R[0].T + camera.t[0])[:, 2] > 0).all():
        roi = mesh_roi(all_verts, camera)[0]
    hits = cast_view(raycasting_scene(all_verts, all_faces), camera, roi)
    mask = hits.mask
    if mask.any():
        label[mask] = shown[hits.triangle[mask] // n_t]
        normals = interpolate(vertex_normals(all_verts, all_faces), all_faces, hits.triangle[mask], hits.bary[mask])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        shade[mask] = np.clip(-(normals @ camera.R[0][2]), 0.0, 1.0) * 0.8 + 0.2
    return label, shade


def overlay_people(
    image: np.ndarray,
    label: np.ndarray,
    shade: np.ndarray,
    palette=PERSON_PALETTE,
    alpha: float = 0.6,
    outline: np.ndarray | None = None,
) -> np.ndarray:
    """Blend each person's shaded silhouette (label (height, width) slot, -1 none) over an RGB image in the colour
    `palette[slot % len(palette)]`; `outline` as in `overlay`."""
    out = image.astype(np.float32).copy()
    mask = label >= 0
    col = np.asarray(palette, np.float32)[label[mask] % len(palette)] * shade[mask][:, None]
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
