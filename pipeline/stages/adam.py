"""Building Adam over a dataset (paper §5): the stages after the Frankenstein fits of every sequence.

`adam_targets` (§5.1) reads, for every training sequence, the fitted meshes and model keypoints of `fit_icp_2` (the
last Frankenstein fit that uses the point cloud: its surface is the closest to the subject the build has) and the
triangulated detections (`triangulate.keypoints3d`), each with its done mask, and learns the sparse detection
regressor (`tasks.adam.regressor`). Frames whose fit failed (not finished, or off its own detections by more than
`max_fit_error_m`) are not used; a sequence without a usable frame is excluded and named in the log and in
`sequence_used`.

`adam_delta` (§5.2, per frame) moves every vertex of the `fit_icp_2` surface along its normal onto the frame's point
cloud (eq. 11, `tasks.adam.clothing`), holding the face and hands (coarse in the clouds) on the model.

`adam_shape` (§5.3, over the dataset) unposes every Δ-fitted surface by inverse LBS at its fit's parameters
(`tasks.adam.unpose`) and takes a PCA of all of them (`tasks.adam.shape_space`): mean and K components.

The stages run only with `adam: {build: true}`.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import scipy.sparse as sp
from totalcapture.pipeline.engine.graph import DatasetContext, FrameSeries
from totalcapture.pipeline.engine.store import Instance
from totalcapture.schemas.adam import AdamConfig
from totalcapture.schemas.keypoints import FACE_CONTOUR, GROUP_BODY, GROUP_HAND, TOTAL_137

log = logging.getLogger(__name__)

_BODY = TOTAL_137.group == GROUP_BODY
_HANDS = TOTAL_137.group == GROUP_HAND


@functools.lru_cache(maxsize=4)
def adam_base_model(name: str):
    """(BodyModel, keep mask (vertex,) bool: face and hand vertices) of the fit model an Adam build starts from."""
    from totalcapture.pipeline.io.models import get_model
    from totalcapture.tasks.models.body_model import PART_BODY

    model, _ = get_model(name)
    keep = np.asarray(model.vertex_part) != PART_BODY
    return model, keep


def _check_vertex_count(verts: np.ndarray, model, config: AdamConfig, source: str) -> None:
    if verts.shape[-2] != model.num_verts_out:
        raise ValueError(
            f"{source} has {verts.shape[-2]} vertices per mesh, but adam.model = {config.model!r} has "
            f"{model.num_verts_out}: set adam.model to the model the fit stages fit"
        )


def adam_active(config: AdamConfig) -> bool:
    """The Adam build stages run only with `adam.build`."""
    return config.build


def _sequence_samples(
    name: str, vertices: FrameSeries, fit_keypoints: FrameSeries, keypoints3d: FrameSeries, max_fit_error_m: float
):
    """Usable (frame, person) samples of one sequence: verts (n, V, 3), fit keypoints (n, 137, 3), detections
    (n, 137, 4); the number of frames used and of frames with a failed fit (not finished, non-finite, or off its
    detections)."""
    from totalcapture.tasks.adam.targets import fit_keypoint_error

    frames_done = np.asarray(keypoints3d.done, bool)
    fit_done = np.asarray(vertices.done, bool) & np.asarray(fit_keypoints.done, bool) & frames_done
    v = np.asarray(vertices.values)[fit_done]  # (f, person, V, 3)
    fk = np.asarray(fit_keypoints.values)[fit_done]
    kp = np.asarray(keypoints3d.values)[fit_done]
    n_f, n_p = v.shape[:2]
    v, fk, kp = (
        v.reshape(n_f * n_p, *v.shape[2:]),
        fk.reshape(n_f * n_p, *fk.shape[2:]),
        kp.reshape(n_f * n_p, *kp.shape[2:]),
    )
    has_person = np.isfinite(kp[..., :3]).all(axis=-1).any(axis=-1)  # slots of several people may be empty
    finite = np.isfinite(v).all(axis=(1, 2))
    err = fit_keypoint_error(fk, kp[..., :3], _BODY)
    ok = has_person & finite & (err <= max_fit_error_m)
    frame_ok = ok.reshape(n_f, n_p).any(axis=1)
    failed = int(frames_done.sum() - frame_ok.sum())
    bad = has_person & ~ok
    if bad.any():
        worst = np.nanmax(np.where(bad & finite, err, np.nan)) if (bad & finite).any() else float("nan")
        log.warning(
            "adam_targets: %s: %d fitted frame(s) not used (failed fit; worst median body keypoint error "
            "%.3f m > %.3f m, or non-finite)",
            name,
            int(bad.sum()),
            worst,
            max_fit_error_m,
        )
    return v[ok], fk[ok], kp[ok], int(frame_ok.sum()), failed


def _samples_and_distance(verts_al: np.ndarray, kp_al: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per keypoint: valid samples (keypoint,) int, and the distance (metres) from its mean detected position to
    the nearest vertex of the mean mesh (keypoint,), NaN where it has no sample; all samples aligned."""
    from totalcapture.tasks.adam.targets import nearest_vertex_distance

    counts = valid.sum(axis=0)
    with np.errstate(invalid="ignore"):
        mean_kp = np.where(
            counts[:, None] > 0, (kp_al * valid[..., None]).sum(0) / np.maximum(counts, 1)[:, None], np.nan
        )
    return counts, nearest_vertex_distance(verts_al.mean(axis=0), mean_kp)


