"""The HTMap overlay in a real browser: the real RobotCar night run is loaded, the HTMap folder is
filled with the real result set, Show colours its sampled poses by location (palette hues that the
red -> orange trajectory never has) and draws the loop closures as red segments; Clear takes them away."""

from __future__ import annotations

import re
from typing import Any

import cv2
import numpy as np
import pytest
from viewer_ui import field, load, wait_for_pixels

from odoviz_server.htmap.overlay import PALETTE_HUES_DEG

pytestmark = pytest.mark.browser

NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
REAL = "htmap/odoviz_htmap_results"
#: Palette hues of the locations away from the trajectory's red -> orange (0°–39°) and the loops' red.
LOCATION_HUES = [h for h in PALETTE_HUES_DEG if 60.0 <= h <= 330.0]
MIN_PIXELS = 40


def hues(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) hue in degrees and a mask of saturated, bright pixels (not the grey grid or background)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV_FULL).astype(np.float64)
    return hsv[..., 0] * 360.0 / 256.0, (hsv[..., 1] > 120) & (hsv[..., 2] > 100)


def palette_hues_seen(rgb: np.ndarray) -> int:
    """How many of :data:`LOCATION_HUES` cover at least MIN_PIXELS pixels (within 12°)."""
    hue, vivid = hues(rgb)
    return sum(int((vivid & (np.abs(hue - h) < 12.0)).sum() >= MIN_PIXELS) for h in LOCATION_HUES)


def pure_red(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: the loops' (255, 0, 0), far from the trajectory's orange side."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (r > 190) & (g < 40) & (b < 40)


def test_real_result_on_the_real_run(open_real_viewer: Any) -> None:
    page = open_real_viewer()
    load(page, NIGHT)
    before = wait_for_pixels(page, lambda im: hues(im)[1].sum() > 200)  # the trajectory is drawn
    assert palette_hues_seen(before) == 0
    red_before = int(pure_red(before).sum())
    box = field(page, "Results folder")
    box.fill(REAL)
    box.press("Enter")
    page.get_by_role("button", name="Show on active trajectory", exact=True).click()
    page.get_by_text("Inliers 45").wait_for()
    shown = wait_for_pixels(page, lambda im: palette_hues_seen(im) >= 4 and pure_red(im).sum() > red_before + 150)
    assert palette_hues_seen(shown) >= 4
    text = page.get_by_role("table").last.inner_text()
    assert "84" in text and "21" in text  # locations, loops
    page.get_by_role("button", name="Clear", exact=True).click()
    wait_for_pixels(page, lambda im: palette_hues_seen(im) == 0)


def test_run_htmap_from_the_viewer(open_viewer: Any) -> None:
    """On the demo (rendered images): Run HTMap starts a server job, its progress bar and status
    follow it, and the finished result is shown on the trajectory in location colours."""
    from viewer_ui import INS, set_number

    page = open_viewer()
    load(page, INS)
    wait_for_pixels(page, lambda im: hues(im)[1].sum() > 200)
    page.get_by_text("Run HTMap", exact=True).click()  # the sub-folder starts closed
    for label, value in (("t_inliers", 20), ("disc_recent", 20), ("t_nn", 0.7)):
        set_number(page, label, value)
    page.get_by_role("button", name="Run on active trajectory", exact=True).click()
    page.get_by_text(re.compile(r"^Job \w{8} (queued|running)")).wait_for()
    page.get_by_text(re.compile(r"^Job \w{8} succeeded")).wait_for(timeout=90_000)
    page.get_by_text("Inliers 20").wait_for()
    shown = wait_for_pixels(page, lambda im: palette_hues_seen(im) >= 3)
    assert palette_hues_seen(shown) >= 3
