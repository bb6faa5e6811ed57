"""GET /api/trajectories/{id}/image/{index} and /api/images/<data-root path>: JPEG, sizes, placeholders,
errors, ETag, raw mosaics demosaiced through the parsers."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_images import BLOCKS, block_centres, blocks_rgb, mosaic, write_robotcar_run

from odoviz_server.api.image_routes import raw_bayer_pattern
from odoviz_server.app import create_app
from odoviz_server.registry import Registry, build_registry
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


# -- GET /api/images/<data-root path> -------------------------------------------------------------
LAB_RAW = '''
from odoviz_server.model.parser_base import Parser

class LabRaw(Parser):
    name = "lab_raw"
    description = "a lab camera that stores raw RGGB PNGs in lab_cam/"
    dataset = "lab"

    @classmethod
    def sniff(cls, path, head):
        return 0.0

    def load(self, path, conf, progress=None):
        raise NotImplementedError

    @classmethod
    def raw_image_bayer(cls, parts):
        return "RGGB" if "lab_cam" in parts[:-1] and parts[-1].endswith(".png") else None

def register(registry):
    registry.add_parser(LabRaw)
'''


def data_client(root: Path, state: Path, registry: Registry | None = None) -> TestClient:
    registry = build_registry(use_entry_points=False) if registry is None else registry
    return TestClient(create_app(Settings(data_root=root, state_dir=state, tile_url=None), registry))


def test_real_jpeg_thumbnail_cached_with_etag(image_root: Path, tmp_path: Path) -> None:
    root = image_root
    client = data_client(root, tmp_path / "state")
    r = client.get("/api/images/pics/blocks.jpg", params={"max_size": 32})
    assert r.status_code == 200 and "x-odoviz-placeholder" not in r.headers
    image = decode(r.content)
    assert image.shape == (32, 32, 3)
    assert all(np.abs(np.subtract(g, w)).max() <= 12 for g, w in zip(block_centres(image), BLOCKS, strict=True))
    again = client.get("/api/images/pics/blocks.jpg", params={"max_size": 32},
                       headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304
    assert len(client.app.state.image_cache) == 1  # type: ignore[attr-defined]


def test_raw_robotcar_png_is_demosaiced(image_root: Path, tmp_path: Path) -> None:
    root = image_root
    client = data_client(root, tmp_path / "state")
    r = client.get("/api/images/oxford_robotcar/run/stereo/centre/1.png")
    assert r.status_code == 200
    assert all(np.abs(np.subtract(g, w)).max() <= 12
               for g, w in zip(block_centres(decode(r.content)), BLOCKS, strict=True))
    shutil.copy(root / "oxford_robotcar/run/stereo/centre/1.png", root / "pics" / "grey.png")
    grey = decode(client.get("/api/images/pics/grey.png").content)  # not under a camera folder: grey
    assert np.abs(grey[..., 0].astype(int) - grey[..., 2]).max() <= 3


def test_bayer_is_recognised_by_camera_folder(registry: Registry) -> None:
    """The route asks the parsers (RobotCar's raw_image_bayer), never a parser module."""
    assert raw_bayer_pattern(registry, "oxford_robotcar/r/stereo/centre/1.png") == "GBRG"
    assert raw_bayer_pattern(registry, "r/mono_rear/1.png") == "RGGB"
    assert raw_bayer_pattern(registry, "oxford_robotcar/r/stereo/centre/1.jpg") is None
    assert raw_bayer_pattern(registry, "r/stereo/1.png") is None
    assert raw_bayer_pattern(registry, "stereo/centre") is None
    without_robotcar = Registry()
    without_robotcar.parsers = {n: c for n, c in registry.parsers.items() if not n.startswith("robotcar")}
    assert raw_bayer_pattern(without_robotcar, "oxford_robotcar/r/stereo/centre/1.png") is None


def test_a_lab_parser_can_claim_its_raw_images(tmp_path: Path) -> None:
    """Any plugin's parser, not only a built-in one, makes the data-root image route demosaic."""
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "lab_raw.py").write_text(LAB_RAW)
    root = tmp_path / "data"
    (root / "lab_cam").mkdir(parents=True)
    cv2.imwrite(str(root / "lab_cam" / "1.png"), mosaic(blocks_rgb(64, 64), "RGGB"))
    client = data_client(root, tmp_path / "state", build_registry([plugins], use_entry_points=False))
    image = decode(client.get("/api/images/lab_cam/1.png").content)
    assert all(np.abs(np.subtract(g, w)).max() <= 12 for g, w in zip(block_centres(image), BLOCKS, strict=True))
