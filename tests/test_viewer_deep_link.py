"""Deep links into the viewer (viewer/deep_link.py, proxy.py, hub.py) without a browser: the link
grammar, the cookie the page sets, and the websocket that opens the named files in its session."""

from __future__ import annotations

import asyncio
import contextlib
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pytest
import websockets
from fastapi.testclient import TestClient
from test_viewer_proxy import INS, SUBPROTOCOL, demo, hello, make_app, served  # noqa: F401

from odoviz_server.errors import ConfError
from odoviz_server.viewer.deep_link import MAX_LOADS, DeepLink, parse_link
from odoviz_server.viewer.proxy import LINK_COOKIE

KITTI = "kitti/poses/00.txt"


def test_link_grammar() -> None:
    link = parse_link(f"load={INS}&load={KITTI}&z=index&darkMode")
    assert link == DeepLink((INS, KITTI), "index")  # order kept; viser's own keys left alone
    assert parse_link(link.query()) == link
    assert parse_link("").empty and parse_link("load=&darkMode").empty
    with pytest.raises(ConfError, match="time-on-z"):
        parse_link("z=sideways")
    with pytest.raises(ConfError, match="at most"):
        parse_link("&".join(f"load=f{i}.txt" for i in range(MAX_LOADS + 1)))


def test_the_page_keeps_the_link_for_its_websocket(demo: Path, tmp_path: Path) -> None:  # noqa: F811
    with TestClient(make_app(demo, tmp_path)) as client:
        page = client.get(f"/viewer/?load={INS}&z=flat")
        assert page.status_code == 200
        assert client.cookies.get(LINK_COOKIE) is not None
        assert client.get("/viewer/").status_code == 200 and client.cookies.get(LINK_COOKIE) is None  # cleared
        bad = client.get("/viewer/?z=sideways")
        assert bad.status_code == 422 and "time-on-z" in bad.json()["message"]
        moved = client.get(f"/viewer?load={INS}", follow_redirects=False)
        assert moved.headers["location"] == f"/viewer/?load={INS}"


def _open(app: Any, host: str, cookie: str | None, n: int, timeout_s: float = 60.0) -> tuple[list[str], str]:
    """Connect a viser client through the proxy (with the link cookie, if any) and, while it is
    connected, wait until its session draws ``n`` trajectories: (their paths, the view mode)."""
    async def talk() -> tuple[list[str], str]:
        headers = {"Cookie": f"{LINK_COOKIE}={cookie}"} if cookie else None
        async with websockets.connect(f"ws://{host}/viewer", subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
                                      max_size=None, additional_headers=headers) as ws:
            await hello(ws)
            deadline = time.monotonic() + timeout_s
            while True:
                for session in app.state.viewer.sessions().values():
                    if len(session.layers) >= n:
                        return [la.loaded.summary["path"] for la in session.layers], session.view.mode
                assert time.monotonic() < deadline, "the link's files were never drawn"
                with contextlib.suppress(TimeoutError):  # keep reading: viser's frames must not pile up
                    await asyncio.wait_for(ws.recv(), timeout=0.05)

    return asyncio.run(talk())


def test_a_websocket_with_the_cookie_opens_the_link(served: tuple[Any, str]) -> None:  # noqa: F811
    app, host = served
    cookie = quote(DeepLink((KITTI, INS), "index").query())
    assert _open(app, host, cookie, 2) == ([KITTI, INS], "index")


def test_first_view_for_tabs_without_a_link(served: tuple[Any, str]) -> None:  # noqa: F811
    app, host = served
    hub = app.state.viewer
    assert _open(app, host, quote(f"load={INS}"), 1)[0] == [INS]
    for _ in range(200):  # the first tab's session goes when viser sees it disconnect
        if not hub.sessions():
            break
        time.sleep(0.05)
    hub.set_first_view(f"load={KITTI}")
    assert _open(app, host, None, 1)[0] == [KITTI]
    with pytest.raises(ConfError):
        hub.set_first_view("z=sideways")
