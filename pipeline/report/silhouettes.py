"""The paper's silhouette evaluation (Total Capture §6.1) on the held-out views of a simulated sequence.

Ground-truth silhouettes are obtained as in a real studio, by background subtraction: a per-pixel Gaussian
background model (mean and standard deviation per colour channel) from the empty-studio frames the simulator
writes (`background/<cam>/`, `SimulationConfig.background_frames`), a pixel is foreground where its normalised
squared distance to the model exceeds `threshold`, then a morphological clean-up (opening, closing, hole filling,
small components dropped). Those silhouettes are compared with the simulator's true masks (`gt/masks/`: how good
the measuring instrument is) and with the fitted mesh's rendered silhouette (the paper's figure), over every
held-out camera and finished frame. Cameras without empty-studio frames or masks are skipped (any subset works).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from totalcapture.pipeline.io import layout
from totalcapture.tasks.capture.metrics import silhouette_iou

log = logging.getLogger(__name__)
MIN_SIGMA = 3.0
"""Floor of the background model's standard deviation, 8-bit grey levels (JPEG and sensor noise)."""
THRESHOLD = 60.0
"""Foreground threshold of the sum over the 3 channels of ((x - mean) / sigma)^2 (chi-square, 3 dof: p < 1e-12; JPEG ringing at the edges needs the margin)."""


def background_model(frames: np.ndarray, min_sigma: float = MIN_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel Gaussian background model of empty-studio frames (N, H, W, 3) uint8: mean and standard
    deviation (H, W, 3) float32, the deviation floored at `min_sigma` grey levels."""
    x = np.asarray(frames, dtype=np.float32)
    if x.ndim != 4 or x.shape[0] < 2:
        raise ValueError(f"frames: expected (N >= 2, H, W, 3) empty-studio images, got shape {x.shape}")
    return x.mean(axis=0), np.maximum(x.std(axis=0), np.float32(min_sigma))


def subtract_background(
    image: np.ndarray,
    mean: np.ndarray,
    sigma: np.ndarray,
    threshold: float = THRESHOLD,
    min_area_fraction: float = 0.05,
) -> np.ndarray:
    """(H, W) bool foreground of `image` (H, W, 3) uint8 against the background model, cleaned: opening (removes
    speckle), closing (bridges thin gaps), holes filled, components smaller than `min_area_fraction` of the
    largest dropped. The structuring elements scale with the image width (3 and 7 px at 960 px)."""
    import cv2

    d2 = np.sum(((np.asarray(image, np.float32) - mean) / sigma) ** 2, axis=-1)
    fg = (d2 > threshold).astype(np.uint8)
    s = max(image.shape[1] / 960.0, 0.5)
    k_open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(3, int(round(3 * s)) | 1),) * 2)
    k_close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(3, int(round(7 * s)) | 1),) * 2)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, k_open)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, k_close)
    # fill holes: background is what the border's flood fill reaches
    h, w = fg.shape
    flood = np.pad(fg, 1).copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    fg = (flood[1:-1, 1:-1] != 2).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return fg.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= min_area_fraction * areas.max()) + 1
    return np.isin(labels, keep)


def _read_rgb(path: Path) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else img[:, :, ::-1]


def _read_mask(path: Path) -> np.ndarray | None:
    import cv2

    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else m > 127


def camera_background(seq: Path, cam: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The background model of camera `cam` from `seq/background/<cam>/*`, or None without (two) frames."""
    files = sorted(layout.empty_studio_dir(seq, cam).glob(f"{cam}_*.*"))
    imgs = [im for im in (_read_rgb(f) for f in files) if im is not None]
    if len(imgs) < 2:
        return None
    return background_model(np.stack(imgs))


def evaluate_silhouettes(
    seq: str | Path, work: str | None = None, stage: str | None = None, every: int = 1, sequence: str | None = None
) -> dict:
    """Silhouette IoUs on the held-out cameras of `seq`.

    Returns {"cameras": {cam: {"bgsub_vs_true", "fit_vs_bgsub", "fit_vs_true"}}, and the means over cameras
    "bgsub_vs_true_iou", "fit_vs_bgsub_iou", "fit_vs_true_iou", "frames"}; the fit entries need `work` and
    `stage` (a fit stage with vertices). Every `every`-th frame is used.
    """
    from totalcapture.pipeline.io.panoptic import discover_sequence, image_path

    seq = Path(seq)
    manifest = discover_sequence(seq)
    cams = list(manifest.rig.eval_cameras)
    inst = model = None
    if work is not None and stage is not None:
        from totalcapture.pipeline.engine.runner import (
            ArtifactStore,
            has_output,
            latest_instance,
            read_output,
            store_location,
        )
        from totalcapture.pipeline.engine.store import DONE
        from totalcapture.pipeline.io.models import model_of_config

        inst = latest_instance(ArtifactStore(store_location(work), create=False), stage, None, sequence)
        if not has_output(inst, "vertices"):
            raise ValueError(f"{stage}: has no vertices to render (choose a fit stage)")
        model, _ = model_of_config(inst.attrs["config"])
        done = np.flatnonzero(inst.status() == DONE)[::every]
        frames = [int(inst.frames[i]) for i in done]
    else:
        done = None
        frames = list(manifest.frames)[::every]
    per_cam: dict = {}
    for cam in cams:
        bg = camera_background(seq, cam)
        camera = manifest.rig.arrays([cam])
        rows: dict[str, list[float]] = {"bgsub_vs_true": [], "fit_vs_bgsub": [], "fit_vs_true": []}
        for k, f in enumerate(frames):
            true = _read_mask(layout.gt_mask_file(seq, cam, f))
            img_path = image_path(seq, cam, f)
            sub = None
            if bg is not None and img_path is not None:
                img = _read_rgb(Path(img_path))
                sub = None if img is None else subtract_background(img, *bg)
            if sub is not None and true is not None:
                rows["bgsub_vs_true"].append(silhouette_iou(sub, true))
            if inst is not None:
                from totalcapture.tasks.viz.overlay import render_silhouette_and_shading

                verts = read_output(inst, "vertices", int(done[k]))[0].astype(np.float64)
                fit, _ = render_silhouette_and_shading(verts, model.faces, camera)
                if sub is not None:
                    rows["fit_vs_bgsub"].append(silhouette_iou(fit, sub))
                if true is not None:
                    rows["fit_vs_true"].append(silhouette_iou(fit, true))
        entry = {k: float(np.mean(v)) for k, v in rows.items() if v}
        if entry:
            per_cam[cam] = entry
        else:
            log.info("%s: no empty-studio frames or masks; skipped in the silhouette evaluation", cam)
    out: dict = {"cameras": per_cam, "frames": len(frames), "stage": stage}
    for key in ("bgsub_vs_true", "fit_vs_bgsub", "fit_vs_true"):
        vals = [c[key] for c in per_cam.values() if key in c]
        out[f"{key}_iou"] = float(np.mean(vals)) if vals else float("nan")
    return out


__all__ = ["background_model", "camera_background", "evaluate_silhouettes", "subtract_background"]
