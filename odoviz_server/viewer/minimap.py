"""The image panel's small map (docs/methods.md §5): the whole track drawn with OpenCV, north up, equal
scale on both axes, the selected pose as a marker with a heading tick.

Map tiles when reachable: for a lon/lat track and a :class:`~odoviz_server.viewer.tiles.TileSource`, the
tiles are fetched in a background thread while the bare track is shown; when they are all there
the track is redrawn on them in Web Mercator and ``on_ready`` is called (the panel then shows the
current pose again). Without a source, without network, or for a metric track (KITTI, NVM), the
map stays the bare track on a plain background.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.viewer.tiles import MercatorTransform, TileSource, tile_map

BACKGROUND_RGB = (245, 245, 240)
TRACK_RGB = (40, 90, 200)
MARKER_RGB = (230, 30, 30)
OUTLINE_RGB = (255, 255, 255)
MARKER_RADIUS_PX = 5
TICK_PX = 14
#: cv2 fixed-point fraction bits: sub-pixel positions for the anti-aliased polyline.
_SHIFT = 4


@dataclass(frozen=True)
class MinimapTransform:
    """Map coordinates to image pixels: ``col = cx + scale·(x·x_factor - mx)``, ``row = cy - scale·(y - my)``
    (rows grow downwards, so north is up).

    Attributes:
        scale: pixels per unit (metre, or degree of latitude for lon/lat input), the same on both axes.
        x_factor: 1 for metres; cos(mean latitude) for lon/lat, so a degree of longitude is drawn as
            long as it is on the ground.
        centre_xy: (mx, my) the middle of the track's bounding box (x already multiplied by x_factor).
        centre_px: (cx, cy) the middle of the image, pixels.
    """

    scale: float
    x_factor: float
    centre_xy: tuple[float, float]
    centre_px: tuple[float, float]

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) map coordinates -> (N, 2) float64 pixel (col, row); NaN stays NaN."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        col = self.centre_px[0] + self.scale * (xy[:, 0] * self.x_factor - self.centre_xy[0])
        row = self.centre_px[1] - self.scale * (xy[:, 1] - self.centre_xy[1])
        return np.column_stack([col, row])


def _checked(xy: np.ndarray, size: tuple[int, int], margin: int) -> np.ndarray:
    pts = np.asarray(xy, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ConfError(f"minimap: xy must have shape (N, 2), got {pts.shape}")
    width, height = size
    if margin < 0 or width < 2 * margin + 2 or height < 2 * margin + 2:
        raise ConfError(f"minimap: size {size} too small for margin {margin}")
    return pts


def minimap_transform(xy: np.ndarray, size: tuple[int, int] = (256, 256), margin: int = 8,
                      lonlat: bool = False) -> MinimapTransform:
    """The transform fitting the finite points of ``xy`` (N, 2) into ``size`` = (width, height) pixels
    less ``margin`` on every side, at one scale for both axes, centred. A track without extent (one
    pose, all equal, no finite point) gets 1 pixel per unit and sits in the middle."""
    pts = _checked(xy, size, margin)
    finite = pts[np.isfinite(pts).all(axis=1)]
    x_factor = math.cos(math.radians(float(np.mean(finite[:, 1])))) if lonlat and len(finite) else 1.0
    if len(finite):
        xs, ys = finite[:, 0] * x_factor, finite[:, 1]
        lo, hi = np.array([xs.min(), ys.min()]), np.array([xs.max(), ys.max()])
    else:
        lo = hi = np.zeros(2)
    extent = hi - lo
    room = np.array(size, np.float64) - 2 * margin - 1
    fits = [r / e for r, e in zip(room, extent, strict=True) if e > 0]
    mid = (lo + hi) / 2
    return MinimapTransform(scale=min(fits) if fits else 1.0, x_factor=x_factor,
                            centre_xy=(float(mid[0]), float(mid[1])),
                            centre_px=((size[0] - 1) / 2, (size[1] - 1) / 2))


class Minimap:
    """A track drawn once, marked many times: ``Minimap(xy).render(selected)`` costs a copy of the
    image and a marker (~0.1 ms), where drawing a 1M-pose track takes ~0.1 s. Arguments as
    :func:`render_minimap`, plus:

    Args:
        tiles: with ``lonlat``, fetch map tiles from here (in a thread) and draw the track on them.
        attribution: text for the tiles' corner (e.g. OpenStreetMap's), or None.
        on_ready: called (from the fetching thread) once the tiled map replaced the bare one.
    """

    def __init__(self, xy: np.ndarray, size: tuple[int, int] = (256, 256), margin: int = 8,
                 lonlat: bool = False, tiles: TileSource | None = None, attribution: str | None = None,
                 on_ready: Callable[[], object] | None = None) -> None:
        pts = _checked(xy, size, margin)
        self.transform: MinimapTransform | MercatorTransform = minimap_transform(pts, size, margin, lonlat)
        track = np.full((size[1], size[0], 3), BACKGROUND_RGB, np.uint8)
        self._drawn = _drawn_on(track, self.transform.to_pixels(pts))
        self.tiled = threading.Event()
        if tiles is not None and lonlat:
            threading.Thread(target=self._fetch_tiles, args=(tiles, pts, size, margin, attribution, on_ready),
                             name="odoviz-minimap-tiles", daemon=True).start()

    @property
    def pixels(self) -> np.ndarray:
        """(N, 2) pixel (col, row) of every pose on the current map."""
        return self._drawn[1]

    @property
    def track(self) -> np.ndarray:
        """(height, width, 3) uint8 RGB: the current map with the track, read-only."""
        return self._drawn[0]

    def render(self, selected: int | None, heading_deg: float | None = None) -> np.ndarray:
        """(height, width, 3) uint8 RGB: the track with pose ``selected`` marked (see :func:`render_minimap`)."""
        track, pixels = self._drawn  # one read: the tile thread swaps both together
        if selected is not None and not 0 <= selected < len(pixels):
            raise ConfError(f"minimap: selected {selected} out of range for {len(pixels)} poses")
        image = track.copy()
        if selected is not None and np.isfinite(pixels[selected]).all():
            _draw_marker(image, pixels[selected], heading_deg)
        return image

    def _fetch_tiles(self, tiles: TileSource, lonlat: np.ndarray, size: tuple[int, int], margin: int,
                     attribution: str | None, on_ready: Callable[[], object] | None) -> None:
        found = tile_map(tiles, lonlat, size, margin)
        if found is None:
            return  # unreachable or incomplete: the bare track stays
        background, transform = found
        if attribution:
            _draw_attribution(background, attribution)
        self.transform = transform
        self._drawn = _drawn_on(background, transform.to_pixels(lonlat))
        self.tiled.set()
        if on_ready is not None:
            on_ready()


def render_minimap(xy: np.ndarray, selected: int | None, size: tuple[int, int] = (256, 256), margin: int = 8,
                   heading_deg: float | None = None, lonlat: bool = False) -> np.ndarray:
    """The small map of a track.

    Args:
        xy: (N, 2) positions: metres (x east, y north), or (longitude, latitude) degrees with ``lonlat``.
            NaN rows break the line (they are gaps, not drawn).
        selected: index of the pose to mark, or None; a pose with a NaN position gets no marker.
        size: (width, height) of the image, pixels.
        margin: pixels kept free on every side.
        heading_deg: the selected pose's heading, clockwise from north; draws a tick that way.
        lonlat: ``xy`` is (longitude, latitude); longitudes are shrunk by cos(latitude).
    Returns:
        (height, width, 3) uint8 RGB image.
    Raises:
        ConfError: wrong shape, a size too small for the margin, or ``selected`` out of range.
    """
    return Minimap(xy, size, margin, lonlat).render(selected, heading_deg)


def _drawn_on(background: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(read-only image with the track drawn on ``background``, ``pixels``)."""
    _draw_track(background, pixels)
    background.flags.writeable = False
    return background, pixels


