"""The viewer's hosting: viser behind the FastAPI proxy on one origin, started lazily, stopped at
shutdown; sessions per websocket client. Raw `websockets` clients stand in for browsers."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgspec
import pytest
import viser
import websockets
import zstandard
from fastapi.testclient import TestClient
from live_server import served_in_thread

from odoviz_server.app import create_app
from odoviz_server.demo import generate
from odoviz_server.settings import Settings

SUBPROTOCOL = f"viser-v{viser.__version__}"
INS = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("viewer-demo") / "demo", images=False)


def make_app(demo: Path, tmp_path: Path) -> Any:
    return create_app(Settings(data_root=demo, state_dir=tmp_path / "state"))


@pytest.fixture()
def served(demo: Path, tmp_path: Path) -> Iterator[tuple[Any, str]]:
    """(app, "127.0.0.1:<port>") of the app under a real uvicorn in a thread."""
    app = make_app(demo, tmp_path)
    with served_in_thread(app, ws_max_size=64 * 2**20) as port:
        yield app, f"127.0.0.1:{port}"


def decoded(frame: bytes) -> bytes:
    """The msgpack part of a viser frame: [8 B size][8 B compressed size][zstd msgpack][raw buffers]
    (viser/infra/_infra.py); strings show in msgpack as plain UTF-8."""
    size, packed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    return zstandard.ZstdDecompressor().decompress(frame[16:16 + packed], max_output_size=size)


async def hello(ws: Any) -> None:
    """What a browser sends first: its camera. viser counts a client as connected (and builds its
    session) only after this message (msgpack, uncompressed, client to server)."""
    await ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -10.0, 5.0), "fov": 1.3,
        "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
        "up_direction": (0.0, 0.0, 1.0)}))


async def read_until(ws: Any, needle: bytes, timeout_s: float = 10.0) -> bytes:
    """Receive frames until their messages contain ``needle`` (GUI labels, scene node names)."""
    seen = b""
    async with asyncio.timeout(timeout_s):
        while needle not in seen:
            seen += decoded(await ws.recv())
    return seen


def wait_sessions(app: Any, n: int) -> list[Any]:
    for _ in range(200):
        sessions = list(app.state.viewer.sessions().values())
        if len(sessions) >= n:
            return sessions
        time.sleep(0.05)
    raise AssertionError(f"expected {n} sessions, have {len(app.state.viewer.sessions())}")


def test_create_app_does_not_start_viser(demo: Path, tmp_path: Path) -> None:
    app = make_app(demo, tmp_path)
    assert not app.state.viewer.started


def test_viewer_page_is_the_viser_client_and_shutdown_stops_viser(demo: Path, tmp_path: Path) -> None:
    app = make_app(demo, tmp_path)
    with TestClient(app) as client:
        page = client.get("/viewer/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert b"<html" in page.content[:2000].lower()
        assert app.state.viewer.started
        assert client.get("/viewer", follow_redirects=False).headers["location"] == "/viewer/"
        port = app.state.viewer.port()
    assert not app.state.viewer.started  # the shutdown handler ran
    with pytest.raises(httpx.TransportError):
        httpx.get(f"http://127.0.0.1:{port}/", timeout=1.0)


def test_proxy_forwards_the_subprotocol_and_frames(served: tuple[Any, str]) -> None:
    app, host = served

    async def talk() -> tuple[str | None, bytes]:
        async with websockets.connect(f"ws://{host}/viewer", subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
                                      max_size=None) as ws:
            await hello(ws)
            # Wait for the Sampling folder, built after Data and Time on z: how viser splits the GUI
            # into frames depends on timing.
            return ws.subprotocol, await read_until(ws, b"Every deg")

    subprotocol, frames = asyncio.run(talk())
    assert subprotocol == SUBPROTOCOL
    assert b"Every m" in frames and b"Time on z" in frames  # this session's GUI came through


def test_wrong_version_is_refused_through_the_proxy(served: tuple[Any, str]) -> None:
    _, host = served

    async def talk() -> int | None:
        async with websockets.connect(f"ws://{host}/viewer", subprotocols=[websockets.Subprotocol("viser-v0.0.1")],
                                      max_size=None) as ws:
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await ws.recv()
            return ws.close_code

    assert asyncio.run(talk()) == 1002  # viser's "Version mismatch", relayed


def test_each_client_has_its_own_session(served: tuple[Any, str]) -> None:
    app, host = served

    async def talk() -> tuple[bytes, bytes]:
        connect = [websockets.connect(f"ws://{host}/viewer", subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
                                      max_size=None) for _ in range(2)]
        async with connect[0] as one, connect[1] as two:
            await hello(one)
            await hello(two)
            await read_until(one, b"Loaded: none")
            await read_until(two, b"Loaded: none")
            sessions = await asyncio.to_thread(wait_sessions, app, 2)
            by_client = sorted(sessions, key=lambda s: s.client.client_id)
            layer = await asyncio.to_thread(by_client[0].load, INS)
            assert layer is not None
            got_one = await read_until(one, b"Sampled: 288 of 5596")
            await asyncio.sleep(0.5)
            got_two = b""
            while True:
                try:
                    async with asyncio.timeout(0.3):
                        got_two += decoded(await two.recv())
                except TimeoutError:
                    break
            assert not by_client[1].layers
            return got_one, got_two

    got_one, got_two = asyncio.run(talk())
    assert b"/trajectories/0/poses" in got_one and b"/trajectories/0/markers" in got_one
    assert b"/trajectories/" not in got_two and b"ins.csv" not in got_two
    assert not app.state.viewer.sessions() or all(not s.closed for s in app.state.viewer.sessions().values())


def test_sessions_share_the_stores_trajectory(served: tuple[Any, str]) -> None:
    app, host = served

    async def talk() -> None:
        connect = [websockets.connect(f"ws://{host}/viewer", subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
                                      max_size=None) for _ in range(2)]
        async with connect[0] as one, connect[1] as two:
            await hello(one)
            await hello(two)
            await read_until(one, b"Loaded: none")
            await read_until(two, b"Loaded: none")
            a, b = await asyncio.to_thread(wait_sessions, app, 2)
            first = await asyncio.to_thread(a.load, INS)
            second = await asyncio.to_thread(b.load, INS)
            assert first is not None and second is not None
            assert first.loaded.trajectory is second.loaded.trajectory  # one parsed copy, shared
            assert first.positions is not second.positions  # each tab places it its own way

    asyncio.run(talk())
    for _ in range(100):  # disconnects drop the sessions
        if not app.state.viewer.sessions():
            break
        time.sleep(0.05)
    assert not app.state.viewer.sessions()
