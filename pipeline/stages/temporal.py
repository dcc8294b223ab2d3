"""Capture in time (paper §5.4): the optical-flow propagation passes (the sequence identity: `stages.identity`)."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import logging

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, FrameSkipped
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.pipeline.stages.array_cache import ArrayCache as _ArrayCache
from totalcapture.pipeline.stages.array_cache import file_key
from totalcapture.pipeline.stages.fit import (
    _fit_outputs,
    _fit_sizes,
    _NoFit,
    fit_model,
    hold_identity,
    identity_here,
    model_source,
    summarize_fit,
    views_2d,
)
from totalcapture.schemas.config import FlowConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.sequence import SequenceManifest

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ flow
@functools.lru_cache(maxsize=4)
def flow_vertices(model: str, max_vertices: int, max_flow_vertices: int, parts=None):
    """(vertex ids (M,), `VertexTargets` map plan) of the propagated vertex subset (once per process)."""
    from totalcapture.tasks.capture.fitting import VertexTargets
    from totalcapture.tasks.capture.flow import even_vertex_subset

    fm = fit_model(model, max_vertices, parts)
    ids = even_vertex_subset(fm.model.num_verts_out, max_flow_vertices)
    return ids, VertexTargets.plan_for(fm.model, ids)


IMAGE_CACHE_BYTES = 256 * 2**20
"""Decoded grey images a process keeps (least recently used dropped first). A flow pass reads every frame's images
three times (as t-1, t and t+1 of its neighbours) and the three passes nine; a block's frames run in order, so a
window of 3 frames serves one pass, and the scheduler runs a block's later passes soon after its first (dask's
depth-first order) while the images are still here: 256 MB holds 30 frames of 16 views at 960x540, 4 at 1080p."""
FLOW_CACHE_BYTES = 384 * 2**20
"""Dense flows (on the crops around the person, float16) a process keeps: the flows between frames t and t+1
computed at frame t (propagating t+1 into t) are the ones frame t+1 needs (propagating t into t+1), the same crop,
the same images; and the later passes need the first pass's flows again (a mesh moves by a pixel or so from pass
to pass, so most crops stay the same: `flow.crop_grid_px`). One pair of frames of 16 views takes about 11 MB at
960x540 (float16), 40 MB at 1080p; on the demo (60 frames, synchronous) the passes ask for a pair's flows again up
to ~40 pairs later, and 384 MB holds them: the three passes compute the flows of 1307 of the 5664 crops they ask
for (float32 in 128 MB: about 4300)."""
VISIBILITY_CACHE_BYTES = 16 * 2**20
"""Visibility tests a process keeps: a pass tests the mesh of frame t for its neighbours t-1 and t+1 alike."""


_IMAGES = _ArrayCache(IMAGE_CACHE_BYTES)
_FLOWS = _ArrayCache(FLOW_CACHE_BYTES)
_VISIBLE = _ArrayCache(VISIBILITY_CACHE_BYTES)
_VIDEO_READ_AHEAD = 8
"""A video frame at most this far after the next one is reached by decoding forward instead of seeking (the frames
in between go to the image cache: a block asks for them next)."""


def clear_caches() -> None:
    """Forget this process's decoded images, flows and visibility tests (results never depend on them)."""
    for cache in (_IMAGES, _FLOWS, _VISIBLE):
        cache.clear()


def _video_frames(path, index: int):
    """(video frame number, RGB image) pairs ending with `index` (None where the video has no such frame), decoding
    forward from this thread's open reader of `path` (`pipeline.io.video.thread_reader`) when `index` is at most
    `_VIDEO_READ_AHEAD` frames ahead of the frame it would decode next."""
    from totalcapture.pipeline.io.video import thread_reader

    reader = thread_reader(path)
    first = reader.next_index if 0 <= index - reader.next_index <= _VIDEO_READ_AHEAD else index
    return [(i, reader.read(i)) for i in range(first, index + 1)]


