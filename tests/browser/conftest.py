"""Real-browser fixtures: the demo served by `odoviz serve` as a subprocess, Debian's Chromium driven
by Playwright (never `playwright install`), SwiftShader for WebGL.

When CI=true a missing /usr/bin/chromium or playwright fails the run; elsewhere the tests skip.
Helpers drive viser's GUI by its visible labels and wait for text, never for fixed times.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from tile_server import TileServer, serve_tiles

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run",
                 "--disable-sync"]
VIEWPORT = {"width": 1200, "height": 800}


def _require_browser() -> Any:
    ci = os.environ.get("CI", "").lower() == "true"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if ci:
            pytest.fail("CI=true but playwright is not installed (pip install playwright)")
        pytest.skip("playwright is not installed")
    if not CHROMIUM.is_file():
        if ci:
            pytest.fail(f"CI=true but {CHROMIUM} is missing (apt-get install chromium)")
        pytest.skip(f"{CHROMIUM} not found")
    return sync_playwright


# Module scope, not session: Playwright's sync API keeps an event loop running in this thread
# while it is open, and later test modules that call asyncio.run() (the proxy tests) would fail.
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _require_browser()
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        # Playwright compiles string predicates (page.wait_for_function) with eval, which the
        # server's Content-Security-Policy forbids on its own pages: contexts bypass CSP unless a
        # test asks otherwise (tests/browser/test_csp_pages.py checks the pages with it enforced).
        new_context = chromium.new_context
        chromium.new_context = lambda **kwargs: new_context(**{"bypass_csp": True, **kwargs})
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def tiles() -> Iterator[TileServer]:
    """A local tile server standing in for OpenStreetMap (no network here)."""
    with serve_tiles() as server:
        yield server


@pytest.fixture(scope="module")
def viewer_url(tmp_path_factory: pytest.TempPathFactory, browser: Any, demo_root: Path,
               tiles: TileServer) -> Iterator[str]:
    """``http://127.0.0.1:<port>/viewer/`` of a real server on the demo (with images), one per module
    (the demo itself is generated once per session), its mini-map tiles from ``tiles``."""
    with serve(demo_root, tmp_path_factory.mktemp("viewer-state"), tiles) as url:
        yield url


@pytest.fixture(scope="module")
def real_viewer_url(tmp_path_factory: pytest.TempPathFactory, browser: Any, shared_data: Path,
                    tiles: TileServer) -> Iterator[str]:
    """The same on the real samples of ../shared/data."""
    with serve(shared_data, tmp_path_factory.mktemp("real-viewer-state"), tiles) as url:
        yield url


@contextmanager
def serve(data_root: Path, state: Path, tiles: TileServer) -> Iterator[str]:
    """Run `odoviz serve` on ``data_root`` until the block ends; yields the viewer's URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "ODOVIZ_STATE_DIR": str(state), "ODOVIZ_TILES": tiles.url,
           "ODOVIZ_TILES_ATTRIBUTION": "(c) test tiles"}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(data_root),
                             "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited: {proc.stdout.read() if proc.stdout else ''}")
            try:
                httpx.get(f"{base}/api/parsers", timeout=1.0)
                break
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    pytest.fail("server did not start within 30 s")
                time.sleep(0.1)
        yield f"{base}/viewer/"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _opener(browser: Any, url: str, contexts: list[Any]) -> Any:
    def open_page() -> Any:
        context = browser.new_context(viewport=VIEWPORT)
        contexts.append(context)
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.goto(url)
        page.get_by_text("Loaded: none").wait_for()
        return page

    return open_page


@pytest.fixture()
def open_viewer(browser: Any, viewer_url: str) -> Iterator[Any]:
    """A function opening the viewer in a new browser context (a new tab session): returns the page."""
    contexts: list[Any] = []
    yield _opener(browser, viewer_url, contexts)
    for context in contexts:
        context.close()


@pytest.fixture()
def open_real_viewer(browser: Any, real_viewer_url: str) -> Iterator[Any]:
    """As ``open_viewer``, on the real samples."""
    contexts: list[Any] = []
    yield _opener(browser, real_viewer_url, contexts)
    for context in contexts:
        context.close()


@pytest.fixture()
def open_real_page(browser: Any, real_viewer_url: str) -> Iterator[Any]:
    """A function opening ``path`` (e.g. ``/plugins/retrieval_review/review.html?...``) of the real-samples server in a
    new browser context: returns the page (not waited on)."""
    contexts: list[Any] = []
    base = real_viewer_url.removesuffix("/viewer/")

    def open_page(path: str) -> Any:
        context = browser.new_context(viewport=VIEWPORT)
        contexts.append(context)
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.goto(base + path)
        return page

    yield open_page
    for context in contexts:
        context.close()
