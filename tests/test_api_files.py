"""GET /api/files (JSON listings) and GET /files (downloads with Range), and every path trick over HTTP."""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from datetime import datetime
from pathlib import Path
from typing import Any

import anyio
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

BODY = b"".join(b"%04d 1 2 3 0 0 0 1\n" % i for i in range(100))


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    (root / "tum" / "sub").mkdir(parents=True)
    (root / "tum" / "a.txt").write_bytes(BODY)
    (root / "b.txt").write_text("b\n")
    (tmp_path / "secret.txt").write_text("secret\n")
    os.symlink(tmp_path / "secret.txt", root / "out_link.txt")
    os.symlink(tmp_path, root / "out_dir")
    os.symlink("tum/a.txt", root / "in_link.txt")
    return root


@pytest.fixture()
def app(data: Path, tmp_path: Path) -> FastAPI:
    return create_app(Settings(data_root=data, state_dir=tmp_path / "state"), build_registry(use_entry_points=False))


@pytest.fixture()
def client(app: FastAPI) -> TestClient:
    return TestClient(app, raise_server_exceptions=False)


def raw_get(app: FastAPI, raw_path: str) -> tuple[int, bytes]:
    """GET ``raw_path`` straight through ASGI: HTTP clients normalise ``..`` away, curl --path-as-is does not."""
    from urllib.parse import unquote

    status: dict[str, Any] = {"body": b""}

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: MutableMapping[str, Any]) -> None:
        if message["type"] == "http.response.start":
            status["code"] = message["status"]
        elif message["type"] == "http.response.body":
            status["body"] += message.get("body", b"")

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
             "path": unquote(raw_path), "raw_path": raw_path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"testserver")], "server": ("testserver", 80), "client": ("test", 1)}
    async def call() -> None:
        await app(scope, receive, send)

    anyio.run(call)
    return status["code"], status["body"]


def test_root_listing(client: TestClient) -> None:
    for url in ("/api/files/", "/api/files"):
        r = client.get(url)
        assert r.status_code == 200
        names = [e["name"] for e in r.json()]
        assert names == ["tum", "b.txt", "in_link.txt"]  # directories first; links out are hidden


def test_listing_entries(client: TestClient, data: Path) -> None:
    entries = {e["name"]: e for e in client.get("/api/files/tum").json()}
    assert entries["sub"]["type"] == "directory" and entries["sub"]["size"] is None
    a = entries["a.txt"]
    assert a["type"] == "file" and a["size"] == len(BODY)
    when = datetime.fromisoformat(a["mtime"].replace("Z", "+00:00"))
    assert when.utcoffset() is not None and abs(when.timestamp() - (data / "tum" / "a.txt").stat().st_mtime) < 1e-3


def test_file_path_gives_its_single_entry(client: TestClient) -> None:
    r = client.get("/api/files/tum/a.txt")
    assert r.status_code == 200 and [e["name"] for e in r.json()] == ["a.txt"]
    assert client.get("/api/files/in_link.txt").json()[0]["size"] == len(BODY)


def test_missing_path_is_404(client: TestClient) -> None:
    r = client.get("/api/files/tum/nope")
    assert r.status_code == 404 and r.json()["error"] == "NotFoundError"


def test_download_whole_file(client: TestClient) -> None:
    r = client.get("/files/tum/a.txt")
    assert r.status_code == 200 and r.content == BODY
    assert r.headers["accept-ranges"] == "bytes"


def test_download_range(client: TestClient) -> None:
    r = client.get("/files/tum/a.txt", headers={"Range": "bytes=20-39"})
    assert r.status_code == 206
    assert r.headers["content-range"] == f"bytes 20-39/{len(BODY)}"
    assert r.content == BODY[20:40]


def test_download_suffix_range(client: TestClient) -> None:
    r = client.get("/files/tum/a.txt", headers={"Range": "bytes=-10"})
    assert r.status_code == 206 and r.content == BODY[-10:]


@pytest.mark.parametrize("bad", [f"bytes={len(BODY) + 10}-", "bytes=50-10"])
def test_unsatisfiable_range_is_416(client: TestClient, bad: str) -> None:
    r = client.get("/files/tum/a.txt", headers={"Range": bad})
    assert r.status_code in (400, 416)
    assert client.get("/files/tum/a.txt", headers={"Range": f"bytes={len(BODY) + 10}-"}).status_code == 416


def test_download_of_a_directory_is_404(client: TestClient) -> None:
    assert client.get("/files/tum").status_code == 404


TRICKS = {
    "encoded_dotdot": "%2e%2e/secret.txt",
    "encoded_dotdot_slash": "..%2fsecret.txt",
    "double_encoded": "%252e%252e%252fsecret.txt",
    "triple_encoded": "%25252e%25252e%25252fsecret.txt",
    "encoded_backslash": "..%5csecret.txt",
    "double_encoded_backslash": "%255c..%255csecret.txt",
    "nul": "b.txt%00.jpg",
    "double_encoded_nul": "b.txt%2500.jpg",
    "absolute": "/etc/passwd",
    "encoded_absolute": "%2fetc%2fpasswd",
    "drive_letter": "C:/Windows/win.ini",
    "symlink_out": "out_link.txt",
    "symlink_dir_out": "out_dir/secret.txt",
}


@pytest.mark.parametrize("prefix", ["/api/files/", "/files/"])
@pytest.mark.parametrize("trick", sorted(TRICKS))
def test_path_tricks_are_refused(client: TestClient, prefix: str, trick: str) -> None:
    r = client.get(prefix + TRICKS[trick])
    assert r.status_code in (403, 404), r.text
    assert b"secret\n" not in r.content and b"root:" not in r.content
    assert r.json()["error"] in ("PathError", "NotFoundError")


@pytest.mark.parametrize("prefix", ["/api/files/", "/files/"])
@pytest.mark.parametrize("raw", ["../secret.txt", "tum/../../secret.txt", "..", "tum/..\\..\\secret.txt"])
def test_literal_dotdot_is_refused(app: FastAPI, prefix: str, raw: str) -> None:
    code, body = raw_get(app, prefix + raw)
    assert code == 403 and b"secret\n" not in body


def test_server_keeps_answering_after_refusals(client: TestClient) -> None:
    for path in TRICKS.values():
        client.get("/files/" + path)
    assert client.get("/files/b.txt").content == b"b\n"


def test_web_ui_is_served(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert client.get("/static/app.js").status_code == 200
    assert client.get("/static/../odoviz_server/settings.py").status_code == 404


def test_a_big_folder_is_finished_in_the_pool_and_listed_whole(data: Path, client: TestClient,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from odoviz_server.api import file_routes

    hops: list[int] = []
    real = file_routes.run_in_threadpool

    async def counted(*args: Any) -> Any:
        hops.append(1)
        return await real(*args)

    monkeypatch.setattr(file_routes, "run_in_threadpool", counted)
    assert client.get("/api/files/tum").status_code == 200 and hops == []  # small: read on the event loop
    big = data / "big"
    big.mkdir()
    names = [f"{k:04d}.png" for k in range(file_routes.INLINE_ENTRIES * 2 + 3)]
    for name in names:
        (big / name).write_bytes(b"x" * 3)
    os.symlink(data.parent / "secret.txt", big / "zz_out.txt")  # left out whichever part reads it
    (big / "sub").mkdir()
    answer = client.get("/api/files/big")
    assert answer.status_code == 200 and hops == [1]
    entries = answer.json()
    assert [e["name"] for e in entries] == ["sub", *names]  # directories first, then by name; link left out
    assert all(e["size"] == 3 for e in entries[1:])
