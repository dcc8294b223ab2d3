"""The fit stages' adapters (paper §4: torso, keypoints, ICP passes)."""

from __future__ import annotations

import functools
import logging

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.engine.graph import RunContext
from totalcapture.pipeline.engine.store import Instance
from totalcapture.schemas.config import (
    FitIcpConfig,
    FitKeypointsConfig,
    FitTorsoConfig,
    ModelPartFile,
    ModelPartsConfig,
)
from totalcapture.schemas.keypoints import GROUP_HAND, TOTAL_137

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ fitting
def model_source(config) -> ModelPartsConfig | ModelPartFile | None:
    """The files a fit section's model comes from: its `parts` ("custom"), its `model_file` ("adam"), or None."""
    return config.parts if config.parts is not None else config.model_file


@functools.lru_cache(maxsize=8)
def fit_model(
    name: str,
    max_icp_vertices: int,
    parts: ModelPartsConfig | ModelPartFile | None = None,
    detector: bool = False,
):
    """The model to fit (a bundled name, "custom" with its `parts`, or "adam" with its `model_file` or None for the
    bundled Adam: `model_source`), prepared once per process (`tasks.capture.fitting.FitModel`). ICP uses the body vertices
    (hands and face masked out) of every model. With `detector` (the sequence's detections come from the built-in
    detector) an Adam with detection targets for it matches those and reports its own keypoints
    (`tasks.models.adam.Adam.fitting_model`)."""
    from totalcapture.pipeline.io.model_files import ModelFileError
    from totalcapture.pipeline.io.models import adam_model, get_model
    from totalcapture.tasks.capture.fitting import FitModel
    from totalcapture.tasks.models.body_model import PART_BODY

    report = None
    try:
        model, fm = get_model(name, parts)
        if name == "adam" and detector:
            adam = adam_model(None if parts is None else parts.path, None if parts is None else parts.sha256)
            if adam.detector_regressor is not None:
                model, report = adam.fitting_model(True), adam.model.keypoint_regressor
    except (ModelFileError, FileNotFoundError) as exc:
        raise InputError(str(exc)) from exc
    icp_mask = fm.icp_mask if fm is not None else model.vertex_part == PART_BODY
    seam = fm.seam_map() if fm is not None else None
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, icp_mask, seam, max_icp_vertices, report)


def _fit_outputs(results) -> dict[str, np.ndarray]:
    return {
        "params": np.stack([r.params for r in results]),
        "vertices": np.stack([r.verts for r in results]).astype(np.float32),
        "keypoints": np.stack([r.keypoints for r in results]).astype(np.float32),
        "costs": np.stack([r.costs for r in results]).astype(np.float32),
        "iterations": np.asarray([r.iterations for r in results], np.int16),
        "icp_matches": np.asarray([r.icp_matches for r in results], np.int32),
    }


class _NoFit:
    """The result of a person slot with nothing to fit (several people: an empty slot, or a failed fit): NaN
    arrays, 0 iterations, 0 ICP matches."""

    def __init__(self, fm):
        from totalcapture.tasks.capture.fitting import TERMS

        self.params = np.full(fm.model.num_params, np.nan)
        self.verts = np.full((fm.model.num_verts_out, 3), np.nan)
        self.keypoints = np.full((len(TOTAL_137), 3), np.nan)
        self.costs = np.full(len(TERMS), np.nan)
        self.iterations = 0
        self.icp_matches = 0


def fit_persons(fm, keypoints3d: np.ndarray, starts, fit_one) -> list:
    """`fit_one(person, keypoints (keypoint, xyzc), start)` for every person, as a list of results.

    A single person is fitted as is (a `FitError` fails the frame, as ever). With several, a slot without
    triangulated keypoints or without a start (NaN params: the previous phase had nothing) gets NaN results, and a
    person whose fit fails gets NaN results and a warning, so that one person does not fail the others.
    `starts`: (person, param) or None."""
    from totalcapture.tasks.capture.fitting import FitError

    n_person = keypoints3d.shape[0]
    if n_person == 1:
        return [fit_one(0, keypoints3d[0], None if starts is None else starts[0])]
    out = []
    for p in range(n_person):
        x0 = None if starts is None else starts[p]
        if not np.isfinite(keypoints3d[p, :, :3]).any() or (x0 is not None and not np.all(np.isfinite(x0))):
            out.append(_NoFit(fm))
            continue
        try:
            out.append(fit_one(p, keypoints3d[p], x0))
        except FitError as exc:
            log.warning("person %d: %s; no fit for this person in this frame", p, exc)
            out.append(_NoFit(fm))
    return out


