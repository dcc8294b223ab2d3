"""`totalcapture models show`: a contact sheet of a bundled body model (open3d CPU raycasting).

Panels (front and side views, parts in colours): the rest pose with seams (ring 0 red, ring 1 orange, for a
Frankenstein) and keypoints (BODY_25 blue, hands green, face magenta) marked; a random pose (moderate body pose,
finger articulation, a facial expression) with keypoints; close-ups of the face and the left hand at rest and posed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import PART_NAMES, BodyModel
from totalcapture.tasks.viz.contact_sheet import fit_view, render_mesh

log = logging.getLogger(__name__)

PART_COLORS = np.array(
    [
        [0.78, 0.78, 0.80],  # body
        [0.95, 0.72, 0.45],  # face
        [0.45, 0.72, 0.95],  # hand_left
        [0.55, 0.88, 0.55],  # hand_right
    ]
)
SEAM_COLORS = np.array([[0.85, 0.05, 0.05], [1.0, 0.55, 0.0]])  # ring 0, ring 1
KEYPOINT_COLORS = {
    "body25": [0.1, 0.2, 0.9],
    "hand_left": [0.0, 0.55, 0.1],
    "hand_right": [0.0, 0.55, 0.1],
    "face70": [0.8, 0.0, 0.8],
}
UP = np.array([0.0, 1.0, 0.0])  # Anny parts: +Y up (see tasks.body_model)


def random_pose(model: BodyModel, seed: int = 0) -> np.ndarray:
    """(P,) a moderate random body pose, articulated fingers and a facial expression at mean identity."""
    rng = np.random.default_rng(seed)
    p = model.default_params()
    sl = model.param_slices
    p[sl["body_pose"]] = rng.normal(size=model.block_sizes["body_pose"]) * 0.15
    for name in ("hand_left_pose", "hand_right_pose"):
        n = model.block_sizes[name]
        if n:
            curl = np.zeros((n // 3, 3))
            curl[:, 0] = rng.uniform(0.1, 0.7, n // 3)  # one axis per joint: a clear articulation
            p[sl[name]] = (curl + rng.normal(size=curl.shape) * 0.1).ravel()
    ke = model.block_sizes["face_expression"]
    if ke:
        e = np.zeros(ke)
        pick = rng.choice(ke, min(6, ke), replace=False)
        e[pick] = rng.uniform(0.4, 1.0, pick.size)
        p[sl["face_expression"]] = e
    return p


def _front(model: BodyModel, keypoints: np.ndarray) -> np.ndarray:
    """Viewing direction towards the model's front (from the nose and ears when present, else -Z)."""
    names = [str(n) for n in model.keypoint_names]
    try:
        nose = keypoints[names.index("body25.Nose")]
        ears = 0.5 * (keypoints[names.index("body25.LEar")] + keypoints[names.index("body25.REar")])
        facing = nose - ears
        facing[1] = 0.0
        if np.linalg.norm(facing) > 1e-6:
            return -facing / np.linalg.norm(facing)
    except ValueError:
        pass
    return np.array([0.0, 0.0, -1.0])


def _keypoint_colors(model: BodyModel) -> np.ndarray:
    return np.array([KEYPOINT_COLORS.get(str(n).split(".")[0], [0.3, 0.3, 0.3]) for n in model.keypoint_names])


