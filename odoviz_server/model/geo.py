"""Geodesy helpers (pure functions on arrays).

Positions from GPS go into a local East-North-Up (ENU) frame about an explicit origin, so that
several traversals of one route can share one frame: pass the same origin to each.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pyproj

#: Earth radius used for haversine distances. The original OdoViz used 6378.137 km (WGS84 equatorial).
EARTH_RADIUS_M = 6_378_137.0


@lru_cache(maxsize=64)
def _enu_transformer(lat0: float, lon0: float, alt0: float) -> pyproj.Transformer:
    pipeline = (
        "+proj=pipeline +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0={alt0!r}"
    )
    return pyproj.Transformer.from_pipeline(pipeline)


def lla_to_enu(lla: np.ndarray, origin_lla: tuple[float, float, float]) -> np.ndarray:
    """WGS84 (lat, lon, alt) to local ENU metres about ``origin_lla``.

    Args:
        lla: (N, 3) latitude and longitude in degrees, altitude in metres (ellipsoidal).
        origin_lla: (lat, lon, alt) of the frame origin.
    Returns:
        (N, 3) float64 east, north, up in metres.
    """
    lla = np.asarray(lla, np.float64).reshape(-1, 3)
    t = _enu_transformer(*map(float, origin_lla))
    e, n, u = t.transform(lla[:, 1], lla[:, 0], lla[:, 2])
    return np.column_stack([e, n, u])


def enu_to_lla(enu: np.ndarray, origin_lla: tuple[float, float, float]) -> np.ndarray:
    """Inverse of :func:`lla_to_enu`: (N, 3) ENU metres to (N, 3) lat, lon (degrees), alt (metres)."""
    enu = np.asarray(enu, np.float64).reshape(-1, 3)
    t = _enu_transformer(*map(float, origin_lla))
    lon, lat, alt = t.transform(enu[:, 0], enu[:, 1], enu[:, 2], direction=pyproj.enums.TransformDirection.INVERSE)
    return np.column_stack([lat, lon, alt])


def utm_epsg(lat: float, lon: float) -> int:
    """EPSG code of the WGS84 UTM zone holding (lat, lon) in degrees (standard zones, no exceptions)."""
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    return (32600 if lat >= 0 else 32700) + zone


def lla_to_utm(lat: np.ndarray, lon: np.ndarray, epsg: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Latitude/longitude (degrees) to UTM easting, northing (metres) in zone ``epsg`` (default: of the first)."""
    lat = np.asarray(lat, np.float64)
    lon = np.asarray(lon, np.float64)
    epsg = epsg or utm_epsg(float(lat.flat[0]), float(lon.flat[0]))
    t = pyproj.Transformer.from_crs(4326, epsg, always_xy=True)
    easting, northing = t.transform(lon, lat)
    return np.asarray(easting), np.asarray(northing), epsg


def haversine_m(lat1: np.ndarray, lon1: np.ndarray, lat2: np.ndarray, lon2: np.ndarray,
                radius_m: float = EARTH_RADIUS_M) -> np.ndarray:
    """Great-circle distance in metres between points given in degrees (broadcasting)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dphi = p2 - p1
    dlmb = np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dphi / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlmb / 2) ** 2
    return 2 * radius_m * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def heading_difference_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed smallest difference ``b - a`` of headings in degrees, wrapped to [-180, 180):
    ``(b - a + 180) mod 360 - 180``, the modulo by :func:`wrap_360` (np.mod's numbers)."""
    wrapped = wrap_360(np.asarray(b, np.float64) - np.asarray(a, np.float64) + 180.0)
    wrapped -= 180.0
    return wrapped


def wrap_360(degrees: np.ndarray) -> np.ndarray:
    """``np.mod(degrees, 360.0)``, the same numbers (signed zeros included), without its division
    when every value lies in [-360, 720), as headings and their sums with a difference do:
    there ``fmod`` is the value itself or the value − 360 (exact), and np.mod then adds 360 to a
    negative one and gives +0.0 for a zero. A fresh array (np.mod's own answer for a scalar)."""
    d = np.asarray(degrees, np.float64)
    if not d.ndim or not d.size or not (float(d.min()) >= -360.0 and float(d.max()) < 720.0):
        return np.mod(d, 360.0)
    out = np.add(d, 0.0)  # a copy in which -0.0 is +0.0, as np.mod gives
    high = d >= 360.0  # taken before the step below: -1e-20 + 360 rounds to 360.0, and stays (np.mod too)
    np.add(out, 360.0, out=out, where=d < 0.0)
    np.subtract(out, 360.0, out=out, where=high)  # zeros from either step are +0.0
    return out


def step_lengths_m(positions_xyz_m: np.ndarray | None = None, gps_lla: np.ndarray | None = None,
                   ground_axes: tuple[int, int] = (0, 1)) -> np.ndarray:
    """(N-1,) distances between consecutive poses, ignoring altitude.

    Haversine on ``gps_lla`` (N, 3) when given, otherwise Euclidean in the ground plane of
    ``positions_xyz_m`` (N, 3), spanned by ``ground_axes`` (KITTI's ground plane is x-z: ``(0, 2)``).
    Steps touching a NaN position count as 0.
    """
    if gps_lla is not None:
        g = np.asarray(gps_lla)
        d = haversine_m(g[:-1, 0], g[:-1, 1], g[1:, 0], g[1:, 1])
    elif positions_xyz_m is not None:
        p = np.asarray(positions_xyz_m)[:, list(ground_axes)]
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    else:
        raise ValueError("step_lengths_m needs positions or GPS")
    return np.nan_to_num(d, nan=0.0)


def path_length_m(positions_xyz_m: np.ndarray | None = None, gps_lla: np.ndarray | None = None,
                  ground_axes: tuple[int, int] = (0, 1)) -> float:
    """Total ground-plane path length in metres (see :func:`step_lengths_m`)."""
    return float(step_lengths_m(positions_xyz_m, gps_lla, ground_axes).sum())
