"""Time from the viewer's Load click to the trajectory's points on screen, in headless Chromium with
SwiftShader (software WebGL: a lower bound on what a GPU browser does).

    python benchmarks/bench_viewer.py DATA_ROOT RELATIVE_PATH [RELATIVE_PATH ...]

Starts `odoviz serve` on DATA_ROOT, opens /viewer/ in a fresh tab per file, waits until the page has
settled (a user takes seconds to pick a file; meanwhile the session's warm-up nodes get their shaders
compiled), types the path, clicks Load and grabs JPEG screenshots of the scene area until red/orange
pixels appear. A grab waits for the next frame, so the figure is when the points were first drawn.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "browser"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from timing import machine  # noqa: E402
from viewer_ui import SCENE_BOX, field, red_orange  # noqa: E402

ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-background-networking",
        "--disable-component-update", "--no-first-run", "--disable-sync"]


def grab(page: object) -> np.ndarray:
    """(H, W, 3) RGB of the scene area, as a quick JPEG screenshot."""
    x0, y0, x1, y1 = SCENE_BOX
    jpeg = page.screenshot(clip={"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0},  # type: ignore[attr-defined]
                           type="jpeg", quality=40)
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def settle(page: object, quick_s: float = 0.5, timeout_s: float = 30.0) -> None:
    """Grab until two grabs in a row come back quickly: the renderer is idle."""
    deadline, quick = time.perf_counter() + timeout_s, 0
    while quick < 2 and time.perf_counter() < deadline:
        started = time.perf_counter()
        grab(page)
        quick = quick + 1 if time.perf_counter() - started < quick_s else 0


def main(root: str, paths: list[str]) -> None:
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    print(f"machine: {machine()}")
    env = {**os.environ, "ODOVIZ_STATE_DIR": tempfile.mkdtemp()}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", root, "--port", str(port)],
                            env=env, stderr=subprocess.DEVNULL)
    try:
        for _ in range(300):
            try:
                httpx.get(f"http://127.0.0.1:{port}/api/parsers", timeout=1)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            for path in paths:
                page = browser.new_context(viewport={"width": 1200, "height": 800}).new_page()
                page.set_default_timeout(120_000)
                page.goto(f"http://127.0.0.1:{port}/viewer/")
                page.get_by_text("Loaded: none").wait_for()
                settle(page)
                field(page, "Path").fill(path)
                field(page, "Path").press("Enter")
                started = time.perf_counter()
                page.get_by_role("button", name="Load", exact=True).click()
                page.get_by_text("Drew ").wait_for()
                gui = time.perf_counter() - started
                while red_orange(grab(page)).sum() < 50:
                    if time.perf_counter() - started > 120:
                        raise SystemExit(f"{path}: never drawn")
                shown = time.perf_counter() - started
                status = page.get_by_text("Drew ").inner_text()
                print(f"{path}: panel says '{status}'; GUI answered after {gui:.2f} s, points on screen after {shown:.2f} s")
                page.context.close()
            browser.close()
    finally:
        proc.terminate()
        proc.wait(10)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
