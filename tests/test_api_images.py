"""GET /api/trajectories/{id}/image/{index}: JPEG, sizes, placeholders, errors, ETag."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_images import BLOCKS, block_centres, write_robotcar_run

from odoviz_server.app import create_app
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings


@pytest.fixture()
def client(tmp_path: Path) -> TestClient:
    root = tmp_path / "data"
    write_robotcar_run(root / "oxford_robotcar" / "run")
    (root / "tum").mkdir()
    (root / "tum" / "fr1.txt").write_text("# timestamp tx ty tz qx qy qz qw\n"
                                          + "".join(f"{100 + k}.0 {k}.0 0 0 0 0 0 1\n" for k in range(5)))
    app = create_app(Settings(data_root=root, state_dir=tmp_path / "state"), build_registry(use_entry_points=False))
    return TestClient(app, raise_server_exceptions=False)


def load(client: TestClient, path: str = "oxford_robotcar/run/gps/ins.csv") -> str:
    r = client.post("/api/trajectories", json={"path": path})
    assert r.status_code == 200, r.text
    return str(r.json()["id"])


def decode(content: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_image_is_a_demosaiced_jpeg(client: TestClient) -> None:
    traj = load(client)
    r = client.get(f"/api/trajectories/{traj}/image/0")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert "x-odoviz-placeholder" not in r.headers
    image = decode(r.content)
    assert image.shape == (48, 64, 3)
    assert all(np.abs(np.subtract(got, want)).max() <= 12
               for got, want in zip(block_centres(image), BLOCKS, strict=True))


def test_max_size_and_camera(client: TestClient) -> None:
    traj = load(client)
    r = client.get(f"/api/trajectories/{traj}/image/1", params={"camera": "stereo_centre", "max_size": 32})
    assert r.status_code == 200 and decode(r.content).shape == (24, 32, 3)
    assert client.get(f"/api/trajectories/{traj}/image/1", params={"max_size": 4}).status_code == 422


def test_missing_file_gives_a_placeholder_or_404(client: TestClient) -> None:
    traj = load(client)
    r = client.get(f"/api/trajectories/{traj}/image/3", params={"max_size": 320})
    assert r.status_code == 200 and r.headers["x-odoviz-placeholder"] == "1"
    assert decode(r.content).shape == (240, 320, 3)
    r = client.get(f"/api/trajectories/{traj}/image/3", params={"placeholder": "false"})
    assert r.status_code == 404
    body = r.json()
    assert body["error"] == "NotFoundError" and body["message"].endswith(".png") and "/tmp" not in body["message"]


def test_index_and_camera_errors_are_422(client: TestClient) -> None:
    traj = load(client)
    r = client.get(f"/api/trajectories/{traj}/image/4")
    assert r.status_code == 422 and "out of range" in r.json()["message"]
    assert client.get(f"/api/trajectories/{traj}/image/-1").status_code == 422
    r = client.get(f"/api/trajectories/{traj}/image/0", params={"camera": "thermal"})
    assert r.status_code == 422 and "stereo_centre" in r.json()["message"]
    assert client.get(f"/api/trajectories/{traj}/image/x").status_code == 422
    assert client.get("/api/trajectories/0123456789abcdef/image/0").status_code == 404


def test_trajectory_without_images(client: TestClient) -> None:
    traj = load(client, "tum/fr1.txt")
    r = client.get(f"/api/trajectories/{traj}/image/0")
    assert r.status_code == 200 and r.headers["x-odoviz-placeholder"] == "1"
    assert client.get(f"/api/trajectories/{traj}/image/0", params={"placeholder": "false"}).status_code == 404
    r = client.get(f"/api/trajectories/{traj}/image/0", params={"camera": "stereo_centre"})
    assert r.status_code == 422 and "cameras: none" in r.json()["message"]


def test_unreadable_image_is_422(client: TestClient, tmp_path: Path) -> None:
    traj = load(client)
    png = next((tmp_path / "data" / "oxford_robotcar" / "run" / "stereo" / "centre").glob("*.png"))
    png.write_bytes(b"garbage")
    r = client.get(f"/api/trajectories/{traj}/image/0")
    assert r.status_code == 422 and r.json()["error"] == "ParseError"


def test_etag_revalidation(client: TestClient) -> None:
    traj = load(client)
    first = client.get(f"/api/trajectories/{traj}/image/0")
    etag = first.headers["etag"]
    again = client.get(f"/api/trajectories/{traj}/image/0", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    other_size = client.get(f"/api/trajectories/{traj}/image/0", params={"max_size": 32})
    assert other_size.headers["etag"] != etag