def _check_targets(keypoints3d: np.ndarray) -> None:
    if not np.isfinite(keypoints3d[..., :3]).any():
        raise FrameError("no triangulated keypoint in this frame")


def fit_torso_frame(
    keypoints3d: np.ndarray, config: FitTorsoConfig, detected: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Phase 1: global rotation and translation to the shoulders and hips (closed-form start, then LM).

    keypoints3d: (person, keypoint, xyzc) metres. Outputs per person: params (param,) float64, vertices
    (vertex, xyz), keypoints (keypoint, xyz) in TOTAL_137 order, costs (term,), iterations, icp_matches.
    `detected`: the `detect` stage's people counts where it ran on the sequence (None otherwise): the detections
    are the built-in detector's (`fit_model`'s `detector`; the same in every fit stage).
    """
    from totalcapture.tasks.capture.fitting import FitError, FitPhase, fit_frame

    fm = fit_model(config.model, 1, model_source(config), detected is not None)
    _check_targets(keypoints3d)
    phase = FitPhase.torso(config)
    try:
        res = fit_persons(fm, keypoints3d, None, lambda p, kp, x0: fit_frame(fm, kp, TOTAL_137.names, None, phase))
    except FitError as exc:
        raise FrameError(str(exc)) from exc
    return _fit_outputs(res)


def fit_keypoints_frame(
    keypoints3d: np.ndarray,
    params: np.ndarray,
    config: FitKeypointsConfig,
    face_views: np.ndarray | None = None,
    cameras=None,
    detected: np.ndarray | None = None,
):
    """Phase 2: all keypoints, all parameters, weak priors, from the torso fit (`params` (person, param)); the face
    and hand keypoints without a 3D point matched in 2D where `face_views` (person, view, keypoint, xyc) has
    detections (`views_2d`); `detected` as `fit_torso_frame`'s."""
    from totalcapture.tasks.capture.fitting import FitPhase, fit_frame

    fm = fit_model(config.model, 1, model_source(config), detected is not None)
    phase = FitPhase.keypoints(config)

    def fit_one(p, kp, x0):
        return fit_frame(fm, kp, TOTAL_137.names, x0, phase, views2d=views_2d(fm, face_views, cameras, p, config))

    return _fit_outputs(fit_persons(fm, keypoints3d, params, fit_one))


def views_2d(fm, face_views: np.ndarray | None, cameras, person: int, config):
    """Person `person`'s detections of `face_views` (person, view, keypoint, xyc) for the fits' reprojection term
    (`tasks.capture.reprojection.KeypointViews`; sigma and Cauchy scale from `config.weights`: the hands' for hand
    keypoints, the face's for the others), or None (no such detections, or no `face_views` input: a store written
    before triangulate had it)."""
    if face_views is None or cameras is None or not np.isfinite(face_views[person, ..., 0]).any():
        return None
    from totalcapture.tasks.capture.reprojection import KeypointViews

    w = config.weights
    hand = TOTAL_137.group == GROUP_HAND
    return KeypointViews.from_detections(
        face_views[person],
        cameras,
        fm.keypoint_target_index,
        np.where(hand, w.sigma_hand_px, w.sigma_face_px),
        np.where(hand, w.robust_hand_px, w.robust_face_px),
    )


