"""The first minute of a new user (issue 14), in a real browser: ``odoviz serve`` on a fresh state
folder builds the demo's text files with progress, answers at once, and the viewer's first view
shows the three RobotCar traversals; deep links open trajectories; the data-root page offers only
recognised files; ``/docs`` renders with the network off."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest
from conftest import VIEWPORT
from tile_server import TileServer
from viewer_ui import wait_for_pixels

pytestmark = pytest.mark.browser

RUNS = ("2014-11-14-12-05-31", "2014-12-09-16-02-47", "2015-02-03-09-10-05")
#: Enough pixels of a colour to be a drawn trajectory, not antialiasing noise.
MIN_PIXELS = 200


class FreshServer:
    """``odoviz serve`` with no ``--data`` on an empty state folder (the demo is built on the way),
    its output collected line by line."""

    def __init__(self, state: Path, tiles: TileServer) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        self.base = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "ODOVIZ_STATE_DIR": str(state), "ODOVIZ_TILES": tiles.url,
               "ODOVIZ_TILES_ATTRIBUTION": "(c) test tiles"}
        self.proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--port", str(self.port)],
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_answering(self, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                pytest.fail("server exited:\n" + "\n".join(self.lines))
            try:
                httpx.get(f"{self.base}/api/parsers", timeout=1.0)
                return
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    pytest.fail("server did not answer:\n" + "\n".join(self.lines))
                time.sleep(0.1)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory, browser: Any, tiles: TileServer) -> Iterator[FreshServer]:
    server = FreshServer(tmp_path_factory.mktemp("fresh-state"), tiles)
    try:
        server.wait_answering()
        yield server
    finally:
        server.stop()


@pytest.fixture()
def new_page(browser: Any) -> Iterator[Any]:
    contexts: list[Any] = []

    def open_page(url: str, offline: bool = False) -> Any:
        context = browser.new_context(viewport=VIEWPORT)
        contexts.append(context)
        if offline:  # the network off: every request that does not go to this machine fails
            context.route("**/*", lambda route: route.continue_()
                          if urlparse(route.request.url).hostname in ("127.0.0.1", "localhost")
                          else route.abort("internetdisconnected"))
        page = context.new_page()
        page.set_default_timeout(60_000)
        page.goto(url)
        return page

    yield open_page
    for context in contexts:
        context.close()


def coloured(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: saturated pixels (a trajectory's colours, not white, grey or black)."""
    wide = rgb.astype(int)
    return (wide.max(axis=2) - wide.min(axis=2)) > 80


def loaded_list(page: Any) -> str:
    """The items of the Data folder's ``Loaded:`` list (``1: <path>`` each), one per line."""
    return "\n".join(t for t in page.locator("li").all_inner_texts() if re.match(r"\d+: ", t))


def test_first_start_shows_progress_and_answers_before_the_images(fresh: FreshServer) -> None:
    text = "\n".join(fresh.lines)
    assert re.search(r"demo data: +\d+% RobotCar traversal 1 of 3", text), text  # plain lines in a log
    assert "demo data: text files ready at" in text and "demo images: rendering 21,258 in the background" in text
    assert f"3D viewer: http://127.0.0.1:{fresh.port}/viewer/" in text
    # An image the background has not reached yet is made on request: a real image, not a placeholder.
    run = f"oxford_robotcar/{RUNS[2]}"
    listing = httpx.get(f"{fresh.base}/api/found/{run}").json()
    assert [t["parser"] for t in listing["trajectories"]] == ["robotcar_gps", "robotcar_ins", "robotcar_vo"]
    last = httpx.get(f"{fresh.base}/files/{run}/stereo.timestamps").text.split()[-2]
    image = httpx.get(f"{fresh.base}/api/images/{run}/stereo/centre/{last}.png", params={"placeholder": "false"})
    assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"


def test_first_view_draws_the_three_traversals(fresh: FreshServer, new_page: Any) -> None:
    page = new_page(f"{fresh.base}/viewer/")
    # Three RobotCar runs parsed on a fresh cache while the images render: minutes on a loaded CI box.
    page.get_by_text(re.compile(r"^Drew \d+ poses of oxford_robotcar/2015-02-03")).wait_for(timeout=300_000)
    listed = loaded_list(page)
    assert all(run in listed for run in RUNS), listed
    # Drawn: coloured pixels in the scene (the three runs overlap on one route, so the first one's
    # red-orange may be mostly under the others; the white background and grey grid are not coloured).
    wait_for_pixels(page, lambda rgb: coloured(rgb).sum() > 3 * MIN_PIXELS, timeout_s=60)


def test_deep_link_opens_only_the_named_trajectories(fresh: FreshServer, new_page: Any) -> None:
    page = new_page(f"{fresh.base}/viewer/?load=kitti/poses/00.txt&load=new_college/ImageCollectionCoordinates.txt")
    page.get_by_text(re.compile(r"^Drew \d+ poses of new_college/")).wait_for()
    listed = loaded_list(page)
    assert "00.txt" in listed and "ImageCollectionCoordinates" in listed
    assert not any(run in listed for run in RUNS), listed  # the first view is not added to a link
    assert listed.index("00.txt") < listed.index("ImageCollectionCoordinates")  # in the link's order


def test_data_root_page_offers_only_recognised_files(fresh: FreshServer, new_page: Any) -> None:
    page = new_page(f"{fresh.base}/")
    page.locator("#found li").first.wait_for()
    assert page.locator("#found li").count() == 12  # the demo's trajectories, every level
    for name in ("README.txt", "demo.json"):  # no parser reads these: no load button, no viewer link
        row = page.locator("#listing tr", has_text=name)
        assert row.count() == 1 and row.get_by_role("button", name="load").count() == 0
    page.get_by_text("kitti/", exact=True).click()
    page.get_by_text("poses/", exact=True).click()
    row = page.locator("#listing tr", has_text="00.txt")
    row.get_by_role("button", name="load").wait_for()
    link = row.get_by_role("link", name="3D")
    assert link.get_attribute("href") == "/viewer/?load=kitti/poses/00.txt"
    link.click()
    page.get_by_text(re.compile(r"^Drew \d+ poses of kitti/poses/00.txt")).wait_for()


def test_api_docs_render_with_the_network_off(fresh: FreshServer, new_page: Any) -> None:
    page = new_page(f"{fresh.base}/docs", offline=True)
    page.locator(".swagger-ui .opblock").first.wait_for()
    assert page.locator(".swagger-ui .opblock").count() > 10
    assert page.get_by_text("/api/found/{path}").count() >= 1
