"""Camera poses from a calibration board seen by two or more cameras at the same moments, optionally refined
with the people in the scene.

1. **Per view**: the board's pose in each camera that sees it (cv2.solvePnPGeneric, IPPE on the undistorted
   normalized corners, the better of its two planar solutions, refined by Levenberg-Marquardt). Views whose
   corners the pose leaves above `max_view_rms_px` are dropped.
2. **Camera graph**: a moment seen by cameras a and b gives their relative pose ``R_ab = R_b R_a^T``,
   ``t_ab = t_b - R_ab t_a``; over the moments a pair shares, the rotations are averaged (chordal mean, then the
   mean of those within 3 x the median angle of it) and the translations of the same moments averaged. The
   weight of the pair is how many moments agreed. The maximum spanning tree of the graph (the one of
   `tasks.calib.extrinsics`) chains the pairs from the camera with the most shared moments: no moment needs to
   show the board to every camera (as caliscope).
3. **Board poses**: each moment seen by two or more placed cameras gets the board's pose in the rig (the chordal
   mean over those cameras).
4. **Bundle adjustment** of the cameras and the board poses together (`tasks.calib.bundle` with rigid objects:
   the board's corners are known in its frame, metres, so the result is metric), in rounds that drop the views
   the previous round left with an RMS above max(`outlier_view_px`, 4 x the median view RMS).

`refine_with_people` then adds the people's body keypoints (triangulated with the board's cameras) as free
points to the same bundle adjustment: cameras, board poses and people points together, the board's corners
weighted by how much better they are located than the keypoints (the ratio of the two median residuals).

Frames: the result is in the frame of the root camera (identity pose), metres; `tasks.calib.world` turns it into
the world (`board_world_frame`: the board at a reference moment; or the floor from the people, the board's
scale kept).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from totalcapture.schemas.calibration import BoardExtrinsicsConfig, ExtrinsicsConfig
from totalcapture.tasks.calib.board import BoardView
from totalcapture.tasks.calib.bundle import RigidObjects, bundle_adjust
from totalcapture.tasks.calib.extrinsics import CalibrationError, PairEdge, robust_triangulate, spanning_tree
from totalcapture.tasks.calib.geometry import normalized_observations, reprojection_pixels, rotation_angle_deg
from totalcapture.tasks.geometry.camera import project_points, undistort_pixels
from totalcapture.tasks.geometry.rotations import nearest_rotation, rotvec_to_rotmat


@dataclass(frozen=True)
class BoardCalibration:
    """Camera poses and board poses from the board, in the root camera's frame, metres."""

    R: np.ndarray
    """(view, 3, 3) world-to-camera rotations (the root camera's frame)."""
    t: np.ndarray
    """(view, 3) translations, metres."""
    moments: list[str]
    """The moments (file names / frames) whose board poses were solved with, sorted."""
    Q: np.ndarray
    """(moment, 3, 3) board-to-rig rotations of those moments."""
    d: np.ndarray
    """(moment, 3) board-to-rig translations, metres."""
    reference: int
    """Index into `moments` of the reference moment (the world frame's board): the first seen by most cameras."""
    view_rms_px: dict
    """(camera index, moment) -> RMS reprojection error of that view after the bundle adjustment, pixels."""
    used: np.ndarray
    """(view,) number of board views of each camera in the final bundle adjustment."""
    dropped: dict
    """camera index -> number of its views dropped (pose fit or bundle-adjustment outliers)."""
    edges: list[PairEdge]
    """Camera pairs: `shared` moments both saw, `inliers` moments whose relative pose agreed."""
    tree: list[tuple[int, int]]
    root: int
    rounds: list[dict] = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    observations: dict = field(default_factory=dict)
    """The bundle adjustment's board observations: cam, obj (index into moments), P (obs, 3), xn (obs, 2), view
    keys (obs,) as (camera, moment); for `refine_with_people`."""


