"""Rotation conversions and slerp on arrays of unit quaternions (w, x, y, z)."""

from __future__ import annotations

import numpy as np


def euler_zyx_to_wxyz(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,) roll, pitch, yaw in radians to (N, 4) quaternions of R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def euler_zyx_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,) roll, pitch, yaw in radians to (N, 3, 3) matrices R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    return wxyz_to_matrix(euler_zyx_to_wxyz(roll, pitch, yaw))


def wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions to (N, 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_wxyz(m: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices to (N, 4) unit quaternions with w >= 0 (Shepperd's method)."""
    m = np.asarray(m, np.float64).reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Pick, per matrix, the largest of 4w², 4x², 4y², 4z² as pivot for numerical stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    for case in range(4):
        s = k == case
        if not s.any():
            continue
        r = m[s]
        if case == 0:
            t = np.sqrt(1 + tr[s]) * 2
            q[s] = np.stack([t / 4, (r[:, 2, 1] - r[:, 1, 2]) / t, (r[:, 0, 2] - r[:, 2, 0]) / t,
                             (r[:, 1, 0] - r[:, 0, 1]) / t], 1)
        else:
            i = case - 1
            j, k2 = (i + 1) % 3, (i + 2) % 3
            t = np.sqrt(1 + r[:, i, i] - r[:, j, j] - r[:, k2, k2]) * 2
            vec = np.empty((int(s.sum()), 3))
            vec[:, i] = t / 4
            vec[:, j] = (r[:, j, i] + r[:, i, j]) / t
            vec[:, k2] = (r[:, k2, i] + r[:, i, k2]) / t
            w = (r[:, k2, j] - r[:, j, k2]) / t
            q[s] = np.column_stack([w, vec])
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a·b of (..., 4) wxyz quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between (N, 4) unit quaternions at fractions (N,) t in [0, 1].

    Takes the short arc (q and -q are the same rotation); falls back to normalised lerp when the
    two are nearly equal, where slerp's division by sin(θ) is ill-conditioned.
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64).copy()
    t = np.asarray(t, np.float64)[:, None]
    dot = np.sum(q0 * q1, axis=1)
    q1[dot < 0] *= -1
    dot = np.abs(dot)[:, None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-8
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1 - t, np.sin((1 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def yaw_deg_from_wxyz(q: np.ndarray) -> np.ndarray:
    """Yaw (rotation about the frame's z axis) of (N, 4) quaternions, in degrees in [0, 360)."""
    q = np.asarray(q, np.float64)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.mod(np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))), 360.0)
