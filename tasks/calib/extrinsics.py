"""Camera poses from the people in the scene: body keypoints as correspondences across views and frames.

1. Confident detections (undistorted with the known intrinsics) of one keypoint at one frame, seen by several
   cameras, are one correspondence (one 3D point per frame and keypoint: the person moves, so the frames fill the
   volume).
2. Every camera pair sharing at least `min_shared` correspondences gets an essential matrix by RANSAC
   (cv2.findEssentialMat on normalized points) and a relative pose (cv2.recoverPose); its weight is the number of
   inliers in front of both cameras.
3. The maximum spanning tree of that camera graph (Kruskal) chains the pairs: the strongest pair fixes the frame
   and the unit (baseline 1); each further camera joins through its tree edge, its pair's scale taken from the
   depths of the points the registered cameras already triangulate.
4. Linear triangulation with the worst view dropped while it is an outlier, then a sparse bundle adjustment of
   all poses and points with a robust loss (`tasks.calib.bundle`), in rounds that drop the previous round's
   outliers.

The result is in the reconstruction's frame and unit (the first camera of the strongest pair at the origin);
`tasks.calib.world` puts it on the floor, in metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from totalcapture.schemas.calibration import ExtrinsicsConfig
from totalcapture.tasks.calib.bundle import bundle_adjust
from totalcapture.tasks.calib.geometry import (
    normalized_observations,
    reprojection_normalized,
    reprojection_pixels,
    triangulate_normalized,
)


class CalibrationError(ValueError):
    """Input that cannot be calibrated from; the message says what to record instead."""


@dataclass(frozen=True)
class PairEdge:
    """A camera pair's relative pose: x_j = R x_i + t (|t| = 1)."""

    i: int
    j: int
    shared: int
    inliers: int
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class PeopleCalibration:
    """Camera poses and the points they were solved with, in the reconstruction's frame and unit."""

    R: np.ndarray
    """(view, 3, 3) world-to-camera rotations."""
    t: np.ndarray
    """(view, 3) translations (reconstruction unit)."""
    frames: np.ndarray
    """(frame_used,) indices into the detections' frame axis of the frames solved with."""
    points: np.ndarray
    """(frame_used, keypoint, 3) points (NaN where not reconstructed); keypoints as `config.keypoints`."""
    used: np.ndarray
    """(frame_used, view, keypoint) bool: observations kept by the last bundle-adjustment round."""
    residual_px: np.ndarray
    """(frame_used, view, keypoint) reprojection error in the (distorted) image, pixels; NaN where not used."""
    edges: list[PairEdge]
    tree: list[tuple[int, int]]
    """Edges (camera, camera) of the maximum spanning tree, in the order the cameras joined."""
    rounds: list[dict] = field(default_factory=list)
    """Per bundle-adjustment round: observations, points, median / 90th percentile residual, seconds, nfev."""
    seconds: dict = field(default_factory=dict)


def _essential(x1: np.ndarray, x2: np.ndarray, threshold: float):
    import cv2

    E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold)
    if E is None or E.shape != (3, 3):
        if E is not None and E.shape[0] > 3:  # several solutions: keep the one with the most inliers
            E = E[:3]
        else:
            return None
    n, R, t, pose_mask = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask.copy())
    return int(n), R, t.reshape(3)


def pairwise_poses(xn: np.ndarray, ok: np.ndarray, thresholds: np.ndarray, min_shared: int) -> list[PairEdge]:
    """Relative poses of every camera pair with enough shared correspondences.

    xn: (point, view, 2) normalized; ok: (point, view); thresholds: (view,) RANSAC thresholds, normalized units.
    """
    n_view = ok.shape[1]
    out = []
    for i in range(n_view):
        for j in range(i + 1, n_view):
            m = ok[:, i] & ok[:, j]
            n = int(m.sum())
            if n < min_shared:
                continue
            thr = float(np.sqrt(thresholds[i] * thresholds[j]))
            got = _essential(xn[m, i].copy(), xn[m, j].copy(), thr)
            if got is None or got[0] < min_shared:
                continue
            out.append(PairEdge(i, j, n, got[0], got[1], got[2]))
    return out


def spanning_tree(n_view: int, edges: list[PairEdge]) -> tuple[list[PairEdge], list[list[int]]]:
    """Maximum spanning forest by inliers (Kruskal): its edges and the connected components."""
    parent = list(range(n_view))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    tree = []
    for e in sorted(edges, key=lambda e: -e.inliers):
        a, b = find(e.i), find(e.j)
        if a != b:
            parent[a] = b
            tree.append(e)
    comps: dict[int, list[int]] = {}
    for v in range(n_view):
        comps.setdefault(find(v), []).append(v)
    return tree, sorted(comps.values(), key=lambda c: (-len(c), c))


