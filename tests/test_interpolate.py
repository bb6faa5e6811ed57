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


def test_wrap_360_is_np_mod_to_the_bit() -> None:
    # The same numbers as np.mod(·, 360) on [-360, 720), signed zeros included; a value that
    # rounds to 360.0 when 360 is added stays 360.0 as in np.mod; outside the range np.mod itself.
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(-360, 720, 20_000),
                        [-360.0, -0.0, 0.0, 360.0, 720 - 1e-13, -1e-20, -1e-300, 5e-324, -5e-324, 359.99999999999994]])
    want, got = np.mod(x, 360.0), ip.wrap_360(x)
    assert np.array_equal(want, got) and np.array_equal(np.signbit(want), np.signbit(got))
    assert got[-5] == 360.0  # -1e-20 + 360
    outside = np.array([720.0, -360.5, 1e6, np.nan])
    assert np.array_equal(ip.wrap_360(outside), np.mod(outside, 360.0), equal_nan=True)
    assert ip.wrap_360(np.array([])).shape == (0,)


def test_lerp_and_heading_reuse_the_next_rows_and_clip_them_to_the_values() -> None:
    rec = np.array([0, 10, 20, 30], np.int64)
    b = ip.bracket(rec, np.array([0, 1, 5, 29, 30, 31]))
    # lower = [0, 0, 0, 2, 2, 2]: the next rows are lower + 1, computed once, also for all-zero lowers.
    assert ip.next_rows(b, 4).tolist() == [1, 1, 1, 3, 3, 3]
    assert ip.next_rows(b, 4) is ip.next_rows(b, 4)
    only_first = ip.bracket(rec, np.array([1, 2]))
    assert ip.next_rows(only_first, 4).tolist() == [1, 1]
    # Applied to fewer values than records, the rows are clipped as np.minimum(lower + 1, R - 1).
    assert ip.next_rows(b, 3).tolist() == [1, 1, 1, 2, 2, 2]
    values = np.array([1.0, 3.0, -2.0, 7.5])
    lo, hi = values[b.lower], values[np.minimum(b.lower + 1, 3)]
    assert np.array_equal(ip.lerp(values, b), lo + b.fraction * (hi - lo))
    headings = np.array([350.0, 10.0, 180.0, 359.0])
    lo, hi = headings[b.lower], headings[np.minimum(b.lower + 1, 3)]
    want = np.mod(lo + b.fraction * ((hi - lo + 180.0) % 360.0 - 180.0), 360.0)
    assert np.array_equal(ip.heading_at(headings, b), want)
    single = ip.bracket(np.array([5], np.int64), np.array([4, 5, 6]))
    assert ip.lerp(np.array([2.0]), single).tolist() == [2.0, 2.0, 2.0]
