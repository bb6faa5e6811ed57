"""The Selection folder's stepping, the Animate replay and the State folder's indicator in a real
browser (Chromium + SwiftShader)."""

from __future__ import annotations

from typing import Any

import pytest
from tile_server import tile_rgb
from viewer_ui import INS, load, set_number, shown_index, wait_for_minimap, wait_index_above

pytestmark = pytest.mark.browser


def test_next_steps_the_selection(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    page.get_by_role("button", name="Next", exact=True).click()
    first = shown_index(page)
    page.get_by_role("button", name="Next", exact=True).click()
    second = wait_index_above(page, first)
    page.get_by_text("Mini-map", exact=True).wait_for()  # the image label, shown with the image
    page.keyboard.press("n")  # hotkey N (viser's command palette)
    assert wait_index_above(page, second) > second  # the image label, shown with the image


def test_minimap_shows_the_track_on_map_tiles(open_viewer: Any) -> None:
    """The server's tiles come from the local tile server (conftest): each tile is one solid colour
    with blue 200 + zoom, so most of the mini-map is such colours once the tiles arrived."""
    page = open_viewer()
    load(page, INS)
    page.get_by_role("button", name="Next", exact=True).click()

    def on_tiles(rgb: Any) -> bool:
        blue = rgb[:, :, 2].astype(int)
        return bool(((blue >= tile_rgb(10, 0, 0)[2]) & (blue <= tile_rgb(19, 0, 0)[2])).mean() > 0.5)

    rgb = wait_for_minimap(page, on_tiles)
    assert (rgb != (245, 245, 240)).any(axis=2).mean() > 0.9  # not the bare background


def test_save_then_a_change_shows_changed(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    page.get_by_role("button", name="Save", exact=True).click()
    page.get_by_text("State: saved", exact=True).wait_for()
    set_number(page, "Rate", 2)
    page.get_by_text("State: changed since last save", exact=True).wait_for()


def test_play_advances_the_index(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    page.get_by_role("button", name="Next", exact=True).click()
    first = shown_index(page)
    page.get_by_role("button", name="Play", exact=True).click()
    page.get_by_role("button", name="Pause", exact=True).wait_for()
    assert wait_index_above(page, first) > first
    page.get_by_role("button", name="Pause", exact=True).click()
    page.get_by_role("button", name="Play", exact=True).wait_for()


def test_a_new_tab_offers_the_saved_session(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    page.get_by_role("button", name="Save", exact=True).click()
    page.get_by_text("State: saved", exact=True).wait_for()
    again = page.context.new_page()  # same browser profile: same local storage
    again.set_default_timeout(20_000)
    again.goto(page.url)
    again.get_by_text("Loaded: none").wait_for()
    again.get_by_role("button", name="Restore last session", exact=True).click()
    again.get_by_text("Restored 1 trajectories.").wait_for()
    again.get_by_text("State: saved", exact=True).wait_for()
    assert again.get_by_text(INS).count()