def read_grey_images(manifest: SequenceManifest, frame: int, cameras) -> list[np.ndarray | None]:
    """Per fitting view the (H, W) uint8 grey image of `frame` (from `hdImgs/`, else decoded from the camera's
    video), None where it is missing or unreadable (logged). An image a few pixels larger or smaller than the
    calibration (an encoder padding 1080 to 1088, or a decoder that drops the padding) is cropped or padded to it
    (`match_calibration_size`); a larger disagreement is an error naming the camera.

    Each image is decoded once per process while it stays in the cache (`IMAGE_CACHE_BYTES`; keyed by the file's
    size, times and inode, so a rewritten file is read again); the arrays are read-only. A video is read forward
    by one open reader per camera (`_video_frames`) instead of being opened and sought for every frame."""
    views = FrameImages(manifest, frame, cameras)
    return [views.image(v) for v in range(len(views.keys))]


class FrameImages:
    """The grey images of one frame's fitting views (`read_grey_images`), each decoded when first asked for: a
    flow pass whose dense flows are all in the cache (`_cached_flows`; the later passes, mostly) decodes none.

    `keys[v]` is view v's image-cache key, None where the view has no image source (no file, no video)."""

    def __init__(self, manifest: SequenceManifest, frame: int, cameras):
        names = manifest.rig.fit_cameras
        self.frame = frame
        self.names = names
        self.keys: list[tuple | None] = []
        self._reads: list[tuple | None] = []
        self._images: dict[int, np.ndarray | None] = {}
        for v, (name, source) in enumerate(zip(names, _image_sources(manifest.root, names, frame))):
            if isinstance(source, FrameError):  # no source: said now, whether or not a flow asks for the view
                self._skipped(v, "no image" if "no video" in str(source) else source)
                self._reads.append(None)
                self.keys.append(None)
                continue
            size = None if cameras.size is None else tuple(int(x) for x in cameras.size[v])
            path, index = source
            where = str(path) if index is None else f"{manifest.root}: camera {name}, frame {frame}"
            file_id = file_key(path)
            self._reads.append((path, index, name, size, where, file_id))
            self.keys.append((*file_id, size, index))

    def image(self, v: int) -> np.ndarray | None:
        """View v's (H, W) uint8 grey image, None where it is missing or cannot be decoded (logged once)."""
        if v not in self._images:
            try:
                self._images[v] = _grey_image(*self._reads[v])
            except _NoImage as exc:
                self._skipped(v, exc)
        return self._images[v]

    def _skipped(self, v: int, why) -> None:
        log.warning("flow: %s, frame %d: %s; view skipped", self.names[v], self.frame, why)
        self._images[v] = None


def _image_sources(root, cameras, frame: int) -> list[tuple[str, int | None] | FrameError]:
    """Where `pipeline.io.panoptic.read_image` reads frame `frame` of each camera: (the image file of
    `hdImgs/<cam>/`, None), else (the camera's video, its frame number: `frame` + the camera's `video_offsets`
    entry), else the `FrameError` that there is neither; the videos and the offsets looked up once."""
    from pathlib import Path

    from totalcapture.pipeline.io.panoptic import image_path, read_sequence_yaml

    out: list[tuple[str, int | None] | FrameError] = []
    videos = offsets = None
    for camera in cameras:
        path = image_path(root, camera, frame)
        if path is not None:
            out.append((str(path), None))
            continue
        if videos is None:
            from totalcapture.pipeline.io.video import find_videos

            videos = find_videos(root)
        if camera not in videos:
            out.append(
                FrameError(f"{Path(root) / 'hdImgs' / camera}: no image for frame {frame} (.jpg or .png) and no video")
            )
            continue
        if offsets is None:
            offsets = read_sequence_yaml(Path(root) / "sequence.yaml").video_offsets
        out.append((str(videos[camera]), frame + offsets.get(camera, 0)))
    return out


class _NoImage(FrameError):
    """A view without a decodable image at this frame (skipped, unlike a size no crop or pad explains)."""


def _grey_image(
    path, index: int | None, camera: str, size: tuple[int, int] | None, where: str, file_id: tuple
) -> np.ndarray:
    """The grey image of an image file (`index` None) or of video frame `index`, at the calibrated `size` (width,
    height; None: as decoded), from the cache or decoded into it (key: `FrameImages.keys`, from the file's
    `file_key` `file_id`); `_NoImage` when it cannot be decoded."""
    import cv2
    from totalcapture.pipeline.io.video import match_calibration_size

    base = (*file_id, size)
    key = (*base, index)
    img = _IMAGES.get(key)
    if img is not None:
        return img
    if index is None:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise _NoImage(f"{path}: cannot decode image")
        decoded = [(None, grey)]
    else:
        frames = _video_frames(path, index)
        decoded = [(i, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)) for i, rgb in frames if rgb is not None]
        if not decoded or decoded[-1][0] != index:
            raise _NoImage(f"{path}: no frame {index} (the video is shorter, or the frame is corrupt)")
    for i, grey in decoded:
        if size is not None:
            grey = match_calibration_size(grey, size, camera, where)
        img = np.ascontiguousarray(grey)
        _IMAGES.put((*base, i), img)
    return img


