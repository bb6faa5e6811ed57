"""The viewer in a real browser (Chromium + SwiftShader): load through the GUI, time on z, picking,
the live sampling slider, and two tabs that never share state."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest
from viewer_ui import (
    INS,
    RUN,
    choose,
    field,
    load,
    red_orange,
    sampled_count,
    scene_pixels,
    set_number,
    wait_for_pixels,
)

pytestmark = pytest.mark.browser
#: Enough pixels of a colour to be a drawn trajectory, not antialiasing noise.
MIN_PIXELS = 200


def test_load_through_the_file_browser_draws_red_to_orange(open_viewer: Any) -> None:
    page = open_viewer()
    assert red_orange(scene_pixels(page)).sum() == 0  # nothing drawn yet
    for folder in ("oxford_robotcar/", "2014-11-14-12-05-31/", "gps/"):
        choose(page, "Folder", folder)
    page.get_by_text(f"/{RUN}/gps").wait_for()
    choose(page, "Trajectory file", "ins.csv (robotcar_ins)")  # found there: gps.csv is the other
    page.wait_for_function("() => [...document.querySelectorAll('input')].some(i => i.value.endsWith('gps/ins.csv'))")
    page.get_by_role("button", name="Load", exact=True).click()
    page.get_by_text(re.compile(r"^Drew 5596 poses")).wait_for()
    rgb = wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS)
    r, g = rgb[..., 0].astype(int), rgb[..., 1].astype(int)
    mask = red_orange(rgb)
    assert (mask & (g < 0.25 * r)).sum() > 20, "the start of the gradient (red) is missing"
    assert (mask & (g > 0.45 * r)).sum() > 20, "the end of the gradient (orange) is missing"
    ys, xs = np.nonzero(mask)
    h, w = mask.shape  # the camera frames the run in the middle of the free part of the scene
    assert w * 0.1 < xs.mean() < w * 0.9 and h * 0.1 < ys.mean() < h * 0.9


def test_time_on_z_rate_changes_the_picture(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    before = wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS)
    set_number(page, "Rate", 5)
    after = wait_for_pixels(page, lambda im: (red_orange(im) != red_orange(before)).sum() > MIN_PIXELS)
    assert red_orange(after).sum() > MIN_PIXELS  # still drawn, elsewhere


def test_clicking_a_pose_fills_the_info_panel(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    mask = red_orange(wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS))
    ys, xs = np.nonzero(mask)
    pick = len(xs) // 2
    from viewer_ui import SCENE_BOX

    page.mouse.click(SCENE_BOX[0] + int(xs[pick]), SCENE_BOX[1] + int(ys[pick]))
    page.get_by_role("cell", name="Index", exact=True).wait_for()
    panel = page.get_by_role("table").inner_text()
    for key in ("Timestamp", "Lat", "Lon", "Heading", "Image name"):
        assert key in panel
    page.get_by_role("link", name="OpenStreetMap").wait_for()


def test_sampling_slider_updates_the_count(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    page.get_by_text("Sampled: 288 of 5596 poses").wait_for()  # RobotCar defaults: 12 m / 15°
    before = sampled_count(page)
    set_number(page, "Every m", 40)
    page.get_by_text(re.compile(r"every 40 m")).wait_for()
    assert sampled_count(page) < before
    set_number(page, "Every m", 2)
    page.get_by_text(re.compile(r"every 2 m")).wait_for()
    assert sampled_count(page) > before


def test_two_tabs_keep_their_state_apart(open_viewer: Any) -> None:
    first, second = open_viewer(), open_viewer()
    load(first, INS)
    wait_for_pixels(first, lambda im: red_orange(im).sum() > MIN_PIXELS)
    assert second.get_by_text("Loaded: none").is_visible()
    assert second.get_by_text("Sampled: —").is_visible()
    assert field(second, "Path").input_value() != INS
    assert red_orange(scene_pixels(second)).sum() == 0
    # and the second tab's own load does not reach the first tab's panel
    load(second, "kitti/poses/00.txt")
    # (the first tab's Trajectory file dropdown may offer the file: found, not loaded)
    assert not first.get_by_text(re.compile(r"Drew \d+ poses of kitti/poses/00\.txt")).count()
    assert first.get_by_text(re.compile(r"Drew \d+ poses of .*ins\.csv")).count()
