"""Rotations, the project's one module for them: conversions between rotation vectors, matrices, quaternions and
Euler angles, their derivatives, and the Procrustes (Kabsch / Umeyama) alignment of point sets. roma-style names:
``source_to_target``. Euler angles in an arbitrary axis order (for file formats such as BVH) go through scipy's
`Rotation`; everything the solvers differentiate is written out here.

Conventions, stated once: rotation matrices act on column vectors (``x' = R @ x``); a rotation vector ``r`` is
``angle * unit_axis`` in radians (right-hand rule); ``euler_xyz`` angles ``(a, b, c)`` are *intrinsic* X-Y-Z:
``R = R_x(a) @ R_y(b) @ R_z(c)``. Every function takes any number of leading batch dimensions ``...`` and keeps
the input floating dtype (float32 stays float32; integers become float64). Derivatives are returned with the
parameter component first: ``d[..., c, :, :] = dR / d p_c``. Quaternions are (x, y, z, w), scalar last (glTF's and
scipy's order).
"""

from __future__ import annotations

import numpy as np

# Below this angle the Rodrigues coefficients use their Taylor series (the closed forms lose digits there).
_SMALL_ANGLE = 0.05


def _float(x: np.ndarray, name: str, last: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x)
    if x.shape[x.ndim - len(last) :] != last or x.ndim < len(last):
        raise ValueError(f"{name}: shape {x.shape}, expected (..., {', '.join(map(str, last))})")
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    return x


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix [v]_x."""
    z = np.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], axis=-2)


_EPS_SKEW = _skew(np.eye(3))  # (3, 3, 3): _EPS_SKEW[c] = [e_c]_x


def _rodrigues_coefficients(theta2: np.ndarray, with_derivative: bool):
    """a = sin t / t, b = (1 - cos t) / t^2 and (optionally) a'(t)/t, b'(t)/t, from theta2 = t^2."""
    t = np.sqrt(theta2)
    small = t < _SMALL_ANGLE
    ts = np.where(small, 1.0, t)  # safe denominator
    s, c = np.sin(ts), np.cos(ts)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, s / ts)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - c) / ts**2)
    if not with_derivative:
        return a, b
    da = np.where(small, -1.0 / 3.0 + theta2 / 30.0 - theta2**2 / 840.0, (ts * c - s) / ts**3)
    db = np.where(small, -1.0 / 12.0 + theta2 / 180.0 - theta2**2 / 6720.0, (ts * s - 2.0 * (1.0 - c)) / ts**4)
    return a, b, da, db


def rotvec_to_rotmat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (Rodrigues).

    rotvec: (..., 3) radians. Returns (..., 3, 3).
    """
    r = _float(rotvec, "rotvec", (3,))
    a, b = _rodrigues_coefficients(np.einsum("...i,...i->...", r, r), False)
    k = _skew(r)
    eye = np.eye(3, dtype=r.dtype)
    # R = I + a K + b K^2, K = [r]_x (unnormalised axis)
    return (eye + a[..., None, None] * k + b[..., None, None] * (k @ k)).astype(r.dtype, copy=False)


