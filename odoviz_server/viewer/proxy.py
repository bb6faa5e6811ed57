"""FastAPI routes that make viser appear mounted at ``/viewer`` on the app's origin (docs/viser_notes.md §2).

* ``GET /viewer/`` serves viser's single-file client (``viser/client/build/index.html``, gzip when
  the browser accepts it). The client derives its websocket URL from the page URL (http→ws, trailing
  slash stripped), so it connects to ``ws://<host>/viewer``.
* ``WS /viewer`` pipes frames both ways to ``ws://127.0.0.1:<viser port>``. The ``viser-v<version>``
  subprotocol the client offers is forwarded on connect and the one viser picks is answered on
  accept; without it viser closes with 1002 "Version mismatch". Close codes travel both ways.

Access: the app's auth middleware (``api/auth_routes.py``) runs before these routes, so in password
mode ``/viewer/`` and its websocket need a logged-in user (an anonymous websocket is closed before
accept); upstream, the proxy proves itself to viser with the hub's key (``hub.upstream_headers()``),
which viser's port demands of every connection (docs/auth.md).

uvicorn must accept large messages (``ws_max_size``; the CLI passes 64 MiB) for renders and uploads.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import importlib.util
from functools import cache
from pathlib import Path
from urllib.parse import quote, unquote

import websockets
from fastapi import FastAPI, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection

from odoviz_server.viewer.deep_link import parse_link
from odoviz_server.viewer.hub import LINK_HEADER, ViewerHub

#: Largest frame relayed either way (viser itself accepts 50 MiB from clients).
MAX_FRAME_BYTES = 64 * 2**20
#: Carries a deep link from the ``/viewer/`` page to its websocket (viewer_page).
LINK_COOKIE = "odoviz_view"


@cache
def client_index() -> tuple[bytes, bytes]:
    """viser's client page, plain and gzipped (read once per process)."""
    spec = importlib.util.find_spec("viser")
    if spec is None or spec.origin is None:  # pragma: no cover - viser is a dependency
        raise RuntimeError("viser is not installed")
    page = (Path(spec.origin).parent / "client" / "build" / "index.html").read_bytes()
    return page, gzip.compress(page, compresslevel=6)


def add_viewer_routes(app: FastAPI, hub: ViewerHub) -> None:
    """Add ``GET /viewer``, ``GET /viewer/`` and ``WS /viewer`` to ``app``, served by ``hub``."""

    @app.get("/viewer", include_in_schema=False)
    def viewer_redirect(request: Request) -> RedirectResponse:
        query = request.url.query  # a deep link survives the redirect
        return RedirectResponse("/viewer/" + (f"?{query}" if query else ""))

    @app.get("/viewer/", include_in_schema=False)
    async def viewer_page(request: Request) -> Response:
        """The viser client; starts viser so the websocket that follows finds it ready. A deep link
        (``?load=…``, deep_link.py) is kept in a cookie for that websocket: viser's client drops
        the page's query from its websocket URL."""
        link = parse_link(request.url.query)  # a malformed link is a 422, not a silently empty tab
        await run_in_threadpool(hub.port)
        plain, zipped = client_index()
        if "gzip" in request.headers.get("accept-encoding", ""):
            response = Response(zipped, media_type="text/html; charset=utf-8",
                                headers={"Content-Encoding": "gzip", "Vary": "Accept-Encoding"})
        else:
            response = Response(plain, media_type="text/html; charset=utf-8", headers={"Vary": "Accept-Encoding"})
        if link.empty:
            response.delete_cookie(LINK_COOKIE, path="/viewer")
        else:  # a minute is plenty for the websocket that follows; a later reconnect opens the link again
            response.set_cookie(LINK_COOKIE, quote(link.query()), max_age=60, path="/viewer", httponly=True,
                                samesite="strict")
        return response

    @app.websocket("/viewer")
    async def viewer_socket(ws: WebSocket) -> None:
        port = await run_in_threadpool(hub.port)
        link = unquote(ws.cookies.get(LINK_COOKIE, ""))
        user = getattr(ws.state, "user", None)  # the auth middleware's (None without accounts)
        headers = hub.upstream_headers(user)
        await relay(ws, f"ws://127.0.0.1:{port}", {**headers, **({LINK_HEADER: link} if link else {})})


async def relay(ws: WebSocket, upstream_url: str, headers: dict[str, str] | None = None) -> None:
    """Connect to ``upstream_url`` with the subprotocols ``ws`` offered (and ``headers``: viser's
    key), accept ``ws`` with the one chosen, then copy frames both ways until either side closes."""
    offered = [websockets.Subprotocol(p) for p in ws.scope.get("subprotocols", [])]
    try:
        upstream = await websockets.connect(upstream_url, subprotocols=offered or None, max_size=MAX_FRAME_BYTES,
                                            compression=None, open_timeout=10, additional_headers=headers)
    except (OSError, websockets.InvalidHandshake, TimeoutError):
        await ws.close(code=1011, reason="viewer unavailable")
        return
    async with upstream:
        await ws.accept(subprotocol=upstream.subprotocol)
        down = asyncio.create_task(_downstream(upstream, ws))
        up = asyncio.create_task(_upstream(ws, upstream))
        done, pending = await asyncio.wait({down, up}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for task in done:
            task.exception()  # retrieved: a closed peer is the normal end, not an error


async def _downstream(upstream: ClientConnection, ws: WebSocket) -> None:
    """viser -> browser; when viser closes, close the browser side with the same code."""
    try:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)
    except websockets.ConnectionClosed:
        pass
    if ws.client_state == WebSocketState.CONNECTED:
        code = upstream.close_code or 1000
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await ws.close(code=code if code != 1006 else 1011, reason=upstream.close_reason or "")


async def _upstream(ws: WebSocket, upstream: ClientConnection) -> None:
    """browser -> viser; when the browser goes, close the viser side."""
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                code = message.get("code") or 1000
                await upstream.close(code=1000 if code in (1005, 1006) else code)
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])
    except (WebSocketDisconnect, websockets.ConnectionClosed):
        await upstream.close()
