"""Memory is bounded by input (issue 12, item 4; docs/limits.md): request bodies (refused while they
stream in), image pixels (read from the header, refused before decoding), parser input per format,
and the in-memory trajectory LRU in bytes. Every over-limit answer is a 413 naming the limit, its
Settings field and its environment variable."""

from __future__ import annotations

import socket
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from live_server import live_server

from odoviz_server.app import create_app
from odoviz_server.errors import ConfError, LimitError, ParseError
from odoviz_server.io.image_size import image_size
from odoviz_server.model.limits import InputLimits, trajectory_nbytes
from odoviz_server.model.pose_images import load_image
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.settings import (
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_IMAGE_PIXELS,
    DEFAULT_MAX_PARSER_INPUT_BYTES,
    DEFAULT_MEMORY_TRAJECTORY_BYTES,
    LIMIT_ENV_NAMES,
    Settings,
    byte_count,
    settings_from_env,
)

MIB = 1 << 20


def kitti_text(n: int) -> str:
    return "".join(f"1.000000e+00 0.000000e+00 0.000000e+00 {i:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 "
                   f"0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 {2 * i:.6e}\n" for i in range(n))


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    folder = tmp_path / "data"
    (folder / "kitti" / "poses").mkdir(parents=True)
    (folder / "kitti" / "poses" / "00.txt").write_text(kitti_text(50))
    (folder / "pics").mkdir()
    return folder


def client_for(root: Path, tmp_path: Path, **limits: object) -> TestClient:
    settings = Settings(data_root=root, state_dir=tmp_path / "state", **limits)  # type: ignore[arg-type]
    return TestClient(create_app(settings, build_registry(use_entry_points=False)), raise_server_exceptions=False)


def assert_limit(answer, setting: str, variable: str, status: int = 413) -> dict:
    body = answer.json()
    assert answer.status_code == status, body
    assert body["error"] in ("LimitError", "QueueFullError")
    assert body["setting"].startswith(setting) and body["variable"] == variable
    assert str(body["limit"]) in body["message"] and setting in body["message"] and variable in body["message"]
    return body


# -- settings ---------------------------------------------------------------------------------------
def test_defaults_are_documented_and_readable_from_the_environment() -> None:
    docs = (Path(__file__).parent.parent / "docs" / "limits.md").read_text()
    for field, variable in LIMIT_ENV_NAMES.items():
        assert f"`{field}`" in docs and f"`{variable}`" in docs, field
    built = Settings(data_root=Path("."))
    assert (built.max_body_bytes, built.max_image_pixels, built.max_parser_input_bytes,
            built.memory_trajectory_bytes) == (DEFAULT_MAX_BODY_BYTES, DEFAULT_MAX_IMAGE_PIXELS,
                                               DEFAULT_MAX_PARSER_INPUT_BYTES, DEFAULT_MEMORY_TRAJECTORY_BYTES)
    read = settings_from_env({"ODOVIZ_MAX_BODY_BYTES": "2M", "ODOVIZ_MAX_IMAGE_PIXELS": "1000000",
                              "ODOVIZ_PARSER_INPUT_BYTES": "kitti=1G, tum=64k", "ODOVIZ_MAX_QUEUED_JOBS": "3",
                              "ODOVIZ_MEMORY_TRAJECTORY_BYTES": "0"})
    assert read.max_body_bytes == 2 * MIB and read.max_image_pixels == 1_000_000 and read.max_queued_jobs == 3
    assert read.parser_input_bytes == {"kitti": 1 << 30, "tum": 64 << 10} and read.memory_trajectory_bytes == 0


@pytest.mark.parametrize(("variable", "text"), [("ODOVIZ_MAX_BODY_BYTES", "lots"), ("ODOVIZ_MAX_BODY_BYTES", "10"),
                                                ("ODOVIZ_PARSER_INPUT_BYTES", "kitti"),
                                                ("ODOVIZ_MAX_QUEUED_JOBS", "0")])
def test_a_bad_limit_names_its_variable(variable: str, text: str) -> None:
    with pytest.raises(ConfError, match=variable):
        settings_from_env({variable: text})