def fit_icp_frame(
    keypoints3d: np.ndarray,
    params: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    count: np.ndarray,
    config: FitIcpConfig,
    identity: np.ndarray | None = None,
    identity_fixed: np.ndarray | None = None,
    frame: int | None = None,
    identity_track: np.ndarray | None = None,
    track_id: np.ndarray | None = None,
    track_frames: np.ndarray | None = None,
    masks: np.ndarray | None = None,
    cameras=None,
    face_views: np.ndarray | None = None,
    detected: np.ndarray | None = None,
):
    """Phase 3: keypoints + point-to-plane ICP (new correspondences per solve) + seams + priors, and the silhouette
    term where the `silhouettes` stage ran (`masks` (view, mask_y, mask_x) uint8, `cameras` the fitting views): in
    a frame without a usable cloud, or in every frame with `config.silhouette.with_cloud` (`silhouette_targets`).

    points, normals: (point, xyz) metres padded with NaN; count () valid points. Without a usable cloud (count below
    `min_matches`) the frame is fitted without the ICP term (icp_matches = 0 records it). identity (person, param)
    with identity_fixed (person,): the sequence identity, set and held fixed where `identity_fixed` says so (with
    several people, only in the frames where the slot holds the track the identity is of: `identity_track`,
    `track_id`, `track_frames`, `frame`; see `identity_here`). face_views, detected: as `fit_keypoints_frame`'s.
    """
    from totalcapture.tasks.capture.fitting import FitPhase, fit_frame

    fm = fit_model(config.model, config.max_vertices, model_source(config), detected is not None)
    identity_fixed = identity_here(identity_fixed, identity_track, track_id, track_frames, frame)
    phase = FitPhase.icp(config)
    n = int(count)
    cloud = (points[:n].astype(np.float64), normals[:n].astype(np.float64)) if n >= config.min_matches else None
    if cloud is None and n > 0:
        log.warning(
            "fit_icp: only %d cloud points (< min_matches %d): fitting without the ICP term", n, config.min_matches
        )
    shares = person_clouds(fm, params, cloud, config.min_matches) if cloud is not None else None
    silhouettes = None
    if masks is not None and (cloud is None or config.silhouette.with_cloud):
        silhouettes = silhouette_targets(fm, masks, cameras, config.silhouette)

    def fit_one(p, kp, x0):
        held, phase_p = hold_identity(fm, x0, identity, identity_fixed, p, phase)
        if phase_p is not phase and not np.array_equal(held, x0):
            # the pose was fitted with another identity: settle it on the keypoints first, so that the ICP
            # correspondences (found once per solve) are taken from a consistent start
            settle = FitPhase(config.weights, phase.settings, fixed_blocks=phase_p.fixed_blocks, irls_rounds=1)
            held = fit_frame(fm, kp, TOTAL_137.names, held, settle).params
        return fit_frame(
            fm,
            kp,
            TOTAL_137.names,
            held,
            phase_p,
            cloud=cloud if shares is None else shares[p],
            silhouettes=silhouettes,
            views2d=views_2d(fm, face_views, cameras, p, config),
        )

    return _fit_outputs(fit_persons(fm, keypoints3d, params, fit_one))


def silhouette_targets(fm, masks: np.ndarray, cameras, config):
    """The `tasks.capture.silhouette.SilhouetteTargets` of one frame's masks (view, mask_y, mask_x) in the fitting
    views `cameras`, with the term's settings (`SilhouetteTermConfig`, pixels at its reference width, scaled by the
    cameras' mean image width), or None where no view has a silhouette."""
    from totalcapture.tasks.capture.silhouette import SilhouetteTargets

    px = float(np.mean(cameras.image_width)) / config.reference_width_px
    return SilhouetteTargets.from_masks(
        masks,
        cameras,
        fm.model.faces,
        sigma_px=config.sigma_px * px,
        max_inside_px=config.max_inside_px * px,
        robust_px=config.robust_px * px,
        max_pairs_per_view=config.max_pairs_per_view,
        rounds=config.rounds,
        max_iterations=config.max_iterations,
        ftol=config.ftol,
    )


def person_clouds(fm, params: np.ndarray, cloud: tuple[np.ndarray, np.ndarray], min_matches: int) -> list | None:
    """Several people: each person's share of the cloud, the points nearest to their current surface (the ICP
    vertices posed by `params` (person, param), the previous phase's fit), None for a share below `min_matches`
    (that person is fitted without the ICP term, logged). One person: None (the whole cloud is theirs)."""
    from totalcapture.tasks.capture.cloud_share import person_shares
    from totalcapture.tasks.models.lbs import forward

    if params.shape[0] == 1:
        return None
    surfaces = [forward(fm.model, x).verts[fm.icp_vertices] if np.all(np.isfinite(x)) else None for x in params]
    out = []
    for p, (pts, nrm) in enumerate(person_shares(cloud[0], cloud[1], surfaces)):
        if surfaces[p] is not None and len(pts) < min_matches:
            log.warning(
                "fit_icp: person %d has %d cloud points (< min_matches %d): fitted without the ICP term",
                p,
                len(pts),
                min_matches,
            )
        out.append((pts, nrm) if len(pts) >= min_matches else None)
    return out


