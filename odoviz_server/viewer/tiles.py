"""Web-map tiles (XYZ, Web Mercator, 256 px) for the viewer's mini-map, fetched when reachable.

A :class:`TileSource` reads tiles from a URL template (``https://.../{z}/{x}/{y}.png``, or
``file:///folder/{z}/{x}/{y}.png`` for a tile folder on disk) into a disk cache, so each tile is
downloaded once per server. A source that fails (no network, refused, timeout, not an image) is
left alone for ``retry_after_s``: an offline server pays one timeout, not one per selection.

:func:`tile_map` composes the tiles under a lon/lat track into one image and returns the
:class:`MercatorTransform` that puts lon/lat on its pixels, so the track drawn with it lies on the map.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.io.atomic import write_atomic

TILE_PX = 256
#: Web Mercator's latitude limit, degrees (the square world map).
MAX_LAT = 85.05112878
MAX_ZOOM = 19
#: Largest tile body accepted, bytes (a 256 px PNG is ~5–50 kB).
MAX_TILE_BYTES = 2_000_000
USER_AGENT = "odoviz-server/0.1 (self-hosted trajectory viewer; tiles cached on disk)"


def world_pixels(lonlat: np.ndarray, zoom: int) -> np.ndarray:
    """(N, 2) longitude/latitude degrees -> (N, 2) float64 Web Mercator pixels (x east, y south) of
    the whole world at ``zoom`` (2^zoom tiles of ``TILE_PX`` a side). NaN stays NaN."""
    pts = np.asarray(lonlat, np.float64).reshape(-1, 2)
    world = TILE_PX * 2.0**zoom
    lat = np.radians(np.clip(pts[:, 1], -MAX_LAT, MAX_LAT))
    x = (pts[:, 0] + 180.0) / 360.0 * world
    y = (1.0 - np.log(np.tan(lat) + 1.0 / np.cos(lat)) / math.pi) / 2.0 * world
    return np.column_stack([x, y])


@dataclass(frozen=True)
class MercatorTransform:
    """Lon/lat degrees to pixels of a map image: ``pixel = world_pixels(lonlat, zoom) - offset_px``.

    Attributes:
        zoom: the tiles' zoom level.
        offset_px: (x, y) world pixel of the image's top-left corner.
    """

    zoom: int
    offset_px: tuple[float, float]

    def to_pixels(self, lonlat: np.ndarray) -> np.ndarray:
        """(N, 2) lon/lat -> (N, 2) float64 pixel (col, row) of the map image; NaN stays NaN."""
        return world_pixels(lonlat, self.zoom) - np.asarray(self.offset_px)


def fitting_zoom(lonlat: np.ndarray, size: tuple[int, int], margin: int, max_zoom: int = MAX_ZOOM) -> int:
    """The largest zoom (≤ ``max_zoom``) at which the finite points of ``lonlat`` (N, 2) fit in
    ``size`` = (width, height) pixels less ``margin`` on every side."""
    pts = np.asarray(lonlat, np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return 0
    extent = np.ptp(world_pixels(pts, 0), axis=0)
    room = np.array(size, np.float64) - 2 * margin - 1
    fits = [math.log2(r / e) for r, e in zip(room, extent, strict=True) if e > 0 and r > 0]
    return int(min(max_zoom, max(0, math.floor(min(fits))))) if fits else max_zoom


class TileSource:
    """XYZ tiles from ``url_template`` cached under ``cache_dir``.

    Args:
        url_template: ``http(s)://`` or ``file://`` URL with ``{z}``, ``{x}`` and ``{y}``.
        cache_dir: tiles are kept in ``cache_dir/<hash of the template>/{z}/{x}/{y}.png``.
        timeout_s: per-request timeout, seconds.
        retry_after_s: after a failure, seconds during which the source is not asked again.
    Raises:
        ConfError: a template without the three fields or with another scheme.
    """

    def __init__(self, url_template: str, cache_dir: Path, timeout_s: float = 3.0,
                 retry_after_s: float = 300.0) -> None:
        if not all(f"{{{k}}}" in url_template for k in "zxy"):
            raise ConfError(f"tiles: the URL template {url_template!r} needs {{z}}, {{x}} and {{y}}")
        if not url_template.startswith(("http://", "https://", "file://")):
            raise ConfError(f"tiles: the URL template {url_template!r} must be http(s):// or file://")
        self.url_template, self.timeout_s, self.retry_after_s = url_template, timeout_s, retry_after_s
        self.cache_dir = Path(cache_dir) / hashlib.sha256(url_template.encode()).hexdigest()[:16]
        self._failed_at: float | None = None
        self._lock = threading.Lock()

    @property
    def reachable(self) -> bool:
        """False for ``retry_after_s`` after a failed request."""
        failed = self._failed_at
        return failed is None or time.monotonic() - failed >= self.retry_after_s

    def tile(self, z: int, x: int, y: int) -> np.ndarray | None:
        """(256, 256, 3) uint8 RGB tile, from the cache or the source; None when it cannot be had."""
        n = 2**z
        if not (0 <= z <= MAX_ZOOM and 0 <= y < n):
            return None
        x %= n  # the map wraps east–west
        cached = self.cache_dir / str(z) / str(x) / f"{y}.png"
        if cached.is_file():
            image = _decode(cached.read_bytes())
            if image is not None:
                return image
        if not self.reachable:
            return None
        body = self._fetch(self.url_template.format(z=z, x=x, y=y))
        image = None if body is None else _decode(body)
        if body is None or image is None:
            # One failure stands for the source (offline, refused, a bad answer): ask again later.
            with self._lock:
                self._failed_at = time.monotonic()
            return None
        write_atomic(cached, body)
        return image

    def _fetch(self, url: str) -> bytes | None:
        request = urllib.request.Request(url, headers={"User-Agent": USER_AGENT})
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:  # noqa: S310 (scheme checked)
                body: bytes = response.read(MAX_TILE_BYTES + 1)
        except (OSError, urllib.error.URLError, ValueError):
            return None
        return body if len(body) <= MAX_TILE_BYTES else None


def _decode(body: bytes) -> np.ndarray | None:
    """A tile's bytes as (256, 256, 3) RGB, or None if they are not a 256 px image."""
    image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.shape[:2] != (TILE_PX, TILE_PX):
        return None
    return np.ascontiguousarray(image[:, :, ::-1])