def test_byte_counts_take_binary_suffixes() -> None:
    assert [byte_count(t) for t in ("512", "4k", "16M", "2G", "3MiB", "1kb")] == \
        [512, 4096, 16 * MIB, 2 << 30, 3 * MIB, 1024]


# -- request bodies ---------------------------------------------------------------------------------
def test_a_declared_body_over_the_limit_is_refused(root: Path, tmp_path: Path) -> None:
    client = client_for(root, tmp_path, max_body_bytes=4096)
    big = b'{"path": "' + b"a" * 5000 + b'"}'
    answer = client.post("/api/trajectories", content=big, headers={"content-type": "application/json"})
    body = assert_limit(answer, "max_body_bytes", "ODOVIZ_MAX_BODY_BYTES")
    assert body["limit"] == 4096 and "5012 bytes" in body["message"]
    assert answer.headers["connection"] == "close"  # the unread rest of the body ends the connection
    small = client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"})
    assert small.status_code == 200, small.text


def test_a_streamed_body_is_cut_off_at_the_limit(root: Path, tmp_path: Path) -> None:
    """No Content-Length (chunked): the bytes are counted as they arrive."""
    client = client_for(root, tmp_path, max_body_bytes=4096)
    sent = []

    def chunks():
        for _ in range(1000):
            sent.append(1)
            yield b"x" * 1000

    answer = client.post("/api/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert_limit(answer, "max_body_bytes", "ODOVIZ_MAX_BODY_BYTES")
    assert client.get("/api/parsers").status_code == 200


def recv_all(s: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection."""
    data = b""
    while chunk := s.recv(65536):
        data += chunk
    return data


def _post_chunked(port: int, total_mib: int) -> tuple[int, bytes]:
    """Stream ``total_mib`` MiB of chunked body to POST /api/jobs; (MiB the server took, its answer)."""
    chunk = b"%x\r\n" % MIB + b"x" * MIB + b"\r\n"
    sent = 0
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Transfer-Encoding: chunked\r\n\r\n")
        try:
            for _ in range(total_mib):
                s.sendall(chunk)
                sent += 1
            s.sendall(b"0\r\n\r\n")
        except OSError:  # the server closed the connection after its 413
            pass
        try:
            answer = s.recv(65536)
        except OSError:  # a reset may eat the 413 already sent: the refusal is what counts
            answer = b""
    return sent, answer


def test_a_300_mb_body_never_reaches_the_servers_memory(root: Path, tmp_path: Path) -> None:
    """A real uvicorn server: 300 MB streamed, declared and undeclared, leave its peak RSS flat."""
    (tmp_path / "state").mkdir()
    with live_server({"data_root": str(root), "state_dir": str(tmp_path / "state")}) as server:
        before = server.memory_kib("VmHWM")
        sent, answer = _post_chunked(server.port, 300)
        assert sent < 300, "the server read the whole body"
        assert answer == b"" or answer.startswith(b"HTTP/1.1 413"), answer[:200]
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as s:
            s.sendall(b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 314572800\r\n\r\n")
            declared = recv_all(s)
        assert declared.startswith(b"HTTP/1.1 413") and b"max_body_bytes" in declared, declared[:300]
        grown_mib = (server.memory_kib("VmHWM") - before) / 1024
        assert grown_mib < 64, f"peak RSS grew by {grown_mib:.0f} MiB"
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as s:  # still serving
            s.sendall(b"GET /api/parsers HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
            assert recv_all(s).startswith(b"HTTP/1.1 200")


# -- image pixels -----------------------------------------------------------------------------------
def png_bomb(path: Path, width: int, height: int) -> Path:
    """A real grey 8-bit PNG of ``width`` x ``height`` zeros (tiny on disk, huge decoded), written
    row by row so this test never holds the pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    packer = zlib.compressobj(9)
    row = b"\x00" * (width + 1)  # filter byte + pixels
    parts = [packer.compress(row) for _ in range(height)]
    idat = b"".join(parts) + packer.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def test_a_20000_square_png_is_refused_before_decoding(root: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    png_bomb(root / "pics" / "bomb.png", 20000, 20000)
    assert image_size(root / "pics" / "bomb.png") == (20000, 20000)
    decoded = []
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: decoded.append(a) or None)
    client = client_for(root, tmp_path)
    for query in ("", "?max_size=128"):
        answer = client.get("/api/images/pics/bomb.png" + query)
        body = assert_limit(answer, "max_image_pixels", "ODOVIZ_MAX_IMAGE_PIXELS")
        assert body["unit"] == "pixels" and "20000x20000" in body["message"]
    assert decoded == []


def test_the_pixel_limit_is_a_setting(root: Path, tmp_path: Path) -> None:
    image = np.full((30, 40, 3), 128, np.uint8)
    cv2.imwrite(str(root / "pics" / "small.png"), image)
    assert client_for(root, tmp_path / "a").get("/api/images/pics/small.png").status_code == 200
    tight = client_for(root, tmp_path / "b", max_image_pixels=1000)
    body = assert_limit(tight.get("/api/images/pics/small.png"), "max_image_pixels", "ODOVIZ_MAX_IMAGE_PIXELS")
    assert body["limit"] == 1000 and "40x30 = 1200 pixels" in body["message"]
    with pytest.raises(LimitError, match="max_image_pixels"):
        load_image(root / "pics" / "small.png", None, max_pixels=1199)
    assert load_image(root / "pics" / "small.png", None, max_pixels=1200).shape == (30, 40, 3)


def test_a_pose_image_over_the_limit_is_refused(root: Path, tmp_path: Path) -> None:
    folder = root / "kitti" / "sequences" / "00" / "image_0"
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "000000.png"), np.zeros((40, 50), np.uint8))
    client = client_for(root, tmp_path, max_image_pixels=1000)
    loaded = client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"}).json()
    answer = client.get(f"/api/trajectories/{loaded['id']}/image/0?camera=cam_0")
    assert_limit(answer, "max_image_pixels", "ODOVIZ_MAX_IMAGE_PIXELS")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".tif", ".webp", ".pgm", ".ppm"])
