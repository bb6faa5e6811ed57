"""Write the screenshots in docs/screenshots/ from a real server on the demo (Chromium + SwiftShader).

    python docs/make_screenshots.py [DEMO_DIR [REAL_DIR]]

DEMO_DIR defaults to a fresh demo in a temporary folder (about 15 s to generate); REAL_DIR (default
../shared/data when it exists) gives the review page and the HTMap overlay on the real samples.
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
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "browser"))
from viewer_ui import SCENE_BOX, choose, load, open_folder, red_orange, scene_pixels, set_number  # noqa: E402

ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-background-networking",
        "--disable-component-update", "--no-first-run", "--disable-sync"]
DAY = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"
DUSK = "oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv"


def serve(root: Path) -> tuple[subprocess.Popen[bytes], str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "ODOVIZ_STATE_DIR": tempfile.mkdtemp()}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(root), "--port",
                             str(port)], env=env, stderr=subprocess.DEVNULL)
    for _ in range(300):
        try:
            httpx.get(f"http://127.0.0.1:{port}/api/parsers", timeout=1.0)
            return proc, f"http://127.0.0.1:{port}"
        except httpx.TransportError:
            time.sleep(0.1)
    raise SystemExit("server did not start")


def dismiss_toast(page) -> None:  # type: ignore[no-untyped-def]
    """Close viser's "Software WebGL rendering detected" notification (it covers the scene)."""
    toast = page.get_by_text("Software WebGL rendering detected")
    try:
        toast.wait_for(timeout=5000)
        toast.locator("xpath=ancestor::div[.//button][1]//button").first.click()
    except Exception:  # the toast is cosmetic: a screenshot with it is still useful
        pass


def settle(page, seconds: float = 2.0) -> None:  # type: ignore[no-untyped-def]
    page.wait_for_timeout(int(seconds * 1000))


def main() -> None:
    from playwright.sync_api import sync_playwright

    from odoviz_server.demo import generate

    root = Path(sys.argv[1]) if len(sys.argv) > 1 else generate(Path(tempfile.mkdtemp()) / "demo", images=True)
    shared = HERE.parent.parent / "shared" / "data"
    real = Path(sys.argv[2]) if len(sys.argv) > 2 else (shared if shared.is_dir() else None)
    proc, base = serve(root)
    out = HERE / "screenshots"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            page = browser.new_context(viewport={"width": 1200, "height": 800}).new_page()
            page.set_default_timeout(30_000)
            page.goto(f"{base}/")
            page.get_by_text("oxford_robotcar/").first.wait_for()
            page.screenshot(path=str(out / "data_browser.png"))
            page.goto(f"{base}/viewer/")
            page.get_by_text("Loaded: none").wait_for()
            dismiss_toast(page)
            load(page, DAY)
            load(page, DUSK)
            set_number(page, "Rate", 3)
            settle(page, 4)
            page.screenshot(path=str(out / "viewer_two_traversals_time_on_z.png"))
            rgb = scene_pixels(page)
            ys, xs = np.nonzero(red_orange(rgb))
            page.mouse.click(SCENE_BOX[0] + int(xs[len(xs) // 2]), SCENE_BOX[1] + int(ys[len(ys) // 2]))
            page.get_by_role("cell", name="Index", exact=True).wait_for()
            settle(page)
            page.screenshot(path=str(out / "viewer_selection.png"))
            page.get_by_label("Trajectory", exact=True).click()
            page.get_by_role("option", name=f"1: {DAY}").click()
            choose(page, "Match against", f"2: {DUSK}")
            page.get_by_role("button", name="Match", exact=True).click()
            page.get_by_text("Matched:").first.wait_for()
            open_folder(page, "Scene")
            page.get_by_role("button", name="Top view").click()
            settle(page, 3)
            page.screenshot(path=str(out / "viewer_matches_top_view.png"))
            if real is not None:
                real_shots(browser, real, out)
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    print(f"wrote {sorted(p.name for p in out.glob('*.png'))}")


def real_shots(browser, real: Path, out: Path) -> None:  # type: ignore[no-untyped-def]
    """The review page on the real embeddings, and the real HTMap result on the real night run."""
    proc, base = serve(real)
    try:
        page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
        page.set_default_timeout(30_000)
        page.goto(f"{base}/plugins/retrieval_review/review.html")
        page.get_by_text("7 epochs, B = 100").wait_for()
        for key in ("ArrowDown", "ArrowDown", "ArrowRight"):
            page.keyboard.press(key)
        settle(page)
        page.screenshot(path=str(out / "review_page.png"))
        page = browser.new_context(viewport={"width": 1200, "height": 800}).new_page()
        page.set_default_timeout(30_000)
        page.goto(f"{base}/viewer/")
        page.get_by_text("Loaded: none").wait_for()
        dismiss_toast(page)
        load(page, "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv")
        page.get_by_role("button", name="Show on active trajectory", exact=True).click()
        page.get_by_text("Inliers 45").wait_for()
        set_number(page, "Rate", 0.2)  # time on z: the loop lines join a pass to a later one above it
        settle(page, 3)
        page.screenshot(path=str(out / "viewer_htmap_overlay.png"))
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
