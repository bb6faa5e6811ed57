"""The image panel's small map: marker where expected, north up, equal scale, degenerate tracks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.viewer.minimap import (
    BACKGROUND_RGB,
    MARKER_RGB,
    TRACK_RGB,
    Minimap,
    minimap_transform,
    render_minimap,
)

LINE = np.column_stack([np.linspace(0, 100, 11), np.zeros(11)])  # 100 m due east


def colour_at(image: np.ndarray, col: float, row: float) -> tuple[int, ...]:
    return tuple(int(v) for v in image[int(round(row)), int(round(col))])


def near(rgb: tuple[int, ...], want: tuple[int, int, int], tol: int = 30) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(rgb, want, strict=True))


def test_marker_is_drawn_where_the_transform_puts_the_pose() -> None:
    image = render_minimap(LINE, selected=3, size=(200, 100), margin=10)
    assert image.shape == (100, 200, 3) and image.dtype == np.uint8
    col, row = minimap_transform(LINE, (200, 100), 10).to_pixels(LINE[3:4])[0]
    # 100 m over 200 - 20 - 1 px: pose 3 (30 m) sits 30 % of the way from the left margin
    assert col == pytest.approx(10 + 0.3 * 179) and row == pytest.approx(49.5)
    assert near(colour_at(image, col, row), MARKER_RGB)
    assert near(colour_at(image, 12, 49.5), TRACK_RGB, 60)  # the line west of the marker
    assert near(colour_at(image, 100, 10), BACKGROUND_RGB, 0)


def test_north_is_up_and_east_is_right() -> None:
    track = np.array([[0.0, 0.0], [0.0, 50.0], [50.0, 50.0]])
    px = minimap_transform(track, (100, 100), 0).to_pixels(track)
    assert px[1, 1] < px[0, 1]  # north is a smaller row
    assert px[2, 0] > px[1, 0]  # east is a larger column


def test_aspect_is_preserved_in_a_non_square_image() -> None:
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    px = minimap_transform(square, (300, 100), 5).to_pixels(square)
    width, height = px[:, 0].max() - px[:, 0].min(), px[:, 1].max() - px[:, 1].min()
    assert width == pytest.approx(height) == pytest.approx(89.0)  # fitted to the shorter side
    assert px[:, 0].mean() == pytest.approx(149.5)  # centred


def test_lonlat_shrinks_longitude_by_cos_latitude() -> None:
    lat = 60.0
    box = np.array([[0.0, lat - 0.005], [0.02, lat + 0.005]])  # 0.02° lon = 0.01° lat on the ground at 60°
    px = minimap_transform(box, (200, 200), 0, lonlat=True).to_pixels(box)
    span = np.abs(px[1] - px[0])
    assert span[0] == pytest.approx(span[1], rel=1e-3)
    assert math.isclose(minimap_transform(box, lonlat=True).x_factor, 0.5, rel_tol=1e-3)


def test_heading_tick_points_along_the_heading() -> None:
    one = np.array([[5.0, 5.0]])
    east = render_minimap(one, 0, size=(64, 64), margin=4, heading_deg=90.0)
    north = render_minimap(one, 0, size=(64, 64), margin=4, heading_deg=0.0)
    centre = 31.5
    assert near(colour_at(east, centre + 11, centre), MARKER_RGB, 40)
    assert near(colour_at(east, centre, centre - 11), BACKGROUND_RGB, 10)
    assert near(colour_at(north, centre, centre - 11), MARKER_RGB, 40)


@pytest.mark.parametrize("xy", [
    np.array([[3.0, 4.0]]),                                   # one pose
    np.full((5, 2), 7.0),                                     # all equal
    np.array([[0.0, 0.0], [np.nan, np.nan], [10.0, 10.0]]),   # a gap
    np.full((3, 2), np.nan),                                  # nothing finite
    np.zeros((0, 2)),                                         # empty
])
def test_degenerate_tracks_render(xy) -> None:
    selected = 0 if len(xy) else None
    image = render_minimap(xy, selected, size=(80, 60), margin=8)
    assert image.shape == (60, 80, 3)
    if len(xy) and np.isfinite(xy[0]).all():
        col, row = minimap_transform(xy, (80, 60), 8).to_pixels(xy[:1])[0]
        assert near(colour_at(image, col, row), MARKER_RGB)
        if np.ptp(xy[np.isfinite(xy).all(1)], 0).max() == 0:
            assert (col, row) == (39.5, 29.5)  # no extent: in the middle


def test_nan_selected_pose_gets_no_marker_and_gaps_are_not_bridged() -> None:
    xy = np.array([[0.0, 0.0], [50.0, 0.0], [np.nan, np.nan], [50.0, 50.0], [100.0, 50.0]])
    image = render_minimap(xy, selected=2, size=(120, 70), margin=10)
    assert not (np.abs(image.astype(int) - MARKER_RGB).sum(axis=2) < 30).any()
    px = minimap_transform(xy, (120, 70), 10).to_pixels(xy)
    mid = (px[1] + px[3]) / 2  # between the two runs: background
    assert near(colour_at(image, *mid), BACKGROUND_RGB, 0)


@pytest.mark.parametrize("xy, selected, size, margin", [
    (np.zeros((3, 3)), None, (64, 64), 8), (LINE, 11, (64, 64), 8), (LINE, -1, (64, 64), 8),
    (LINE, None, (10, 64), 8), (LINE, None, (64, 64), -1),
])
def test_bad_inputs(xy, selected, size, margin) -> None:
    with pytest.raises(ConfError):
        render_minimap(xy, selected, size=size, margin=margin)


def test_minimap_draws_the_track_once_and_marks_any_pose() -> None:
    minimap = Minimap(LINE, size=(200, 100), margin=10)
    np.testing.assert_array_equal(minimap.render(3), render_minimap(LINE, 3, size=(200, 100), margin=10))
    np.testing.assert_array_equal(minimap.render(None), minimap.track)
    assert not np.array_equal(minimap.render(5, 45.0), minimap.render(5))
    with pytest.raises(ConfError):
        minimap.render(len(LINE))