def _draw_attribution(image: np.ndarray, text: str) -> None:
    """``text`` small in the bottom-right corner on a light band (tile providers ask for it)."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.3
    (w, h), base = cv2.getTextSize(text, font, scale, 1)
    rows, cols = image.shape[:2]
    band = image[rows - h - base - 3:, max(cols - w - 4, 0):]
    band[:] = (0.35 * band + 0.65 * 255).astype(np.uint8)
    cv2.putText(image, text, (max(cols - w - 2, 0), rows - base - 1), font, scale, (60, 60, 60), 1, cv2.LINE_AA)


def _fixed(p: np.ndarray) -> np.ndarray:
    """Pixel coordinates as cv2's fixed-point int32 (``_SHIFT`` fraction bits)."""
    return np.rint(np.asarray(p) * (1 << _SHIFT)).astype(np.int32)


def _draw_track(image: np.ndarray, pixels: np.ndarray) -> None:
    """Anti-aliased polylines over each run of finite points; a lone point is a dot."""
    finite = np.isfinite(pixels).all(axis=1)
    edges = np.flatnonzero(np.diff(np.r_[0, finite.astype(np.int8), 0]))
    runs = [pixels[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True)]
    lines = [_fixed(_thinned(run)).reshape(-1, 1, 2) for run in runs if len(run) > 1]
    if lines:
        cv2.polylines(image, lines, False, TRACK_RGB, 2, cv2.LINE_AA, _SHIFT)
    for run in runs:
        if len(run) == 1:
            cv2.circle(image, tuple(int(v) for v in _fixed(run[0])), 2 << _SHIFT, TRACK_RGB, -1, cv2.LINE_AA,
                       _SHIFT)


def _thinned(run: np.ndarray) -> np.ndarray:
    """``run`` (M, 2) pixels without the points that stay in the same pixel as the one before (the
    last is kept): a 1M-pose track becomes a few thousand vertices, the drawing looks the same."""
    moved = np.any(np.diff(np.rint(run), axis=0) != 0, axis=1)
    return run[np.r_[True, moved[:-1], True]] if len(run) > 2 else run


def _draw_marker(image: np.ndarray, at: np.ndarray, heading_deg: float | None) -> None:
    """A filled disc with a white outline at ``at`` (col, row), and a tick along the heading."""
    centre = tuple(int(v) for v in _fixed(at))
    if heading_deg is not None and math.isfinite(heading_deg):
        h = math.radians(heading_deg)
        tip = at + TICK_PX * np.array([math.sin(h), -math.cos(h)])
        cv2.line(image, centre, tuple(int(v) for v in _fixed(tip)), MARKER_RGB, 2, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, centre, (MARKER_RADIUS_PX + 1) << _SHIFT, OUTLINE_RGB, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, centre, MARKER_RADIUS_PX << _SHIFT, MARKER_RGB, -1, cv2.LINE_AA, _SHIFT)