def _learn_rows(cfg, verts, keypoints, valid, rows, keypoint_names=None) -> sp.csr_array:
    """`learn_keypoint_regressor` for the TOTAL_137 keypoints `rows` (the columns of `keypoints` / `valid`), the
    hands' with `cfg.hand_radius` where set (a hand keypoint with no vertex that close, the wrist's, gets
    `cfg.radius`), the others with `cfg.radius`; (len(rows), vertex) in `rows`' order."""
    from totalcapture.tasks.adam.regressor import learn_keypoint_regressor

    rows = np.asarray(rows)
    names = list(keypoint_names if keypoint_names is not None else [TOTAL_137.names[k] for k in rows])

    def learn(cols: np.ndarray, radius: float) -> sp.csr_array:
        return learn_keypoint_regressor(
            verts,
            keypoints[:, cols],
            valid[:, cols],
            radius=radius,
            max_support=cfg.max_support,
            max_candidates=cfg.max_candidates,
            min_samples=cfg.min_samples,
            keypoint_names=[names[c] for c in cols],
            candidates=cfg.candidates,
        )

    hand = _HANDS[rows] if cfg.hand_radius is not None else np.zeros(len(rows), bool)
    if not hand.any():
        return learn(np.arange(len(rows)), cfg.radius)
    out = sp.lil_array((len(rows), verts.shape[1]))
    if (~hand).any():
        out[np.flatnonzero(~hand)] = learn(np.flatnonzero(~hand), cfg.radius)
    for c in np.flatnonzero(hand):
        try:
            out[[c]] = learn(np.array([c]), cfg.hand_radius)
        except ValueError:  # no vertex within hand_radius
            out[[c]] = learn(np.array([c]), cfg.radius)
    return sp.csr_array(out)


def _cross_validated_rms(
    learner, cfg, verts, verts_al, kp, kp_al, fit_kp, valid, sequence, learn
) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint,) RMS distance (metres) to the detections of held-out subjects: of the targets learned without
    them, and of the fit's own keypoints on the same samples; NaN where a keypoint has no such sample (or
    `cfg.cv_folds` is 0, or fewer than two sequences have samples). Subjects are split into `cfg.cv_folds` groups
    by their order in the dataset; a keypoint short of samples (or farther than `cfg.radius` from the mesh) in a
    fold's training part is not predicted there."""
    from totalcapture.tasks.adam.regressor import apply_regressor

    k_all = len(learn)
    sq_learned, sq_model, n = np.zeros(k_all), np.zeros(k_all), np.zeros(k_all)
    seqs = np.unique(sequence)
    folds = min(cfg.cv_folds, len(seqs))
    if folds < 2:
        return np.full(k_all, np.nan), np.full(k_all, np.nan)
    fold_of = {s: i % folds for i, s in enumerate(seqs)}
    fold = np.array([fold_of[s] for s in sequence])
    for f in range(folds):
        train, test = fold != f, fold == f
        counts, dist = _samples_and_distance(verts_al[train], kp_al[train], valid[train])
        rows = np.flatnonzero(learn & (counts >= cfg.min_samples) & (dist <= cfg.radius))
        if rows.size == 0:
            continue
        try:
            reg = learner(verts_al[train], kp_al[train][:, rows], valid[train][:, rows], rows)
        except ValueError as exc:  # a keypoint at the edge of `radius` in this fold: the fold checks nothing
            log.warning("adam_targets: cross-validation fold %d of %d skipped: %s", f + 1, folds, exc)
            continue
        pred = apply_regressor(reg, verts[test])  # rows sum to one: world frame as captured
        m = valid[test][:, rows] & np.isfinite(fit_kp[test][:, rows]).all(axis=-1)
        sq_learned[rows] += np.where(m, np.sum((pred - kp[test][:, rows]) ** 2, axis=-1), 0.0).sum(axis=0)
        d_model = np.sum((fit_kp[test][:, rows] - kp[test][:, rows]) ** 2, axis=-1)
        sq_model[rows] += np.where(m, d_model, 0.0).sum(axis=0)
        n[rows] += m.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(sq_learned / n), np.nan), np.where(n > 0, np.sqrt(sq_model / n), np.nan)


