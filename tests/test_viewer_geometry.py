"""Viewer geometry: offsets (order, defaults, validation), time on z, scene frame, colours,
decimation, ray picking and the follow camera."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from odoviz_server.errors import ConfError
from odoviz_server.model.parser_base import Offsets
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.parsers.kitti import KittiParser
from odoviz_server.parsers.nvm import NvmParser
from odoviz_server.parsers.robotcar_ins import RobotCarInsParser
from odoviz_server.viewer.geometry import (
    VIRIDIS_ANCHORS,
    ViewOffsets,
    apply_offsets,
    decimate,
    follow_camera,
    gradient_colors,
    lift,
    nearest_pose_to_ray,
    offsets_matrix,
    rotation_matrix,
    scene_positions,
    track_headings_deg,
    trajectory_palette,
    viridis_colors,
)

P = np.array([[1.0, 2.0, 3.0]])
angles = st.floats(-720, 720, allow_nan=False)
flags = st.tuples(st.booleans(), st.booleans(), st.booleans())
pairs = st.none() | st.sampled_from([(0, 1), (0, 2), (1, 2), (2, 0)])


def trajectory(xyz: np.ndarray, valid: np.ndarray | None = None, t0: float = 100.0) -> Trajectory:
    n = len(xyz)
    return Trajectory(timestamps_s=t0 + np.arange(n) * 0.5, positions_xyz_m=xyz, valid=valid,
                      meta=TrajectoryMeta(dataset="test", parser="test", parser_version="1"))


# -- offsets -------------------------------------------------------------------------------------
def test_swap_y_z_then_invert_y() -> None:
    # The original RobotCar offsets (docs/methods.md §5) by hand: (1, 2, 3) -> (1, 3, 2) -> (1, -3, 2).
    o = ViewOffsets.from_parser(Offsets(invert_position=(False, True, False), swap_position=("y", "z")))
    assert o.swap_position == (1, 2) and o.invert_position == (False, True, False)
    np.testing.assert_array_equal(apply_offsets(P, o), [[1.0, -3.0, 2.0]])


def test_180_about_y_is_exact() -> None:
    o = ViewOffsets.from_parser(Offsets(rotation_deg=(0.0, -180.0, 0.0)))
    np.testing.assert_array_equal(apply_offsets(P, o), [[-1.0, 2.0, -3.0]])


def test_swaps_inversions_and_a_turn_by_hand() -> None:
    # invert x after swapping y/z: (1, 2, 3) -> (1, 3, 2) -> (-1, 3, 2); rotation swap x/y leaves
    # (0, 0, 90); +90° about z: (x, y) -> (-y, x).
    o = ViewOffsets.from_parser(Offsets(rotation_deg=(0.0, 0.0, 90.0), invert_position=(True, False, False),
                                        swap_position=("y", "z"), swap_rotation=("x", "y")))
    np.testing.assert_allclose(apply_offsets(P, o), [[-3.0, -1.0, 2.0]], atol=1e-12)


def test_parser_defaults_stand_each_frame_upright_in_the_z_up_scene() -> None:
    from odoviz_server.parsers.robotcar_vo import RobotCarVoParser

    # RobotCar INS: ENU already; KITTI: -90° about x, (x, y down, z forward) -> (x, z, -y);
    # RobotCar VO: the vehicle frame (z down) half a turn about x.
    np.testing.assert_array_equal(apply_offsets(P, ViewOffsets.from_parser(RobotCarInsParser.default_offsets)), P)
    np.testing.assert_allclose(apply_offsets(P, ViewOffsets.from_parser(KittiParser.default_offsets)),
                               [[1.0, 3.0, -2.0]], atol=1e-12)
    np.testing.assert_allclose(apply_offsets(P, ViewOffsets.from_parser(RobotCarVoParser.default_offsets)),
                               [[1.0, -2.0, -3.0]], atol=1e-12)
    np.testing.assert_array_equal(apply_offsets(P, ViewOffsets.from_parser(NvmParser.default_offsets)), P)


def test_order_rotate_then_scale_then_translate() -> None:
    o = ViewOffsets(position_m=(10, 20, 30), rotation_deg=(0, 0, 90), scale=2.0)
    # Rz(90): (1, 2, 3) -> (-2, 1, 3); ×2 -> (-4, 2, 6); + t.
    np.testing.assert_allclose(apply_offsets(P, o), [[6.0, 22.0, 36.0]])


def test_rotation_about_x_first_then_y_then_z() -> None:
    o = ViewOffsets(rotation_deg=(90, 90, 0))
    # Rx(90): (1, 2, 3) -> (1, -3, 2); Ry(90): (x, z) -> (z, -x): (2, -3, -1).
    np.testing.assert_allclose(apply_offsets(P, o), [[2.0, -3.0, -1.0]], atol=1e-12)


def test_rotation_swap_and_invert_apply_to_the_angles() -> None:
    swapped = ViewOffsets(rotation_deg=(0, 0, 90), swap_rotation=(1, 2))  # the 90 goes to y
    np.testing.assert_allclose(rotation_matrix(swapped), rotation_matrix(ViewOffsets(rotation_deg=(0, 90, 0))))
    inverted = ViewOffsets(rotation_deg=(0, 0, 90), invert_rotation=(False, False, True))
    np.testing.assert_allclose(rotation_matrix(inverted), rotation_matrix(ViewOffsets(rotation_deg=(0, 0, -90))))


def test_nan_rows_stay_nan() -> None:
    out = apply_offsets(np.array([[np.nan, 0, 0], [1, 2, 3]]), ViewOffsets(rotation_deg=(0, 0, 30)))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


@given(rot=st.tuples(angles, angles, angles), inv=flags, inv_rot=flags, swap=pairs, swap_rot=pairs,
       pts=arrays(np.float64, (5, 3), elements=st.floats(-1e4, 1e4)))
def test_unit_scale_no_translation_preserves_distances(rot, inv, inv_rot, swap, swap_rot, pts) -> None:
    o = ViewOffsets(rotation_deg=rot, invert_position=inv, invert_rotation=inv_rot, swap_position=swap,
                    swap_rotation=swap_rot)
    out = apply_offsets(pts, o)
    before = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    after = np.linalg.norm(out[:, None] - out[None], axis=-1)
    np.testing.assert_allclose(after, before, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.linalg.det(offsets_matrix(o))), 1.0)


@given(rot=st.tuples(angles, angles, angles))
def test_snapped_rotations_are_multiples_of_45(rot) -> None:
    snapped = ViewOffsets(rotation_deg=rot).snapped().rotation_deg
    for raw, a in zip(rot, snapped, strict=True):
        assert a % 45 == 0 and abs(a - raw) <= 22.5 and str(a) != "-0.0"


@given(pos=st.tuples(angles, angles, angles), rot=st.tuples(angles, angles, angles), inv=flags, swap=pairs,
       scale=st.floats(0.01, 100))
def test_dict_round_trip(pos, rot, inv, swap, scale) -> None:
    o = ViewOffsets(position_m=pos, rotation_deg=rot, invert_position=inv, swap_rotation=swap, scale=scale)
    assert ViewOffsets.from_dict(o.to_dict()) == o


def test_from_dict_accepts_axis_names_and_defaults() -> None:
    o = ViewOffsets.from_dict({"swap_position": ["y", "z"]})
    assert o == ViewOffsets(swap_position=(1, 2))


@pytest.mark.parametrize("bad", [
    {"scale": 0}, {"scale": -1.0}, {"scale": float("nan")}, {"scale": True}, {"position_m": [1, 2]},
    {"rotation_deg": [0, 0, float("inf")]}, {"invert_position": [1, 0, 0]}, {"swap_position": [1, 1]},
    {"swap_rotation": ["x", "w"]}, {"swap_position": [0, 3]}, {"swap_position": "yz"}, {"colour": 1},
])
def test_from_dict_rejects_bad_values(bad) -> None:
    with pytest.raises(ConfError):
        ViewOffsets.from_dict(bad)


def test_from_dict_rejects_a_non_mapping() -> None:
    with pytest.raises(ConfError):
        ViewOffsets.from_dict([1, 2])  # type: ignore[arg-type]


def test_from_parser_of_plain_offsets() -> None:
    o = ViewOffsets.from_parser(Offsets(swap_rotation=("z", "x"), scale=3))
    assert o.swap_rotation == (2, 0) and o.scale == 3.0


# -- lift and scene positions ------------------------------------------------------------------------
def test_lift_modes() -> None:
    xyz = np.array([[1.0, 2.0, 50.0], [3.0, 4.0, 60.0]])
    t, idx = np.array([10.0, 12.0]), np.array([5, 6])
    np.testing.assert_array_equal(lift(xyz, t, idx, "time", 0.5)[:, 2], [0.0, 1.0])
    np.testing.assert_array_equal(lift(xyz, t, idx, "time", 0.5, t0_s=8.0)[:, 2], [1.0, 2.0])
    np.testing.assert_array_equal(lift(xyz, t, idx, "index", 2.0)[:, 2], [10.0, 12.0])
    np.testing.assert_array_equal(lift(xyz, t, idx, "flat", 2.0)[:, 2], [0.0, 0.0])
    np.testing.assert_array_equal(lift(xyz, t, idx, "altitude", 2.0), xyz)
    np.testing.assert_array_equal(lift(xyz, t, idx, "time", 2.0)[:, :2], xyz[:, :2])
    assert xyz[0, 2] == 50.0  # input untouched


@pytest.mark.parametrize("mode, rate", [("height", 1.0), ("time", float("nan")), ("time", "1")])
def test_lift_rejects_bad_mode_or_rate(mode, rate) -> None:
    with pytest.raises(ConfError):
        lift(np.zeros((1, 3)), np.zeros(1), np.zeros(1), mode, rate)


def test_scene_positions_recentre_far_coordinates_in_float32() -> None:
    # UTM-sized numbers: float32 alone would have 0.5 m steps; re-centred they keep millimetres.
    base = np.array([620000.0, 5735000.0, 100.0])
    xyz = base + np.array([[0.0, 0.0, 0.0], [1.001, 0.0, 0.0], [2.002, 2.0, 4.0]])
    pos, origin = scene_positions(trajectory(xyz), ViewOffsets(), "altitude", 0.0)
    assert pos.dtype == np.float32 and origin.dtype == np.float64
    np.testing.assert_allclose(origin, xyz.mean(axis=0))
    np.testing.assert_allclose(pos + origin, xyz, atol=1e-3)
    np.testing.assert_allclose(pos[1, 0] - pos[0, 0], 1.001, atol=1e-4)


def test_scene_positions_origin_z_is_zero_when_lifted_and_invalid_rows_are_nan() -> None:
    xyz = np.array([[0.0, 0.0, 100.0], [2.0, 0.0, 100.0], [1000.0, 1000.0, 100.0], [4.0, 6.0, 100.0]])
    valid = np.array([True, True, False, True])
    pos, origin = scene_positions(trajectory(xyz, valid), ViewOffsets(), "time", 2.0)
    np.testing.assert_allclose(origin, [2.0, 2.0, 0.0])  # invalid pose left out of the mean
    assert np.isnan(pos[2]).all()
    np.testing.assert_allclose(pos[[0, 1, 3], 2], [0.0, 1.0, 3.0])  # 0.5 s apart × 2 m/s


def test_scene_positions_share_a_given_origin_and_apply_offsets_first() -> None:
    xyz = np.array([[1.0, 2.0, 3.0]])
    pos, origin = scene_positions(trajectory(xyz), ViewOffsets(swap_position=(1, 2)), "altitude", 0.0,
                                  origin=np.array([1.0, 1.0, 1.0]))
    np.testing.assert_array_equal(origin, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(pos, [[0.0, 2.0, 1.0]])


def test_scene_positions_without_valid_poses() -> None:
    pos, origin = scene_positions(trajectory(np.zeros((2, 3)), np.array([False, False])), ViewOffsets(), "flat", 1)
    assert np.isnan(pos).all() and (origin == 0).all()


# -- colours ---------------------------------------------------------------------------------------
def test_gradient_colors_default_red_to_orange() -> None:
    c = gradient_colors(3)
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    np.testing.assert_array_equal(c, [[255, 0, 0], [255, 82, 0], [255, 165, 0]])  # 82.5 rounds to even
    np.testing.assert_array_equal(gradient_colors(1), [[255, 0, 0]])
    assert gradient_colors(0).shape == (0, 3)
    with pytest.raises(ConfError):
        gradient_colors(-1)


def test_trajectory_palette_first_is_red_orange_and_the_next_are_distinct() -> None:
    assert trajectory_palette(0) == ((255, 0, 0), (255, 165, 0))
    starts = [trajectory_palette(k)[0] for k in range(12)]
    assert len(set(starts)) == 12
    for k in range(12):
        for rgb in trajectory_palette(k):
            assert all(isinstance(c, int) and 0 <= c <= 255 for c in rgb)
    with pytest.raises(ConfError):
        trajectory_palette(-1)


def test_viridis_ends_and_percentile_clip() -> None:
    values = np.r_[np.arange(10.0), 1000.0]  # one far point
    c = viridis_colors(values, clip_percentile=90.0)
    assert c.dtype == np.uint8 and c.shape == (11, 3)
    np.testing.assert_array_equal(c[0], VIRIDIS_ANCHORS[0])
    np.testing.assert_array_equal(c[-1], VIRIDIS_ANCHORS[-1])  # clipped to the top colour
    np.testing.assert_array_equal(c[-2], VIRIDIS_ANCHORS[-1])  # 9 is the 90th percentile
    # without clipping the far point would put 0..9 all near the bottom colour
    assert np.abs(c[5].astype(int) - VIRIDIS_ANCHORS[0]).sum() > 100
    mid = viridis_colors(np.array([0.0, 0.5, 1.0]), 100.0)[1]
    np.testing.assert_array_equal(mid, VIRIDIS_ANCHORS[4])


def test_viridis_degenerate_inputs() -> None:
    np.testing.assert_array_equal(viridis_colors(np.array([3.0, 3.0]))[0], VIRIDIS_ANCHORS[0])
    np.testing.assert_array_equal(viridis_colors(np.array([np.nan, 0.0, 1.0]), 100)[0], VIRIDIS_ANCHORS[0])
    assert viridis_colors(np.array([np.nan])).shape == (1, 3)
    assert viridis_colors(np.zeros(0)).shape == (0, 3)
    with pytest.raises(ConfError):
        viridis_colors(np.zeros(3), clip_percentile=0)


@given(arrays(np.float64, st.integers(1, 50), elements=st.floats(-1e6, 1e6)))
def test_viridis_is_monotonic_in_the_first_channel_order(values) -> None:
    # viridis' blue channel rises then falls, but green rises strictly: colours follow the values.
    g = viridis_colors(values, 100.0)[:, 1].astype(int)
    order = np.argsort(values, kind="stable")
    assert (np.diff(g[order]) >= 0).all()


# -- decimate ----------------------------------------------------------------------------------------
def test_decimate_by_hand() -> None:
    np.testing.assert_array_equal(decimate(10, 4), [0, 3, 6, 9])
    np.testing.assert_array_equal(decimate(11, 4), [0, 4, 8, 10])
    np.testing.assert_array_equal(decimate(11, 4, keep=[5]), [0, 4, 5, 8, 10])
    np.testing.assert_array_equal(decimate(3, 10), [0, 1, 2])
    assert decimate(0, 10).shape == (0,)


@given(n=st.integers(1, 5000), max_points=st.integers(2, 600), data=st.data())
@settings(max_examples=200)
def test_decimate_properties(n, max_points, data) -> None:
    keep = data.draw(st.lists(st.integers(0, n - 1), max_size=20))
    out = decimate(n, max_points, keep)
    assert out.dtype == np.int64 and (np.diff(out) > 0).all()
    assert out[0] == 0 and out[-1] == n - 1
    assert set(keep) <= set(out.tolist())
    assert len(out) <= max_points + len(set(keep))
    assert len(decimate(n, max_points)) <= max_points


@pytest.mark.parametrize("max_points, keep", [(1, None), (10, [10]), (10, [-1])])
def test_decimate_rejects(max_points, keep) -> None:
    with pytest.raises(ConfError):
        decimate(10, max_points, keep)


# -- picking and the camera ---------------------------------------------------------------------------
def test_nearest_pose_to_ray() -> None:
    points = np.array([[0.0, 10.0, 0.5], [0.0, -10.0, 0.0], [3.0, 5.0, 0.0], [np.nan, 0, 0]])
    o, d = np.array([0.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0])
    assert nearest_pose_to_ray(points, o, d) == 0  # the one behind is closer to the line but ignored
    assert nearest_pose_to_ray(points, o, d, max_distance=0.4) is None
    assert nearest_pose_to_ray(points, o, -d) == 1
    assert nearest_pose_to_ray(points, o, np.array([0.0, 0.0, -1.0])) is None  # nothing in front
    assert nearest_pose_to_ray(np.zeros((0, 3)), o, d) is None


def test_nearest_pose_to_ray_tie_goes_to_the_nearer_point() -> None:
    points = np.array([[1.0, 20.0, 0.0], [1.0, 10.0, 0.0]])
    assert nearest_pose_to_ray(points, np.zeros(3), np.array([0.0, 1.0, 0.0])) == 1


def test_nearest_pose_to_ray_rejects_zero_direction() -> None:
    with pytest.raises(ConfError):
        nearest_pose_to_ray(np.zeros((1, 3)), np.zeros(3), np.zeros(3))


@given(pts=arrays(np.float64, (20, 3), elements=st.floats(-100, 100)),
       target=st.integers(0, 19), direction=arrays(np.float64, 3, elements=st.floats(-1, 1)))
def test_a_ray_through_a_point_picks_a_point_on_the_ray(pts, target, direction) -> None:
    if np.linalg.norm(direction) < 1e-3:
        return
    origin = pts[target] - 5.0 * direction / np.linalg.norm(direction)
    got = nearest_pose_to_ray(pts, origin, direction)
    assert got is not None
    d = direction / np.linalg.norm(direction)
    v = pts[got] - origin
    assert np.linalg.norm(v - (v @ d) * d) <= 1e-6


def test_follow_camera_behind_and_above() -> None:
    cam, look = follow_camera(np.array([1.0, 2.0, 3.0]), 90.0, distance=10.0, height=4.0)  # heading +x
    np.testing.assert_allclose(cam, [-9.0, 2.0, 7.0], atol=1e-12)
    np.testing.assert_array_equal(look, [1.0, 2.0, 3.0])
    cam, _ = follow_camera(np.zeros(3), 0.0, 5.0, 0.0)  # heading +y
    np.testing.assert_allclose(cam, [0.0, -5.0, 0.0], atol=1e-12)


def test_track_headings() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1.0, 5.0]])
    h = track_headings_deg(pts)
    np.testing.assert_allclose(h[:2], [0.0, 90.0])
    assert math.isnan(h[2]) and math.isnan(h[3])  # no horizontal motion
    assert track_headings_deg(np.zeros((1, 3))).shape == (1,)
