"""Adaptive sampling (Algorithm 1): hand-checked branches, properties, and the literal loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.curation.sampling import adaptive_sample, sample_steps, steps_of
from odoviz_server.errors import ConfError
from odoviz_server.model.geo import heading_difference_deg
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta

META = TrajectoryMeta(dataset="test", parser="test", parser_version="1")


def trajectory(xy, headings=None, valid=None, gps=None) -> Trajectory:
    xy = np.asarray(xy, float)
    n = len(xy)
    return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=np.column_stack([xy, np.zeros(n)]),
                      headings_deg=None if headings is None else np.mod(headings, 360.0), valid=valid,
                      gps_lla=gps, meta=META)


def line(n, step=1.0, heading=0.0):
    return trajectory(np.column_stack([np.zeros(n), np.arange(n) * step]), np.full(n, heading))


def algorithm_1(step_m, step_deg, every_m, every_deg):
    """The literal loop of Algorithm 1 (docs/methods.md §2), for comparison."""
    kept, d_acc, th_acc = [0], 0.0, 0.0
    for i, (d, th) in enumerate(zip(step_m, step_deg, strict=True), start=1):
        d_acc += d
        th_acc += th
        if d_acc >= every_m or th_acc > every_deg:
            kept.append(i)
            d_acc = th_acc = 0.0
    return kept


def test_a_stationary_car_gives_one_sample():
    still = trajectory(np.zeros((500, 2)), np.full(500, 37.0))
    assert adaptive_sample(still, 12.0, 15.0).tolist() == [0]


def test_distance_threshold_keeps_on_equality():
    # Steps of exactly 1 m: d_acc reaches 3 m at every third pose, and 3 >= 3 keeps it.
    assert adaptive_sample(line(10), 3.0).tolist() == [0, 3, 6, 9]


def test_angle_threshold_needs_strictly_more():
    # 5° per pose, no distance: θ_acc = 15° is not > 15°, so a pose is kept every 4 steps (20°).
    spin = trajectory(np.zeros((13, 2)), np.arange(13) * 5.0)
    assert adaptive_sample(spin, math.inf, 15.0).tolist() == [0, 4, 8, 12]


def test_heading_wraps_at_north():
    # 358°, 2°, 6°, ...: 4° per step, not 356°.
    turn = trajectory(np.zeros((9, 2)), 358.0 + np.arange(9) * 4.0)
    assert adaptive_sample(turn, math.inf, 15.0).tolist() == [0, 4, 8]


def test_a_90_degree_corner_is_sampled_densely():
    # 100 m north, a 90° turn over 10 poses 1 m apart, then 100 m east.
    north = np.column_stack([np.zeros(100), np.arange(100.0)])
    angles = np.radians(np.linspace(0, 90, 11)[1:])
    corner = np.column_stack([10 - 10 * np.cos(angles), 99 + 10 * np.sin(angles)])
    east = corner[-1] + np.column_stack([np.arange(1, 101.0), np.zeros(100)])
    xy = np.vstack([north, corner, east])
    headings = np.concatenate([np.zeros(100), np.linspace(0, 90, 11)[1:], np.full(100, 90.0)])
    kept = adaptive_sample(trajectory(xy, headings), 12.0, 15.0)
    in_corner = ((kept >= 100) & (kept < 110)).sum()
    assert in_corner >= 4  # 9° per pose: a sample every second pose
    assert len(kept) - in_corner <= 2 * 100 / 12 + 2  # the straights: one every 12 m


def test_uniform_and_infinite_thresholds():
    wiggle = trajectory(np.column_stack([np.zeros(50), np.arange(50.0)]), np.tile([0.0, 40.0], 25))
    assert len(adaptive_sample(wiggle, 10.0, math.inf)) == 5  # uniform: angles ignored
    assert len(adaptive_sample(wiggle, 10.0, 15.0)) == 50  # 40° per step: every pose
    assert adaptive_sample(wiggle, math.inf, math.inf).tolist() == [0]
    assert len(adaptive_sample(wiggle, 0.0)) == 50  # τ_d = 0 keeps every pose


def test_a_route_revisited_keeps_both_passes():
    # Out 100 m and back along the same road: binning by location would merge the passes.
    out = np.arange(0, 101.0)
    xy = np.column_stack([np.zeros(201), np.concatenate([out, out[::-1][1:]])])
    headings = np.concatenate([np.zeros(101), np.full(100, 180.0)])
    kept = adaptive_sample(trajectory(xy, headings), 10.0, 15.0)
    near_50 = [i for i in kept if abs(xy[i, 1] - 50) <= 5]
    assert any(i < 101 for i in near_50) and any(i > 101 for i in near_50)


def test_invalid_poses_are_never_kept():
    xy = np.column_stack([np.zeros(20), np.arange(20.0)])
    valid = np.arange(20) < 15
    xy[15:] = np.nan
    kept = adaptive_sample(trajectory(xy, np.zeros(20), valid=valid), 2.0)
    assert kept.tolist() == [0, 2, 4, 6, 8, 10, 12, 14]
    assert adaptive_sample(trajectory(xy[:0], np.zeros(0)), 2.0).tolist() == []


def test_gps_distances_are_haversine():
    # Positions say "stationary"; GPS moves 0.0001° of latitude (about 11.1 m) per pose.
    n = 6
    gps = np.column_stack([np.arange(n) * 1e-4, np.zeros(n), np.zeros(n)])
    t = trajectory(np.zeros((n, 2)), np.zeros(n), gps=gps)
    assert adaptive_sample(t, 22.0).tolist() == [0, 2, 4]


def test_ground_axes_select_the_plane():
    xyz = np.column_stack([np.zeros(10), np.arange(10.0), np.zeros(10)])  # moves along y only
    t = Trajectory(timestamps_s=np.arange(10.0), positions_xyz_m=xyz, meta=META)
    assert len(adaptive_sample(t, 3.0, ground_axes=(0, 1))) == 4
    assert adaptive_sample(t, 3.0, ground_axes=(0, 2)).tolist() == [0]  # KITTI's x-z plane: no motion


@pytest.mark.parametrize("every_m, every_deg", [(-1, 15), (math.nan, 15), (10, -0.5), (10, math.nan),
                                                ("10", 15), (True, 15), (None, 15)])
def test_invalid_thresholds_are_conf_errors(every_m, every_deg):
    with pytest.raises(ConfError):
        adaptive_sample(line(5), every_m, every_deg)


walks = st.integers(2, 300).flatmap(lambda n: st.tuples(
    st.lists(st.integers(0, 12), min_size=n - 1, max_size=n - 1),       # steps in quarter metres
    st.lists(st.integers(-40, 40), min_size=n - 1, max_size=n - 1)))     # heading changes in degrees


def walk_trajectory(quarter_steps, turns):
    step = np.asarray(quarter_steps, float) / 4
    headings = np.concatenate([[0.0], np.cumsum(turns)])
    y = np.concatenate([[0.0], np.cumsum(step)])  # a straight-line walk whose heading varies
    return trajectory(np.column_stack([np.zeros(len(y)), y]), headings)


@settings(max_examples=200, deadline=None)
@given(walks, st.sampled_from([0.0, 0.25, 1.0, 2.5, 12.0, math.inf]), st.sampled_from([0.0, 5.0, 15.0, math.inf]))
def test_equals_the_literal_loop(walk, every_m, every_deg):
    # Quarter metres and whole degrees are exact in binary, so prefix sums and running sums agree.
    t = walk_trajectory(*walk)
    step_deg = np.abs(heading_difference_deg(t.headings_deg[:-1], t.headings_deg[1:]))
    want = algorithm_1(np.diff(t.positions_xyz_m[:, 1]), step_deg, every_m, every_deg)
    assert adaptive_sample(t, every_m, every_deg).tolist() == want


@settings(max_examples=150, deadline=None)
@given(walks, st.floats(0, 50), st.floats(0, 50), st.sampled_from([5.0, 15.0, math.inf]))
def test_properties(walk, tau_a, tau_b, every_deg):
    t = walk_trajectory(*walk)
    steps = steps_of(t)
    small, large = sorted((tau_a, tau_b))
    kept = sample_steps(steps, small, every_deg)
    assert kept[0] == 0 and np.all(np.diff(kept) > 0) and kept[-1] < len(t)  # subset, sorted, first kept
    assert len(sample_steps(steps, large, every_deg)) <= len(kept)  # never more with a larger τ_d
