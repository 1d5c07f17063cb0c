"""Rotation conversions used across the project (numpy, batched over leading axes).

Axis-angle (..., 3), rotation matrices (..., 3, 3), unit quaternions (..., 4) in (w, x, y, z)
order, the continuous 6D representation (..., 6) of Zhou et al. 2019 (the first two columns
of the matrix), and Euler angles in any axis order (BVH channels). All functions accept any
number of leading batch axes and keep them.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-8


def _as_float(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return a if np.issubdtype(a.dtype, np.floating) else a.astype(np.float64)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula. ``aa`` (..., 3) -> (..., 3, 3); exact near zero angle (Taylor terms)."""
    aa = _as_float(aa)
    theta2 = np.sum(aa * aa, axis=-1, keepdims=True)[..., None]  # (..., 1, 1)
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1-cos t)/t^2 with their series where t is tiny.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = _skew(aa)
    eye = np.broadcast_to(np.eye(3, dtype=aa.dtype), K.shape)
    return eye + a * K + b * (K @ K)


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Shepperd's method: pick the largest of the four candidate denominators so that the
    result stays accurate for every angle, pi included.
    """
    R = _as_float(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cands, axis=-1)
    q = np.empty(R.shape[:-2] + (4,), dtype=R.dtype)
    # Each branch computes all four components from the largest one.
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2.0
        b0 = np.stack([0.25 * s0, (R[..., 2, 1] - R[..., 1, 2]) / s0,
                       (R[..., 0, 2] - R[..., 2, 0]) / s0, (R[..., 1, 0] - R[..., 0, 1]) / s0], -1)
        s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2.0
        b1 = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s1, 0.25 * s1,
                       (R[..., 0, 1] + R[..., 1, 0]) / s1, (R[..., 0, 2] + R[..., 2, 0]) / s1], -1)
        s2 = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 0.0)) * 2.0
        b2 = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s2, (R[..., 0, 1] + R[..., 1, 0]) / s2,
                       0.25 * s2, (R[..., 1, 2] + R[..., 2, 1]) / s2], -1)
        s3 = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 0.0)) * 2.0
        b3 = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s3, (R[..., 0, 2] + R[..., 2, 0]) / s3,
                       (R[..., 1, 2] + R[..., 2, 1]) / s3, 0.25 * s3], -1)
    for i, b in enumerate((b0, b1, b2, b3)):
        sel = k == i
        q[sel] = b[sel]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised first -> (..., 3, 3)."""
    q = _as_float(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) (w, x, y, z) -> (..., 3) with angle in [0, pi]."""
    q = _as_float(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    q = np.where(q[..., :1] < 0, -q, q)  # the same rotation, angle <= pi
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-8
    # angle / sin(angle/2) -> 2 as s -> 0
    scale = np.where(small, 2.0 / np.maximum(q[..., :1], _EPS), angle / np.where(small, 1.0, s))
    return v * scale


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 4) (w, x, y, z)."""
    aa = _as_float(aa)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = theta < 1e-8
    half = 0.5 * theta
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), aa * k], axis=-1)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3); accurate at zero angle and near pi (through the quaternion)."""
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) (w, x, y, z) quaternions (rotation b first, then a)."""
    aw, ax, ay, az = np.moveaxis(_as_float(a), -1, 0)
    bw, bx, by, bz = np.moveaxis(_as_float(b), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns, column after column."""
    R = _as_float(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; any 6-vector with independent halves works."""
    d6 = _as_float(d6)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


_AXES = {"X": 0, "Y": 1, "Z": 2}


def euler_to_matrix(angles: np.ndarray, order: str, degrees: bool = True) -> np.ndarray:
    """Intrinsic Euler angles -> matrices, as BVH channels mean them.

    ``angles`` (..., len(order)); ``order`` like ``"ZYX"``: R = R_Z(a0) @ R_Y(a1) @ R_X(a2),
    the product taken in channel order.
    """
    angles = _as_float(angles)
    if angles.shape[-1] != len(order):
        raise ValueError(f"euler_to_matrix: {angles.shape[-1]} angles for order {order!r}")
    if degrees:
        angles = np.deg2rad(angles)
    R = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for i, ax in enumerate(order.upper()):
        if ax not in _AXES:
            raise ValueError(f"euler_to_matrix: unknown axis {ax!r} in {order!r}")
        aa = np.zeros(angles.shape[:-1] + (3,))
        aa[..., _AXES[ax]] = angles[..., i]
        R = R @ axis_angle_to_matrix(aa)
    return R


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``; (..., 3) -> (..., 3, 3).

    Opposite vectors get a half turn about an axis perpendicular to ``a``.
    """
    a = _as_float(a) / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    b = _as_float(b) / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), _EPS)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    # Antiparallel: any perpendicular axis will do; take the one from the least-aligned basis axis.
    helper = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
    perp = np.cross(a, helper)
    perp = perp / np.maximum(np.linalg.norm(perp, axis=-1, keepdims=True), _EPS)
    unit = np.where(s > 1e-9, axis / np.maximum(s, _EPS), perp)
    return axis_angle_to_matrix(unit * angle)
