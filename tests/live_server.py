"""A real uvicorn server in a child process, for tests that need a real HTTP connection (keep-alive
after errors) or the server's own memory (a huge request body must not grow its RSS); and
:func:`served_in_thread`, an app under a real uvicorn in this process (real websocket handshakes,
with the app's state at hand).

``python tests/live_server.py CONFIG_JSON`` serves ``create_app(Settings(**config["settings"]))`` on
``127.0.0.1:config["port"]``; with ``config["boom"]`` it adds ``GET /test/boom``, which raises a bug
(a 500), the case that used to break the next request on the same connection.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import uvicorn


@dataclass(frozen=True)
class LiveServer:
    """A running server: its base URL and process id (for /proc/<pid>/status)."""

    url: str
    port: int
    pid: int

    def memory_kib(self, field: str = "VmHWM") -> int:
        """``VmHWM`` (peak resident set) or ``VmRSS`` of the server process, KiB."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
        raise KeyError(field)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def served_in_thread(app: Any, **config: Any) -> Iterator[int]:
    """Serve ``app`` on a free loopback port under uvicorn in a daemon thread (``config``: more
    ``uvicorn.Config`` options); yield the port once it listens; then stop the server and the app's
    viewer."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", **config))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.02)
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(10)
        app.state.viewer.stop()


@contextmanager
def live_server(settings: dict[str, Any], *, boom: bool = False, timeout_s: float = 60.0) -> Iterator[LiveServer]:
    """Start the server with ``settings`` (JSON-able Settings fields), wait until it answers, yield it,
    stop it (SIGTERM to the one process started here, then SIGKILL if it lingers)."""
    port = free_port()
    config = json.dumps({"settings": settings, "port": port, "boom": boom})
    repo = Path(__file__).resolve().parent.parent
    log = open(Path(settings["state_dir"]) / "live-server.log", "ab")  # noqa: SIM115 (closed below)
    process = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), config], cwd=repo,
                               stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/parsers", timeout=2.0).status_code in (200, 401):
                    break  # 401: up, with accounts on
            except httpx.TransportError:
                pass
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"live server did not start (exit {process.poll()}); see {log.name}")
            time.sleep(0.1)
        yield LiveServer(f"http://127.0.0.1:{port}", port, process.pid)
    finally:
        if process.poll() is None:
            os.kill(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.kill(process.pid, signal.SIGKILL)
                process.wait()
        log.close()


def _serve(config: dict[str, Any]) -> None:
    from odoviz_server.app import create_app
    from odoviz_server.registry import build_registry
    from odoviz_server.settings import Settings

    app = create_app(Settings(**config["settings"]), build_registry(use_entry_points=False))
    if config.get("boom"):
        @app.get("/test/boom", include_in_schema=False)
        def boom() -> None:
            raise RuntimeError("a bug in a route (test)")

    uvicorn.run(app, host="127.0.0.1", port=int(config["port"]), log_level="warning", http="h11")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    _serve(json.loads(sys.argv[1]))
