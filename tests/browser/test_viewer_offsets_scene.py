"""The Offsets and Scene folders in a real browser: a rotation offset turns the drawn run at once,
and "Top view" moves the camera."""

from __future__ import annotations

from typing import Any

import pytest
from viewer_ui import INS, load, open_folder, red_orange, set_vector, wait_for_pixels

pytestmark = pytest.mark.browser
#: Enough changed pixels of the trajectory's colours to be a different picture, not noise.
MIN_PIXELS = 200


def test_rotation_offset_changes_the_picture(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    before = wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS)
    open_folder(page, "Offsets")
    page.get_by_text("Offsets of:").wait_for()
    set_vector(page, "Rotation deg", 2, 100)  # snaps to 90° about z
    page.wait_for_function("() => [...document.querySelectorAll('input')].some(i => i.value === '90')")
    after = wait_for_pixels(page, lambda im: (red_orange(im) != red_orange(before)).sum() > MIN_PIXELS)
    assert red_orange(after).sum() > MIN_PIXELS  # still drawn, turned


def test_top_view_moves_the_camera(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    before = wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS)
    open_folder(page, "Scene")
    page.get_by_role("button", name="Top view").click()
    after = wait_for_pixels(page, lambda im: (red_orange(im) != red_orange(before)).sum() > MIN_PIXELS)
    assert red_orange(after).sum() > MIN_PIXELS
