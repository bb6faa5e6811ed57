"""Driving viser's GUI from Playwright by visible labels, and reading the scene from screenshots."""

from __future__ import annotations

import re
import time
from typing import Any

import cv2
import numpy as np
import pytest

try:
    from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
except ImportError:  # the browser tests skip without playwright; this module must still import
    PlaywrightTimeoutError = TimeoutError  # type: ignore[misc, assignment]

#: Where the scene shows and the GUI does not: left of the control panel, below viser's software-GL
#: toast (top left), above the axes gizmo (bottom left). (x0, y0, x1, y1) pixels of a 1200x800 page.
SCENE_BOX = (0, 160, 790, 740)
RUN = "oxford_robotcar/2014-11-14-12-05-31"
INS = f"{RUN}/gps/ins.csv"

def field(page: Any, label: str) -> Any:
    """The input next to a viser GUI label (text, number, or a slider's number box)."""
    return page.locator(f"xpath=//label[normalize-space()='{label}']"
                        "/ancestor::div[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]").first


def choose(page: Any, label: str, option: str, attempts: int = 4) -> None:
    """Pick ``option`` in the dropdown labelled ``label``.

    The server may re-send the dropdown's options while it is open (a panel refreshing after a load
    lands), and the re-rendered Select closes its list: the click then waits for an option that is
    gone. So each try opens the list anew and waits a bounded time for the option."""
    for attempt in range(attempts):
        page.get_by_label(label, exact=True).click()
        try:
            page.get_by_role("option", name=option, exact=True).click(timeout=30_000)
            return
        except PlaywrightTimeoutError:
            if attempt == attempts - 1:
                raise
            page.keyboard.press("Escape")


def set_number(page: Any, label: str, value: float) -> None:
    """Type ``value`` into the number box of the slider labelled ``label``."""
    box = field(page, label)
    box.fill(f"{value:g}")
    box.press("Enter")


def load(page: Any, path: str) -> None:
    """Load ``path`` (relative to the data root) through the Path box and wait until it is drawn."""
    box = field(page, "Path")
    box.fill(path)
    box.press("Enter")
    page.get_by_role("button", name="Load", exact=True).click()
    page.get_by_text(re.compile(r"^Drew \d+ poses")).wait_for()


def sampled_count(page: Any) -> int:
    text = page.get_by_text(re.compile(r"^Sampled: \d+ of")).inner_text()
    match = re.match(r"Sampled: (\d+) of", text)
    assert match, text
    return int(match.group(1))


def scene_pixels(page: Any) -> np.ndarray:
    """(H, W, 3) RGB screenshot of :data:`SCENE_BOX`."""
    png = page.screenshot()
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    x0, y0, x1, y1 = SCENE_BOX
    return bgr[y0:y1, x0:x1, ::-1]


def red_orange(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of the first trajectory's red -> orange gradient (points or darker markers)."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (r > 120) & (b < 80) & (g < 0.8 * r) & (r - b > 100)


def wait_for_pixels(page: Any, predicate: Any, timeout_s: float = 15.0) -> np.ndarray:
    """Screenshots until ``predicate(rgb)`` holds (the renderer is asynchronous); returns that one."""
    deadline = time.monotonic() + timeout_s
    while True:
        rgb = scene_pixels(page)
        if predicate(rgb):
            return rgb
        if time.monotonic() > deadline:
            pytest.fail("the scene never showed what was expected")
        page.wait_for_timeout(250)


def open_folder(page: Any, name: str) -> None:
    """Expand the GUI folder titled ``name`` (the Offsets and Scene folders start closed)."""
    page.get_by_text(name, exact=True).first.click()


def set_vector(page: Any, label: str, index: int, value: float) -> None:
    """Type ``value`` into component ``index`` (0 = x) of the vector input labelled ``label``."""
    box = page.locator(f"xpath=//label[normalize-space()='{label}']"
                       "/ancestor::div[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]").nth(index)
    box.fill(f"{value:g}")
    box.press("Enter")


def shown_index(page: Any) -> int:
    """The Index row of the Selection folder's table (the pose position)."""
    cell = page.get_by_role("cell", name="Index", exact=True)
    cell.wait_for()
    text = cell.locator("xpath=following-sibling::td[1]").inner_text()
    match = re.match(r"\s*(\d+)", text)
    assert match, text
    return int(match.group(1))


def wait_index_above(page: Any, value: int, timeout_s: float = 15.0) -> int:
    """Poll the shown Index until it exceeds ``value``; returns it."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            index = shown_index(page)
        except AssertionError:
            index = -1
        if index > value:
            return index
        if time.monotonic() > deadline:
            pytest.fail(f"the selected Index never went above {value}")
        page.wait_for_timeout(100)


#: Reads the Selection folder's mini-map (the only 256×256 image of the page) as RGBA bytes.
_MINIMAP_JS = """() => {
  const img = Array.from(document.querySelectorAll('img'))
    .find(i => i.complete && i.naturalWidth === 256 && i.naturalHeight === 256);
  if (!img) return null;
  const canvas = document.createElement('canvas');
  canvas.width = canvas.height = 256;
  const ctx = canvas.getContext('2d');
  ctx.drawImage(img, 0, 0);
  return Array.from(ctx.getImageData(0, 0, 256, 256).data);
}"""


def minimap_pixels(page: Any) -> np.ndarray | None:
    """(256, 256, 3) RGB of the mini-map as the browser shows it, or None before it is shown."""
    data = page.evaluate(_MINIMAP_JS)
    return None if data is None else np.array(data, np.uint8).reshape(256, 256, 4)[:, :, :3]


def wait_for_minimap(page: Any, predicate: Any, timeout_s: float = 15.0) -> np.ndarray:
    """Poll the mini-map until ``predicate(rgb)`` holds; fail with the last picture's colours."""
    deadline = time.monotonic() + timeout_s
    while True:
        rgb = minimap_pixels(page)
        if rgb is not None and predicate(rgb):
            return rgb
        if time.monotonic() > deadline:
            pytest.fail(f"mini-map never matched; last: {None if rgb is None else np.unique(rgb.reshape(-1, 3), axis=0)[:8]}")
        time.sleep(0.2)
