"""Benchmark the first start: the demo built eagerly (before, what ``odoviz serve`` used to wait for)
vs its text files first with the images in the background (now), and ``odoviz serve`` itself on an
empty state folder: seconds until it answers HTTP, until the viewer's first-view files are there,
and until every image is made; plus one image made on request while the background runs.

Every figure is one run (the work is tens of seconds; repeat the script for more), wall time.

Run: ``python benchmarks/bench_demo.py [--workers N] [--skip-eager]``
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from timing import machine, repeat

from odoviz_server.demo import generate, generate_text_first


def eager(dest: Path, workers: int | None) -> float:
    return repeat(lambda: generate(dest, workers=workers), runs=1).median_s


def lazy(dest: Path, workers: int | None) -> tuple[float, float, float]:
    """(text files s, one image on request ms, background images s)."""
    timed = repeat(lambda: generate_text_first(dest, workers=workers), runs=1)
    images = timed.result
    assert images is not None
    batch = images.batches[-1]
    one = repeat(lambda: images.make(dest / batch.paths[len(batch.paths) // 2]), runs=1)
    started = time.perf_counter()
    images.run()
    return timed.median_s, one.median_ms, time.perf_counter() - started


def serve(state: Path) -> dict[str, float]:
    """Seconds from starting ``odoviz serve`` (no --data) to: HTTP answers, first image served,
    every image made (the marker says so)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "ODOVIZ_STATE_DIR": str(state), "ODOVIZ_TILES": "file:///nonexistent/{z}/{x}/{y}.png"}
    started = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    out: dict[str, float] = {}
    try:
        while "answers" not in out:
            try:
                httpx.get(f"{base}/api/parsers", timeout=1.0)
                out["answers"] = time.perf_counter() - started
            except httpx.TransportError:
                time.sleep(0.05)
        run = "oxford_robotcar/2015-02-03-09-10-05"
        last = httpx.get(f"{base}/files/{run}/stereo.timestamps").text.split()[-2]
        t0 = time.perf_counter()
        image = httpx.get(f"{base}/api/images/{run}/stereo/centre/{last}.png", params={"placeholder": "false"})
        assert image.status_code == 200, image.text
        out["image_on_request_ms"] = (time.perf_counter() - t0) * 1e3
        marker = next(state.glob("demo-*")) / "demo.json"
        while json.loads(marker.read_text()).get("images") is not True:
            time.sleep(0.5)
        out["all_images"] = time.perf_counter() - started
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=None, help="rendering processes (default: the CPUs, <= 8)")
    parser.add_argument("--skip-eager", action="store_true", help="leave out the eager build (the 'before')")
    args = parser.parse_args()
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if not args.skip_eager:
            print(f"before: eager demo (text + 21,258 images) ready in {eager(root / 'eager', args.workers):.1f} s")
        text_s, one_ms, images_s = lazy(root / "lazy", args.workers)
        print(f"now: text files installed in {text_s:.1f} s; one image on request {one_ms:.1f} ms; "
              f"the images in the background {images_s:.1f} s")
        figures = serve(root / "state")
        print(f"odoviz serve, empty state folder: answers HTTP after {figures['answers']:.1f} s, an image "
              f"not rendered yet served in {figures['image_on_request_ms']:.0f} ms, every image made after "
              f"{figures['all_images']:.1f} s")


if __name__ == "__main__":
    main()