def _title(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((26, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def contact_sheet(model: BodyModel, fm=None, panel: tuple[int, int] = (300, 420), seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB contact sheet of `model` (and its Frankenstein extras `fm`, for the seams)."""
    w, h = panel
    colors = PART_COLORS[model.vertex_part]
    rest = lbs.forward(model, model.default_params())
    posed = lbs.forward(model, random_pose(model, seed))
    front = _front(model, rest.keypoints)
    side = np.cross(UP, front)  # looking at the model's left side
    kp_col = _keypoint_colors(model)
    seam_pts, seam_col = np.zeros((0, 3)), np.zeros((0, 3))
    if fm is not None and fm.seam_vertex.size:
        rows = fm.internal_to_output[fm.seam_vertex]
        ok = rows >= 0
        seam_rows, seam_col = rows[ok], SEAM_COLORS[np.clip(fm.seam_ring[ok], 0, 1)]
        seam_pts = rest.verts[seam_rows]
    names = [str(n) for n in model.keypoint_names]
    is_face = np.array([n.startswith("face70") for n in names])
    is_lhand = np.array([n.startswith("hand_left") for n in names])

    def panel_img(out, view_dir, subset, markers, mcolors, title, radius=3):
        view = fit_view(out.verts[subset], view_dir, UP, w, h)
        return _title(render_mesh(out.verts, model.faces, colors, view, markers, mcolors, radius), title)

    everything = np.arange(model.num_verts_out)
    rest_markers = np.concatenate([rest.keypoints, seam_pts])
    rest_mcol = np.concatenate([kp_col, seam_col])
    panels_top = [
        panel_img(rest, front, everything, rest_markers, rest_mcol, "rest: front (seams, keypoints)", 2),
        panel_img(rest, side, everything, rest_markers, rest_mcol, "rest: side", 2),
    ]
    panels_bottom = [
        panel_img(posed, front, everything, posed.keypoints, kp_col, "random pose: front", 2),
        panel_img(posed, side, everything, posed.keypoints, kp_col, "random pose: side", 2),
    ]
    face_v = np.nonzero(model.vertex_part == PART_NAMES.index("face"))[0]
    if face_v.size == 0:  # no face part: the head region from the face keypoints
        face_v = _near(rest.verts, rest.keypoints[is_face], 0.03)
    hand_v = np.nonzero(model.vertex_part == PART_NAMES.index("hand_left"))[0]
    if hand_v.size == 0:
        hand_v = _near(rest.verts, rest.keypoints[is_lhand], 0.03)
    for out, panels, label in ((rest, panels_top, "rest"), (posed, panels_bottom, "expression / fingers")):
        markers = np.concatenate([out.keypoints[is_face], seam_pts if out is rest else np.zeros((0, 3))])
        mcol = np.concatenate([kp_col[is_face], seam_col if out is rest else np.zeros((0, 3))])
        if face_v.size:
            panels.append(panel_img(out, front, face_v, markers, mcol, f"face, {label}", 2))
        markers = np.concatenate([out.keypoints[is_lhand], seam_pts if out is rest else np.zeros((0, 3))])
        mcol = np.concatenate([kp_col[is_lhand], seam_col if out is rest else np.zeros((0, 3))])
        if hand_v.size:
            panels.append(panel_img(out, front, hand_v, markers, mcol, f"left hand, {label}", 3))
    n = max(len(panels_top), len(panels_bottom))
    blank = np.full_like(panels_top[0], 255)
    rows = [np.concatenate(p + [blank] * (n - len(p)), axis=1) for p in (panels_top, panels_bottom)]
    sheet = np.concatenate(rows, axis=0)
    header = np.full((34, sheet.shape[1], 3), 255, np.uint8)
    text = (
        f"{model.name}: {model.num_verts_out} vertices, {model.num_joints} joints, {model.num_params} params, "
        f"{model.num_keypoints} keypoints"
    )
    cv2.putText(header, text, (8, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([header, sheet], axis=0)


def _near(verts: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """Vertices within `radius` metres of the bounding box of `points`."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    lo, hi = points.min(0) - radius, points.max(0) + radius
    return np.nonzero(np.all((verts >= lo) & (verts <= hi), axis=1))[0]


def models_show_main(model_name: str, out: str) -> int:
    """Render the contact sheet of the bundled model `model_name` to the PNG `out`."""
    from totalcapture.pipeline.io.models import get_model

    path = Path(out)
    if path.suffix.lower() != ".png":
        raise ValueError(f"--out: {out!r}, expected a .png path")
    model, fm = get_model(model_name or "frankenstein")
    sheet = contact_sheet(model, fm)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{path}: could not write the PNG")
    log.info("wrote %s (%d x %d)", path, sheet.shape[1], sheet.shape[0])
    return 0


__all__ = ["contact_sheet", "models_show_main", "random_pose"]