def _digest(*arrays: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.data)
    return h.digest()


def _visible(verts: np.ndarray, faces: np.ndarray, cameras, ids: np.ndarray, tolerance: float) -> np.ndarray:
    """`tasks.capture.flow.visible_vertices` of one mesh, from the cache when the same mesh was tested (its
    neighbour on the other side asked for it), bit for bit the same."""
    from totalcapture.tasks.capture.flow import visible_vertices

    centres = cameras.centres_world
    key = (_digest(verts, faces, centres, ids), float(tolerance))
    hit = _VISIBLE.get(key)
    if hit is None:
        hit = visible_vertices(verts, faces, centres, ids, tolerance, nthreads=1)
        _VISIBLE.put(key, hit)
    return hit


def _cached_flows(src: FrameImages, dst: FrameImages, method: str, preset: str):
    """A `flows` argument of `tasks.capture.flow.propagate_mesh`: the dense flows between two frames of a view on a
    crop, as float16 (a hundredth of a pixel at 16 px of motion, against DIS's 0.16 px end-point error; half the
    memory), from the cache (either direction: the neighbour that propagated the other way computed them, or an
    earlier pass) or computed into it from the two images (decoded only then); the same bits as computing them;
    None where the view lacks an image at either frame."""
    import cv2
    from totalcapture.tasks.capture.flow import crop_flows

    def flows(v: int, box: tuple[int, int, int, int]):
        if src.keys[v] is None or dst.keys[v] is None:
            return None
        fwd_key = (src.keys[v], dst.keys[v], box, method, preset)
        bwd_key = (dst.keys[v], src.keys[v], box, method, preset)
        fwd, bwd = _FLOWS.get(fwd_key), _FLOWS.get(bwd_key)
        if fwd is None or bwd is None:
            a, b = src.image(v), dst.image(v)
            if a is None or b is None:
                return None
            # OpenCV's conversion: numpy's astype bits (with -0.0 kept) at half its time
            fwd, bwd = (cv2.multiply(f, 1.0, dtype=cv2.CV_16F) for f in crop_flows(a, b, box, method, preset))
            _FLOWS.put(fwd_key, fwd)
            _FLOWS.put(bwd_key, bwd)
        return fwd, bwd

    return flows


def _neighbours(manifest: SequenceManifest, frame: int, max_gap: int) -> tuple[bool, bool]:
    """Whether the previous and next frames of the sequence are within `max_gap` frame numbers of `frame`."""
    frames = manifest.frames
    t = frames.index(frame)
    prev_ok = t > 0 and frame - frames[t - 1] <= max_gap
    next_ok = t + 1 < len(frames) and frames[t + 1] - frame <= max_gap
    for ok, j in ((prev_ok, t - 1), (next_ok, t + 1)):
        if not ok and 0 <= j < len(frames):
            log.info("flow: frame %d: neighbour %d is beyond max_frame_gap %d: not used", frame, frames[j], max_gap)
    return prev_ok, next_ok


def _start_params(own, prev, nxt) -> np.ndarray:
    """The start of a frame's re-fit: its own previous-pass fit, else the mean of its neighbours' (linear in the
    rotation vectors, which is fine over one frame)."""
    if own is not None:
        return np.array(own, dtype=np.float64)
    present = [x for x in (prev, nxt) if x is not None]
    return np.mean(present, axis=0).astype(np.float64)