def targets_reduce(
    vertices: dict[str, FrameSeries],
    fit_keypoints: dict[str, FrameSeries],
    keypoints3d: dict[str, FrameSeries],
    config: AdamConfig,
) -> dict[str, np.ndarray]:
    """Learn the detection targets from every sequence of the dataset (each input: sequence name -> FrameSeries).

    vertices (frame, person, V, 3) and fit_keypoints (frame, person, 137, 3) of the fit, metres, world;
    keypoints3d (frame, person, 137, xyzc) triangulated. Returns vertex_index (keypoint, support) int32 (-1 =
    unused), weight (keypoint, support) float64 (rows >= 0, summing to 1 where learned), learned (keypoint,) int8,
    samples (keypoint,) int32, rms_learned / rms_model (keypoint,) float32 metres (the learned regressor's and the
    fit's own keypoints' RMS distance to the detections over the samples used, NaN where not learned),
    cv_rms_learned / cv_rms_model (keypoint,) float32 metres (the same on held-out subjects, `cv_folds`; a target
    is learned only where the first is the lower), and per
    sequence (dataset order) sequence_used int8, sequence_frames int32 (frames used), sequence_failed int32.
    """
    from totalcapture.tasks.adam.regressor import apply_regressor
    from totalcapture.tasks.adam.targets import apply_rigid, padded_rows, rigid_to_reference

    cfg = config.targets
    names = list(vertices)
    parts, used, n_frames, n_failed = [], [], [], []
    for i, name in enumerate(names):
        v, fk, kp, frames_used, failed = _sequence_samples(
            name, vertices[name], fit_keypoints[name], keypoints3d[name], cfg.max_fit_error_m
        )
        parts.append((v, fk, kp, np.full(len(v), i)))
        used.append(len(v) > 0)
        n_frames.append(frames_used)
        n_failed.append(failed)
    excluded = [n for n, u in zip(names, used) if not u]
    if excluded:
        log.warning(
            "adam_targets: %d of %d sequence(s) excluded (no usable fit): %s",
            len(excluded),
            len(names),
            ", ".join(excluded),
        )
    if not any(used):
        raise ValueError(f"adam_targets: no sequence has a usable fit (of {len(names)}: {', '.join(names)})")
    verts = np.concatenate([p[0] for p in parts if len(p[0])]).astype(np.float64)  # (S, V, 3)
    fit_kp = np.concatenate([p[1] for p in parts if len(p[0])]).astype(np.float64)
    det = np.concatenate([p[2] for p in parts if len(p[0])]).astype(np.float64)  # (S, 137, 4)
    sequence = np.concatenate([p[3] for p in parts if len(p[0])])  # (S,) index into names
    valid = np.isfinite(det[..., :3]).all(axis=-1) & (det[..., 3] > cfg.min_confidence)
    kp = np.where(valid[..., None], det[..., :3], 0.0)
    rot, t = rigid_to_reference(verts, verts[0])
    verts_al = apply_rigid(verts, rot, t)
    kp_al = apply_rigid(kp, rot, t)
    counts, dist = _samples_and_distance(verts_al, kp_al, valid)
    far = dist > cfg.radius
    learn = (counts >= cfg.min_samples) & ~far
    names_k = list(TOTAL_137.names)
    if not learn.any():
        raise ValueError(
            f"adam_targets: no keypoint has min_samples = {cfg.min_samples} valid detections near the mesh over "
            f"{len(verts)} frame(s) of {sum(used)} sequence(s) (most: {int(counts.max())})"
        )
    if (~learn).any():
        few = [names_k[k] for k in np.flatnonzero(~learn & ~far)]
        log.warning(
            "adam_targets: %d keypoint(s) not learned: %d with fewer than %d samples%s, %d farther than "
            "%.3f m from the mesh",
            int((~learn).sum()),
            len(few),
            cfg.min_samples,
            f" ({', '.join(few[:8])}{', ...' if len(few) > 8 else ''})" if few else "",
            int(far.sum()),
            cfg.radius,
        )
    if not cfg.learn_contour:  # after the warning above, which names keypoints without enough samples
        learn &= ~FACE_CONTOUR
        log.info(
            "adam_targets: the jaw line (%d keypoints) keeps the model's own landmarks (adam.targets.learn_contour)",
            int(FACE_CONTOUR.sum()),
        )
    learner = functools.partial(_learn_rows, cfg)
    cv_learned, cv_model = _cross_validated_rms(
        learner, cfg, verts, verts_al, kp, kp_al, fit_kp, valid, sequence, learn
    )
    if cfg.cv_folds and np.isnan(cv_learned).all():
        log.warning(
            "adam_targets: the cross-validated check needs samples of at least two subjects (%d here); "
            "every learned target is kept",
            len(np.unique(sequence)),
        )
    elif cfg.cv_folds:
        better = learn & (cv_learned < cv_model)
        log.info(
            "adam_targets: %d of %d learned targets predict held-out subjects better than the model's own "
            "keypoints (%d-fold by subject); the model keeps the rest",
            int(better.sum()),
            int(learn.sum()),
            cfg.cv_folds,
        )
        if not better.any():
            log.warning("adam_targets: no learned target beats the model's own keypoints on held-out subjects")
        learn = better
    rows = np.flatnonzero(learn)
    if rows.size:
        reg = learner(verts_al, kp_al[:, rows], valid[:, rows], rows, keypoint_names=[names_k[k] for k in rows])
    else:
        reg = sp.csr_array((0, verts.shape[1]))
    index, weight = padded_rows(reg, rows, len(TOTAL_137), cfg.max_support)
    # errors on the samples as captured (world frame): the rows sum to one, so the alignment changes nothing
    pred = apply_regressor(reg, verts)  # (S, learned, 3)
    rms_learned = np.full(len(TOTAL_137), np.nan, np.float32)
    rms_model = np.full(len(TOTAL_137), np.nan, np.float32)
    d_learn = np.sum((pred - kp[:, rows]) ** 2, axis=-1)
    d_model = np.sum((fit_kp[:, rows] - kp[:, rows]) ** 2, axis=-1)
    m = valid[:, rows]
    rms_learned[rows] = np.sqrt((d_learn * m).sum(0) / m.sum(0))
    m_model = m & np.isfinite(d_model)  # a model without some keypoint has NaN there
    with np.errstate(invalid="ignore"):
        rms_model[rows] = np.sqrt(np.where(m_model, d_model, 0.0).sum(0) / m_model.sum(0))
    log.info(
        "adam_targets: %d keypoints learned from %d frame(s) of %d of %d sequence(s); RMS %.4f m (fit's own "
        "keypoints %.4f m)",
        rows.size,
        len(verts),
        sum(used),
        len(names),
        float(np.nanmean(rms_learned)),
        float(np.nanmean(rms_model)),
    )
    return {
        "vertex_index": index,
        "weight": weight,
        "learned": learn.astype(np.int8),
        "samples": counts.astype(np.int32),
        "rms_learned": rms_learned,
        "rms_model": rms_model,
        "cv_rms_learned": cv_learned.astype(np.float32),
        "cv_rms_model": cv_model.astype(np.float32),
        "sequence_used": np.asarray(used, np.int8),
        "sequence_frames": np.asarray(n_frames, np.int32),
        "sequence_failed": np.asarray(n_failed, np.int32),
    }


