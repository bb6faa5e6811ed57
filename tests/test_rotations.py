"""Rotation conversions against explicit matrix products."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from odoviz_server.model import rotations as rot

angles = st.floats(-np.pi, np.pi, allow_nan=False)


def rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def ry(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@given(angles, angles, angles)
def test_euler_zyx_is_rz_ry_rx(roll, pitch, yaw):
    m = rot.euler_zyx_to_matrix(np.array([roll]), np.array([pitch]), np.array([yaw]))[0]
    assert np.allclose(m, rz(yaw) @ ry(pitch) @ rx(roll), atol=1e-12)


@given(angles, angles, angles)
def test_matrix_quaternion_round_trip(roll, pitch, yaw):
    m = rz(yaw) @ ry(pitch) @ rx(roll)
    q = rot.matrix_to_wxyz(m[None])
    assert q[0, 0] >= 0 and np.isclose(np.linalg.norm(q), 1)
    assert np.allclose(rot.wxyz_to_matrix(q)[0], m, atol=1e-9)


def test_matrix_to_quaternion_handles_half_turns():
    # Trace = -1: the w pivot would divide by ~0; other pivots must take over.
    for m in (rx(np.pi), ry(np.pi), rz(np.pi), np.diag([-1.0, -1.0, 1.0])):
        assert np.allclose(rot.wxyz_to_matrix(rot.matrix_to_wxyz(m[None]))[0], m, atol=1e-12)


@given(angles, angles, angles, angles, angles, angles)
def test_quaternion_product_is_matrix_product(a, b, c, d, e, f):
    q1 = rot.euler_zyx_to_wxyz(np.array([a]), np.array([b]), np.array([c]))
    q2 = rot.euler_zyx_to_wxyz(np.array([d]), np.array([e]), np.array([f]))
    m = rot.wxyz_to_matrix(rot.quat_multiply(q1, q2))[0]
    assert np.allclose(m, rot.wxyz_to_matrix(q1)[0] @ rot.wxyz_to_matrix(q2)[0], atol=1e-9)


def test_slerp_halfway_about_z_and_short_arc():
    q0 = np.array([[1.0, 0, 0, 0]])
    q90 = rot.euler_zyx_to_wxyz(np.array([0.0]), np.array([0.0]), np.array([np.pi / 2]))
    mid = rot.slerp(q0, q90, np.array([0.5]))
    assert np.allclose(rot.wxyz_to_matrix(mid)[0], rz(np.pi / 4), atol=1e-12)
    # -q90 is the same rotation: slerp must take the short arc, giving the same midpoint rotation.
    mid2 = rot.slerp(q0, -q90, np.array([0.5]))
    assert np.allclose(rot.wxyz_to_matrix(mid2)[0], rz(np.pi / 4), atol=1e-12)


def test_slerp_of_equal_quaternions_is_stable():
    q = rot.euler_zyx_to_wxyz(np.array([0.1]), np.array([0.2]), np.array([0.3]))
    assert np.allclose(rot.slerp(q, q, np.array([0.3])), q)


@pytest.mark.parametrize("yaw_deg", [0.0, 45.0, 179.0, 270.0])
def test_yaw_from_quaternion(yaw_deg):
    q = rot.euler_zyx_to_wxyz(np.array([0.05]), np.array([-0.02]), np.array([np.radians(yaw_deg)]))
    assert rot.yaw_deg_from_wxyz(q)[0] == pytest.approx(yaw_deg % 360, abs=1e-9)


def test_sin_cos_from_the_half_angle_tangent_matches_numpy() -> None:
    # Within a few ulp of libm's sin and cos everywhere, including near ±π/2 (where cos uses
    # (1 − u)(1 + u)), at ±π, at 2π (tan(π) is finite in floating point) and on large angles.
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-7, 7, 50_000), rng.uniform(-1e4, 1e4, 5_000),
                        np.pi / 2 + rng.uniform(-1e-6, 1e-6, 1_000),
                        [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, np.pi / 2, -np.pi / 2, 1e-300, 5e-324]])
    sin, cos = rot.sin_cos(x)
    assert cos is not None
    assert np.max(np.abs(sin - np.sin(x))) <= 5e-16
    assert np.max(np.abs(cos - np.cos(x))) <= 5e-16
    assert sin[-9] == 0.0 and cos[-9] == 1.0  # exact at zero
    rows = x[:300].reshape(3, 100)  # any shape
    only_sin, none = rot.sin_cos(rows, want_cos=False)
    assert none is None and only_sin.shape == (3, 100) and np.allclose(only_sin, np.sin(rows), atol=5e-16, rtol=0)
    with np.errstate(invalid="ignore"):
        bad_sin, bad_cos = rot.sin_cos(np.array([np.nan, np.inf, -np.inf]))
    assert bad_cos is not None and np.isnan(bad_sin).all() and np.isnan(bad_cos).all()


def test_euler_and_slerp_rows_agree_with_libm_trigonometry() -> None:
    # euler_zyx_to_wxyz_rows / slerp_rows use sin_cos; the quaternions equal those from numpy's
    # sin and cos to 1e-15 (the benchmark's saved RobotCar outputs: within 4.5e-16).
    rng = np.random.default_rng(3)
    r, p, y = rng.uniform(-np.pi, np.pi, (3, 2_000))
    c, s = np.cos(np.array([r, p, y]) / 2), np.sin(np.array([r, p, y]) / 2)
    want = np.array([c[0] * c[1] * c[2] + s[0] * s[1] * s[2], s[0] * c[1] * c[2] - c[0] * s[1] * s[2],
                     c[0] * s[1] * c[2] + s[0] * c[1] * s[2], c[0] * c[1] * s[2] - s[0] * s[1] * c[2]])
    q = rot.euler_zyx_to_wxyz_rows(r, p, y)
    assert np.max(np.abs(q - want)) <= 1e-15
    t = rng.uniform(0, 1, 1_000)
    q0, q1 = q[:, :1_000], q[:, 1_000:]
    dot = np.abs(np.sum(q0 * q1, axis=0))
    theta = np.arccos(np.clip(dot, -1, 1))
    sign = np.where(np.sum(q0 * q1, axis=0) < 0, -1.0, 1.0)
    ref = (np.sin((1 - t) * theta) / np.sin(theta)) * q0 + (np.sin(t * theta) / np.sin(theta) * sign) * q1
    ref /= np.linalg.norm(ref, axis=0)
    assert np.max(np.abs(rot.slerp_rows(q0, q1, t) - ref)) <= 1e-13
