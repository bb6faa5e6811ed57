"""The viewer behind accounts: its websocket is refused without a session (before accept) and works
with one; viser's own loopback port refuses every websocket that lacks the hub's key, so nobody on
the machine reaches the 3D scene around the proxy."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import viser
import websockets
from live_server import served_in_thread
from test_auth_api import BOB, make_users, password_app
from test_viewer_proxy import hello, read_until

from odoviz_server.api.auth_routes import SESSION_COOKIE
from odoviz_server.auth import UserStore, users_path
from odoviz_server.demo import generate
from odoviz_server.viewer.hub import KEY_HEADER

SUBPROTOCOL = websockets.Subprotocol(f"viser-v{viser.__version__}")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("viewer-demo") / "demo", images=False)


@pytest.fixture()
def served(demo: Path, tmp_path: Path) -> Iterator[tuple[Any, str, str]]:
    """(app, "127.0.0.1:<port>", bob's session id) of a password-mode app under uvicorn in a thread."""
    state = tmp_path / "state"
    make_users(state)
    store = UserStore(users_path(state))
    sid = store.create_session(BOB[0])
    store.close()
    app = password_app(demo, state)
    with served_in_thread(app) as port:
        yield app, f"127.0.0.1:{port}", sid


def test_the_viewer_websocket_is_refused_without_a_session(served: tuple[Any, str, str]) -> None:
    app, host, sid = served

    async def go() -> None:
        for headers in ({}, {"Cookie": f"{SESSION_COOKIE}=forged"}, {"Authorization": "Bearer odv_nope"}):
            with pytest.raises(websockets.InvalidStatus) as refused:
                await websockets.connect(f"ws://{host}/viewer", subprotocols=[SUBPROTOCOL], additional_headers=headers)
            assert refused.value.response.status_code == 403
        async with websockets.connect(f"ws://{host}/viewer", subprotocols=[SUBPROTOCOL], max_size=None,
                                      additional_headers={"Cookie": f"{SESSION_COOKIE}={sid}"}) as ws:
            await hello(ws)
            await read_until(ws, b"Data")  # the session's GUI arrives

    asyncio.run(go())


def test_the_viewer_page_needs_a_login(served: tuple[Any, str, str]) -> None:
    import httpx

    app, host, sid = served
    anonymous = httpx.get(f"http://{host}/viewer/", headers={"accept": "text/html"})
    assert anonymous.status_code == 303 and anonymous.headers["location"] == "/login?next=%2Fviewer%2F"
    assert not app.state.viewer.started  # nothing started for an anonymous visitor
    page = httpx.get(f"http://{host}/viewer/", headers={"accept": "text/html"}, cookies={SESSION_COOKIE: sid})
    assert page.status_code == 200 and b"<html" in page.content[:2000].lower()


def test_viser_port_refuses_a_direct_websocket_without_the_key(served: tuple[Any, str, str]) -> None:
    app, _, _ = served
    hub = app.state.viewer
    port = hub.port()

    async def go() -> None:
        for headers in ({}, {KEY_HEADER: "guessed"}):
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None,
                                          additional_headers=headers) as ws:
                with pytest.raises(websockets.ConnectionClosed) as closed:
                    await hello(ws)  # even a first message sent at once (if still open) gets no session
                    while True:
                        frame = await ws.recv()
                        raise AssertionError(f"viser sent a frame to a connection without the key: {frame[:40]!r}")
                assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        assert hub.sessions() == {}
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None,
                                      additional_headers=hub.upstream_headers()) as ws:  # what the proxy sends
            await hello(ws)
            await read_until(ws, b"Data")
        assert len(hub.sessions()) <= 1  # the keyed one (it may be dropped already after the close)

    asyncio.run(go())