def _targets_sizes(ctx: DatasetContext, config: AdamConfig) -> dict[str, int]:
    return {"keypoint": len(TOTAL_137), "support": config.targets.max_support, "sequence": len(ctx.manifests)}


def summarize_targets(inst: Instance, done: np.ndarray) -> dict:
    """Subjects and frames used, subjects excluded (named by their folders), keypoints learned, RMS errors."""
    if not done.any():
        return {"learned": 0}
    used = inst.read_reduction("sequence_used").astype(bool)
    roots = inst.attrs.get("sequence") or []
    labels = [str(r).rstrip("/").rsplit("/", 1)[-1] for r in roots] if len(roots) == len(used) else []
    learned = inst.read_reduction("learned").astype(bool)
    out = {
        "subjects_used": int(used.sum()),
        "subjects_excluded": int((~used).sum()),
        "frames_used": int(inst.read_reduction("sequence_frames").sum()),
        "frames_failed": int(inst.read_reduction("sequence_failed").sum()),
        "keypoints_learned": int(learned.sum()),
        "rms_learned_m": float(np.nanmean(inst.read_reduction("rms_learned"))),
        "rms_model_m": float(np.nanmean(inst.read_reduction("rms_model"))),
        "support_max": int((inst.read_reduction("vertex_index") >= 0).sum(axis=1).max()),
    }
    cv_learned, cv_model = inst.read_reduction("cv_rms_learned"), inst.read_reduction("cv_rms_model")
    checked = np.isfinite(cv_learned) & np.isfinite(cv_model)
    if checked.any():  # over every checked keypoint: what choosing the better of the two gives on held-out subjects
        out["keypoints_checked"] = int(checked.sum())
        out["cv_rms_model_m"] = float(np.mean(cv_model[checked]))
        out["cv_rms_chosen_m"] = float(np.mean(np.where(learned, cv_learned, cv_model)[checked]))
    if labels and (~used).any():
        out["excluded"] = ",".join(label for label, u in zip(labels, used) if not u)
    return out