@pytest.mark.parametrize(("w", "h"), [(37, 23), (300, 1)])
def test_header_sizes_match_what_opencv_writes(tmp_path: Path, ext: str, w: int, h: int) -> None:
    channels = 1 if ext == ".pgm" else 3
    image = np.random.default_rng(0).integers(0, 255, (h, w, channels), dtype=np.uint8)
    path = tmp_path / f"img{ext}"
    assert cv2.imwrite(str(path), image)
    assert image_size(path) == (w, h)


def test_header_reader_handles_progressive_jpegs_and_16_bit_pngs(tmp_path: Path) -> None:
    image = np.zeros((45, 61, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "p.jpg"), image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((45, 61), np.uint16))
    assert image_size(tmp_path / "p.jpg") == (61, 45) and image_size(tmp_path / "d.png") == (61, 45)


@pytest.mark.parametrize("content", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n\x00\x00", b"\xff\xd8\xff\xe0"])
def test_unreadable_headers_are_a_parse_error(tmp_path: Path, content: bytes) -> None:
    (tmp_path / "x.png").write_bytes(content)
    with pytest.raises(ParseError, match="image size"):
        image_size(tmp_path / "x.png")


def test_an_unreadable_image_is_422_not_500(root: Path, tmp_path: Path) -> None:
    (root / "pics" / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 10)
    answer = client_for(root, tmp_path).get("/api/images/pics/junk.png")
    assert answer.status_code == 422 and answer.json()["error"] == "ParseError"


# -- parser input -----------------------------------------------------------------------------------
def test_a_file_over_the_parser_limit_is_refused_before_parsing(root: Path, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from odoviz_server.parsers.kitti import KittiParser

    size = (root / "kitti" / "poses" / "00.txt").stat().st_size
    monkeypatch.setattr(KittiParser, "load", lambda *a, **k: pytest.fail("the parser ran"))
    answer = client_for(root, tmp_path, max_parser_input_bytes=1000).post(
        "/api/trajectories", json={"path": "kitti/poses/00.txt", "parser": "kitti"})
    body = assert_limit(answer, "max_parser_input_bytes", "ODOVIZ_MAX_PARSER_INPUT_BYTES")
    assert f"'kitti/poses/00.txt' ({size} bytes, for parser 'kitti')" in body["message"]
    assert str(root) not in answer.text


def test_a_per_parser_limit_overrides_the_default(root: Path, tmp_path: Path) -> None:
    client = client_for(root, tmp_path, max_parser_input_bytes=1000, parser_input_bytes={"kitti": 1 * MIB})
    assert client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"}).status_code == 200
    tum = client_for(root, tmp_path / "b", max_parser_input_bytes=1 * MIB, parser_input_bytes={"kitti": 1000})
    answer = tum.post("/api/trajectories", json={"path": "kitti/poses/00.txt"})
    body = assert_limit(answer, "parser_input_bytes[kitti]", "ODOVIZ_PARSER_INPUT_BYTES")
    assert body["limit"] == 1000


def test_a_companion_over_the_limit_is_refused(root: Path, tmp_path: Path) -> None:
    """KITTI's times.txt is read by the parser too: it is held to the same limit."""
    times = root / "kitti" / "sequences" / "00" / "times.txt"
    times.parent.mkdir(parents=True)
    times.write_text("".join(f"{i * 0.1:.6e}\n" for i in range(50)) + "#" * 20000 + "\n")
    answer = client_for(root, tmp_path, max_parser_input_bytes=15000).post(
        "/api/trajectories", json={"path": "kitti/poses/00.txt"})
    body = assert_limit(answer, "max_parser_input_bytes", "ODOVIZ_MAX_PARSER_INPUT_BYTES")
    assert "kitti/sequences/00/times.txt" in body["message"]


def test_input_limits_of_a_store(root: Path, tmp_path: Path) -> None:
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=root,
                            input_limits=InputLimits(default=100))
    with pytest.raises(LimitError, match="max_parser_input_bytes"):
        store.open(root / "kitti" / "poses" / "00.txt")
    assert InputLimits().of(store.registry.parser("kitti")) == (DEFAULT_MAX_PARSER_INPUT_BYTES,
                                                                 "max_parser_input_bytes")


# -- the trajectory LRU in bytes --------------------------------------------------------------------
def test_the_memory_lru_is_bounded_in_bytes(root: Path, tmp_path: Path) -> None:
    for n in (100, 200, 400):
        (root / "kitti" / "poses" / f"{n}.txt").write_text(kitti_text(n))
    registry = build_registry(use_entry_points=False)
    one = TrajectoryStore(registry, tmp_path / "probe", data_root=root).open(root / "kitti" / "poses" / "100.txt")
    per_pose = trajectory_nbytes(one.trajectory) / 100  # times, positions, orientations, ..., image names
    assert per_pose > 8 * 3  # counts every array, not just positions
    store = TrajectoryStore(registry, tmp_path / "cache", data_root=root, memory_items=10,
                            memory_bytes=int(per_pose * 450))
    loaded = {n: store.open(root / "kitti" / "poses" / f"{n}.txt") for n in (100, 200, 400)}
    count, held = store.memory_usage()
    assert held <= per_pose * 450 and count == 1  # 100 + 200 + 400 poses do not fit: the older ones went
    assert store.get(loaded[100].id).from_cache  # a dropped one comes back from the disk cache
    assert store.memory_usage()[1] <= per_pose * 450


def test_a_trajectory_larger_than_the_bound_is_not_kept(root: Path, tmp_path: Path) -> None:
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=root,
                            memory_bytes=1000)
    loaded = store.open(root / "kitti" / "poses" / "00.txt")
    assert trajectory_nbytes(loaded.trajectory) > 1000 and store.memory_usage() == (0, 0)
    again = store.get(loaded.id)
    assert again.id == loaded.id and len(again.trajectory) == 50 and store.memory_usage() == (0, 0)


def test_the_app_store_takes_the_byte_bound_from_settings(root: Path, tmp_path: Path) -> None:
    client = client_for(root, tmp_path, memory_trajectory_bytes=1000)
    client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"})
    assert client.app.state.store.memory_usage() == (0, 0)  # type: ignore[attr-defined]
