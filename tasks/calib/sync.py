"""Frame offsets between unsynchronized cameras, from the people's motion.

1. **Cross-correlation**: per camera, a motion signal -- the median image speed of the confident keypoints over
   the person's image height (so near and far cameras compare) -- is correlated (Pearson) with the reference
   camera's at every offset within `max_offset`; the peak is the first guess. Perspective modulates each view's
   speeds differently (walking towards a camera looks slow in it), so the peak can be several frames off.
2. **Reprojection**: for every offset d within `max_offset`, the reference's frame f and the camera's frame f + d
   give correspondences, triangulated with the two cameras; the median reprojection error (pixels) is least at
   the right offset, sharply (a mis-synchronized moving point cannot be triangulated consistently). The least
   wins (integer); a parabola through it and its neighbours gives the sub-frame offset reported.
3. Without extrinsics, the cameras for step 2 are calibrated from the people (`tasks.calib.extrinsics`) with the
   current offsets, using only the keypoints that move little over the frames the offsets may still be wrong by
   (their correspondences hardly depend on the offsets). After the first round, each camera in turn is scored
   against the keypoints the other cameras triangulate, its pose refitted at each offset (PnP) so that a pose
   calibrated with a wrong offset cannot favour it. The rounds repeat until the offsets no longer change, then
   calibrate from every keypoint until they no longer change again.

Offsets: camera c's frame ``f + offset[c]`` shows what the reference camera shows at its frame f (the
reference's offset is 0). `video_offsets` in sequence.yaml are these shifted so that the smallest is 0.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from totalcapture.schemas.calibration import SyncConfig
from totalcapture.tasks.calib.geometry import normalized_observations, triangulate_normalized
from totalcapture.tasks.geometry.rotations import rotmat_to_rotvec

SLOW_WINDOW = 8
"""Frames (either way) over which a keypoint must move little to calibrate from while the offsets are uncertain."""
SLOW_QUANTILE = 0.15
"""Share of the keypoints (the slowest) calibrated from while the offsets are uncertain."""


@dataclass(frozen=True)
class CameraOffset:
    camera: int
    offset: int
    """Integer offset (frames) against the reference camera."""
    subframe: float
    """Sub-frame estimate, frames."""
    correlation: np.ndarray
    """(2 max_offset + 1,) correlation of the motion signals at offsets -max_offset..max_offset (NaN: too little
    overlap)."""
    cost: dict
    """Offset -> median reprojection error (pixels) of the two cameras' triangulation at that offset."""
    windows: list = field(default_factory=list)
    """[(first frame, last frame, offset)] per window when windowed (drift)."""


@dataclass(frozen=True)
class SyncResult:
    reference: int
    offsets: list[CameraOffset]
    iterations: int = 0
    """Calibrate-and-refine rounds (0 when the extrinsics were given)."""
    history: list = field(default_factory=list)
    """The (view,) integer offsets after the correlation and after each round."""

    def integer_offsets(self) -> np.ndarray:
        out = np.zeros(len(self.offsets) + 1, np.int64)
        for o in self.offsets:
            out[o.camera] = o.offset
        return out