# ------------------------------------------------------------------------------------------------ adam_delta
def delta_frame(
    vertices: np.ndarray, points: np.ndarray, normals: np.ndarray, count: np.ndarray, config: AdamConfig
) -> dict[str, np.ndarray]:
    """Clothes and hair of one frame: normal offsets of the fitted surface onto the cloud (eq. 11).

    vertices (person, V, 3) of the fit, metres, world; points / normals (point, 3) the cloud padded with NaN beyond
    count (). Returns offsets (person, V) float32 metres along the vertex normals, matched (person, V) int8
    (1 = a gated cloud correspondence), vertices (person, V, 3) float32 the displaced surface; NaN / 0 for an
    empty person slot. A frame without a cloud keeps the fit (offsets 0).
    """
    from totalcapture.tasks.adam.clothing import fit_normal_offsets

    cfg = config.delta
    model, keep = adam_base_model(config.model)
    _check_vertex_count(vertices, model, config, "fit_icp_2.vertices")
    n = int(count)
    cloud, cloud_n = np.asarray(points[:n], np.float64), np.asarray(normals[:n], np.float64)
    n_p, n_v = vertices.shape[:2]
    offsets = np.full((n_p, n_v), np.nan, np.float32)
    matched = np.zeros((n_p, n_v), np.int8)
    displaced = np.full((n_p, n_v, 3), np.nan, np.float32)
    for p in range(n_p):
        verts = np.asarray(vertices[p], np.float64)
        if not np.isfinite(verts).all():  # an empty slot (several people) or a failed person
            continue
        fit = fit_normal_offsets(
            verts,
            model.faces,
            cloud,
            cloud_n,
            keep_mask=keep,
            max_distance=cfg.max_distance,
            max_normal_angle_deg=cfg.max_normal_angle_deg,
            smoothing_length=cfg.smoothing_length,
            keep_weight=cfg.keep_weight,
            smooth_scalar=cfg.smooth_scalar,
        )
        offsets[p], matched[p], displaced[p] = fit.offsets, fit.matched, fit.verts_displaced
    return {"offsets": offsets, "matched": matched, "vertices": displaced}


def _delta_sizes(ctx, config: AdamConfig) -> dict[str, int]:
    return {"vertex": adam_base_model(config.model)[0].num_verts_out}


def summarize_delta(inst: Instance, done: np.ndarray) -> dict:
    if not done.any():
        return {"frames": 0}
    off = inst.read_all("offsets")[done]
    matched = inst.read_all("matched")[done].astype(bool)
    return {
        "frames": int(done.sum()),
        "matched_fraction": float(matched.mean()),
        "offset_mean_m": float(np.nanmean(off[matched])) if matched.any() else 0.0,
        "offset_abs_p95_m": float(np.nanpercentile(np.abs(off), 95)),
    }