def identity_here(
    identity_fixed: np.ndarray | None,
    identity_track: np.ndarray | None,
    track_id: np.ndarray | None,
    track_frames: np.ndarray | None,
    frame: int | None,
) -> np.ndarray | None:
    """`identity_fixed` (person,) for this frame: with several people, a slot holds its sequence identity only
    while it holds the track that identity is of (a slot reused by a new person fits that person's shape)."""
    if identity_fixed is None or track_id is None or identity_track is None:
        return identity_fixed
    row = np.flatnonzero(np.asarray(track_frames) == frame)
    now = track_id[row[0]] if row.size else np.full(len(identity_fixed), -1)
    return np.where(now == identity_track, identity_fixed, 0).astype(identity_fixed.dtype)


def hold_identity(fm, x0: np.ndarray, identity: np.ndarray | None, fixed: np.ndarray | None, person: int, phase):
    """The start and phase of a per-frame fit under the sequence identity: identity columns set and held fixed
    (unchanged when the identity stage runs in `per_frame` mode or has no result)."""
    from totalcapture.tasks.capture.fitting import IDENTITY_BLOCKS
    from totalcapture.tasks.capture.identity import identity_columns

    if identity is None or fixed is None or not fixed[person]:
        return x0, phase  # the same phase object: callers test `is` to know nothing was held
    cols = identity_columns(fm)
    x = np.array(x0, dtype=np.float64)
    x[cols] = identity[person, cols]
    return x, phase.with_fixed(IDENTITY_BLOCKS)


def _fit_sizes(ctx: RunContext, config) -> dict[str, int]:
    fm = fit_model(config.model, 1, model_source(config))
    from totalcapture.tasks.capture.fitting import TERMS

    return {
        "param": fm.model.num_params,
        "vertex": fm.model.num_verts_out,
        "keypoint": len(TOTAL_137),
        "term": len(TERMS),
    }


def summarize_fit(inst: Instance, done: np.ndarray) -> dict[str, float]:
    """Mean final cost per term and iterations over finished frames; keypoint residual to the targets is in
    `totalcapture evaluate`."""
    if not done.any():
        return {"frames": 0}
    from totalcapture.tasks.capture.fitting import TERMS

    costs = inst.read_all("costs")[done][:, 0]
    out = {"frames": int(done.sum())}
    out.update({f"cost_{t}": float(costs[:, i].mean()) for i, t in enumerate(TERMS)})
    out["iterations"] = float(inst.read_all("iterations")[done].mean())
    matches = inst.read_all("icp_matches")[done]
    if matches.any():
        out["icp_matches"] = float(matches.mean())
    return out


def derive_vertices(stored: dict[str, np.ndarray], context, frame: int, config) -> dict[str, np.ndarray]:
    """A fit stage's `vertices` (person, vertex, xyz) float32 metres from its stored `params` (person, param): the
    model's forward, bit-identical to what the fit returned (NaN for an empty slot); a few ms per person."""
    from totalcapture.tasks.models.lbs import forward

    model = fit_model(config.model, 1, model_source(config)).model
    params = np.asarray(stored["params"], dtype=np.float64)
    verts = np.full((params.shape[0], model.num_verts_out, 3), np.nan, np.float32)
    for p in np.flatnonzero(np.isfinite(params).all(axis=1)):
        verts[p] = forward(model, params[p]).verts
    return {"vertices": verts}


@functools.cache
def _models_fingerprint() -> str:
    """Short hash of the bundled model files: rebuilt assets give fit stages new cache keys."""
    import hashlib

    from totalcapture.pipeline.io.models import ASSETS

    digest = hashlib.sha256()
    for path in sorted(ASSETS.glob("anny_*.npz")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def models_key(config) -> str:
    """Extra cache-key text of the fit stages (computed when planning, never at import): the model files' hash (and
    the bundled Adam's with `model: adam` and no `model_file`; a user's file is keyed by its sha256 in the config)."""
    key = f"models.{_models_fingerprint()}"
    if config.model == "adam" and config.model_file is None:
        from totalcapture.pipeline.io.models import bundled_adam_path, file_sha256

        path = bundled_adam_path()
        key += f".adam.{file_sha256(path)[:12] if path.is_file() else 'missing'}"
    return key
