"""Rotation conversions and slerp on arrays of unit quaternions (w, x, y, z)."""

from __future__ import annotations

import numpy as np


def sin_cos(x: np.ndarray, want_cos: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """(sin x, cos x) of float64 ``x`` from u = tan(x/2): sin x = 2u/(1 + u²), cos x = (1 − u)(1 + u)/(1 + u²).

    numpy's float64 ``sin`` and ``cos`` have no vector path here (about 25 ns an element each);
    its ``tan`` has one (about 5 ns), so one ``tan`` and six multiplications and additions cost a
    third of the pair. The identities hold for every finite x (tan(x/2) is finite in floating
    point: x/2 is never exactly an odd multiple of π/2); the results lie within 4e-16 of
    numpy's sin and cos (a few units in the last place; (1 − u)(1 + u) rather than 1 − u² keeps
    cos accurate near ±π/2). NaN and infinity give NaN, as sin and cos do. ``want_cos=False``
    returns (sin x, None).
    """
    u = np.tan(np.multiply(x, 0.5, dtype=np.float64))
    inv = u * u
    inv += 1.0
    np.reciprocal(inv, out=inv)
    sin = u * 2.0
    sin *= inv
    if not want_cos:
        return sin, None
    cos = np.subtract(1.0, u)
    u += 1.0
    cos *= u
    cos *= inv
    return sin, cos


def euler_zyx_to_wxyz(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,) roll, pitch, yaw in radians to (N, 4) quaternions of R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    return np.ascontiguousarray(np.moveaxis(euler_zyx_to_wxyz_rows(roll, pitch, yaw), 0, -1))


def euler_zyx_to_wxyz_rows(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """:func:`euler_zyx_to_wxyz` as (4, N) float64 rows w, x, y, z (any common shape of the angles).

    Rows rather than (N, 4) so that every step below is a contiguous 1-D loop: one :func:`sin_cos`
    over all 3·N half angles, the four products shared by the components computed once.
    """
    half = np.empty((3, *np.broadcast_shapes(np.shape(roll), np.shape(pitch), np.shape(yaw))), np.float64)
    for row, angle in zip(half, (roll, pitch, yaw), strict=True):
        np.multiply(angle, 0.5, out=row)
    sines, cosines = sin_cos(half)
    assert cosines is not None
    (cr, cp, cy), (sr, sp, sy) = cosines, sines
    cpcy, spsy, spcy, cpsy = cp * cy, sp * sy, sp * cy, cp * sy
    q = np.empty((4, *cr.shape), np.float64)
    w, x, y, z = q
    np.add(np.multiply(cr, cpcy, out=w), sr * spsy, out=w)
    np.subtract(np.multiply(sr, cpcy, out=x), cr * spsy, out=x)
    np.add(np.multiply(cr, spcy, out=y), sr * cpsy, out=y)
    np.subtract(np.multiply(cr, cpsy, out=z), sr * spcy, out=z)
    return q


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
    rows0 = np.asarray(q0, np.float64).T
    rows1 = np.asarray(q1, np.float64).T
    return np.ascontiguousarray(slerp_rows(rows0, rows1, t).T)


def slerp_rows(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """:func:`slerp` on (4, N) rows w, x, y, z (either layout in memory); returns (4, N) rows.

    Works on (N,) rows throughout (no (N, 1) broadcasts, no (N, 4) temporaries per step).
    """
    t = np.asarray(t, np.float64)
    dot = q0[0] * q1[0]
    for k in (1, 2, 3):
        dot += q0[k] * q1[k]
    sign = np.where(dot < 0, -1.0, 1.0)  # the short arc: q1 -> -q1 where the dot is negative
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    # sin θ, sin((1 − t)θ) and sin(tθ) by one sin_cos on (3, N) rows.
    angles = np.empty((3, *theta.shape), np.float64)
    angles[0] = theta
    np.multiply(1 - t, theta, out=angles[1])
    np.multiply(t, theta, out=angles[2])
    sin_t, sin_0, sin_1 = sin_cos(angles, want_cos=False)[0]
    near = sin_t < 1e-8
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1 - t, sin_0 / safe)
    w1 = np.where(near, t, sin_1 / safe) * sign
    q = np.empty((4, len(t)), np.float64)
    for k in range(4):
        np.add(np.multiply(w0, q0[k], out=q[k]), w1 * q1[k], out=q[k])
    norm = q[0] * q[0]
    for k in (1, 2, 3):
        norm += q[k] * q[k]
    q /= np.sqrt(norm)
    return q


def yaw_deg_from_wxyz(q: np.ndarray) -> np.ndarray:
    """Yaw (rotation about the frame's z axis) of (N, 4) quaternions, in degrees in [0, 360)."""
    q = np.asarray(q, np.float64)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.mod(np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))), 360.0)