def robust_triangulate(xn, ok, R, t, scale, threshold_px: float, min_views: int = 2):
    """DLT from every view, then the worst view dropped while its error (pixels at the reference) exceeds
    `threshold_px` and more than `min_views` views remain. Returns the points (point, 3) and the views kept."""
    ok = ok.copy()
    X = triangulate_normalized(xn, ok, R, t)
    for _ in range(ok.shape[1]):
        err, depth = reprojection_normalized(X, xn, R, t)
        err = np.where(ok, err * scale[None], -1.0)
        err = np.where(ok & ~(depth > 0), np.inf, err)
        worst = np.argmax(err, axis=1)
        bad = (err[np.arange(len(X)), worst] > threshold_px) & (ok.sum(axis=1) > min_views)
        if not bad.any():
            break
        ok[np.flatnonzero(bad), worst[bad]] = False
        X[bad] = triangulate_normalized(xn[bad], ok[bad], R, t)
    err, depth = reprojection_normalized(X, xn, R, t)
    keep = ok & (err * scale[None] <= threshold_px) & (depth > 0)
    X[keep.sum(axis=1) < min_views] = np.nan
    keep[keep.sum(axis=1) < min_views] = False
    return X, keep


def _motion_span(det: np.ndarray, ok: np.ndarray) -> float:
    """Largest over views of the 75th-percentile keypoint path extent / the person's median image height."""
    spans = []
    for v in range(det.shape[1]):
        okv = ok[:, v]
        if okv.sum() < 10:
            continue
        y = np.where(okv, det[:, v, :, 1], np.nan)
        with np.errstate(all="ignore"), _quiet():
            height = np.nanmedian(np.nanmax(y, axis=1) - np.nanmin(y, axis=1))
            xy = np.where(okv[..., None], det[:, v, :, :2], np.nan)
            ext = np.nanpercentile(xy, 95, axis=0) - np.nanpercentile(xy, 5, axis=0)  # (keypoint, 2)
            path = np.linalg.norm(ext, axis=-1)
            path = path[np.isfinite(path)]
        if path.size and height > 0:
            spans.append(float(np.percentile(path, 75) / height))
    return max(spans) if spans else 0.0


class _quiet:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *a):
        self._w.__exit__(*a)


@dataclass
class _Prepared:
    det: np.ndarray
    frames: np.ndarray
    xp: np.ndarray
    okp: np.ndarray
    scale: np.ndarray
    edges: list
    tree: list
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    keep: np.ndarray
    n_f: int
    n_k: int
    t0: float
    t_pairs: float
    t_chain: float
    t_ba: float


def _prepare(
    detections: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    sizes: np.ndarray,
    config: ExtrinsicsConfig | None = None,
    names: list[str] | None = None,
) -> _Prepared:
    """Correspondences, pair poses, the tree, the chained poses: everything before the bundle adjustment."""
    t0 = time.perf_counter()
    det = np.asarray(detections, np.float64)[:, :, list(config.keypoints)]
    n_frame, n_view = det.shape[:2]
    names = names or [str(i) for i in range(n_view)]
    if n_view < 2:
        raise CalibrationError(f"{n_view} camera: at least two are needed")
    K = np.asarray(K, np.float64)
    diag_scale = np.hypot(*np.asarray(sizes, np.float64).T) / config.reference_diagonal_px
    f = (K[:, 0, 0] + K[:, 1, 1]) / 2.0
    scale = f / diag_scale  # reference pixels per normalized unit

    xn_all, ok_all = normalized_observations(det, K, dist, config.min_confidence)
    seen2 = ok_all.any(axis=2).sum(axis=1) >= 2  # frames where >= 2 cameras see someone
    frames = np.flatnonzero(seen2)
    if len(frames) < config.min_frames:
        raise CalibrationError(
            f"only {len(frames)} frames show a person to two or more cameras (of {n_frame}); at least "
            f"{config.min_frames} are needed: record a longer sequence of someone walking through the volume"
        )
    span = _motion_span(det, ok_all)
    if span < config.min_motion:
        raise CalibrationError(
            f"degenerate motion: the keypoints move over {100 * span:.0f}% of the person's image height at most "
            f"(at least {100 * config.min_motion:.0f}% needed); record someone walking around the whole volume "
            "and moving their arms"
        )
    if len(frames) > config.max_frames:
        frames = frames[np.round(np.linspace(0, len(frames) - 1, config.max_frames)).astype(np.int64)]
    xn = xn_all[frames]  # (F, V, K, 2)
    ok = ok_all[frames]
    n_f, _, n_k = ok.shape
    # points = (frame, keypoint), flattened: (point, view, ...)
    xp = np.moveaxis(xn, 1, 2).reshape(n_f * n_k, n_view, 2)
    okp = np.moveaxis(ok, 1, 2).reshape(n_f * n_k, n_view)

    thresholds = config.ransac_threshold_px / scale
    t_pairs = time.perf_counter()
    edges = pairwise_poses(xp, okp, thresholds, config.min_shared)
    tree, comps = spanning_tree(n_view, edges)
    if len(comps) > 1:
        shared = {
            (min(a, b), max(a, b)): int((okp[:, a] & okp[:, b]).sum())
            for a in range(n_view)
            for b in range(n_view)
            if a != b
        }
        parts = "; ".join("{" + ", ".join(names[v] for v in c) + "}" for c in comps)
        best = max((shared[(min(a, b), max(a, b))] for c in comps[1:] for a in c for b in comps[0]), default=0)
        raise CalibrationError(
            f"cameras with no overlap: the camera graph splits into {parts} (the most correspondences between "
            f"the first group and the others: {best}, at least {config.min_shared} needed); record the person "
            "where these cameras see them at the same time"
        )
    t_chain = time.perf_counter()
    R, t = _chain(tree, xp, okp, n_view, scale, config)
    t_ba = time.perf_counter()
    X, keep = robust_triangulate(xp, okp, R, t, scale, 3.0 * config.outlier_px)
    return _Prepared(det, frames, xp, okp, scale, edges, tree, R, t, X, keep, n_f, n_k, t0, t_pairs, t_chain, t_ba)


