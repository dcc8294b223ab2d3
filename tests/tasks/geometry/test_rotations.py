"""Property tests of tasks.geometry.rotations: validity, round trips, derivatives, tiny/huge angles, dtypes, batch shapes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from totalcapture.tasks.geometry.rotations import (
    euler_to_rotmat,
    euler_xyz_to_rotmat,
    euler_xyz_to_rotmat_derivative,
    nearest_rotation,
    procrustes,
    quat_to_rotmat,
    rodrigues_flat,
    rotmat_to_euler,
    rotmat_to_euler_xyz,
    rotmat_to_quat,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    rotvec_to_rotmat_derivative,
)

RNG = np.random.default_rng(0)


def _random_rotvecs(shape, max_angle=np.pi):
    axis = RNG.normal(size=(*shape, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * RNG.uniform(0, max_angle, size=(*shape, 1))


@pytest.mark.parametrize("shape", [(), (5,), (2, 3, 4)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_rotvec_to_rotmat_is_rotation_and_matches_scipy(shape, dtype):
    r = _random_rotvecs(shape).astype(dtype)
    rot = rotvec_to_rotmat(r)
    assert rot.shape == (*shape, 3, 3) and rot.dtype == dtype
    tol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=tol)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=tol)
    ref = Rotation.from_rotvec(r.reshape(-1, 3).astype(np.float64)).as_matrix().reshape(rot.shape)
    np.testing.assert_allclose(rot, ref, atol=tol)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 0.049, 0.051, 1.0, 3.0, np.pi - 1e-9])
def test_rotvec_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    r = axis * angle
    back = rotmat_to_rotvec(rotvec_to_rotmat(r))
    if angle > np.pi - 1e-6:  # r and -r are the same rotation at pi
        back = back if back @ r > 0 else -back
    np.testing.assert_allclose(back, r, atol=1e-9)


def test_rotmat_to_rotvec_batch_matches_scipy():
    r = _random_rotvecs((4, 50))
    rot = Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(4, 50, 3, 3)
    np.testing.assert_allclose(rotmat_to_rotvec(rot), r, atol=1e-10)


def test_huge_angles_are_periodic():
    axis = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotvec_to_rotmat(axis * (0.3 + 4 * np.pi)), rotvec_to_rotmat(axis * 0.3), atol=1e-12)


def _central_difference(fun, x, h=1e-6):
    out = []
    for c in range(3):
        e = np.zeros(3)
        e[c] = h
        out.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(out, axis=-3)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.04, 0.06, 0.7, 2.5, 3.1])
def test_rotvec_derivative_matches_finite_differences(angle):
    axis = np.array([0.6, 0.0, -0.8])
    r = axis * angle + (RNG.normal(size=3) * 1e-3 if angle > 0.01 else 0.0)
    rot, d = rotvec_to_rotmat_derivative(r)
    np.testing.assert_allclose(rot, rotvec_to_rotmat(r), atol=1e-15)
    np.testing.assert_allclose(d, _central_difference(rotvec_to_rotmat, r), atol=1e-8)


def test_rotvec_derivative_at_zero_is_the_generators():
    _, d = rotvec_to_rotmat_derivative(np.zeros(3))
    gen = np.array(
        [[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]], [[0, -1, 0], [1, 0, 0], [0, 0, 0]]],
        dtype=float,
    )
    np.testing.assert_allclose(d, gen, atol=1e-15)


@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_euler_xyz_matches_scipy_and_derivative(shape):
    e = RNG.uniform(-np.pi, np.pi, size=(*shape, 3))
    rot = euler_xyz_to_rotmat(e)
    ref = Rotation.from_euler("XYZ", e.reshape(-1, 3)).as_matrix().reshape(rot.shape)
    np.testing.assert_allclose(rot, ref, atol=1e-12)
    rot2, d = euler_xyz_to_rotmat_derivative(e)
    np.testing.assert_allclose(rot2, rot, atol=1e-15)
    flat = e.reshape(-1, 3)
    dflat = d.reshape(-1, 3, 3, 3)
    for n in range(flat.shape[0]):
        np.testing.assert_allclose(dflat[n], _central_difference(euler_xyz_to_rotmat, flat[n]), atol=1e-8)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"rotvec: shape \(4,\), expected \(\.\.\., 3\)"):
        rotvec_to_rotmat(np.zeros(4))
    with pytest.raises(ValueError, match="rotmat: shape"):
        rotmat_to_rotvec(np.zeros((3, 4)))


def test_quaternions_match_scipy_and_round_trip():
    R = Rotation.random(200, random_state=4).as_matrix()
    q = rotmat_to_quat(R)
    ref = Rotation.from_matrix(R).as_quat()
    ref = np.where(ref[:, 3:4] < 0, -ref, ref)  # scipy does not fix the sign
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(5.0 * q[:3]), R[:3], atol=1e-12)  # normalised first
    assert rotmat_to_quat(np.broadcast_to(np.eye(3), (2, 3, 3, 3))).shape == (2, 3, 4)


def test_euler_xyz_inverse_and_gimbal_lock():
    rng = np.random.default_rng(5)
    e = rng.uniform(-1.5, 1.5, (100, 3))
    np.testing.assert_allclose(rotmat_to_euler_xyz(euler_xyz_to_rotmat(e)), e, atol=1e-10)
    locked = euler_xyz_to_rotmat(np.array([0.3, np.pi / 2, 0.2]))
    np.testing.assert_allclose(euler_xyz_to_rotmat(rotmat_to_euler_xyz(locked)), locked, atol=1e-9)


@pytest.mark.parametrize("order", ["ZXY", "xyz", "YXZ"])
def test_any_order_euler_round_trip(order):
    R = Rotation.random(50, random_state=6).as_matrix().reshape(5, 10, 3, 3)
    e = rotmat_to_euler(R, order, degrees=True)
    assert e.shape == (5, 10, 3)
    np.testing.assert_allclose(euler_to_rotmat(e, order, degrees=True), R, atol=1e-12)


def test_rodrigues_flat_matches_the_batched_formulas():
    r = np.random.default_rng(7).normal(size=(40, 3)) * np.r_[1e-4, 0.3, 2.0][np.arange(40) % 3, None]
    rot, d = rodrigues_flat(r, True)
    rot2, d2 = rotvec_to_rotmat_derivative(r)
    np.testing.assert_allclose(rot, rot2, atol=1e-14)
    np.testing.assert_allclose(d, d2, atol=1e-13)
    assert rodrigues_flat(r, False)[1] is None


@pytest.mark.parametrize("with_scale", [False, True])
def test_procrustes_recovers_a_known_motion(with_scale):
    rng = np.random.default_rng(8)
    src = rng.normal(size=(4, 30, 3))
    R = Rotation.random(4, random_state=9).as_matrix()
    s = np.array([0.5, 1.0, 2.0, 3.0]) if with_scale else np.ones(4)
    t = rng.normal(size=(4, 3))
    dst = s[:, None, None] * np.einsum("bij,bnj->bni", R, src) + t[:, None]
    scale, rot, trans, sing = procrustes(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(scale, s, rtol=1e-12)
    np.testing.assert_allclose(rot, R, atol=1e-12)
    np.testing.assert_allclose(trans, t, atol=1e-12)
    assert sing.shape == (4, 3)


def test_procrustes_never_reflects_and_handles_coincident_points():
    rng = np.random.default_rng(10)
    src = rng.normal(size=(20, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])  # only a reflection would map it exactly
    _, rot, _, _ = procrustes(src, mirrored)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    scale, _, trans, _ = procrustes(np.zeros((5, 3)), np.ones((5, 3)), with_scale=True)
    assert scale == 1.0
    np.testing.assert_allclose(trans, 1.0)
    with pytest.raises(ValueError, match="expected equal"):
        procrustes(src, src[:5])


def test_nearest_rotation_projects_onto_rotations():
    R = Rotation.random(30, random_state=11).as_matrix()
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)  # a rotation is its own nearest
    noisy = R + np.random.default_rng(12).normal(scale=0.05, size=R.shape)
    P = nearest_rotation(noisy)
    np.testing.assert_allclose(P @ np.swapaxes(P, -1, -2), np.broadcast_to(np.eye(3), P.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(P), 1.0)
    np.testing.assert_allclose(nearest_rotation(-np.eye(3)) @ nearest_rotation(-np.eye(3)).T, np.eye(3), atol=1e-12)
    assert np.linalg.det(nearest_rotation(-np.eye(3))) == pytest.approx(1.0)  # never a reflection
