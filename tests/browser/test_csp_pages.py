"""The pages work under the server's Content-Security-Policy (api/security.py): Chromium reports no
violation while the home page, the viewer (viser's inline loader, WebAssembly, the websocket), the
review page and the API docs load and run."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest

pytestmark = pytest.mark.browser

# Recorded from the start of every document: the event the browser fires for each blocked thing.
RECORD = """window.__csp = [];
document.addEventListener('securitypolicyviolation',
  e => window.__csp.push(`${e.violatedDirective} ${e.blockedURI}`));"""


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> Iterator[str]:
    """``http://127.0.0.1:<port>`` of `odoviz serve` on a one-file data root (no demo: quick)."""
    root = tmp_path_factory.mktemp("csp") / "data"
    (root / "kitti" / "poses").mkdir(parents=True)
    (root / "kitti" / "poses" / "00.txt").write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(5)))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "ODOVIZ_TILES": "off", "ODOVIZ_STATE_DIR": str(root.parent / "state")}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(root),
                             "--port", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, "odoviz serve exited"
            try:
                httpx.get(f"{base}/api/parsers", timeout=1.0)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "odoviz serve did not start within 60 s"
                time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture()
def open_page(browser: Any, base_url: str) -> Iterator[Callable[[str], tuple[Any, list[str]]]]:
    """Opens ``path`` of the server in a new context: (page, console lines about CSP)."""
    contexts: list[Any] = []

    def opener(path: str) -> tuple[Any, list[str]]:
        context = browser.new_context(viewport={"width": 1200, "height": 800}, bypass_csp=False)  # enforced
        contexts.append(context)
        page = context.new_page()
        page.set_default_timeout(60_000)  # 2 CPUs may be busy with viser and Chromium
        page.add_init_script(RECORD)
        console: list[str] = []
        page.on("console", lambda m: console.append(m.text) if "Content Security Policy" in m.text else None)
        response = page.goto(base_url + path)
        assert response is not None and "content-security-policy" in response.headers
        return page, console

    yield opener
    for context in contexts:
        context.close()


def violations(page: Any, console: list[str]) -> list[str]:
    return [*page.evaluate("window.__csp"), *console]


def test_home_page(open_page):
    page, console = open_page("/")
    page.locator("#listing tr td").first.wait_for()  # the listing came from the API
    page.locator("#plugin-pages a").first.wait_for()  # and the plugin links from /api/plugins
    assert violations(page, console) == []


def test_viewer_runs_its_inline_loader_and_websocket(open_page):
    page, console = open_page("/viewer/")
    page.get_by_text("Loaded: none").wait_for()  # the app ran and its websocket got viser's GUI
    assert violations(page, console) == []


def test_review_page(open_page):
    page, console = open_page("/plugins/retrieval_review/review.html")
    # The script ran and its fetch of /discover came back (connect-src): it rewrites the placeholder.
    page.locator("#folder[placeholder^='no distances']").wait_for()
    assert violations(page, console) == []


def test_api_docs(open_page):
    page, console = open_page("/docs")
    page.locator(".swagger-ui .info").wait_for()
    assert violations(page, console) == []
