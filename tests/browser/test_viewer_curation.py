"""Live curation in a real browser: load two demo traversals of one route, match the first's sampled
poses in the second, and see the count and the blue match lines."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest
from viewer_ui import INS, choose, load, scene_pixels, wait_for_pixels

pytestmark = pytest.mark.browser
DUSK = "oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv"


def blue(rgb: np.ndarray) -> np.ndarray:
    """Pixels of the match lines' blue (40, 110, 255), allowing for antialiasing."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (b > 180) & (r < 110) & (g > 60) & (g < 170)


def test_matching_two_traversals_shows_count_and_lines(open_viewer: Any) -> None:
    page = open_viewer()
    load(page, INS)
    load(page, DUSK)
    page.get_by_label("Trajectory", exact=True).click()
    page.get_by_role("option", name=re.compile(r"^1: ")).click()  # the day run is the reference
    before = int(blue(scene_pixels(page)).sum())
    choose(page, "Match against", f"2: {DUSK}")
    page.get_by_role("button", name="Match", exact=True).click()
    text = page.get_by_text(re.compile(r"^Matched: \d+ of \d+")).inner_text()
    matched, total = map(int, re.findall(r"\d+", text)[:2])
    assert 0.8 * total <= matched <= total  # the same route, a few metres apart
    wait_for_pixels(page, lambda im: blue(im).sum() > before + 100)
