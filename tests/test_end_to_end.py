"""The README's first command, end to end: `odoviz serve` on the embedded demo, as a real process.

The demo is generated once per test session into a scratch state dir; the server process then finds
it complete (generation is idempotent) and serves it. Through HTTP: the API lists the demo files,
loads every demo trajectory and returns its poses.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from odoviz_server.demo import default_demo_dir, generate
from odoviz_server.settings import settings_from_env

#: A trajectory file of every kind the demo holds, found by file name.
TRAJECTORY_NAMES = ("ins.csv", "gps.csv", "vo.csv", "00.txt", "ImageCollectionCoordinates.txt", "model.nvm")


@pytest.fixture(scope="module")
def state_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("state")


@pytest.fixture(scope="module")
def demo_root(state_dir: Path) -> Path:
    os.environ["ODOVIZ_STATE_DIR"] = str(state_dir)
    try:
        return generate(default_demo_dir(settings_from_env()))
    finally:
        del os.environ["ODOVIZ_STATE_DIR"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server(state_dir: Path, demo_root: Path) -> Iterator[str]:
    port = free_port()
    env = {**os.environ, "ODOVIZ_STATE_DIR": str(state_dir)}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--port", str(port)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            if proc.poll() is not None:
                pytest.fail(f"server exited: {proc.stdout.read() if proc.stdout else ''}")
            try:
                httpx.get(f"{url}/api/parsers", timeout=1.0)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        else:
            pytest.fail("server did not start within 30 s")
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def walk(url: str, folder: str = "") -> Iterator[str]:
    for entry in httpx.get(f"{url}/api/files/{folder}").json():
        path = f"{folder}/{entry['name']}" if folder else entry["name"]
        if entry["type"] == "directory":
            if not entry["name"].endswith(("centre", "image_2", "Images", "images")):  # skip image folders
                yield from walk(url, path)
        else:
            yield path


def test_serves_on_loopback_by_default_and_lists_the_demo(server: str) -> None:
    names = {e["name"] for e in httpx.get(f"{server}/api/files/").json()}
    assert {"oxford_robotcar", "kitti", "new_college", "cmu_seasons"} <= names
    assert httpx.get(f"{server}/").status_code == 200
    assert httpx.get(f"{server}/docs").status_code == 200


def test_every_demo_trajectory_loads_and_returns_its_poses(server: str) -> None:
    files = [p for p in walk(server) if p.rsplit("/", 1)[-1] in TRAJECTORY_NAMES]
    assert len(files) >= 3 * 3 + 3, files  # three RobotCar runs (INS, GPS, VO), KITTI, New College, NVM
    for path in files:
        answer = httpx.post(f"{server}/api/trajectories", json={"path": path}, timeout=60)
        assert answer.status_code == 200, (path, answer.text)
        summary = answer.json()
        assert summary["poses"] > 10, path
        poses = httpx.get(f"{server}/api/trajectories/{summary['id']}/poses", timeout=60).json()
        assert poses["n"] == summary["poses"]
        assert len(poses["fields"]["position"]) == summary["poses"]
