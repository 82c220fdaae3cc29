"""SE(3) helpers and the eigenvector quaternion average."""
import warnings

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_gt.core.errors import AmbiguousAverageError
from mocap_gt.core.geometry import R_to_quat_wxyz, T_from_rvec, T_from_xyz_quat, T_to_rvec, T_to_xyz_quat, average_poses, average_quaternions, compose, invert, make_T, pose_error, quat_wxyz_to_R, rotation_angle, transform_points


def _random_T(rng, n=None):
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.normal(size=(3,) if n is None else (n, 3))
    if n is None:
        return make_T(R, t)
    return np.stack([make_T(R[i], t[i]) for i in range(n)])


def _xyzw_to_wxyz(q):
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def test_invert_compose_transform_points():
    rng = np.random.default_rng(0)
    T_a_b, T_b_c = _random_T(rng), _random_T(rng)
    np.testing.assert_allclose(invert(T_a_b) @ T_a_b, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(compose(T_a_b, T_b_c), T_a_b @ T_b_c, atol=1e-15)
    np.testing.assert_allclose(compose(T_a_b, invert(T_a_b), T_b_c), T_b_c, atol=1e-14)
    p_c = rng.normal(size=(10, 3))
    p_a = transform_points(compose(T_a_b, T_b_c), p_c)
    np.testing.assert_allclose(p_a, transform_points(T_a_b, transform_points(T_b_c, p_c)), atol=1e-14)
    np.testing.assert_allclose(transform_points(invert(T_a_b), transform_points(T_a_b, p_c)), p_c, atol=1e-14)
    stack = _random_T(rng, 5)
    inv = invert(stack)
    for i in range(5):
        np.testing.assert_allclose(inv[i], np.linalg.inv(stack[i]), atol=1e-13)


def test_xyz_quat_round_trip_and_order():
    rng = np.random.default_rng(1)
    for _ in range(50):
        T = _random_T(rng)
        xyz, q = T_to_xyz_quat(T)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(T_from_xyz_quat(xyz, q), T, atol=1e-14)
        np.testing.assert_allclose(T_from_xyz_quat(xyz, -q), T, atol=1e-14)  # sign-free
    # (w, x, y, z) order: 90 degrees about z
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quat_wxyz_to_R(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(R_to_quat_wxyz(quat_wxyz_to_R(q)), q, atol=1e-15)


def test_rvec_round_trip_matches_opencv_rodrigues():
    rng = np.random.default_rng(2)
    for _ in range(50):
        rvec, tvec = rng.normal(size=3), rng.normal(size=3)
        T = T_from_rvec(rvec, tvec)
        np.testing.assert_allclose(T[:3, :3], cv2.Rodrigues(rvec)[0], atol=1e-12)
        r2, t2 = T_to_rvec(T)
        np.testing.assert_allclose(T_from_rvec(r2, t2), T, atol=1e-12)
        np.testing.assert_array_equal(t2, tvec)


def test_pose_error():
    rng = np.random.default_rng(3)
    T = _random_T(rng)
    dR = Rotation.from_rotvec([0.0, 0.01, 0.0]).as_matrix()
    T2 = T.copy()
    T2[:3, :3] = T[:3, :3] @ dR
    T2[:3, 3] += [0.003, -0.004, 0.0]
    dt, dr = pose_error(T2, T)
    assert dt == pytest.approx(0.005) and dr == pytest.approx(0.01)
    assert pose_error(T, T) == (0.0, pytest.approx(0.0, abs=1e-7))
    assert rotation_angle(Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()) == pytest.approx(np.pi)
    # accurate for tiny angles too (arccos of the trace would give ~1e-8 rad of noise)
    for a in (1e-9, 1e-6, 0.3, 3.0):
        R = Rotation.from_rotvec(np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25) * a).as_matrix()
        assert rotation_angle(R) == pytest.approx(a, rel=1e-6)


def test_average_is_sign_invariant():
    rng = np.random.default_rng(4)
    q = _xyzw_to_wxyz(Rotation.from_rotvec(rng.normal(scale=0.2, size=(20, 3))).as_quat())
    flip = q * np.where(rng.random(20) < 0.5, -1.0, 1.0)[:, None]
    w = rng.uniform(0.1, 2.0, 20)
    np.testing.assert_allclose(average_quaternions(flip, w), average_quaternions(q, w), atol=1e-14)
    # naive component mean would be wrong on the flipped set
    naive = flip.mean(0) / np.linalg.norm(flip.mean(0))
    assert abs(abs(naive @ average_quaternions(q, w)) - 1.0) > 1e-3


def test_weights_matter():
    qa = np.array([1.0, 0.0, 0.0, 0.0])
    qb = R_to_quat_wxyz(Rotation.from_rotvec([0.0, 0.0, 0.5]).as_matrix())
    q_eq = average_quaternions(np.stack([qa, qb]))
    q_a = average_quaternions(np.stack([qa, qb]), [10.0, 1.0])
    ang = lambda q: rotation_angle(quat_wxyz_to_R(q))
    assert ang(q_eq) == pytest.approx(0.25, abs=1e-12)  # midway
    assert ang(q_a) < 0.1  # pulled to qa
    np.testing.assert_allclose(average_quaternions(np.stack([qa, qb]), [0.0, 1.0]), qb, atol=1e-12)
    with pytest.raises(ValueError):
        average_quaternions(np.stack([qa, qb]), [-1.0, 1.0])


def test_average_equals_chordal_l2_mean_and_scipy():
    rng = np.random.default_rng(5)
    R0 = Rotation.random(random_state=rng)
    rots = R0 * Rotation.from_rotvec(rng.normal(scale=0.4, size=(30, 3)))
    w = rng.uniform(0.1, 3.0, 30)
    q = average_quaternions(_xyzw_to_wxyz(rots.as_quat()), w)
    ref = rots.mean(weights=w)  # scipy implements the Markley eigenvector average
    assert rotation_angle(quat_wxyz_to_R(q).T @ ref.as_matrix()) < 1e-10
    # chordal L2 mean: minimises sum w_i ||R - R_i||_F^2, i.e. the projection of sum w_i R_i onto SO(3)
    M = np.einsum("i,ijk->jk", w, rots.as_matrix())
    U, _, Vt = np.linalg.svd(M)
    R_chordal = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    assert rotation_angle(quat_wxyz_to_R(q).T @ R_chordal) < 1e-10
    cost = lambda R: np.sum(w * np.linalg.norm(rots.as_matrix() - R, axis=(1, 2)) ** 2)
    for d in Rotation.from_rotvec(rng.normal(scale=1e-3, size=(20, 3))).as_matrix():
        assert cost(quat_wxyz_to_R(q) @ d) > cost(quat_wxyz_to_R(q))


def test_ambiguous_average_warns_or_raises():
    # identity and a 180-degree turn, equal weights: every rotation about z between them ties
    q = np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 1.0]])
    with pytest.warns(RuntimeWarning, match="ambiguous"):
        average_quaternions(q)
    with pytest.raises(AmbiguousAverageError):
        average_quaternions(q, raise_on_ambiguous=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        average_quaternions(q, [1.0, 0.5])  # unequal weights: well defined, no warning


def test_average_poses():
    rng = np.random.default_rng(6)
    T = _random_T(rng)
    noisy = []
    for _ in range(40):
        d = make_T(Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix(),
                   rng.normal(scale=0.001, size=3))
        noisy.append(T @ d)
    dt, dr = pose_error(average_poses(np.stack(noisy)), T)
    assert dt < 0.001 and dr < 0.005
    T2 = _random_T(rng)
    np.testing.assert_allclose(average_poses(np.stack([T, T2]), [1.0, 0.0]), T, atol=1e-12)
