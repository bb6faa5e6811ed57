"""Logging in with a real browser: `odoviz serve` on a state folder with a user runs with accounts
(auto mode), the viewer sends an anonymous browser to the login page, the plain form logs it in and
returns it to the viewer, whose websocket then works with the session cookie, which page scripts
cannot read (HttpOnly)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from odoviz_server.auth import UserStore, users_path

pytestmark = pytest.mark.browser
PASSWORD = "bob's password"


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> Iterator[str]:
    """``http://127.0.0.1:<port>`` of `odoviz serve` (no --auth: auto) on a one-file data root
    whose state folder has the user bob."""
    root = tmp_path_factory.mktemp("auth") / "data"
    (root / "kitti" / "poses").mkdir(parents=True)
    (root / "kitti" / "poses" / "00.txt").write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(5)))
    state = root.parent / "state"
    store = UserStore(users_path(state))
    store.add("bob", PASSWORD)
    store.close()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "ODOVIZ_TILES": "off", "ODOVIZ_STATE_DIR": str(state)}
    env.pop("ODOVIZ_AUTH", None)
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(root),
                             "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, f"odoviz serve exited: {proc.stdout.read() if proc.stdout else ''}"
            try:
                httpx.get(f"{base}/login", timeout=1.0)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "odoviz serve did not start within 60 s"
                time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_the_login_form_leads_back_to_a_working_viewer(browser: Any, base_url: str) -> None:
    assert httpx.get(f"{base_url}/api/files").status_code == 401  # accounts are on (auto mode)
    context = browser.new_context()
    try:
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.goto(f"{base_url}/viewer/")
        page.wait_for_url("**/login?next=%2Fviewer%2F")
        page.get_by_label("user name").fill("bob")
        page.get_by_label("password").fill("wrong password")
        page.get_by_role("button", name="log in").click()
        page.get_by_text("wrong user name or password").wait_for()
        page.get_by_label("user name").fill("bob")
        page.get_by_label("password").fill(PASSWORD)
        page.get_by_role("button", name="log in").click()
        page.wait_for_url(f"{base_url}/viewer/")
        page.get_by_text("Loaded: none").wait_for(timeout=90_000)  # viser's GUI arrived over the proxied websocket
        assert "odoviz_session" not in page.evaluate("document.cookie")  # HttpOnly
        cookie = next(c for c in context.cookies() if c["name"] == "odoviz_session")
        assert cookie["httpOnly"] and cookie["sameSite"] == "Lax" and not cookie["secure"]  # plain http here
        me = page.evaluate("fetch('/api/auth/me').then(r => r.json())")
        assert me["user"]["name"] == "bob" and me["via"] == "session"
    finally:
        context.close()