def calibrate_from_people(
    detections: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    sizes: np.ndarray,
    config: ExtrinsicsConfig | None = None,
    names: list[str] | None = None,
    method: str = "analytic",
) -> PeopleCalibration:
    """Estimate every camera's pose from synchronized detections of people.

    Args:
        detections: (frame, view, keypoint, 3) pixel x, y, confidence (BODY_25 first: `config.keypoints` index it).
        K: (view, 3, 3) intrinsics. dist: (view, 5). sizes: (view, 2) image width, height.
        names: camera names for the messages (default: indices).
        method: the bundle adjustment's solver ("analytic", "schur", "sparsity", "dense": `tasks.calib.bundle`).

    Raises:
        CalibrationError: too few frames, a person who never moves, cameras that share no view.
    """
    config = config or ExtrinsicsConfig()
    p = _prepare(detections, K, dist, sizes, config, names)
    det, frames, xp, okp, scale, edges, tree = p.det, p.frames, p.xp, p.okp, p.scale, p.edges, p.tree
    R, t, X, keep, n_f, n_k = p.R, p.t, p.X, p.keep, p.n_f, p.n_k
    n_view = len(R)
    t0, t_pairs, t_chain, t_ba = p.t0, p.t_pairs, p.t_chain, p.t_ba

    # bundle adjustment rounds
    rounds = []
    root = tree[0].i
    for rnd in range(config.rounds):
        valid = keep.sum(axis=1) >= 2
        pts = np.flatnonzero(valid)
        remap = np.full(len(X), -1)
        remap[pts] = np.arange(len(pts))
        p_idx, v_idx = np.nonzero(keep & valid[:, None])
        res = bundle_adjust(
            R,
            t,
            X[pts],
            v_idx,
            remap[p_idx],
            xp[p_idx, v_idx],
            scale,
            fixed=(root,),
            scale_camera=tree[0].j,
            loss=config.loss,
            f_scale=config.loss_scale_px,
            max_nfev=config.max_nfev,
            method=method,
            ftol=config.ftol,
        )
        R, t = res.R, res.t
        X = np.full_like(X, np.nan)
        X[pts] = res.X
        med = float(np.median(res.residual))
        rounds.append(
            {
                "observations": len(p_idx),
                "points": len(pts),
                "median_px": med,
                "p90_px": float(np.percentile(res.residual, 90)),
                "seconds": res.seconds,
                "nfev": res.nfev,
            }
        )
        thr = max(config.outlier_px, 4.0 * med)
        if rnd + 1 < config.rounds:
            # re-admit every detection within the gate (outliers of the first guess may be good now)
            X, keep = robust_triangulate(xp, okp, R, t, scale, thr)
    _check_flatness(X, config)
    t_end = time.perf_counter()

    points = X.reshape(n_f, n_k, 3)
    used = np.moveaxis(keep.reshape(n_f, n_k, n_view), 2, 1)
    uv = det[frames][..., :2]  # (F, V, K, 2)
    err = reprojection_pixels(X, np.moveaxis(uv, 1, 2).reshape(n_f * n_k, n_view, 2), K, dist, R, t)
    err = np.moveaxis(err.reshape(n_f, n_k, n_view), 2, 1)
    err = np.where(used, err, np.nan)
    order = [(e.i, e.j) for e in tree]
    seconds = {"pairs": t_chain - t_pairs, "chain": t_ba - t_chain, "bundle": t_end - t_ba, "total": t_end - t0}
    return PeopleCalibration(R, t, frames, points, used, err, edges, order, rounds, seconds)