def rotvec_to_rotmat_derivative(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices and their derivatives w.r.t. the rotation vector, exact at and near angle 0.

    rotvec: (..., 3) radians. Returns R (..., 3, 3) and dR (..., 3, 3, 3) with dR[..., c, :, :] = dR / dr_c.
    """
    r = _float(rotvec, "rotvec", (3,))
    a, b, da, db = _rodrigues_coefficients(np.einsum("...i,...i->...", r, r), True)
    k = _skew(r)
    k2 = k @ k
    eye = np.eye(3, dtype=r.dtype)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    e = _EPS_SKEW.astype(r.dtype)  # (3, 3, 3) [e_c]_x
    ek = np.einsum("cij,...jk->...cik", e, k)  # (..., c, 3, 3) E_c K
    ke = np.einsum("...ij,cjk->...cik", k, e)  # (..., c, 3, 3) K E_c
    # dR/dr_c = (a'/t) r_c K + a E_c + (b'/t) r_c K^2 + b (E_c K + K E_c)
    d = (
        (da[..., None] * r)[..., :, None, None] * k[..., None, :, :]
        + a[..., None, None, None] * e
        + (db[..., None] * r)[..., :, None, None] * k2[..., None, :, :]
        + b[..., None, None, None] * (ek + ke)
    )
    return rot.astype(r.dtype, copy=False), d.astype(r.dtype, copy=False)


def _axis_rotations(angles: np.ndarray):
    """Per-axis rotation matrices R_x(a), R_y(b), R_z(c) and their derivatives, each (..., 3, 3)."""
    c, s = np.cos(angles), np.sin(angles)
    o, z = np.ones_like(c[..., 0]), np.zeros_like(c[..., 0])

    def mat(rows):
        return np.stack([np.stack(r, -1) for r in rows], -2)

    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    sx, sy, sz = s[..., 0], s[..., 1], s[..., 2]
    rx = mat([[o, z, z], [z, cx, -sx], [z, sx, cx]])
    ry = mat([[cy, z, sy], [z, o, z], [-sy, z, cy]])
    rz = mat([[cz, -sz, z], [sz, cz, z], [z, z, o]])
    drx = mat([[z, z, z], [z, -sx, -cx], [z, cx, -sx]])
    dry = mat([[-sy, z, cy], [z, z, z], [-cy, z, -sy]])
    drz = mat([[-sz, -cz, z], [cz, -sz, z], [z, z, z]])
    return (rx, ry, rz), (drx, dry, drz)


def euler_xyz_to_rotmat(euler_xyz: np.ndarray) -> np.ndarray:
    """Rotation matrices of intrinsic X-Y-Z Euler angles, R = R_x(a) R_y(b) R_z(c).

    euler_xyz: (..., 3) radians. Returns (..., 3, 3).
    """
    e = _float(euler_xyz, "euler_xyz", (3,))
    (rx, ry, rz), _ = _axis_rotations(e)
    return rx @ ry @ rz


def euler_xyz_to_rotmat_derivative(euler_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices of intrinsic X-Y-Z Euler angles and their derivatives.

    euler_xyz: (..., 3) radians. Returns R (..., 3, 3) and dR (..., 3, 3, 3), dR[..., c, :, :] = dR / de_c.
    """
    e = _float(euler_xyz, "euler_xyz", (3,))
    (rx, ry, rz), (drx, dry, drz) = _axis_rotations(e)
    ryz = ry @ rz
    d = np.stack([drx @ ryz, rx @ dry @ rz, rx @ ry @ drz], axis=-3)
    return rx @ ryz, d


def rotmat_to_quat(rotmat: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w), w >= 0, of rotation matrices, by Shepperd's method (the largest of the trace
    and the diagonal picks the stable branch).

    rotmat: (..., 3, 3) rotation matrices. Returns (..., 4).
    """
    m = _float(rotmat, "rotmat", (3, 3))
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    choice = np.argmax(np.concatenate([diag, tr[:, None]], -1), -1)  # 3 -> trace largest
    q = np.empty((m.shape[0], 4), dtype=m.dtype)  # (x, y, z, w)
    # trace branch
    sel = choice == 3
    q[sel, 3] = 1.0 + tr[sel]
    q[sel, 0] = m[sel, 2, 1] - m[sel, 1, 2]
    q[sel, 1] = m[sel, 0, 2] - m[sel, 2, 0]
    q[sel, 2] = m[sel, 1, 0] - m[sel, 0, 1]
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        sel = choice == i
        q[sel, i] = 1.0 - tr[sel] + 2.0 * m[sel, i, i]
        q[sel, j] = m[sel, j, i] + m[sel, i, j]
        q[sel, k] = m[sel, k, i] + m[sel, i, k]
        q[sel, 3] = m[sel, k, j] - m[sel, j, k]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    return q.reshape(*shape, 4)


def quat_to_rotmat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions (x, y, z, w) (normalised first).

    quat: (..., 4). Returns (..., 3, 3).
    """
    q = _float(quat, "quat", (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def rotmat_to_rotvec(rotmat: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of rotation matrices, via a robust (Shepperd) quaternion.

    rotmat: (..., 3, 3) rotation matrices. Returns (..., 3) radians.
    """
    m = _float(rotmat, "rotmat", (3, 3))
    shape = m.shape[:-2]
    q = rotmat_to_quat(m).reshape(-1, 4)
    v = q[:, :3]
    sin_half = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, q[:, 3])
    # angle / sin(angle/2) -> 2 as the angle -> 0
    small = sin_half < 1e-7
    scale = np.where(small, 2.0 / np.maximum(q[:, 3], 1e-30), angle / np.where(small, 1.0, sin_half))
    return (v * scale[:, None]).reshape(*shape, 3)


def rotmat_to_euler_xyz(rotmat: np.ndarray) -> np.ndarray:
    """Intrinsic X-Y-Z Euler angles (the inverse of `euler_xyz_to_rotmat`), b in [-pi/2, pi/2]; at gimbal lock
    (|b| = pi/2) the whole remaining rotation goes to a and c = 0.

    rotmat: (..., 3, 3). Returns (..., 3) radians.
    """
    m = _float(rotmat, "rotmat", (3, 3))
    # R = R_x(a) R_y(b) R_z(c): R[0, 2] = sin b, R[1, 2] = -sin a cos b, R[2, 2] = cos a cos b,
    # R[0, 1] = -cos b sin c, R[0, 0] = cos b cos c
    b = np.arcsin(np.clip(m[..., 0, 2], -1.0, 1.0))
    lock = np.abs(m[..., 0, 2]) > 1.0 - 1e-12
    a = np.where(lock, np.arctan2(m[..., 2, 1], m[..., 1, 1]), np.arctan2(-m[..., 1, 2], m[..., 2, 2]))
    c = np.where(lock, 0.0, np.arctan2(-m[..., 0, 1], m[..., 0, 0]))
    return np.stack([a, b, c], -1)


def rotmat_to_euler(rotmat: np.ndarray, order: str, degrees: bool = False) -> np.ndarray:
    """Euler angles in any axis order, scipy's convention (upper case: intrinsic, lower case: extrinsic), for
    formats that name their own order (BVH). rotmat: (..., 3, 3). Returns (..., 3)."""
    from scipy.spatial.transform import Rotation

    m = _float(rotmat, "rotmat", (3, 3))
    out = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_euler(order, degrees=degrees)
    return out.reshape(*m.shape[:-2], 3)


def euler_to_rotmat(angles: np.ndarray, order: str, degrees: bool = False) -> np.ndarray:
    """Rotation matrices of Euler angles in any axis order (scipy's convention, as `rotmat_to_euler`).

    angles: (..., len(order)). Returns (..., 3, 3).
    """
    from scipy.spatial.transform import Rotation

    a = np.asarray(angles, dtype=np.float64)
    out = Rotation.from_euler(order, a.reshape(-1, len(order)), degrees=degrees).as_matrix()
    return out.reshape(*a.shape[:-1], 3, 3)


def rodrigues_flat(r: np.ndarray, with_derivative: bool):
    """R (n, 3, 3) and optionally dR (n, 3, 3, 3) of rotation vectors r (n, 3): the formulas of
    `rotvec_to_rotmat_derivative` for one flat batch, with K^2 = r r^T - |r|^2 I written out (the skinning's hot
    path; None instead of dR without the derivative)."""
    theta2 = np.einsum("ni,ni->n", r, r)
    coef = _rodrigues_coefficients(theta2, with_derivative)
    a, b = coef[0], coef[1]
    n = r.shape[0]
    k = np.zeros((n, 9))
    k[:, 1], k[:, 2], k[:, 3] = -r[:, 2], r[:, 1], r[:, 2]
    k[:, 5], k[:, 6], k[:, 7] = -r[:, 0], -r[:, 1], r[:, 0]
    k = k.reshape(n, 3, 3)  # [r]_x
    eye = np.eye(3)
    k2 = r[:, :, None] * r[:, None, :] - theta2[:, None, None] * eye  # [r]_x^2 = r r^T - |r|^2 I
    rot = eye + a[:, None, None] * k + b[:, None, None] * k2
    if not with_derivative:
        return rot, None
    da, db = coef[2], coef[3]
    # E_c K + K E_c = r e_c^T + e_c r^T - 2 r_c I, indexed [n, c, i, j]
    sym = (
        r[:, None, :, None] * eye[None, :, None, :]
        + eye[None, :, :, None] * r[:, None, None, :]
        - 2.0 * r[:, :, None, None] * eye[None, None]
    )
    # dR/dr_c = (a'/t) r_c K + a E_c + (b'/t) r_c K^2 + b (E_c K + K E_c)
    d = (
        (da[:, None] * r)[:, :, None, None] * k[:, None]
        + a[:, None, None, None] * _EPS_SKEW[None]
        + (db[:, None] * r)[:, :, None, None] * k2[:, None]
        + b[:, None, None, None] * sym
    )
    return rot, d


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest each matrix in the Frobenius norm (U diag(1, 1, det) V^T of its SVD): the chordal
    mean of rotations when given their average. matrix: (..., 3, 3). Returns (..., 3, 3)."""
    m = _float(matrix, "matrix", (3, 3)).astype(np.float64, copy=False)
    u, _, vt = np.linalg.svd(m)
    fix = np.ones(m.shape[:-1])
    fix[..., 2] = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    return (u * fix[..., None, :]) @ vt


def procrustes(src: np.ndarray, dst: np.ndarray, with_scale: bool = False):
    """The rigid motion (Kabsch) or similarity (Umeyama 1991) minimising sum |s R src + t - dst|^2, never a
    reflection.

    src, dst: (..., n, 3) corresponding points (n >= 3 for a unique answer). Returns scale (...,) (1 without
    `with_scale`), R (..., 3, 3) and t (..., 3): ``dst ≈ scale * src @ R.T + t``; the singular values (..., 3) of
    the cross-covariance come back too (small second value: collinear points, the rotation is not determined).
    """
    src = _float(src, "src", (3,)).astype(np.float64, copy=False)
    dst = _float(dst, "dst", (3,)).astype(np.float64, copy=False)
    if src.shape != dst.shape or src.ndim < 2:
        raise ValueError(f"src / dst: shapes {src.shape} / {dst.shape}, expected equal (..., n, 3)")
    mu_s, mu_d = src.mean(-2), dst.mean(-2)
    a, b = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    cov = np.swapaxes(b, -1, -2) @ a  # (..., 3, 3) sum_n b_n a_n^T
    u, sing, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones(sing.shape)
    fix[..., 2] = np.where(d < 0, -1.0, 1.0)
    rot = (u * fix[..., None, :]) @ vt  # U diag(1, 1, d) V^T
    if with_scale:
        var = (a**2).sum((-1, -2))
        scale = np.where(var > 0, (sing * fix).sum(-1) / np.where(var > 0, var, 1.0), 1.0)  # coincident: 1
    else:
        scale = np.ones(sing.shape[:-1])
    t = mu_d - scale[..., None] * np.einsum("...ij,...j->...i", rot, mu_s)
    return scale, rot, t, sing