def tile_map(source: TileSource, lonlat: np.ndarray, size: tuple[int, int] = (256, 256),
             margin: int = 8) -> tuple[np.ndarray, MercatorTransform] | None:
    """The map under a track: tiles at the largest zoom where the track fits, centred on it.

    Args:
        source: where tiles come from.
        lonlat: (N, 2) longitude/latitude degrees (NaN rows ignored).
        size: (width, height) of the image, pixels.
        margin: pixels the track keeps from every side.
    Returns:
        ((height, width, 3) uint8 RGB image, its transform), or None when a tile is missing or the
        track has no finite point (the caller then draws the bare track).
    """
    pts = np.asarray(lonlat, np.float64).reshape(-1, 2)
    finite = pts[np.isfinite(pts).all(axis=1)]
    if len(finite) == 0:
        return None
    zoom = fitting_zoom(finite, size, margin)
    world = world_pixels(finite, zoom)
    centre = (world.min(axis=0) + world.max(axis=0)) / 2
    offset = np.floor(centre - (np.array(size, np.float64) - 1) / 2)
    transform = MercatorTransform(zoom, (float(offset[0]), float(offset[1])))
    image = np.zeros((size[1], size[0], 3), np.uint8)
    first = np.floor(offset / TILE_PX).astype(int)
    last = np.floor((offset + np.array(size) - 1) / TILE_PX).astype(int)
    for ty in range(first[1], last[1] + 1):
        for tx in range(first[0], last[0] + 1):
            if not 0 <= ty < 2**zoom:
                continue  # beyond the poles: leave black
            tile = source.tile(zoom, tx, ty)
            if tile is None:
                return None
            _paste(image, tile, tx * TILE_PX - int(offset[0]), ty * TILE_PX - int(offset[1]))
    return image, transform


def _paste(image: np.ndarray, tile: np.ndarray, col: int, row: int) -> None:
    """Copy ``tile`` into ``image`` with its top-left at (col, row), clipped to the image."""
    h, w = image.shape[:2]
    r0, c0 = max(row, 0), max(col, 0)
    r1, c1 = min(row + TILE_PX, h), min(col + TILE_PX, w)
    if r0 < r1 and c0 < c1:
        image[r0:r1, c0:c1] = tile[r0 - row:r1 - row, c0 - col:c1 - col]
