"""The `silhouettes` stage: a person mask per frame and fitting view (issue 28 §2), the surface cue of the fits
where there is no point cloud: background subtraction against the camera's empty-studio frames where it has them
(`background/<cam>/`, as the silhouette evaluation reads them), else MediaPipe Pose's bundled person segmentation
(nothing is downloaded). Masks are stored at a reduced resolution (`silhouettes.reduction`)."""

from __future__ import annotations

import functools
import logging

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.io import layout
from totalcapture.schemas.config import SilhouettesConfig
from totalcapture.schemas.sequence import SequenceManifest
from totalcapture.tasks.capture.silhouette import MASK_NONE

log = logging.getLogger(__name__)
SOURCE_NONE, SOURCE_BACKGROUND, SOURCE_SEGMENTATION = 0, 1, 2
"""`source` codes: no silhouette in the view, background subtraction, MediaPipe segmentation."""


def silhouettes_active_for(context: RunContext, config: SilhouettesConfig) -> bool:
    """Whether the stage runs on this sequence: `always`, or `auto` on a sequence without point clouds."""
    if config.mode == "off":
        return False
    return config.mode == "always" or not context.manifest.modalities.ptclouds


def _grid(manifest: SequenceManifest, config: SilhouettesConfig) -> tuple[int, int]:
    """(height, width) of the mask grid: the largest fitting image reduced by `config.reduction`."""
    size = manifest.rig.arrays(manifest.rig.fit_cameras).image_sizes()
    return int(size[:, 1].max()) // config.reduction, int(size[:, 0].max()) // config.reduction


def _silhouette_sizes(ctx: RunContext, config: SilhouettesConfig) -> dict[str, int]:
    h, w = _grid(ctx.manifest, config)
    return {"view": len(ctx.manifest.rig.fit_cameras), "mask_y": h, "mask_x": w}


def _reduce(image: np.ndarray, reduction: int) -> np.ndarray:
    """`image` (H, W, ...) averaged over reduction x reduction blocks (cv2 INTER_AREA), size (H // r, W // r)."""
    import cv2

    if reduction == 1:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (w // reduction, h // reduction), interpolation=cv2.INTER_AREA)


@functools.lru_cache(maxsize=64)
def _background(root: str, camera: str, min_sigma: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The Gaussian background model (mean, sigma) (H, W, 3) of `camera`'s empty-studio frames (float16: 12 bytes a
    pixel), or None without two of them; once per process and camera."""
    from totalcapture.pipeline.report.silhouettes import _read_rgb, background_model

    files = sorted(layout.empty_studio_dir(root, camera).glob(f"{camera}_*.*"))
    imgs = [im for im in (_read_rgb(f) for f in files) if im is not None]
    if len(imgs) < 2:
        return None
    mean, sigma = background_model(np.stack(imgs), min_sigma)
    return mean.astype(np.float16), sigma.astype(np.float16)


@functools.lru_cache(maxsize=1)
def _segmenter():
    """MediaPipe Pose with its bundled segmentation (static images: no tracking state shared between cameras)."""
    from totalcapture.pipeline.detect.holistic import require_mediapipe

    mp = require_mediapipe()
    return mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=True)


def segment_person(rgb: np.ndarray, threshold: float) -> np.ndarray:
    """(H, W) bool person mask of `rgb` (H, W, 3) uint8 by MediaPipe's segmentation (all False: nobody found)."""
    res = _segmenter().process(np.ascontiguousarray(rgb))
    if res.segmentation_mask is None:
        return np.zeros(rgb.shape[:2], bool)
    return np.asarray(res.segmentation_mask) > threshold


def silhouettes_frame(manifest: SequenceManifest, frame: int, config: SilhouettesConfig) -> dict[str, np.ndarray]:
    """One frame's person masks in the fitting views.

    Returns masks (view, mask_y, mask_x) uint8 — 1 person, 0 background, `MASK_NONE` (255) where the view has no
    silhouette (no image, no source) — on the grid of the largest image reduced by `config.reduction` (smaller
    images padded with `MASK_NONE`), and source (view,) int8 (`SOURCE_*`).
    """
    from totalcapture.pipeline.io.panoptic import read_image
    from totalcapture.pipeline.report.silhouettes import subtract_background

    h, w = _grid(manifest, config)
    cams = manifest.rig.fit_cameras
    masks = np.full((len(cams), h, w), MASK_NONE, np.uint8)
    source = np.zeros(len(cams), np.int8)
    for v, cam in enumerate(cams):
        bg = None
        if config.source in ("auto", "background"):
            bg = _background(str(manifest.root), cam, config.min_sigma)
        if bg is None and config.source == "background":
            continue
        try:
            rgb = read_image(manifest.root, cam, frame)
        except FrameError as exc:
            log.warning("silhouettes: %s, frame %d: %s; view without a silhouette", cam, frame, exc)
            continue
        if bg is not None:
            if rgb.shape[:2] != bg[0].shape[:2]:
                raise FrameError(
                    f"silhouettes: {cam}: image {rgb.shape[1]}x{rgb.shape[0]} differs from its empty-studio frames"
                )
            full = subtract_background(rgb, *bg, threshold=config.threshold)  # at full size: the clean-up's scale
            source[v] = SOURCE_BACKGROUND
        else:
            full = segment_person(rgb, config.segmentation_threshold)
            source[v] = SOURCE_SEGMENTATION
        m = _reduce(full.astype(np.float32), config.reduction) > 0.5
        masks[v, : m.shape[0], : m.shape[1]] = m.astype(np.uint8)
    return {"masks": masks, "source": source}


def summarize_silhouettes(inst, done: np.ndarray) -> dict[str, float]:
    """Views per source and the mean mask area (fraction of the grid) over finished frames."""
    if not done.any():
        return {"frames": 0}
    source = inst.read_all("source")[done]
    return {
        "frames": int(done.sum()),
        "views_background": float((source == SOURCE_BACKGROUND).sum(axis=1).mean()),
        "views_segmentation": float((source == SOURCE_SEGMENTATION).sum(axis=1).mean()),
    }


def silhouettes_files(manifest: SequenceManifest, frame: int, config: SilhouettesConfig) -> list[str]:
    """The image files one frame reads (the fitting cameras' images; videos are fingerprinted by the sequence)."""
    from totalcapture.pipeline.io.panoptic import image_path

    paths = (image_path(manifest.root, cam, frame) for cam in manifest.rig.fit_cameras)
    return [str(p) for p in paths if p is not None]