def _chain(tree: list[PairEdge], xp, okp, n_view, scale, config) -> tuple[np.ndarray, np.ndarray]:
    """Initial poses: the strongest edge fixes frame and unit, the others join along the tree."""
    R = np.tile(np.eye(3), (n_view, 1, 1))
    t = np.zeros((n_view, 3))
    first = tree[0]
    R[first.j], t[first.j] = first.R, first.t
    registered = {first.i, first.j}
    pending = list(tree[1:])
    while pending:
        k = next(n for n, e in enumerate(pending) if (e.i in registered) != (e.j in registered))
        e = pending.pop(k)
        if e.i in registered:
            p, c, Rpc, tpc = e.i, e.j, e.R, e.t
        else:  # invert: x_i = R^T x_j - R^T t
            p, c, Rpc, tpc = e.j, e.i, e.R.T, -e.R.T @ e.t
        reg = np.zeros(n_view, dtype=bool)
        reg[list(registered)] = True
        # points the registered cameras see (>= 2 of them), and that p and c both see
        both = okp[:, p] & okp[:, c] & (okp[:, reg].sum(axis=1) >= 2)
        sub_ok = okp[both] & reg[None]
        Xg, keep = robust_triangulate(xp[both], sub_ok, R, t, scale, 3.0 * config.outlier_px)
        # the same points from the pair alone, in p's frame with a unit baseline
        Rp2 = np.stack([np.eye(3), Rpc])
        tp2 = np.stack([np.zeros(3), tpc])
        Xp = triangulate_normalized(xp[both][:, [p, c]], np.ones((both.sum(), 2), bool), Rp2, tp2)
        depth_g = (Xg @ R[p].T + t[p])[:, 2]
        depth_p = Xp[:, 2]
        good = np.isfinite(depth_g) & np.isfinite(depth_p) & (depth_g > 0) & (depth_p > 0) & (keep.sum(1) >= 2)
        if good.sum() < 5:
            s = 1.0
        else:
            s = float(np.median(depth_g[good] / depth_p[good]))
        R[c] = Rpc @ R[p]
        t[c] = Rpc @ t[p] + s * tpc
        registered.add(c)
    return R, t


def _check_flatness(X: np.ndarray, config: ExtrinsicsConfig) -> None:
    Xf = X[np.all(np.isfinite(X), axis=1)]
    if len(Xf) < 10:
        raise CalibrationError(f"only {len(Xf)} points could be reconstructed: too few to calibrate from")
    sd = np.linalg.svd(Xf - Xf.mean(0), compute_uv=False) / np.sqrt(len(Xf))
    if sd[2] / sd[0] < config.min_flatness:
        raise CalibrationError(
            f"degenerate motion: the reconstructed keypoints lie nearly on a plane (spread ratio "
            f"{sd[2] / sd[0]:.3f} < {config.min_flatness}); record someone walking around the whole volume"
        )


def first_bundle_problem(detections, K, dist, sizes, config: ExtrinsicsConfig | None = None) -> dict:
    """The arguments of the first bundle-adjustment round of `calibrate_from_people` (for timing solvers on the
    same problem: `benchmarks/bench_calib.py`)."""
    config = config or ExtrinsicsConfig()
    p = _prepare(detections, K, dist, sizes, config)
    valid = p.keep.sum(axis=1) >= 2
    pts = np.flatnonzero(valid)
    remap = np.full(len(p.X), -1)
    remap[pts] = np.arange(len(pts))
    p_idx, v_idx = np.nonzero(p.keep & valid[:, None])
    return {
        "R0": p.R,
        "t0": p.t,
        "X0": p.X[pts],
        "cam": v_idx,
        "pt": remap[p_idx],
        "xn": p.xp[p_idx, v_idx],
        "scale": p.scale,
        "fixed": (p.tree[0].i,),
        "scale_camera": p.tree[0].j,
        "loss": config.loss,
        "f_scale": config.loss_scale_px,
    }


__all__ = [
    "first_bundle_problem",
    "CalibrationError",
    "PairEdge",
    "PeopleCalibration",
    "calibrate_from_people",
    "pairwise_poses",
    "robust_triangulate",
    "spanning_tree",
]
