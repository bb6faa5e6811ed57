"""Web map and street view links of a pose."""

from __future__ import annotations

from urllib.parse import parse_qs, urlsplit

import pytest
from hypothesis import given
from hypothesis import strategies as st

from odoviz_server.errors import ConfError
from odoviz_server.viewer.links import osm_url, street_view_url


def test_osm_url_by_hand() -> None:
    assert osm_url(51.760643, -1.26125) == (
        "https://www.openstreetmap.org/?mlat=51.760643&mlon=-1.261250#map=18/51.760643/-1.261250")
    assert osm_url(-27.5, 153, zoom=12).endswith("#map=12/-27.500000/153.000000")


def test_street_view_url_by_hand() -> None:
    assert street_view_url(51.760643, -1.26125, 268.26) == (
        "https://www.google.com/maps/@?api=1&map_action=pano&viewpoint=51.760643,-1.261250&heading=268.3")


@given(lat=st.floats(-90, 90), lon=st.floats(-180, 180), heading=st.floats(-1e4, 1e4))
def test_street_view_query_round_trips(lat, lon, heading) -> None:
    query = parse_qs(urlsplit(street_view_url(lat, lon, heading)).query)
    assert query["map_action"] == ["pano"] and query["api"] == ["1"]
    got_lat, got_lon = map(float, query["viewpoint"][0].split(","))
    assert abs(got_lat - lat) <= 5e-7 and abs(got_lon - lon) <= 5e-7
    assert 0.0 <= float(query["heading"][0]) <= 360.0


@pytest.mark.parametrize("lat, lon", [(91, 0), (-90.5, 0), (0, 180.1), (float("nan"), 0), (0, float("inf")),
                                      (True, 0), ("51", 0)])
def test_coordinates_out_of_range(lat, lon) -> None:
    with pytest.raises(ConfError):
        osm_url(lat, lon)
    with pytest.raises(ConfError):
        street_view_url(lat, lon, 0.0)


@pytest.mark.parametrize("zoom", [-1, 20, 1.5, True])
def test_bad_zoom(zoom) -> None:
    with pytest.raises(ConfError):
        osm_url(0, 0, zoom=zoom)


@pytest.mark.parametrize("heading", [float("nan"), float("inf"), None])
def test_bad_heading(heading) -> None:
    with pytest.raises(ConfError):
        street_view_url(0, 0, heading)
