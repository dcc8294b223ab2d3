"""Rotation conversions and their derivatives (roma-style names: ``source_to_target``).

Conventions, stated once: rotation matrices act on column vectors (``x' = R @ x``); a rotation vector ``r`` is
``angle * unit_axis`` in radians (right-hand rule); ``euler_xyz`` angles ``(a, b, c)`` are *intrinsic* X-Y-Z:
``R = R_x(a) @ R_y(b) @ R_z(c)``. Every function takes any number of leading batch dimensions ``...`` and keeps
the input floating dtype (float32 stays float32; integers become float64). Derivatives are returned with the
parameter component first: ``d[..., c, :, :] = dR / d p_c``.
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


def rotmat_to_rotvec(rotmat: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of rotation matrices, via a robust (Shepperd) quaternion.

    rotmat: (..., 3, 3) rotation matrices. Returns (..., 3) radians.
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
    v = q[:, :3]
    sin_half = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, q[:, 3])
    # angle / sin(angle/2) -> 2 as the angle -> 0
    small = sin_half < 1e-7
    scale = np.where(small, 2.0 / np.maximum(q[:, 3], 1e-30), angle / np.where(small, 1.0, sin_half))
    return (v * scale[:, None]).reshape(*shape, 3)
