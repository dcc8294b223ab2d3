"""Robust multiview triangulation of 2D keypoint detections into 3D keypoints, vectorized over frames x keypoints.

Per keypoint and frame (a "problem"), all at once for a block of problems:

1. undistort the detections (`tasks.camera.undistort_pixels`); drop missing ones (NaN / inf / confidence 0) and
   those below `min_confidence`;
2. RANSAC over view pairs: the `max_pairs` pairs with the highest confidence product each give a 2-view linear
   (DLT) hypothesis; its inliers are the views with positive depth whose undistorted reprojection error is below
   the per-camera threshold `inlier_threshold_px * image_width / reference_width_px`; the hypothesis with the
   most inliers wins, ties broken by the lower summed squared inlier error; pairs are scored in rounds
   (8, 16, 32, ...) and a keypoint stops once `ransac_success_probability` is reached (adaptive RANSAC);
3. confidence-weighted homogeneous DLT on the inliers (smallest eigenvector of the 4x4 normal matrix), then
   `gauss_newton_iterations` confidence-weighted Gauss-Newton steps on the undistorted pixel reprojection error;
4. inliers recomputed with the refined point; keypoints with fewer inlier views than their group's minimum
   (body / hand / face) are unsupported: NaN position, confidence 0, no inlier views.

Camera conventions are those of `tasks.camera` (`x_cam = R X + t`, metres; OpenCV distortion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.config import TriangulateConfig
from schemas.keypoints import GROUP_BODY, GROUP_FACE, GROUP_HAND
from tasks.camera import as_camera_arrays, project_points, projection_matrices, undistort_pixels

# Problems (frame x keypoint) per block, chosen so that the RANSAC scoring arrays
# (problem, hypothesis, view, 3) float64 stay around 16 MB.
_BLOCK_ELEMENTS = 2_000_000

# Flat indices into a row-major 4x4 symmetric matrix: the 3x3 block (00, 01, 02, 11, 12, 22), then column 3.
_SYM3_AND_COL3 = np.array([0, 1, 2, 5, 6, 10, 3, 7, 11])

# RANSAC hypotheses scored in the first round; each further round scores twice as many.
_FIRST_ROUND_PAIRS = 8


@dataclass(frozen=True)
class Triangulation:
    """3D keypoints with their support, per frame."""

    xyz: np.ndarray
    """(frame, keypoint, 3) float64, metres, world frame; NaN where unsupported."""
    confidence: np.ndarray
    """(frame, keypoint) float32 in [0, 1]: mean confidence of the inlier detections; 0 where unsupported."""
    inlier_views: np.ndarray
    """(frame, keypoint) int16: number of inlier views; 0 where unsupported."""
    reprojection_error: np.ndarray
    """(frame, keypoint) float32, pixels: mean distance, in the (distorted) image, between the projected point and
    the inlier detections; NaN where unsupported."""
    inlier_mask: np.ndarray
    """(frame, view, keypoint) bool: detections used for the point; all False where unsupported."""


def triangulate(
    detections: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    image_width: np.ndarray,
    keypoint_group: np.ndarray,
    config: TriangulateConfig,
) -> Triangulation:
    """Triangulate 2D detections from calibrated views into 3D keypoints, robustly (RANSAC + Gauss-Newton).

    Args:
        detections: (frame, view, keypoint, 3) pixel x, pixel y, confidence; NaN, inf or confidence 0 = missing.
        K: (view, 3, 3) intrinsics, pixels.
        dist: (view, 5) distortion (k1, k2, p1, p2, k3).
        R: (view, 3, 3) world-to-camera rotations.
        t: (view, 3) world-to-camera translations, metres.
        image_width: (view,) image widths, pixels; scale the inlier threshold per camera.
        keypoint_group: (keypoint,) int8: GROUP_BODY (0), GROUP_HAND (1) or GROUP_FACE (2).
        config: thresholds and iteration counts.

    Returns:
        A `Triangulation` (see its fields for shapes, dtypes and units).
    """
    K, dist, R, t = as_camera_arrays(K, dist, R, t)
    n_view = K.shape[0]
    detections = np.asarray(detections)
    if detections.ndim != 4 or detections.shape[1] != n_view or detections.shape[3] != 3:
        raise ValueError(
            f"detections: expected shape (frame, view, keypoint, 3) with view = {n_view}, got {detections.shape}"
        )
    n_frame, _, n_kp, _ = detections.shape
    image_width = np.asarray(image_width, dtype=np.float64)
    if image_width.shape != (n_view,):
        raise ValueError(f"image_width: expected shape (view,) = ({n_view},), got {image_width.shape}")
    if not np.all(np.isfinite(image_width) & (image_width > 0)):
        raise ValueError(f"image_width: expected finite positive pixel widths, got {image_width}")
    keypoint_group = np.asarray(keypoint_group)
    if keypoint_group.shape != (n_kp,):
        raise ValueError(f"keypoint_group: expected shape (keypoint,) = ({n_kp},), got {keypoint_group.shape}")
    known = np.isin(keypoint_group, [GROUP_BODY, GROUP_HAND, GROUP_FACE])
    if not np.all(known):
        raise ValueError(
            f"keypoint_group: values must be {GROUP_BODY} (body), {GROUP_HAND} (hand) or {GROUP_FACE} (face), "
            f"got {np.unique(keypoint_group[~known]).tolist()}"
        )
    if not isinstance(config, TriangulateConfig):
        raise TypeError(f"config: expected TriangulateConfig, got {type(config).__name__}")

    min_views_of_group = np.zeros(3, dtype=np.int64)
    min_views_of_group[GROUP_BODY] = config.min_views_body
    min_views_of_group[GROUP_HAND] = config.min_views_hand
    min_views_of_group[GROUP_FACE] = config.min_views_face
    min_views = min_views_of_group[keypoint_group.astype(np.int64)]  # (keypoint,)

    cams = _Cameras(
        K=K,
        dist=dist,
        R=R,
        t=t,
        P_pix=projection_matrices(K, R, t),  # (view, 3, 4), undistorted pixels
        P_norm=np.concatenate([R, t[:, :, None]], axis=2),  # (view, 3, 4), normalized coordinates
        threshold_px=config.inlier_threshold_px * image_width / config.reference_width_px,  # (view,)
    )

    xyz = np.full((n_frame, n_kp, 3), np.nan)
    confidence = np.zeros((n_frame, n_kp), dtype=np.float32)
    inlier_views = np.zeros((n_frame, n_kp), dtype=np.int16)
    reprojection_error = np.full((n_frame, n_kp), np.nan, dtype=np.float32)
    inlier_mask = np.zeros((n_frame, n_view, n_kp), dtype=bool)
    if n_frame == 0 or n_kp == 0 or n_view < 2:
        return Triangulation(xyz, confidence, inlier_views, reprojection_error, inlier_mask)

    n_pairs = min(config.max_pairs, n_view * (n_view - 1) // 2)
    # The largest RANSAC round scores about n_pairs / 2 pairs per problem.
    block_frames = max(1, _BLOCK_ELEMENTS // (n_kp * max(1, n_pairs // 2) * n_view * 3))
    with np.errstate(all="ignore"):
        for f0 in range(0, n_frame, block_frames):
            f1 = min(n_frame, f0 + block_frames)
            n_b = f1 - f0
            # (frame, view, keypoint, 3) -> (problem = frame * keypoint, view, 3)
            block = np.asarray(detections[f0:f1], dtype=np.float64).transpose(0, 2, 1, 3).reshape(-1, n_view, 3)
            out = _triangulate_problems(block, cams, config, n_pairs)
            x_b, conf_b, n_in_b, err_b, mask_b = out
            supported = (n_in_b >= np.tile(min_views, n_b)) & np.all(np.isfinite(x_b), axis=1)
            mask_b &= supported[:, None]
            xyz[f0:f1] = np.where(supported[:, None], x_b, np.nan).reshape(n_b, n_kp, 3)
            confidence[f0:f1] = np.where(supported, np.clip(conf_b, 0.0, 1.0), 0.0).reshape(n_b, n_kp)
            inlier_views[f0:f1] = np.where(supported, n_in_b, 0).reshape(n_b, n_kp)
            reprojection_error[f0:f1] = np.where(supported, err_b, np.nan).reshape(n_b, n_kp)
            inlier_mask[f0:f1] = mask_b.reshape(n_b, n_kp, n_view).transpose(0, 2, 1)
    return Triangulation(xyz, confidence, inlier_views, reprojection_error, inlier_mask)


@dataclass(frozen=True)
class _Cameras:
    K: np.ndarray  # (view, 3, 3)
    dist: np.ndarray  # (view, 5)
    R: np.ndarray  # (view, 3, 3)
    t: np.ndarray  # (view, 3)
    P_pix: np.ndarray  # (view, 3, 4): K [R | t]
    P_norm: np.ndarray  # (view, 3, 4): [R | t]
    threshold_px: np.ndarray  # (view,) inlier threshold, pixels


def _triangulate_problems(
    block: np.ndarray, cams: _Cameras, config: TriangulateConfig, n_pairs: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate a block of independent problems; returns xyz (P,3), conf (P,), n_in (P,), err (P,), mask (P,V).

    `block`: (problem, view, 3) pixel x, pixel y, confidence, float64.
    """
    n_prob, n_view, _ = block.shape
    uv = block[..., :2]  # (P, V, 2) distorted pixels
    conf = block[..., 2]  # (P, V)
    valid = np.all(np.isfinite(block), axis=-1) & (conf > 0) & (conf >= config.min_confidence)
    uv = np.where(valid[..., None], uv, 0.0)

    # Undistort: (V, P, 2) normalized coordinates -> back to (P, V, 2).
    xn = undistort_pixels(uv.transpose(1, 0, 2), cams.K, cams.dist, config.undistort_iterations).transpose(1, 0, 2)
    valid &= np.all(np.isfinite(xn), axis=-1)
    xn = np.where(valid[..., None], xn, 0.0)
    conf = np.where(valid, conf, 0.0)
    # Undistorted pixels: K [x, y, 1].
    Kv = cams.K
    u_obs = Kv[None, :, 0, 0] * xn[..., 0] + Kv[None, :, 0, 1] * xn[..., 1] + Kv[None, :, 0, 2]  # (P, V)
    v_obs = Kv[None, :, 1, 1] * xn[..., 1] + Kv[None, :, 1, 2]  # (P, V)

    # DLT rows in normalized coordinates: x P3 - P1, y P3 - P2, with P = [R | t]; per-view normal matrices.
    Pn = cams.P_norm
    row_x = xn[..., 0, None] * Pn[None, :, 2, :] - Pn[None, :, 0, :]  # (P, V, 4)
    row_y = xn[..., 1, None] * Pn[None, :, 2, :] - Pn[None, :, 1, :]  # (P, V, 4)
    normal = row_x[..., :, None] * row_x[..., None, :] + row_y[..., :, None] * row_y[..., None, :]  # (P, V, 4, 4)
    normal = normal.reshape(n_prob, n_view, 16)

    # --- RANSAC over the most confident view pairs, in rounds (adaptive stopping) ---------------------------
    pair_i, pair_j = np.triu_indices(n_view, 1)  # (Q,)
    pair_score = conf[:, pair_i] * conf[:, pair_j]  # (P, Q)
    if n_pairs < pair_i.size:
        top = np.argpartition(-pair_score, n_pairs - 1, axis=1)[:, :n_pairs]  # (P, H), unordered
    else:
        top = np.broadcast_to(np.arange(pair_i.size), (n_prob, pair_i.size))
    top_score = np.take_along_axis(pair_score, top, axis=1)  # (P, H)
    order = np.argsort(-top_score, axis=1, kind="stable")
    top = np.take_along_axis(top, order, axis=1)  # (P, H), most confident first
    top_score = np.take_along_axis(top_score, order, axis=1)
    compact = normal[..., _SYM3_AND_COL3]  # (P, V, 9)
    # Invalid views get a negative threshold so that they are never inliers.
    thr2_eff = np.where(valid, (cams.threshold_px**2)[None, :], -1.0)  # (P, V)
    n_valid = valid.sum(axis=1)  # (P,)
    tie_scale = float(n_view) * float(cams.threshold_px.max() ** 2) + 1.0  # > any summed squared inlier error
    log_fail = np.log1p(-config.ransac_success_probability)

    best_key = np.full(n_prob, -np.inf)
    inliers = np.zeros((n_prob, n_view), dtype=bool)
    active = np.arange(n_prob)
    start, size = 0, min(_FIRST_ROUND_PAIRS, n_pairs)
    while active.size and start < n_pairs:
        stop = min(n_pairs, start + size)
        vi = pair_i[top[active, start:stop]]  # (A, h)
        vj = pair_j[top[active, start:stop]]
        hyp_ok = top_score[active, start:stop] > 0  # (A, h)
        c_a = compact[active]  # (A, V, 9)
        m = np.take_along_axis(c_a, vi[..., None], axis=1) + np.take_along_axis(c_a, vj[..., None], axis=1)
        # Inhomogeneous 2-view DLT: minimize |A [X, 1]|^2 -> N33 X = -n3, (A, h, 3).
        X_hyp = _solve_sym3(m[..., :6], -m[..., 6:])
        hyp_ok &= np.all(np.isfinite(X_hyp), axis=-1)
        X_hyp = np.where(hyp_ok[..., None], X_hyp, 0.0)
        key, inl = _score_hypotheses(X_hyp, cams.P_pix, u_obs[active], v_obs[active], thr2_eff[active], tie_scale)
        key = np.where(hyp_ok, key, -np.inf)
        b = np.argmax(key, axis=1)  # (A,)
        key_b = key[np.arange(active.size), b]
        improved = key_b > best_key[active]
        upd = active[improved]
        best_key[upd] = key_b[improved]
        inliers[upd] = inl[improved, b[improved]]
        # Adaptive stop: enough pairs tried to have drawn an all-inlier pair with the wanted probability,
        # given the best inlier ratio so far: stop >= log(1 - p) / log(1 - ratio^2).
        ratio = inliers[active].sum(axis=1) / np.maximum(n_valid[active], 1)
        needed = log_fail / np.log1p(-(ratio * ratio))
        if stop >= n_pairs:
            break
        exhausted = ~(top_score[active, stop] > 0)  # no valid pair left
        active = active[~((stop >= needed) | exhausted)]
        start, size = stop, 2 * size

    # --- confidence-weighted DLT on the inliers --------------------------------------------------------------
    weight = np.where(inliers, conf, 0.0)  # (P, V)
    normal_w = (weight[:, None, :] @ normal)[:, 0, :].reshape(n_prob, 4, 4)  # (P,1,V) @ (P,V,16) -> (P, 4, 4)
    scale = np.trace(normal_w, axis1=1, axis2=2)
    scale = np.where(scale > 0, scale, 1.0)
    normal_w = normal_w / scale[:, None, None]
    enough = inliers.sum(axis=1) >= 2
    normal_w[~enough] = np.eye(4)
    _, vecs = np.linalg.eigh(normal_w)  # ascending eigenvalues
    Xh = vecs[:, :, 0]  # (P, 4)
    X = Xh[:, :3] / Xh[:, 3:4]
    X[~enough] = np.nan

    # --- Gauss-Newton on the weighted undistorted pixel reprojection error -----------------------------------
    ok = np.all(np.isfinite(X), axis=1)
    X = np.where(ok[:, None], X, 0.0)
    cost, jtj, jtr = _residuals(X, cams.P_pix, u_obs, v_obs, weight)
    for _ in range(config.gauss_newton_iterations):
        step = _solve_sym3(jtj, -jtr)  # (P, 3)
        X_new = X + np.where(np.isfinite(step), step, 0.0)
        cost_new, jtj_new, jtr_new = _residuals(X_new, cams.P_pix, u_obs, v_obs, weight)
        better = cost_new < cost  # keep the previous point where the step did not reduce the cost
        X = np.where(better[:, None], X_new, X)
        cost = np.where(better, cost_new, cost)
        jtj = np.where(better[:, None], jtj_new, jtj)
        jtr = np.where(better[:, None], jtr_new, jtr)
    X[~ok] = np.nan

    # --- final inliers, confidence and image-space reprojection error -----------------------------------------
    hom = _project_hom(X[:, None, :], cams.P_pix)[:, 0]  # (P, V, 3)
    w = hom[..., 2]
    ex = hom[..., 0] - u_obs * w
    ey = hom[..., 1] - v_obs * w
    inliers = (w > 0) & (ex * ex + ey * ey < thr2_eff * (w * w)) & ok[:, None]  # (P, V)
    n_in = inliers.sum(axis=1)
    conf_mean = np.where(inliers, conf, 0.0).sum(axis=1) / np.maximum(n_in, 1)
    uv_proj = project_points(np.where(ok[:, None], X, 0.0), cams.K, cams.dist, cams.R, cams.t).uv  # (V, P, 2)
    err_img = np.linalg.norm(uv_proj.transpose(1, 0, 2) - uv, axis=-1)  # (P, V)
    err_mean = np.where(inliers, err_img, 0.0).sum(axis=1) / np.where(n_in > 0, n_in, np.nan)
    return X, conf_mean, n_in, err_mean, inliers