def flow_frame(
    params: list,
    vertices: list,
    keypoints3d: np.ndarray | None,
    identity: np.ndarray | None,
    identity_fixed: np.ndarray | None,
    points: np.ndarray | None,
    normals: np.ndarray | None,
    count: np.ndarray | None,
    manifest: SequenceManifest,
    frame: int,
    config: FlowConfig,
    filled_before: np.ndarray | None = None,
    identity_track: np.ndarray | None = None,
    track_id: np.ndarray | None = None,
    track_frames: np.ndarray | None = None,
    face_views: np.ndarray | None = None,
    detected: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """One optical-flow propagation pass at frame t.

    params, vertices: [t-1, t, t+1] of the previous pass ((person, param), (person, vertex, xyz) metres; None where
    absent); keypoints3d: (person, keypoint, xyzc) or None; identity: (person, param) the sequence identity with
    `identity_fixed` (person,); points, normals: (point, xyz) padded cloud with `count` valid points;
    filled_before: (person,) the previous flow pass's `filled` (None for the first pass); identity_track, track_id,
    track_frames: several people, see `identity_here`; face_views: (person, view, keypoint, xyc) the face
    detections matched in 2D (`views_2d`), or None; detected: the `detect` stage's people counts where it ran
    (`fit_model`'s `detector`), else None.
    Outputs the fit stages' arrays plus propagated (person, candidate=2 (from t-1, from t+1), flow_vertex, xyz)
    float32 metres, support (person, candidate, flow_vertex) int16 views, filled (person,) int8.
    """
    from totalcapture.tasks.capture.fitting import FitError, FitPhase, VertexTargets, fit_frame
    from totalcapture.tasks.capture.flow import propagate_mesh

    fm = fit_model(config.model, config.max_vertices, model_source(config), detected is not None)
    identity_fixed = identity_here(identity_fixed, identity_track, track_id, track_frames, frame)
    ids, plan = flow_vertices(config.model, config.max_vertices, config.max_flow_vertices, model_source(config))
    prev_ok, next_ok = _neighbours(manifest, frame, config.max_frame_gap)
    nb = {
        -1: (params[0], vertices[0]) if prev_ok else (None, None),
        1: (params[2], vertices[2]) if next_ok else (None, None),
    }
    own_params, own_verts = params[1], vertices[1]
    if own_params is None and not config.fill_missing:
        raise FrameError("no fit in the previous pass (fill_missing is off)")
    if own_params is None and nb[-1][0] is None and nb[1][0] is None:
        # inside a gap: a later pass fills this frame from the neighbours this pass fills
        raise FrameSkipped("no fit in the previous pass at this frame or at a neighbour within max_frame_gap")
    n_person = next(x for x in (own_params, nb[-1][0], nb[1][0]) if x is not None).shape[0]
    cameras = manifest.rig.arrays(manifest.rig.fit_cameras)
    images = {}
    for off in (-1, 0, 1):
        if off == 0 or nb[off][1] is not None:
            images[off] = FrameImages(manifest, manifest.frames[manifest.frames.index(frame) + off], cameras)
    if all(key is None for key in images[0].keys):
        log.warning("flow: frame %d: no image in any fitting view: re-fitting without propagated vertices", frame)
    th_fb, th_in = config.fb_threshold_px, config.inlier_threshold_px
    n = int(count) if count is not None else 0
    cloud = (points[:n].astype(np.float64), normals[:n].astype(np.float64)) if n >= config.min_matches else None
    shares = None
    if n_person > 1 and cloud is not None:  # each person ICPs to the points nearest their previous-pass surface
        from totalcapture.tasks.capture.cloud_share import person_shares

        surf = [None if own_verts is None else own_verts[p][fm.icp_vertices] for p in range(n_person)]
        shares = [(c if len(c[0]) >= config.min_matches else None) for c in person_shares(*cloud, surf)]
    results, propagated, support, filled = [], [], [], []
    for p in range(n_person):
        if n_person > 1 and not _has_fit(p, own_params, nb):  # an empty slot (several people)
            results.append(_NoFit(fm))
            propagated.append(np.full((2, ids.size, 3), np.nan, np.float32))
            support.append(np.zeros((2, ids.size), np.int16))
            filled.append(0)
            continue
        own_v = _person(own_verts, p)
        own_v = None if own_v is None else own_v.astype(np.float64)
        cand = np.full((3, ids.size, 3), np.nan)
        conf = np.zeros((3, ids.size))
        views = np.zeros((2, ids.size), np.int16)
        for c, off in enumerate((-1, 1)):
            src_v = nb[off][1]
            if src_v is None or not np.all(np.isfinite(src_v[p])):  # no neighbour (or an empty slot there)
                continue
            src = src_v[p].astype(np.float64)
            prop = propagate_mesh(
                src,
                fm.model.faces,
                ids,
                cameras,
                None,
                None,
                fb_threshold_px=th_fb,
                inlier_threshold_px=th_in,
                min_views=config.min_views,
                margin_px=config.crop_margin_px,
                visibility_tolerance=config.visibility_tolerance_m,
                reference_diagonal_px=config.reference_diagonal_px,
                method=config.method,
                preset=config.dis_preset,
                verts_dst_guess=own_v,
                nthreads=1,
                crop_grid_px=config.crop_grid_px,
                visible=_visible(src, fm.model.faces, cameras, ids, config.visibility_tolerance_m),
                flows=_cached_flows(images[off], images[0], config.method, config.dis_preset),
            )
            cand[c] = prop.xyz
            conf[c] = np.isfinite(prop.xyz).all(axis=1)
            views[c] = prop.views
        if own_v is not None and config.own_weight > 0:
            cand[2] = own_v[ids]
            conf[2] = min(1.0, config.own_weight)
        own_p, prev_p, next_p = (_person(x, p) for x in (own_params, nb[-1][0], nb[1][0]))
        is_filled = own_p is None
        x0 = _start_params(own_p, prev_p, next_p)
        phase = FitPhase.icp(config)
        phase = dataclasses.replace(
            phase, irls_rounds=max(2, config.robust_rounds) if is_filled else config.robust_rounds
        )
        x0, phase = hold_identity(fm, x0, identity, identity_fixed, p, phase)
        kp = np.full((len(TOTAL_137), 4), np.nan) if keypoints3d is None else keypoints3d[p]
        vt = VertexTargets(plan, ids, cand, conf, config.sigma_vertex, config.vertex_robust_scale)
        try:
            res = fit_frame(
                fm,
                kp,
                TOTAL_137.names,
                x0,
                phase,
                cloud=cloud if shares is None else shares[p],
                vertex_targets=vt,
                views2d=views_2d(fm, face_views, cameras, p, config),
            )
        except FitError as exc:
            raise FrameError(str(exc)) from exc
        if is_filled:
            log.info("flow: frame %d person %d filled from its propagated neighbours", frame, p)
        results.append(res)
        propagated.append(cand[:2].astype(np.float32))
        support.append(views)
        filled.append(int(is_filled or (filled_before is not None and bool(filled_before[p]))))
    out = _fit_outputs(results)
    out["propagated"] = np.stack(propagated)
    out["support"] = np.stack(support)
    out["filled"] = np.asarray(filled, np.int8)
    return out


def _person(x: np.ndarray | None, p: int) -> np.ndarray | None:
    """Person p's row of a previous-pass array, None where absent (no array, or NaN: an empty slot)."""
    if x is None or not np.all(np.isfinite(x[p])):
        return None
    return x[p]


def _has_fit(p: int, own_params, nb: dict) -> bool:
    """Person p has a previous-pass fit at t or at a usable neighbour (not an empty slot)."""
    present = [x for x in (own_params, nb[-1][0], nb[1][0]) if x is not None]
    return any(np.all(np.isfinite(x[p])) for x in present)


def _flow_sizes(ctx: RunContext, config: FlowConfig) -> dict[str, int]:
    if len(ctx.manifest.frames) < 2:
        from totalcapture.pipeline.engine.errors import InputError

        raise InputError(
            f"{ctx.manifest.root}: the flow passes need at least 2 frames, the sequence has "
            f"{len(ctx.manifest.frames)} (run with --until fit_icp_2)"
        )
    ids, _ = flow_vertices(config.model, config.max_vertices, config.max_flow_vertices, model_source(config))
    return {**_fit_sizes(ctx, config), "candidate": 2, "flow_vertex": int(ids.size)}


def summarize_flow(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """The fit summary plus how many frames were filled from their neighbours (and which) and the mean number of
    views supporting a propagated vertex."""
    out = summarize_fit(inst, done)
    if not done.any():
        return out
    filled = inst.read_all("filled")[done][:, 0].astype(bool)
    frames = np.asarray(inst.frames)[done]
    out["filled"] = int(filled.sum())
    if filled.any():
        out["filled_frames"] = ",".join(str(int(f)) for f in frames[filled])
    sup = inst.read_all("support")[done].astype(np.float64)
    out["propagated_fraction"] = float((sup > 0).mean())
    return out
