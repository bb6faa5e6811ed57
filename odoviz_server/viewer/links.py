"""Links that open a pose in a web map or in street view (docs/methods.md §5, the image panel).

Pure string building: nothing here touches the network.
"""

from __future__ import annotations

import math
from urllib.parse import urlencode

from odoviz_server.errors import ConfError

#: OpenStreetMap's standard layer zooms.
OSM_MAX_ZOOM = 19


def _coordinate(value: float, limit: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or abs(value) > limit:
        raise ConfError(f"{name} must be a finite number in [-{limit:g}, {limit:g}] degrees, got {value!r}")
    return float(value)


def osm_url(lat: float, lon: float, zoom: int = 18) -> str:
    """OpenStreetMap with a marker at (lat, lon) degrees, e.g.
    ``https://www.openstreetmap.org/?mlat=51.760643&mlon=-1.261250#map=18/51.760643/-1.261250``.

    Raises:
        ConfError: latitude outside [-90, 90], longitude outside [-180, 180], zoom not an int in [0, 19].
    """
    lat, lon = _coordinate(lat, 90.0, "latitude"), _coordinate(lon, 180.0, "longitude")
    if isinstance(zoom, bool) or not isinstance(zoom, int) or not 0 <= zoom <= OSM_MAX_ZOOM:
        raise ConfError(f"zoom must be an integer in [0, {OSM_MAX_ZOOM}], got {zoom!r}")
    return f"https://www.openstreetmap.org/?mlat={lat:.6f}&mlon={lon:.6f}#map={zoom}/{lat:.6f}/{lon:.6f}"


def street_view_url(lat: float, lon: float, heading_deg: float) -> str:
    """Google Maps street view panorama nearest (lat, lon) degrees, looking along ``heading_deg``
    (clockwise from north; wrapped into [0, 360)), by the Maps URLs API:
    ``https://www.google.com/maps/@?api=1&map_action=pano&viewpoint=lat,lon&heading=h``.

    Raises:
        ConfError: coordinates out of range, or a heading that is not a finite number.
    """
    lat, lon = _coordinate(lat, 90.0, "latitude"), _coordinate(lon, 180.0, "longitude")
    if isinstance(heading_deg, bool) or not isinstance(heading_deg, int | float) or not math.isfinite(heading_deg):
        raise ConfError(f"heading must be a finite number of degrees, got {heading_deg!r}")
    heading = float(heading_deg) % 360.0
    query = urlencode({"api": 1, "map_action": "pano", "viewpoint": f"{lat:.6f},{lon:.6f}",
                       "heading": f"{heading:.1f}"}, safe=",")
    return f"https://www.google.com/maps/@?{query}"