def _robust_mean_pose(Rs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average poses (n, 3, 3), (n, 3): the chordal mean, then the mean of those within 3 x the median angle (at
    least 0.5 deg) of it. Returns R, t and which agreed (n,) bool."""
    R = nearest_rotation(Rs.mean(axis=0))
    ang = rotation_angle_deg(Rs, R[None])
    ok = ang <= max(3.0 * float(np.median(ang)), 0.5)
    R = nearest_rotation(Rs[ok].mean(axis=0))
    return R, ts[ok].mean(axis=0), ok


def board_view_poses(
    views: list[dict[str, BoardView]], K: np.ndarray, dist: np.ndarray, max_rms_px: float
) -> tuple[dict, dict]:
    """The board's pose in every view: (camera, moment) -> (R (3, 3), t (3,), rms px) board -> camera, for the
    views whose PnP fit leaves an RMS <= max_rms_px; and camera -> how many were dropped."""
    import cv2

    poses, dropped = {}, {}
    for v, per in enumerate(views):
        dropped[v] = 0
        if not per:
            continue
        keys = sorted(per)
        uv = np.concatenate([per[k].image_points for k in keys]).astype(np.float64)
        xn_all = undistort_pixels(uv[None], K[v][None], dist[v][None])[0]
        split = np.cumsum([len(per[k].image_points) for k in keys])[:-1]
        f = (K[v, 0, 0] + K[v, 1, 1]) / 2.0
        for k, xn in zip(keys, np.split(xn_all, split)):
            obj = per[k].object_points.astype(np.float64)
            got = None
            if len(obj) >= 4:
                n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, xn, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
                if n:
                    i = int(np.argmin(np.asarray(errs).ravel()))
                    r, tt = cv2.solvePnPRefineLM(obj, xn, np.eye(3), None, rvecs[i].copy(), tvecs[i].copy())
                    R = rotvec_to_rotmat(r.reshape(3))
                    Xc = obj @ R.T + tt.reshape(3)
                    rms = float(f * np.sqrt(np.mean(np.sum((Xc[:, :2] / Xc[:, 2:3] - xn) ** 2, axis=1))))
                    if np.all(Xc[:, 2] > 0) and rms <= max_rms_px:
                        got = (R, tt.reshape(3).astype(np.float64), rms)
            if got is None:
                dropped[v] += 1
            else:
                poses[(v, k)] = got
    return poses, dropped


def _pair_edges(poses: dict, n_view: int, min_shared: int) -> list[PairEdge]:
    by_moment: dict[str, list[int]] = {}
    for v, k in poses:
        by_moment.setdefault(k, []).append(v)
    edges = []
    for a in range(n_view):
        for b in range(a + 1, n_view):
            ks = sorted(k for k, vs in by_moment.items() if a in vs and b in vs)
            if len(ks) < min_shared:
                continue
            Ra = np.stack([poses[(a, k)][0] for k in ks])
            ta = np.stack([poses[(a, k)][1] for k in ks])
            Rb = np.stack([poses[(b, k)][0] for k in ks])
            tb = np.stack([poses[(b, k)][1] for k in ks])
            Rab = Rb @ np.swapaxes(Ra, 1, 2)
            tab = tb - np.einsum("nij,nj->ni", Rab, ta)
            R, t, ok = _robust_mean_pose(Rab, tab)
            edges.append(PairEdge(a, b, len(ks), int(ok.sum()), R, t))
    return edges


def _chain(tree: list[PairEdge], n_view: int, root: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses of every camera from the tree's relative poses (x_j = R x_i + t), the root at the identity."""
    R = np.tile(np.eye(3), (n_view, 1, 1))
    t = np.zeros((n_view, 3))
    placed = {root}
    pending = list(tree)
    while pending:
        k = next(n for n, e in enumerate(pending) if (e.i in placed) != (e.j in placed))
        e = pending.pop(k)
        if e.i in placed:
            p, c, Rpc, tpc = e.i, e.j, e.R, e.t
        else:
            p, c, Rpc, tpc = e.j, e.i, e.R.T, -e.R.T @ e.t
        R[c] = Rpc @ R[p]
        t[c] = Rpc @ t[p] + tpc
        placed.add(c)
    return R, t


def _explain_split(views, poses, comps, names, min_shared) -> str:
    """The error for a camera graph in pieces: a camera that never sees the board with another one, by name and
    with its count, else the groups."""
    by_moment: dict[str, set[int]] = {}
    for v, k in poses:
        by_moment.setdefault(k, set()).add(v)
    lonely = []
    for c in comps:
        for v in c:
            n_views = sum(1 for (w, _) in poses if w == v)
            shared = sum(1 for vs in by_moment.values() if v in vs and len(vs) > 1)
            if shared == 0:
                lonely.append((v, n_views, len(views[v])))
    if lonely:
        parts = [
            f"camera {names[v]} sees the board in {n} views ({tried} found), none at the same moment as another camera"
            for v, n, tried in lonely
        ]
        return "; ".join(parts) + (
            " (moments are matched by file name, or the frame of a video): record views of the board that it "
            "and a neighbouring camera see at once"
        )
    groups = "; ".join("{" + ", ".join(names[v] for v in c) + "}" for c in comps)
    return (
        f"the board views split the cameras into {groups} (a pair needs {min_shared} moment(s) seen by both): "
        "record views of the board that cameras of both groups see at once"
    )


def calibrate_from_board(
    views: list[dict[str, BoardView]],
    K: np.ndarray,
    dist: np.ndarray,
    sizes: np.ndarray,
    config: BoardExtrinsicsConfig | None = None,
    names: list[str] | None = None,
) -> BoardCalibration:
    """Camera poses from board views seen by several cameras at the same moments.

    Args:
        views: per camera, moment -> the board in that camera at that moment (`tasks.calib.board.detect_board`
            with `oriented=True`: the corners in the order every camera agrees on). Moments are any keys that
            are equal across cameras for the same instant (file names, frame numbers).
        K: (view, 3, 3) intrinsics; dist: (view, 5); sizes: (view, 2) image width, height.
        names: camera names for the messages.

    Raises:
        CalibrationError: fewer than two cameras with board views, a camera that never sees the board at the
            same moment as another one, a camera graph in pieces.
    """
    config = config or BoardExtrinsicsConfig()
    t0 = time.perf_counter()
    n_view = len(views)
    names = names or [str(i) for i in range(n_view)]
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64)
    with_views = [v for v in range(n_view) if views[v]]
    if len(with_views) < 2:
        raise CalibrationError(
            f"board views from {len(with_views)} camera(s) ({', '.join(names[v] for v in with_views) or 'none'}); "
            "camera poses from a board need at least two cameras seeing it at the same moments"
        )
    diag_scale = np.hypot(*np.asarray(sizes, np.float64).T) / config.reference_diagonal_px
    f = (K[:, 0, 0] + K[:, 1, 1]) / 2.0
    scale = f / diag_scale  # reference pixels per normalized unit
    poses, dropped = board_view_poses(views, K, dist, config.max_view_rms_px)
    edges = _pair_edges(poses, n_view, config.min_shared_views)
    tree, comps = spanning_tree(n_view, edges)
    if len(comps) > 1:
        raise CalibrationError(_explain_split(views, poses, comps, names, config.min_shared_views))
    degree = np.zeros(n_view)
    for e in edges:
        degree[[e.i, e.j]] += e.inliers
    root = int(np.argmax(degree))
    R, t = _chain(tree, n_view, root)
    t_chain = time.perf_counter()

    # board poses of the moments seen by two or more cameras, in the rig
    by_moment: dict[str, list[int]] = {}
    for v, k in poses:
        by_moment.setdefault(k, []).append(v)
    moments = sorted(k for k, vs in by_moment.items() if len(vs) >= 2)
    Q = np.zeros((len(moments), 3, 3))
    d = np.zeros((len(moments), 3))
    for m, k in enumerate(moments):
        vs = sorted(by_moment[k])
        Qs = np.stack([R[v].T @ poses[(v, k)][0] for v in vs])
        ds = np.stack([R[v].T @ (poses[(v, k)][1] - t[v]) for v in vs])
        Q[m], d[m], _ = _robust_mean_pose(Qs, ds)
    counts = np.array([len(by_moment[k]) for k in moments])
    reference = int(np.flatnonzero(counts == counts.max())[0])
    if config.world_moment is not None:
        if config.world_moment not in m_index(moments):
            raise CalibrationError(
                f"world moment {config.world_moment!r}: not among the moments at least two cameras saw the board "
                f"({', '.join(moments[:8])}{', ...' if len(moments) > 8 else ''})"
            )
        reference = m_index(moments)[config.world_moment]

    # observations: every corner of the views of those moments
    keys = [(v, k) for k in moments for v in sorted(by_moment[k])]
    m_of = {k: m for m, k in enumerate(moments)}
    cam = np.concatenate([np.full(len(views[v][k].image_points), v) for v, k in keys])
    obj = np.concatenate([np.full(len(views[v][k].image_points), m_of[k]) for v, k in keys])
    view_id = np.concatenate([np.full(len(views[v][k].image_points), i) for i, (v, k) in enumerate(keys)])
    P = np.concatenate([views[v][k].object_points for v, k in keys]).astype(np.float64)
    uv = np.concatenate([views[v][k].image_points for v, k in keys]).astype(np.float64)
    xn = np.zeros_like(uv)
    for v in range(n_view):
        sel = cam == v
        if sel.any():
            xn[sel] = undistort_pixels(uv[sel][None], K[v][None], dist[v][None])[0]

    rounds = []
    keep = np.ones(len(keys), bool)
    empty = np.zeros((0, 3))
    none = np.zeros(0, np.int64)
    for rnd in range(config.rounds):
        o = keep[view_id]
        objs = RigidObjects(Q, d, cam[o], obj[o], P[o], xn[o])
        res = bundle_adjust(
            R,
            t,
            empty,
            none,
            none,
            np.zeros((0, 2)),
            scale,
            fixed=(root,),
            scale_camera=None,
            loss=config.loss,
            f_scale=config.loss_scale_px,
            max_nfev=config.max_nfev,
            objects=objs,
            ftol=config.ftol,
        )
        R, t, Q, d = res.R, res.t, res.Q, res.d
        # view RMS in the image's own pixels (all views, also the ones left out, to re-admit them)
        err = board_errors(R, t, Q, d, cam, obj, P, uv, K, dist)
        view_rms = np.sqrt(np.bincount(view_id, err**2, len(keys)) / np.bincount(view_id, minlength=len(keys)))
        med = float(np.median(view_rms[keep]))
        rounds.append(
            {
                "views": int(keep.sum()),
                "observations": int(o.sum()),
                "median_view_rms_px": med,
                "max_view_rms_px": float(view_rms[keep].max()),
                "seconds": res.seconds,
                "nfev": res.nfev,
            }
        )
        if rnd + 1 < config.rounds:
            new_keep = view_rms <= max(config.outlier_view_px, 4.0 * med)
            # a moment needs two views, every camera one
            if np.array_equal(new_keep, keep) or not _still_connected(keys, new_keep, n_view):
                break
            keep = new_keep
    for i in np.flatnonzero(~keep):
        dropped[keys[i][0]] += 1
    used = np.bincount([v for (v, _), k in zip(keys, keep) if k], minlength=n_view)
    t_end = time.perf_counter()
    o = keep[view_id]
    return BoardCalibration(
        R,
        t,
        moments,
        Q,
        d,
        reference,
        {keys[i]: float(view_rms[i]) for i in range(len(keys)) if keep[i]},
        used,
        dropped,
        edges,
        [(e.i, e.j) for e in tree],
        root,
        rounds,
        {"poses_and_graph": t_chain - t0, "bundle": t_end - t_chain, "total": t_end - t0},
        {"cam": cam[o], "obj": obj[o], "P": P[o], "xn": xn[o], "uv": uv[o], "scale": scale},
    )