def motion_signal(detections: np.ndarray, min_confidence: float) -> np.ndarray:
    """(frame, view) median keypoint image speed between frame f and f + 1 over the person's image height; NaN
    where unknown (the last frame, missing people)."""
    det = np.asarray(detections, np.float64)
    ok = np.isfinite(det[..., 0]) & (np.nan_to_num(det[..., 2]) >= min_confidence)
    xy = np.where(ok[..., None], det[..., :2], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        height = np.nanmax(xy[..., 1], axis=2) - np.nanmin(xy[..., 1], axis=2)  # (frame, view)
        speed = np.linalg.norm(xy[1:] - xy[:-1], axis=-1)  # (frame - 1, view, keypoint)
        sig = np.nanmedian(speed, axis=2) / np.nanmedian(height, axis=0)[None]
    out = np.full(det.shape[:2], np.nan)
    out[:-1] = sig
    return out


def correlate(a: np.ndarray, b: np.ndarray, max_offset: int, min_overlap: int) -> np.ndarray:
    """Pearson correlation of a(f) with b(f + d) for d in -max_offset..max_offset (NaN: fewer than min_overlap
    frames both known)."""
    n = len(a)
    out = np.full(2 * max_offset + 1, np.nan)
    for k, d in enumerate(range(-max_offset, max_offset + 1)):
        lo, hi = max(0, -d), min(n, n - d)
        if hi - lo < min_overlap:
            continue
        x, y = a[lo:hi], b[lo + d : hi + d]
        m = np.isfinite(x) & np.isfinite(y)
        if m.sum() < min_overlap:
            continue
        x, y = x[m] - x[m].mean(), y[m] - y[m].mean()
        den = np.sqrt((x * x).sum() * (y * y).sum())
        out[k] = (x * y).sum() / den if den > 0 else np.nan
    return out


def _peaks(c: np.ndarray, k: int) -> list[int]:
    """Indices of the k highest local maxima of c (NaN ignored)."""
    v = np.nan_to_num(c, nan=-np.inf)
    left = np.concatenate([[-np.inf], v[:-1]])
    right = np.concatenate([v[1:], [-np.inf]])
    peaks = np.flatnonzero((v >= left) & (v >= right) & np.isfinite(v))
    return [int(i) for i in peaks[np.argsort(-v[peaks])][:k]]


def pair_cost(xa, oka, xb, okb, scale_a, scale_b, threshold_px, R=None, t=None, min_points: int = 30) -> float:
    """Median reprojection error (pixels) of correspondences xa <-> xb (point, 2) normalized, triangulated from the
    two cameras: posed by (R, t) (2, 3, 3), (2, 3) when given, else by an essential matrix (RANSAC)."""
    import cv2

    m = oka & okb
    if m.sum() < min_points:
        return np.nan
    a, b = xa[m], xb[m]
    if R is None:
        thr = threshold_px / np.sqrt(scale_a * scale_b)
        E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
        if E is None or E.shape[0] < 3:
            return np.nan
        _, Rb, tb, _ = cv2.recoverPose(E[:3], a, b, np.eye(3), mask=mask.copy())
        R = np.stack([np.eye(3), Rb])
        t = np.stack([np.zeros(3), tb.reshape(3)])
    X = triangulate_normalized(np.stack([a, b], 1), np.ones((len(a), 2), bool), R, t)
    Xc = np.einsum("vij,pj->pvi", R, X) + t[None]
    with np.errstate(all="ignore"):
        proj = Xc[..., :2] / Xc[..., 2:3]
    err = np.linalg.norm(proj - np.stack([a, b], 1), axis=-1) * np.array([scale_a, scale_b])
    err = np.where(Xc[..., 2] > 0, err, 1e3)
    return float(np.median(err.mean(axis=1)))


def shift_detections(detections: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Detections re-indexed by offsets: out[f, c] = detections[f + offsets[c], c] (missing outside)."""
    n_f = detections.shape[0]
    out = np.full_like(detections, np.nan)
    out[..., 2] = 0.0
    for c, d in enumerate(np.asarray(offsets, np.int64)):
        src = np.arange(n_f) + d
        ok = (src >= 0) & (src < n_f)
        out[ok, c] = detections[src[ok], c]
    return out


def slow_observations(detections: np.ndarray, window: int, quantile: float = 0.3) -> np.ndarray:
    """(frame, keypoint) bool: keypoints whose image displacement over +-window frames (the largest over the
    views, over the person's image height) is in the lowest `quantile` -- their correspondences barely depend on
    a synchronization error of up to `window` frames."""
    xy = np.asarray(detections, np.float64)[..., :2]
    n_f = xy.shape[0]
    w = int(max(1, min(window, (n_f - 1) // 2)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        h = np.nanmedian(np.nanmax(xy[..., 1], 2) - np.nanmin(xy[..., 1], 2), axis=0)  # (view,)
        disp = np.full(xy.shape[:3], np.nan)
        disp[w : n_f - w] = np.linalg.norm(xy[2 * w :] - xy[: n_f - 2 * w], axis=-1) / h[None, :, None]
        worst = np.nanmax(disp, axis=1)  # (frame, keypoint)
        thr = np.nanpercentile(worst, 100 * quantile) if np.isfinite(worst).any() else np.nan
    return worst <= thr


def _pair_arrays(xn, ok, ref, v, d, frames=None):
    n = xn.shape[0]
    f = np.arange(n) if frames is None else frames
    f = f[(f + d >= 0) & (f + d < n)]
    return (
        xn[f, ref].reshape(-1, 2),
        ok[f, ref].reshape(-1),
        xn[f + d, v].reshape(-1, 2),
        ok[f + d, v].reshape(-1),
        len(f),
    )


def _best(cost: dict) -> tuple[int, float]:
    finite = {d: c for d, c in cost.items() if np.isfinite(c)}
    best = min(finite, key=finite.get)
    sub = float(best)
    if best - 1 in finite and best + 1 in finite:
        c0, cm, cp = finite[best], finite[best - 1], finite[best + 1]
        den = cm - 2 * c0 + cp
        if den > 0:
            sub = best + float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5))
    return int(best), sub


def _refine(xn, ok, scale, R, t, ref, max_off, config, threshold_px, around=None, radius=None):
    """Per camera: the reprojection cost of every offset within max_off (or within `radius` of `around[v]`)
    against the reference camera."""
    n_f, n_v = ok.shape[:2]
    out = {}
    for v in range(n_v):
        if v == ref:
            continue
        Rp, tp = np.stack([R[ref], R[v]]), np.stack([t[ref], t[v]])
        lo, hi = -max_off, max_off
        if around is not None:
            lo, hi = max(lo, around[v] - radius), min(hi, around[v] + radius)
        cost = {}
        for d in range(lo, hi + 1):
            xa, oa, xb, ob, n_ov = _pair_arrays(xn, ok, ref, v, d)
            enough = n_ov >= config.min_overlap
            cost[d] = pair_cost(xa, oa, xb, ob, scale[ref], scale[v], threshold_px, Rp, tp) if enough else np.nan
        if not any(np.isfinite(c) for c in cost.values()):
            raise ValueError(f"camera {v}: no offset within ±{max_off} frames shares keypoints with camera {ref}")
        out[v] = cost
    return out


def _aligned(xn, ok, offsets, views):
    """Observations of `views` re-indexed to the reference's frames: (frame, len(views), keypoint, ...)."""
    n_f = xn.shape[0]
    xo = np.full((n_f, len(views)) + xn.shape[2:], np.nan)
    oko = np.zeros((n_f, len(views), ok.shape[2]), bool)
    for i, u in enumerate(views):
        src = np.arange(n_f) + offsets[u]
        m = (src >= 0) & (src < n_f)
        xo[m, i] = xn[src[m], u]
        oko[m, i] = ok[src[m], u]
    return xo, oko


def _refine_multiview(xn, ok, scale, R, t, offsets, v, lo, hi, config, threshold_px, fresh_pose=False):
    """Camera v's cost of each offset in lo..hi: the keypoints triangulated from the other cameras (at their
    current offsets) against camera v's detections at frame f + d, its pose refitted (PnP, from the estimate),
    median reprojection error in pixels. Refitting the pose per offset keeps a pose calibrated with a wrong
    offset from favouring it; `fresh_pose` starts each fit from scratch (RANSAC EPnP) instead of the estimate."""
    import cv2
    from totalcapture.tasks.calib.extrinsics import robust_triangulate

    n_f, n_v, n_k = ok.shape
    others = [u for u in range(n_v) if u != v]
    xo, oko = _aligned(xn, ok, offsets, others)
    pts = np.moveaxis(xo, 1, 2).reshape(n_f * n_k, len(others), 2)
    okp = np.moveaxis(oko, 1, 2).reshape(n_f * n_k, len(others))
    X, _ = robust_triangulate(pts, okp, R[others], t[others], scale[others], 5.0 * threshold_px)
    X = X.reshape(n_f, n_k, 3)
    rv0 = rotmat_to_rotvec(np.asarray(R[v], np.float64)).reshape(3, 1)
    tv0 = np.asarray(t[v], np.float64).reshape(3, 1)
    cost, errors = {}, {}
    for d in range(lo, hi + 1):
        f = np.arange(n_f)
        f = f[(f + d >= 0) & (f + d < n_f)]
        if len(f) < config.min_overlap:
            cost[d] = np.nan
            continue
        Xv = X[f].reshape(-1, 3)
        obs = xn[f + d, v].reshape(-1, 2)
        m = ok[f + d, v].reshape(-1) & np.all(np.isfinite(Xv), axis=1)
        if m.sum() < 30:
            cost[d] = np.nan
            continue
        Xv, obs = Xv[m], obs[m]
        rv, tv, keep = rv0.copy(), tv0.copy(), np.ones(len(Xv), bool)
        if fresh_pose:
            found, rv, tv, inl = cv2.solvePnPRansac(
                Xv,
                obs,
                np.eye(3),
                None,
                flags=cv2.SOLVEPNP_EPNP,
                reprojectionError=threshold_px / scale[v],
                iterationsCount=200,
            )
            if not found or inl is None or len(inl) < 10:
                cost[d] = np.nan
                continue
            keep = np.zeros(len(Xv), bool)
            keep[inl.ravel()] = True
        for _ in range(3):
            _, rv, tv = cv2.solvePnP(
                Xv[keep], obs[keep], np.eye(3), None, rv, tv, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE
            )
            proj = cv2.projectPoints(Xv, rv, tv, np.eye(3), None)[0].reshape(-1, 2)
            err = np.linalg.norm(proj - obs, axis=1) * scale[v]
            keep = err <= max(3.0 * np.median(err), threshold_px)
        errors[d] = err
    if not errors:
        return cost
    # truncated quadratic (MSAC) with one threshold for every offset: more telling than a median under heavy-
    # tailed, time-correlated detector errors, still blind to gross outliers
    thr = 2.5 * min(float(np.median(e)) for e in errors.values())
    for d, e in errors.items():
        cost[d] = float(np.sqrt(np.mean(np.minimum(e, thr) ** 2)))
    return cost


def estimate_offsets(
    detections: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    sizes: np.ndarray,
    config: SyncConfig | None = None,
    keypoints: tuple[int, ...] = tuple(range(25)),
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
    reference: int | None = None,
    threshold_px: float = 6.0,
    extrinsics_config=None,
    max_rounds: int = 8,
) -> SyncResult:
    """Frame offsets of every camera against a reference camera (see the module docstring).

    Args:
        detections: (frame, view, keypoint, 3) as each camera recorded them (its own frame numbers).
        K, dist, sizes: intrinsics and image sizes (view, ...). R, t: the extrinsics when known.
        reference: the reference camera (default: the one with the most confident detections).
        extrinsics_config: `schemas.calibration.ExtrinsicsConfig` of the calibrations of step 3.
    """
    from totalcapture.schemas.calibration import ExtrinsicsConfig
    from totalcapture.tasks.calib.extrinsics import calibrate_from_people

    config = config or SyncConfig()
    det = np.asarray(detections, np.float64)[:, :, list(keypoints)]
    n_f, n_v = det.shape[:2]
    xn, ok = normalized_observations(det, K, dist, config.min_confidence)
    ref = int(np.argmax(ok.sum(axis=(0, 2)))) if reference is None else int(reference)
    diag = np.hypot(*np.asarray(sizes, np.float64).T) / 2202.9
    scale = (np.asarray(K)[:, 0, 0] + np.asarray(K)[:, 1, 1]) / 2.0 / diag
    sig = motion_signal(det, config.min_confidence)
    max_off = min(config.max_offset, n_f // 3)
    corr = {}
    cur = np.zeros(n_v, np.int64)
    for v in range(n_v):
        if v != ref:
            corr[v] = correlate(sig[:, ref], sig[:, v], max_off, config.min_overlap)
            peaks = _peaks(corr[v], 1)
            cur[v] = peaks[0] - max_off if peaks else 0
    history = [cur.copy()]
    rounds = 0
    if R is not None:
        costs = _refine(xn, ok, scale, np.asarray(R), np.asarray(t), ref, max_off, config, threshold_px)
    else:
        ecfg = extrinsics_config or ExtrinsicsConfig()
        ecfg = ecfg.model_copy(
            update={"rounds": min(ecfg.rounds, 2), "min_motion": 1e-6, "keypoints": tuple(range(len(keypoints)))}
        )
        change, full = None, False
        for rounds in range(1, max_rounds + 1):  # noqa: B007 (reported)
            aligned = shift_detections(det, cur)
            if full:  # the offsets have settled: calibrate from every keypoint to check them
                masked = aligned
            else:
                window = SLOW_WINDOW if change is None else max(2, min(change + 1, SLOW_WINDOW))
                slow = slow_observations(aligned, window, SLOW_QUANTILE)
                masked = aligned.copy()
                masked[np.broadcast_to(~slow[:, None], masked.shape[:3])] = (np.nan, np.nan, 0.0)
            cal = calibrate_from_people(masked, K, dist, sizes, ecfg)
            new = cur.copy()
            if change is None or n_v < 3:  # the first round: each camera against the reference, every offset
                costs = _refine(
                    xn,
                    ok,
                    scale,
                    cal.R,
                    cal.t,
                    ref,
                    max_off,
                    config,
                    threshold_px,
                    None if change is None else cur,
                    max(3, 2 * (change or 0)),
                )
                for v, cost in costs.items():
                    new[v] = _best(cost)[0]
            else:  # then each camera against all the others, in turn (Gauss-Seidel), near its last offset
                radius = max(3, 2 * change)
                best_cost = {v: np.nanmin(list(c.values())) for v, c in costs.items() if len(c)}
                typical = float(np.median(list(best_cost.values()))) if best_cost else np.inf
                for v in range(n_v):  # the reference too: it may be the one out of step with the others
                    # a camera much worse than the others, or at the edge of its search, searches everything
                    c_last = costs.get(v, {})
                    lost = bool(c_last) and (
                        best_cost.get(v, 0) > 2.0 * typical or _best(c_last)[0] in (min(c_last), max(c_last))
                    )
                    if lost:
                        lo, hi = -max_off, max_off
                    else:
                        lo, hi = max(-max_off, new[v] - radius), min(max_off, new[v] + radius)
                    c_v = _refine_multiview(
                        xn, ok, scale, cal.R, cal.t, new, v, lo, hi, config, threshold_px, fresh_pose=lost
                    )
                    if any(np.isfinite(c) for c in c_v.values()):
                        new[v] = _best(c_v)[0]
                    costs[v] = c_v
                shift = int(new[ref])
                new = new - shift  # offsets stay relative to the reference
                costs = {v: {d - shift: x for d, x in c.items()} for v, c in costs.items() if v != ref}
            cycling = any(np.array_equal(new, h) for h in history[:-1])
            history.append(new.copy())
            change = int(np.abs(new - cur).max())
            cur = new
            if cycling:  # the offsets alternate between values of nearly equal error (ambiguous)
                if full:
                    break
                full, change = True, 0
                continue
            if change == 0:
                if full:
                    break
                full = True
        R, t = cal.R, cal.t
    out = []
    for v, cost in costs.items():
        best, sub = _best(cost)
        windows = []
        if config.window and n_f > config.window:
            Rp, tp = np.stack([R[ref], R[v]]), np.stack([t[ref], t[v]])
            for lo in range(0, n_f - config.min_overlap + 1, config.window):
                frames = np.arange(lo, min(n_f, lo + config.window))
                wc = {}
                for d in range(best - config.refine_radius, best + config.refine_radius + 1):
                    xa, oa, xb, ob, n_ov = _pair_arrays(xn, ok, ref, v, d, frames)
                    if n_ov >= config.min_overlap:
                        wc[d] = pair_cost(xa, oa, xb, ob, scale[ref], scale[v], threshold_px, Rp, tp)
                wc = {d: c for d, c in wc.items() if np.isfinite(c)}
                if wc:
                    windows.append((int(frames[0]), int(frames[-1]), int(min(wc, key=wc.get))))
        out.append(CameraOffset(v, best, sub, corr[v], cost, windows))
    return SyncResult(ref, out, rounds, history)


def video_offsets(result: SyncResult, previous: np.ndarray | None = None) -> np.ndarray:
    """(view,) non-negative video offsets (sequence.yaml's `video_offsets`) from the offsets found on detections
    that were made with offsets `previous` (default zeros): previous + offset, shifted so that the smallest is 0."""
    off = result.integer_offsets()
    prev = np.zeros_like(off) if previous is None else np.asarray(previous, np.int64)
    new = prev + off
    return new - new.min()


__all__ = [
    "CameraOffset",
    "SyncResult",
    "correlate",
    "estimate_offsets",
    "motion_signal",
    "pair_cost",
    "shift_detections",
    "slow_observations",
    "video_offsets",
]
