"""Logging in with a real browser: `odoviz serve` on a state folder with a user runs with accounts
(auto mode), the viewer sends an anonymous browser to the login page, the plain form logs it in and
returns it to the viewer, whose websocket then works with the session cookie, which page scripts
cannot read (HttpOnly); the viewer and the data-root page say who is logged in, the page's "log out"
ends the session; without accounts the page shows no user."""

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
        page.get_by_text("Logged in as bob").wait_for()  # the viewer's line above its folders
    finally:
        context.close()


def test_the_data_root_page_shows_the_user_and_logs_out(browser: Any, base_url: str) -> None:
    context = browser.new_context()
    try:
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.goto(f"{base_url}/login")
        page.get_by_label("user name").fill("bob")
        page.get_by_label("password").fill(PASSWORD)
        page.get_by_role("button", name="log in").click()
        page.wait_for_url(f"{base_url}/")
        account = page.locator("#account")
        account.wait_for(state="visible")
        assert account.inner_text().startswith("logged in as bob")
        page.get_by_role("button", name="log out").click()
        page.wait_for_url(f"{base_url}/login")
        assert page.evaluate("fetch('/api/auth/me').then(r => r.status)") == 401  # the session has ended
        page.goto(f"{base_url}/")
        page.wait_for_url("**/login?next=%2F")  # logged out: the data root page is behind the login again
    finally:
        context.close()


@pytest.fixture(scope="module")
def no_auth_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``http://127.0.0.1:<port>`` of an app without accounts (auth none), uvicorn in a thread."""
    import threading

    import uvicorn

    from odoviz_server.app import create_app
    from odoviz_server.settings import Settings

    root = tmp_path_factory.mktemp("no-auth")
    (root / "notes.txt").write_text("hello\n")
    app = create_app(Settings(data_root=root, state_dir=root.parent / "no-auth-state"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


def test_without_accounts_the_page_shows_no_user(browser: Any, no_auth_url: str) -> None:
    context = browser.new_context()
    try:
        page = context.new_page()
        page.set_default_timeout(20_000)
        with page.expect_response("**/api/auth/me") as answer:
            page.goto(f"{no_auth_url}/")
        assert answer.value.json() == {"auth": "none", "user": None, "via": None}
        page.get_by_text("notes.txt").wait_for()
        assert page.locator("#account").is_hidden() and not page.get_by_role("button", name="log out").is_visible()
    finally:
        context.close()