def m_index(moments: list[str]) -> dict[str, int]:
    return {k: m for m, k in enumerate(moments)}


def _still_connected(keys, keep, n_view) -> bool:
    by_moment: dict[str, list[int]] = {}
    for (v, k), ok in zip(keys, keep):
        if ok:
            by_moment.setdefault(k, []).append(v)
    edges = [PairEdge(a, b, 1, 1, np.eye(3), np.zeros(3)) for vs in by_moment.values() for a in vs for b in vs if a < b]
    return len(spanning_tree(n_view, edges)[1]) == 1 and all(len(vs) >= 2 for vs in by_moment.values())


def board_errors(R, t, Q, d, cam, obj, P, uv, K, dist) -> np.ndarray:
    """(obs,) distance in the (distorted) image between the projected board corners and the detections, px."""
    Xw = np.einsum("nij,nj->ni", Q[obj], P) + d[obj]
    err = np.zeros(len(cam))
    for v in np.unique(cam):
        sel = cam == v
        proj = project_points(Xw[sel], K[v][None], dist[v][None], R[v][None], t[v][None]).uv[0]
        err[sel] = np.linalg.norm(proj - uv[sel], axis=1)
    return err


@dataclass(frozen=True)
class JointCalibration:
    """The board's calibration refined with the people: cameras, board poses and people points together."""

    R: np.ndarray
    t: np.ndarray
    Q: np.ndarray
    d: np.ndarray
    frames: np.ndarray
    """(frame_used,) indices into the detections' frame axis."""
    points: np.ndarray
    """(frame_used, keypoint, 3) people points, metres, the root camera's frame."""
    used: np.ndarray
    """(frame_used, view, keypoint) bool: the people observations kept."""
    residual_px: np.ndarray
    """(frame_used, view, keypoint) reprojection error of the people observations used, pixels (NaN elsewhere)."""
    board_weight: float
    """The weight of the board's residuals relative to the keypoints'."""
    board_median_px: float
    """Median reprojection error of the board's corners after the joint adjustment, pixels."""
    rounds: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def refine_with_people(
    board: BoardCalibration,
    detections: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    sizes: np.ndarray,
    config: ExtrinsicsConfig | None = None,
    board_config: BoardExtrinsicsConfig | None = None,
) -> JointCalibration:
    """The board's calibration refined with the people's body keypoints: the keypoints seen by two or more
    cameras are triangulated with the board's cameras, then one bundle adjustment of cameras, board poses and
    people points, in `config.rounds` rounds that re-triangulate the people and drop their outliers.

    Args:
        board: `calibrate_from_board`'s result (same cameras, same order).
        detections: (frame, view, keypoint, 3) pixel x, y, confidence (BODY_25 first).
        K, dist, sizes: as `calibrate_from_board`.

    Raises:
        CalibrationError: fewer than `config.min_frames` frames showing a person to two cameras.
    """
    config = config or ExtrinsicsConfig()
    bcfg = board_config or BoardExtrinsicsConfig()
    t0 = time.perf_counter()
    det = np.asarray(detections, np.float64)[:, :, list(config.keypoints)]
    n_view = det.shape[1]
    K = np.asarray(K, np.float64)
    scale = board.observations["scale"]
    xn_all, ok_all = normalized_observations(det, K, dist, config.min_confidence)
    frames = np.flatnonzero(ok_all.any(axis=2).sum(axis=1) >= 2)
    if len(frames) < config.min_frames:
        raise CalibrationError(
            f"only {len(frames)} frames show a person to two or more cameras (of {det.shape[0]}); at least "
            f"{config.min_frames} are needed to refine the board's calibration with the people"
        )
    if len(frames) > config.max_frames:
        frames = frames[np.round(np.linspace(0, len(frames) - 1, config.max_frames)).astype(np.int64)]
    xn, ok = xn_all[frames], ok_all[frames]
    n_f, _, n_k = ok.shape
    xp = np.moveaxis(xn, 1, 2).reshape(n_f * n_k, n_view, 2)
    okp = np.moveaxis(ok, 1, 2).reshape(n_f * n_k, n_view)
    R, t, Q, d = board.R, board.t, board.Q, board.d
    ob = board.observations
    # the board's residual level relative to the keypoints' (reference pixels): their weight
    b_res = np.linalg.norm(_normalized_residual(R, t, Q, d, ob) * scale[ob["cam"], None], axis=1)
    X, keep = robust_triangulate(xp, okp, R, t, scale, 3.0 * config.outlier_px)
    rounds = []
    weight = 1.0
    for rnd in range(config.rounds):
        valid = keep.sum(axis=1) >= 2
        pts = np.flatnonzero(valid)
        remap = np.full(len(X), -1)
        remap[pts] = np.arange(len(pts))
        p_idx, v_idx = np.nonzero(keep & valid[:, None])
        if rnd == 0:
            Xc = np.einsum("nij,nj->ni", R[v_idx], X[pts][remap[p_idx]]) + t[v_idx]
            k_res = scale[v_idx] * np.linalg.norm(Xc[:, :2] / Xc[:, 2:3] - xp[p_idx, v_idx], axis=1)
            weight = float(np.clip(np.median(k_res) / max(np.median(b_res), 1e-9), 1.0, bcfg.max_board_weight))
        objs = RigidObjects(Q, d, ob["cam"], ob["obj"], ob["P"], ob["xn"], weight)
        res = bundle_adjust(
            R,
            t,
            X[pts],
            v_idx,
            remap[p_idx],
            xp[p_idx, v_idx],
            scale,
            fixed=(board.root,),
            scale_camera=None,
            loss=config.loss,
            f_scale=config.loss_scale_px,
            max_nfev=config.max_nfev,
            objects=objs,
            ftol=config.ftol,
        )
        R, t, Q, d = res.R, res.t, res.Q, res.d
        X = np.full_like(X, np.nan)
        X[pts] = res.X
        med = float(np.median(res.residual))
        rounds.append(
            {
                "observations": len(p_idx),
                "points": len(pts),
                "median_px": med,
                "board_median_px": float(np.median(res.object_residual)),
                "board_weight": weight,
                "seconds": res.seconds,
                "nfev": res.nfev,
            }
        )
        if rnd + 1 < config.rounds:
            X, keep = robust_triangulate(xp, okp, R, t, scale, max(config.outlier_px, 4.0 * med))
    points = X.reshape(n_f, n_k, 3)
    used = np.moveaxis(keep.reshape(n_f, n_k, n_view), 2, 1)
    uv = det[frames][..., :2]
    err = reprojection_pixels(X, np.moveaxis(uv, 1, 2).reshape(n_f * n_k, n_view, 2), K, dist, R, t)
    err = np.where(used, np.moveaxis(err.reshape(n_f, n_k, n_view), 2, 1), np.nan)
    b_err = board_errors(R, t, Q, d, ob["cam"], ob["obj"], ob["P"], ob["uv"], K, dist)
    return JointCalibration(
        R, t, Q, d, frames, points, used, err, weight, float(np.median(b_err)), rounds, time.perf_counter() - t0
    )


def _normalized_residual(R, t, Q, d, ob) -> np.ndarray:
    Xw = np.einsum("nij,nj->ni", Q[ob["obj"]], ob["P"]) + d[ob["obj"]]
    Xc = np.einsum("nij,nj->ni", R[ob["cam"]], Xw) + t[ob["cam"]]
    return Xc[:, :2] / Xc[:, 2:3] - ob["xn"]


__all__ = [
    "BoardCalibration",
    "JointCalibration",
    "board_errors",
    "board_view_poses",
    "calibrate_from_board",
    "refine_with_people",
]