# ------------------------------------------------------------------------------------------------ adam_shape
def shape_reduce(
    vertices: dict[str, FrameSeries], params: dict[str, FrameSeries], config: AdamConfig
) -> dict[str, np.ndarray]:
    """Unpose every Δ-fitted surface of the dataset and fit the shape space (PCA, K = `shape.components`).

    vertices: sequence -> (frame, person, V, 3) adam_delta's displaced surfaces, metres, world; params: sequence ->
    (frame, person, P) the fit's parameters they were posed with. Returns mean (V, 3) float64 metres, components
    (K, V, 3) float32 orthonormal, stddev (K,) float64 metres, explained_variance_ratio (K,) float64,
    sequence_meshes (sequence,) int32 meshes used, reconstruction_rms (sequence,) float32 metres (RMS vertex
    distance of its meshes to their K-component reconstruction; NaN where none).
    """
    from totalcapture.tasks.adam.shape_space import fit_shape_space
    from totalcapture.tasks.adam.unpose import unpose_surface, vertex_transforms
    from totalcapture.tasks.models.lbs import forward

    model, _ = adam_base_model(config.model)
    k = config.shape.components
    rest, owner, names = [], [], list(vertices)
    for si, name in enumerate(names):
        v_s, p_s = vertices[name], params[name]
        done = np.asarray(v_s.done, bool) & np.asarray(p_s.done, bool)
        verts = np.asarray(v_s.values)[done]
        prm = np.asarray(p_s.values)[done]
        _check_vertex_count(verts, model, config, f"adam_delta.vertices of {name}")
        for f in range(verts.shape[0]):
            for p in range(verts.shape[1]):
                if not (np.isfinite(verts[f, p]).all() and np.isfinite(prm[f, p]).all()):
                    continue
                tr = vertex_transforms(model, forward(model, np.asarray(prm[f, p], np.float64)))
                rest.append(unpose_surface(tr, verts[f, p]))
                owner.append(si)
    owner = np.asarray(owner, np.int64)
    counts = np.bincount(owner, minlength=len(names)) if owner.size else np.zeros(len(names), np.int64)
    if len(rest) < k + 1:
        raise ValueError(
            f"adam_shape: {len(rest)} unposed mesh(es) from {int((counts > 0).sum())} of {len(names)} sequence(s), "
            f"but components = {k} needs at least {k + 1}: lower adam.shape.components or capture more poses/subjects"
        )
    meshes = np.stack(rest)
    space = fit_shape_space(meshes, k)
    recon = space.reconstruct(space.project(meshes))
    d2 = ((recon - meshes) ** 2).sum(axis=-1).mean(axis=-1)  # (mesh,)
    rms = np.full(len(names), np.nan, np.float32)
    for si in np.flatnonzero(counts):
        rms[si] = np.sqrt(d2[owner == si].mean())
    if (counts == 0).any():
        log.warning(
            "adam_shape: sequence(s) without a usable mesh: %s", ", ".join(n for n, c in zip(names, counts) if c == 0)
        )
    log.info(
        "adam_shape: %d components from %d meshes of %d sequence(s); explained variance %.3f",
        k,
        len(rest),
        int((counts > 0).sum()),
        float(space.explained_variance_ratio.sum()),
    )
    return {
        "mean": space.mean,
        "components": space.components.astype(np.float32),
        "stddev": space.stddev,
        "explained_variance_ratio": space.explained_variance_ratio,
        "sequence_meshes": counts.astype(np.int32),
        "reconstruction_rms": rms,
    }


def _shape_sizes(ctx: DatasetContext, config: AdamConfig) -> dict[str, int]:
    return {
        "vertex": adam_base_model(config.model)[0].num_verts_out,
        "component": config.shape.components,
        "sequence": len(ctx.manifests),
    }


def summarize_shape(inst: Instance, done: np.ndarray) -> dict:
    if not done.any():
        return {"components": 0}
    meshes = inst.read_reduction("sequence_meshes")
    return {
        "components": int(inst.read_reduction("stddev").shape[0]),
        "meshes": int(meshes.sum()),
        "subjects_used": int((meshes > 0).sum()),
        "explained_variance": float(inst.read_reduction("explained_variance_ratio").sum()),
        # the standard deviation of a whole mesh along component 1, as an RMS per vertex
        "first_component_rms_m": float(
            inst.read_reduction("stddev")[0] / np.sqrt(inst.read_reduction("mean").shape[0])
        ),
    }
