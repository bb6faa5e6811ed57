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
