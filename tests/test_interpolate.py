"""Poses at image timestamps: exact µs brackets, lerp, slerp, wrap-safe heading, span flags."""

from __future__ import annotations

import numpy as np
import pytest

from odoviz_server.model import interpolate as ip
from odoviz_server.model.rotations import euler_zyx_to_wxyz, yaw_deg_from_wxyz

T0 = 1418235094380671  # a real 16-digit RobotCar timestamp: float32 could not hold it


def test_bracket_is_exact_on_microseconds():
    rec = np.array([T0, T0 + 20_000, T0 + 40_000], np.int64)
    b = ip.bracket(rec, np.array([T0 + 5_000, T0 + 20_000, T0 + 39_999], np.int64))
    assert b.lower.tolist() == [0, 1, 1]
    assert b.fraction.tolist() == pytest.approx([0.25, 0.0, 19_999 / 20_000])
    assert b.in_span.all()


def test_lerp_positions_between_neighbours_not_the_next_record():
    rec = np.array([0, 10, 20], np.int64)
    pos = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]])
    got = ip.lerp(pos, ip.bracket(rec, np.array([5, 15])))
    assert np.allclose(got, [[5, 0, 0], [10, 5, 0]])


def test_outside_the_span_is_flagged_and_held_not_extrapolated():
    rec = np.array([10, 20], np.int64)
    pos = np.array([[0.0, 0, 0], [10, 0, 0]])
    b = ip.bracket(rec, np.array([0, 15, 30]))
    assert b.in_span.tolist() == [False, True, False]
    assert np.allclose(ip.lerp(pos, b)[:, 0], [0, 5, 10])


def test_heading_interpolation_wraps_through_north():
    b = ip.bracket(np.array([0, 10]), np.array([5, 2]))
    assert ip.heading_at(np.array([350.0, 10.0]), b).tolist() == pytest.approx([0.0, 354.0])


def test_slerp_at_gives_the_middle_yaw():
    q = euler_zyx_to_wxyz(np.zeros(2), np.zeros(2), np.radians([10.0, 50.0]))
    got = ip.slerp_at(q, ip.bracket(np.array([0, 4]), np.array([1])))
    assert yaw_deg_from_wxyz(got)[0] == pytest.approx(20.0)


def test_single_record():
    b = ip.bracket(np.array([5]), np.array([5, 6]))
    assert b.in_span.tolist() == [True, False]
    assert ip.lerp(np.array([[1.0, 2, 3]]), b).tolist() == [[1, 2, 3], [1, 2, 3]]