def _score_hypotheses(
    X_hyp: np.ndarray, P: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, thr2: np.ndarray, tie_scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inliers and ranking key of point hypotheses.

    `X_hyp`: (A, h, 3) points; `P`: (V, 3, 4) pixel projection matrices; `u_obs`, `v_obs`: (A, V) undistorted
    pixels; `thr2`: (A, V) squared thresholds, negative for missing views. Returns key (A, h) = inlier count *
    tie_scale - summed squared inlier error (higher is better) and the inlier mask (A, h, V).
    """
    hom = _project_hom(X_hyp, P)  # (A, h, V, 3)
    w = hom[..., 2]
    inv_w = 1.0 / w
    du = hom[..., 0] * inv_w - u_obs[:, None, :]
    dv = hom[..., 1] * inv_w - v_obs[:, None, :]
    e2 = du * du + dv * dv  # (A, h, V) squared pixel error
    inl = (e2 < thr2[:, None, :]) & (w > 0)
    key = inl.sum(axis=-1) * tie_scale - np.where(inl, e2, 0.0).sum(axis=-1)
    return key, inl


def _project_hom(X: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Homogeneous projections of points into all views.

    `X`: (A, B, 3) points; `P`: (V, 3, 4). Returns (A, B, V, 3) = P_v @ [X, 1].
    """
    n_a, n_b, _ = X.shape
    n_view = P.shape[0]
    P_flat = P.transpose(2, 0, 1).reshape(4, n_view * 3)  # [k, v*3 + i] = P[v, i, k]
    out = X.reshape(n_a * n_b, 3) @ P_flat[:3] + P_flat[3]  # (A*B, 3V)
    return out.reshape(n_a, n_b, n_view, 3)


def _residuals(
    X: np.ndarray,
    P: np.ndarray,
    u_obs: np.ndarray,
    v_obs: np.ndarray,
    weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted squared reprojection cost (P,) and the Gauss-Newton normal terms.

    `X`: (P, 3); `P`: (V, 3, 4) pixel projection matrices; `u_obs`, `v_obs`, `weight`: (P, V).
    Views with non-positive depth get zero weight. Returns cost (P,), J^T W J as 6 symmetric entries
    (P, 6) (00, 01, 02, 11, 12, 22) and J^T W r (P, 3).
    """
    hom = _project_hom(X[:, None, :], P)[:, 0]  # (P, V, 3)
    w = hom[..., 2]
    in_front = w > 0
    wt = np.where(in_front, weight, 0.0)
    inv_w = np.where(in_front, 1.0 / w, 0.0)
    u = hom[..., 0] * inv_w
    v = hom[..., 1] * inv_w
    ru = np.where(in_front, u - u_obs, 0.0)  # (P, V)
    rv = np.where(in_front, v - v_obs, 0.0)
    cost = (wt * (ru * ru + rv * rv)).sum(axis=1)
    # du/dX = (P0 - u P2)[:3] / w, dv/dX = (P1 - v P2)[:3] / w, stacked over views: (P, 2V, 3)
    jac = np.concatenate(
        [
            (P[None, :, 0, :3] - u[..., None] * P[None, :, 2, :3]) * inv_w[..., None],
            (P[None, :, 1, :3] - v[..., None] * P[None, :, 2, :3]) * inv_w[..., None],
        ],
        axis=1,
    )
    jac_w = jac * np.concatenate([wt, wt], axis=1)[..., None]  # (P, 2V, 3)
    jtj_full = jac_w.transpose(0, 2, 1) @ jac  # (P, 3, 3)
    a, b = np.triu_indices(3)  # (6,) entries 00, 01, 02, 11, 12, 22
    jtj = jtj_full[:, a, b]  # (P, 6)
    jtr = (jac_w.transpose(0, 2, 1) @ np.concatenate([ru, rv], axis=1)[..., None])[..., 0]  # (P, 3)
    return cost, jtj, jtr


def _solve_sym3(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve symmetric 3x3 systems by the adjugate; NaN where (near-)singular.

    `m`: (..., 6) entries 00, 01, 02, 11, 12, 22; `b`: (..., 3). Returns (..., 3).
    """
    a00, a01, a02, a11, a12, a22 = (m[..., i] for i in range(6))
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    size = np.abs(a00) + np.abs(a11) + np.abs(a22)
    singular = ~(np.abs(det) > 1e-14 * size**3)
    inv_det = np.where(singular, np.nan, 1.0 / np.where(singular, 1.0, det))
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv_det
    x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv_det
    x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv_det
    return np.stack([x0, x1, x2], axis=-1)
