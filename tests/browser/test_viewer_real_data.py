"""The viewer on the real samples of ../shared/data in a real browser: the real RobotCar INS and
KITTI 00 load by auto-detection and draw in their colours, a click fills the info panel, the
Remove button takes one away, and the Match settings reach the matcher."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest
from viewer_ui import SCENE_BOX, choose, load, red_orange, scene_pixels, set_number, wait_for_pixels

pytestmark = pytest.mark.browser

DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
KITTI = "kitti_odometry/KITTI_00_gt.txt"
MIN_PIXELS = 200


def test_real_robotcar_draws_and_is_picked(open_real_viewer: Any) -> None:
    page = open_real_viewer()
    load(page, DAY)
    mask = red_orange(wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS))
    ys, xs = np.nonzero(mask)
    page.mouse.click(SCENE_BOX[0] + int(xs[len(xs) // 2]), SCENE_BOX[1] + int(ys[len(ys) // 2]))
    page.get_by_role("cell", name="Index", exact=True).wait_for()
    assert "51.7" in page.get_by_role("table").inner_text()  # Oxford's latitude


def test_real_kitti_loads_then_is_removed(open_real_viewer: Any) -> None:
    page = open_real_viewer()
    load(page, KITTI)
    wait_for_pixels(page, lambda im: red_orange(im).sum() > MIN_PIXELS)
    page.get_by_text(re.compile(r"^Drew 4541 poses")).wait_for()
    page.get_by_role("button", name="Remove", exact=True).click()
    page.get_by_text(re.compile(r"^Removed 1: kitti_odometry")).wait_for()
    wait_for_pixels(page, lambda im: red_orange(im).sum() == 0)
    assert red_orange(scene_pixels(page)).sum() == 0


def test_real_traversals_match_with_the_settings(open_real_viewer: Any) -> None:
    page = open_real_viewer()
    load(page, DAY)
    load(page, NIGHT)
    choose(page, "Trajectory", f"1: {DAY}")
    page.get_by_text("Match settings", exact=True).click()
    page.get_by_role("button", name="Match", exact=True).click()
    loose = _matched(page)
    set_number(page, "Radius m", 2)
    page.get_by_role("button", name="Match", exact=True).click()
    page.wait_for_function(f"() => !document.body.innerText.includes('Matched: {loose} of')")
    assert _matched(page) < loose


def _matched(page: Any) -> int:
    text = page.get_by_text(re.compile(r"^Matched: \d+ of")).inner_text()
    found = re.match(r"Matched: (\d+) of", text)
    assert found, text
    return int(found.group(1))
