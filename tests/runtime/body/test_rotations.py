import numpy as np
import pytest

from runtime.body import rotations as r


def random_rot(rng, n):
    return r.axis_angle_to_matrix(rng.normal(size=(n, 3)))


def test_axis_angle_matrix_round_trip(rng):
    aa = rng.uniform(-1, 1, size=(500, 3))
    aa *= (rng.uniform(0, np.pi - 1e-3, size=(500, 1)) / np.linalg.norm(aa, axis=1, keepdims=True))
    back = r.matrix_to_axis_angle(r.axis_angle_to_matrix(aa))
    np.testing.assert_allclose(back, aa, atol=1e-9)


def test_matrices_are_rotations(rng):
    R = random_rot(rng, 200)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-4])
def test_zero_and_tiny_angles(angle):
    aa = np.array([angle, 0.0, 0.0])
    R = r.axis_angle_to_matrix(aa)
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(r.matrix_to_axis_angle(R), aa, atol=1e-12)
    np.testing.assert_allclose(r.quaternion_to_axis_angle(r.axis_angle_to_quaternion(aa)), aa, atol=1e-12)


@pytest.mark.parametrize("eps", [0.0, 1e-9, 1e-6, 1e-3])
def test_angle_near_pi(eps, rng):
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    aa = axes * (np.pi - eps)
    R = r.axis_angle_to_matrix(aa)
    back = r.matrix_to_axis_angle(R)
    # At exactly pi, axis and -axis are the same rotation: compare matrices and the angle.
    np.testing.assert_allclose(r.axis_angle_to_matrix(back), R, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.pi - eps, atol=1e-7)


def test_quaternion_round_trip_and_product(rng):
    R1, R2 = random_rot(rng, 100), random_rot(rng, 100)
    q1, q2 = r.matrix_to_quaternion(R1), r.matrix_to_quaternion(R2)
    np.testing.assert_allclose(r.quaternion_to_matrix(q1), R1, atol=1e-12)
    np.testing.assert_allclose(r.quaternion_to_matrix(r.quaternion_multiply(q1, q2)), R1 @ R2, atol=1e-12)
    assert np.all(q1[:, 0] >= 0)


def test_rot6d_round_trip_and_gram_schmidt(rng):
    R = random_rot(rng, 100)
    np.testing.assert_allclose(r.rot6d_to_matrix(r.matrix_to_rot6d(R)), R, atol=1e-12)
    # Any non-degenerate 6-vector gives a proper rotation.
    M = r.rot6d_to_matrix(rng.normal(size=(100, 6)))
    np.testing.assert_allclose(np.linalg.det(M), 1.0, atol=1e-12)


def test_euler_matches_composed_axes():
    a = np.array([30.0, -45.0, 60.0])
    Rz = r.axis_angle_to_matrix(np.array([0, 0, np.radians(30)]))
    Ry = r.axis_angle_to_matrix(np.array([0, np.radians(-45), 0]))
    Rx = r.axis_angle_to_matrix(np.array([np.radians(60), 0, 0]))
    np.testing.assert_allclose(r.euler_to_matrix(a, "ZYX"), Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(r.euler_to_matrix(a[[2, 0, 1]], "XZY"), Rx @ Rz @ Ry, atol=1e-12)
    with pytest.raises(ValueError, match="angles for order"):
        r.euler_to_matrix(a, "ZY")


def test_rotation_between_including_opposite(rng):
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    R = r.rotation_between(a, b)
    ua, ub = a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, ua), ub, atol=1e-10)
    R = r.rotation_between(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]))
    np.testing.assert_allclose(R @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
