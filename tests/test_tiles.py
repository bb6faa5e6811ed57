"""Map tiles for the mini-map: Web Mercator maths against closed-form values, a disk cache that
asks the server once per tile, an unreachable or broken source that is not asked again at once,
and the track drawn where the tiles put its lon/lat (a local tile server stands in for OSM)."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest
from tile_server import serve_tiles, tile_png, tile_rgb

from odoviz_server.errors import ConfError
from odoviz_server.settings import OSM_TILES, settings_from_env
from odoviz_server.viewer.minimap import TRACK_RGB, Minimap
from odoviz_server.viewer.tiles import TILE_PX, TileSource, fitting_zoom, tile_map, world_pixels

#: A stretch of Oxford (lon, lat), about 1.4 km × 0.9 km.
OXFORD = np.array([[-1.2600, 51.7520], [-1.2500, 51.7560], [-1.2400, 51.7600]])


def test_world_pixels_closed_form() -> None:
    px = world_pixels(np.array([[0.0, 0.0], [-180.0, 85.05112878], [180.0, -85.05112878]]), 0)
    np.testing.assert_allclose(px, [[128, 128], [0, 0], [256, 256]], atol=1e-6)
    # the OSM wiki's slippy-map tile formula (asinh form) for a point in Oxford at zoom 15
    lon, lat, n = -1.2577, 51.7520, 2**15
    tile = ((lon + 180) / 360 * n, (1 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2 * n)
    np.testing.assert_allclose(world_pixels(np.array([[lon, lat]]), 15)[0] / TILE_PX, tile, rtol=1e-12)
    assert (math.floor(tile[0]), math.floor(tile[1])) == (16269, 10860)
    assert np.isnan(world_pixels(np.array([[np.nan, 1.0]]), 3)).any()


def test_fitting_zoom_is_the_largest_that_fits() -> None:
    zoom = fitting_zoom(OXFORD, (256, 256), 8)
    extent = np.ptp(world_pixels(OXFORD, zoom), axis=0)
    assert extent.max() <= 256 - 17 and np.ptp(world_pixels(OXFORD, zoom + 1), axis=0).max() > 256 - 17
    assert fitting_zoom(OXFORD[:1], (256, 256), 8) == 19  # one point: the closest zoom


def test_template_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfError, match=r"\{z\}"):
        TileSource("https://example.org/tiles.png", tmp_path)
    with pytest.raises(ConfError, match="http"):
        TileSource("ftp://example.org/{z}/{x}/{y}.png", tmp_path)


def test_tiles_are_fetched_once_then_read_from_the_cache(tmp_path: Path) -> None:
    with serve_tiles() as server:
        source = TileSource(server.url, tmp_path)
        tile = source.tile(15, 16269, 10813)
        assert tile is not None and tile.shape == (256, 256, 3) and tuple(tile[0, 0]) == tile_rgb(15, 16269, 10813)
        again = TileSource(server.url, tmp_path).tile(15, 16269, 10813)  # a new source, same cache
        assert again is not None and np.array_equal(again, tile)
        assert server.requests == ["/15/16269/10813.png"]
        assert source.tile(2, 5, 1) is not None and server.requests[-1] == "/2/1/1.png"  # x wraps
        assert source.tile(2, 0, 4) is None and source.tile(-1, 0, 0) is None  # no such tiles


def test_a_broken_source_is_left_alone_and_nothing_is_cached(tmp_path: Path) -> None:
    with serve_tiles() as server:
        source = TileSource(server.broken_url, tmp_path)
        assert source.tile(3, 1, 1) is None and not source.reachable
        assert source.tile(3, 1, 2) is None and len(server.requests) == 1  # not asked again yet
        assert not any(p.is_file() for p in tmp_path.rglob("*"))
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    offline = TileSource(f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png", tmp_path, retry_after_s=0.0)
    assert offline.tile(1, 0, 0) is None and offline.reachable  # retry_after 0: may ask again


def test_file_templates_read_a_tile_folder(tmp_path: Path) -> None:
    folder = tmp_path / "tiles" / "4" / "7"
    folder.mkdir(parents=True)
    (folder / "5.png").write_bytes(tile_png(4, 7, 5))
    source = TileSource(f"file://{tmp_path}/tiles/{{z}}/{{x}}/{{y}}.png", tmp_path / "cache")
    tile = source.tile(4, 7, 5)
    assert tile is not None and tuple(tile[9, 9]) == tile_rgb(4, 7, 5)


def test_tile_map_puts_each_tile_where_its_pixels_say(tmp_path: Path) -> None:
    with serve_tiles() as server:
        found = tile_map(TileSource(server.url, tmp_path), OXFORD, (256, 200), 8)
    assert found is not None
    image, transform = found
    assert image.shape == (200, 256, 3)
    for col, row in [(0, 0), (255, 199), (128, 100), (17, 180)]:
        wx, wy = np.array([col, row]) + np.array(transform.offset_px)
        expected = tile_rgb(transform.zoom, int(wx // TILE_PX), int(wy // TILE_PX))
        assert tuple(image[row, col]) == expected
    px = transform.to_pixels(OXFORD)
    assert (px >= 8 - 1).all() and (px[:, 0] <= 256 - 8).all() and (px[:, 1] <= 200 - 8).all()


def test_minimap_swaps_in_the_tiles_and_draws_the_track_on_them(tmp_path: Path) -> None:
    ready: list[bool] = []
    with serve_tiles() as server:
        source = TileSource(server.url, tmp_path)
        minimap = Minimap(OXFORD, (256, 256), 8, lonlat=True, tiles=source, attribution="(c) test",
                          on_ready=lambda: ready.append(True))
        assert minimap.tiled.wait(10)
    assert ready == [True]
    image = minimap.render(1, 45.0)
    corner = tuple(image[2, 2])
    assert corner == tile_rgb(minimap.transform.zoom, *(int(v) // TILE_PX for v in minimap.transform.offset_px))
    col, row = np.rint(minimap.transform.to_pixels(OXFORD[2:3])[0]).astype(int)
    assert np.abs(image[row, col].astype(int) - TRACK_RGB).max() < 60  # the track's end lies on the map
    bare = Minimap(OXFORD, (256, 256), 8, lonlat=True)  # no source: the plain background
    assert not bare.tiled.is_set() and tuple(bare.render(None)[2, 2]) == (245, 245, 240)
    assert cv2.absdiff(image, bare.render(1, 45.0)).max() > 0


def test_settings_choose_the_tiles() -> None:
    assert settings_from_env({}).tile_url == OSM_TILES
    assert settings_from_env({"ODOVIZ_TILES": "off"}).tile_url is None
    local = settings_from_env({"ODOVIZ_TILES": "file:///t/{z}/{x}/{y}.png", "ODOVIZ_TILES_ATTRIBUTION": "me"})
    assert local.tile_url == "file:///t/{z}/{x}/{y}.png" and local.tile_attribution == "me"
