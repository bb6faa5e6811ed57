"""A local XYZ tile server for tests (no network here): every tile is a solid colour that encodes
its (z, x, y), so a test can tell from a pixel which tile lies under it. ``/broken/...`` answers
with bytes that are not an image."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np


def tile_rgb(z: int, x: int, y: int) -> tuple[int, int, int]:
    """The colour of tile (z, x, y): distinct for neighbouring tiles, never the mini-map's own colours."""
    return (40 + (x * 37) % 160, 40 + (y * 53) % 160, 200 + z % 50)


def tile_png(z: int, x: int, y: int) -> bytes:
    rgb = np.full((256, 256, 3), tile_rgb(z, x, y), np.uint8)
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    return png.tobytes()


class TileServer:
    """Running server: ``url`` is the template, ``requests`` the paths asked for."""

    def __init__(self, server: ThreadingHTTPServer) -> None:
        self.server = server
        self.requests: list[str] = []
        host, port = server.server_address[:2]
        self.base = f"http://{host!s}:{port}"
        self.url = f"{self.base}/{{z}}/{{x}}/{{y}}.png"
        self.broken_url = f"{self.base}/broken/{{z}}/{{x}}/{{y}}.png"


@contextmanager
def serve_tiles() -> Iterator[TileServer]:
    holder: list[TileServer] = []

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            holder[0].requests.append(self.path)
            parts = self.path.strip("/").removesuffix(".png").split("/")
            if parts[0] == "broken":
                body, kind = b"<html>not a tile</html>", "text/html"
            else:
                z, x, y = (int(p) for p in parts)
                body, kind = tile_png(z, x, y), "image/png"
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    holder.append(TileServer(server))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield holder[0]
    finally:
        server.shutdown()
        server.server_close()
