"""The sequence identity (paper §5.4): one identity per person and sequence, fitted jointly over key frames."""

from __future__ import annotations

import logging

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.engine.graph import FrameSeries, RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.pipeline.stages.fit import (
    fit_model,
    model_source,
    silhouette_targets,
)
from totalcapture.schemas.config import IdentityConfig

log = logging.getLogger(__name__)


def identity_reduce(
    params: FrameSeries,
    keypoints3d: FrameSeries,
    points: FrameSeries,
    normals: FrameSeries,
    count: FrameSeries,
    config: IdentityConfig,
    track_id: np.ndarray | None = None,
    masks: FrameSeries | None = None,
    cameras=None,
    detected: FrameSeries | None = None,
) -> dict[str, np.ndarray]:
    """One identity per person from `config.key_frames` key frames of `fit_keypoints`, fitted jointly.

    params: (frame, person, param) per-frame fits; keypoints3d: (frame, person, keypoint, xyzc); points, normals:
    lazily read clouds (point, xyz) metres with `count` valid points; track_id: (frame, person) the `track` ids per
    slot (several people; None for one): a slot that held several people over the sequence gets the identity of
    the one it held longest, from their frames only. Returns params (person, param) float64 (the identity columns
    hold the sequence identity), key_frames (person, key_frame) int32 frame numbers (-1 = unused), fixed (person,)
    int8 (1: later stages hold the identity fixed), cost (person,) float32, track_id (person,) int32 the track the
    identity is of (-1: a single person, or none). masks: lazily read person masks (view, mask_y, mask_x) of the
    `silhouettes` stage (None where it did not run), with `cameras` the fitting views: the silhouette term in the
    key frames without a usable cloud (in all with `config.silhouette.with_cloud`). detected: the `detect` stage's
    people counts where it ran (the built-in detector's detections: `fit_model`'s `detector`), else None.
    """
    from totalcapture.tasks.capture.fitting import FitPhase
    from totalcapture.tasks.capture.identity import choose_key_frames, fit_sequence_identity, identity_columns

    fm = fit_model(config.model, config.max_vertices, model_source(config), detected is not None)
    usable = params.done & keypoints3d.done
    if not usable.any():
        raise FrameError("identity: no frame has both a fit_keypoints result and triangulated keypoints")
    n_person, n_param = params.values.shape[1:]
    out = {
        "params": np.zeros((n_person, n_param)),
        "key_frames": np.full((n_person, config.key_frames), -1, np.int32),
        "fixed": np.zeros(n_person, np.int8),
        "cost": np.full(n_person, np.nan, np.float32),
        "track_id": np.full(n_person, -1, np.int32),
    }
    frames = np.asarray(params.frames)
    id_cols = identity_columns(fm)
    for p in range(n_person):
        # several people: a slot is empty in some frames (NaN fits there)
        usable_p = usable & np.all(np.isfinite(params.values[:, p]), axis=-1)
        if track_id is not None and (usable_p & (track_id[:, p] >= 0)).any():
            ids, n = np.unique(track_id[usable_p & (track_id[:, p] >= 0), p], return_counts=True)
            out["track_id"][p] = ids[np.argmax(n)]
            usable_p &= track_id[:, p] == out["track_id"][p]
            if ids.size > 1:
                log.info(
                    "identity: slot %d held tracks %s; its identity is track %d's", p, ids.tolist(), out["track_id"][p]
                )
        if not usable_p.any():
            log.warning("identity: person %d has no fit in any frame; identity left free (fitted per frame)", p)
            continue
        key = choose_key_frames(keypoints3d.values[:, p], usable_p, config.key_frames)
        x0 = params.values[key, p].astype(np.float64)
        out["key_frames"][p, : key.size] = frames[key]
        if config.mode == "per_frame":
            out["params"][p] = x0[0]
            out["params"][p, id_cols] = np.median(params.values[usable_p, p][:, id_cols], axis=0)
            continue
        clouds = None
        if config.use_cloud:
            clouds = []
            for k in key:
                n = int(count.values[k]) if count.done[k] else 0
                ok = n >= config.min_matches
                clouds.append(
                    (points.values[k][:n].astype(np.float64), normals.values[k][:n].astype(np.float64)) if ok else None
                )
        sils = None
        if masks is not None:
            sils = [
                silhouette_targets(fm, masks.values[k], cameras, config.silhouette)
                if masks.done[k] and (clouds is None or clouds[i] is None or config.silhouette.with_cloud)
                else None
                for i, k in enumerate(key)
            ]
        res = fit_sequence_identity(
            fm, keypoints3d.values[key, p], x0, FitPhase.icp(config), clouds, config.rounds, sils
        )
        out["params"][p] = res.params
        out["fixed"][p] = 1
        out["cost"][p] = res.cost
        log.info("identity: person %d from key frames %s (%d iterations)", p, frames[key].tolist(), res.iterations)
    return out


def _identity_sizes(ctx: RunContext, config: IdentityConfig) -> dict[str, int]:
    fm = fit_model(config.model, 1, model_source(config))
    return {"param": fm.model.num_params, "key_frame": config.key_frames}


def summarize_identity(inst: Instance, done: np.ndarray) -> dict[str, float]:
    if not done.any():
        return {"frames": 0}
    keys = inst.read_reduction("key_frames")[0]
    return {"key_frames": ",".join(str(int(k)) for k in keys if k >= 0), "fixed": int(inst.read_reduction("fixed")[0])}
