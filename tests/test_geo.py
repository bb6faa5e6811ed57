"""Geo helpers against independent values (real RobotCar UTM columns, closed-form sphere arcs)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from odoviz_server.model import geo


def test_haversine_one_degree_of_equator_is_r_times_pi_over_180():
    d = geo.haversine_m(0.0, 0.0, 0.0, 1.0)
    assert d == pytest.approx(geo.EARTH_RADIUS_M * math.pi / 180, rel=1e-12)


def test_haversine_pole_to_equator_is_a_quarter_circle():
    assert geo.haversine_m(90.0, 0.0, 0.0, 123.0) == pytest.approx(geo.EARTH_RADIUS_M * math.pi / 2)


def test_utm_matches_the_real_robotcar_row():
    # gps/ins.csv of 2014-12-10-18-10-50, first row: lat, lon -> northing, easting in zone 30U.
    easting, northing, epsg = geo.lla_to_utm(np.array([51.760643]), np.array([-1.261250]))
    assert epsg == 32630
    # The file prints degrees to 6 decimals (0.11 m of latitude), hence the tolerance.
    assert easting[0] == pytest.approx(619997.429080, abs=0.1)
    assert northing[0] == pytest.approx(5735847.027321, abs=0.1)


def test_enu_origin_and_directions():
    origin = (51.76, -1.26, 100.0)
    enu = geo.lla_to_enu(np.array([[51.76, -1.26, 100.0], [51.761, -1.26, 100.0], [51.76, -1.259, 105.0]]), origin)
    assert np.allclose(enu[0], 0, atol=1e-6)
    # 0.001 deg of latitude at 51.76 N is about 111.3 m north (meridian arc), east 0.
    assert enu[1, 1] == pytest.approx(111.3, abs=0.3) and abs(enu[1, 0]) < 1e-6
    # 0.001 deg of longitude is about 111.3 * cos(51.76) = 68.9 m east; 5 m up (minus curvature).
    assert enu[2, 0] == pytest.approx(68.97, abs=0.2) and enu[2, 2] == pytest.approx(5.0, abs=0.01)


def test_enu_distance_agrees_with_utm_distance_locally():
    lat = np.array([51.7606, 51.7620, 51.7500])
    lon = np.array([-1.2612, -1.2500, -1.2700])
    enu = geo.lla_to_enu(np.column_stack([lat, lon, np.zeros(3)]), (lat[0], lon[0], 0.0))
    e, n, _ = geo.lla_to_utm(lat, lon)
    d_enu = np.linalg.norm(enu[1:, :2] - enu[0, :2], axis=1)
    d_utm = np.hypot(e[1:] - e[0], n[1:] - n[0])
    # UTM scale in zone 30 near 1.26 W is within 0.04 % of true scale.
    assert np.allclose(d_enu, d_utm, rtol=5e-4)


@given(st.floats(-80, 80), st.floats(-179, 179), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01))
def test_enu_round_trip(lat, lon, dlat, dlon):
    origin = (lat, lon, 10.0)
    lla = np.array([[lat + dlat, lon + dlon, 30.0]])
    back = geo.enu_to_lla(geo.lla_to_enu(lla, origin), origin)
    assert np.allclose(back, lla, atol=1e-7)


@pytest.mark.parametrize("a,b,want", [(350, 10, 20), (10, 350, -20), (0, 180, -180), (90, 90, 0), (359, 0, 1)])
def test_heading_difference_wraps(a, b, want):
    assert geo.heading_difference_deg(a, b) == pytest.approx(want)


def test_path_length_of_a_square_ignores_altitude():
    square = np.array([[0, 0, 0], [10, 0, 5], [10, 10, -3], [0, 10, 0], [0, 0, 0]], float)
    assert geo.path_length_m(square) == pytest.approx(40.0)
    # KITTI's ground plane is x-z: y (down) is ignored there.
    assert geo.path_length_m(square[:, [0, 2, 1]], ground_axes=(0, 2)) == pytest.approx(40.0)


def test_path_length_on_gps_uses_haversine():
    gps = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 500.0]])
    assert geo.path_length_m(gps_lla=gps) == pytest.approx(geo.haversine_m(0, 0, 0, 1))
