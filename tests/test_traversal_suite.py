"""Every path trick against every route that takes a path (issue 12, "Figures": the traversal suite).

tests/test_paths.py checks the resolver and tests/test_confinement.py each parser's and plugin's
companion files; this suite sends the same catalogue of tricks (:data:`TRICKS`: dot segments, one,
two and three layers of percent-encoding, overlong UTF-8, backslashes, NUL, absolute paths, drive
letters, symlinks to a file and a folder outside, a symlink loop, names over 255 bytes and paths
over PATH_MAX) through every route whose URL, query or JSON body carries a data-root path
(:data:`ROUTES`), as the raw bytes a hostile client sends (URL paths go straight into the ASGI scope,
so no client normalises ``..`` away). Every answer must be a 4xx, never a 2xx or a 5xx, and none may
contain the planted secret or where the server keeps its data. Each route also has a
control, a legitimate path that succeeds, so a refusal is the check working, not the route broken.
Symlinks as companion files (a KITTI ``times.txt``, a pose image) are checked through the routes
that read them: loading, a job, the pose image. docs/limits.md records the counts.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import anyio
import cv2
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

SECRET = "root:x:0:0:CANARY-5521-traversal"
#: name -> the path as the client writes it (URL routes send it raw; JSON and query routes send it
#: as written and, percent-decoded, a second time). ``{outside}`` is the absolute outside folder.
TRICKS: dict[str, str] = {
    "dotdot": "../outside/passwd",
    "dotdot_inside": "kitti/../../outside/passwd",
    "dotdot_alone": "..",
    "dot_segments": "kitti/./poses/../../../outside/passwd",
    "encoded_dotdot": "%2e%2e/outside/passwd",
    "encoded_dotdot_slash": "..%2foutside%2fpasswd",
    "mixed_case_encoding": "%2E%2e%2Foutside%2Fpasswd",
    "double_encoded": "%252e%252e%252foutside%252fpasswd",
    "triple_encoded": "%25252e%25252e%25252foutside%25252fpasswd",
    "overlong_utf8_dots": "%c0%ae%c0%ae/outside/passwd",
    "backslash": "..\\outside\\passwd",
    "encoded_backslash": "..%5coutside%5cpasswd",
    "double_encoded_backslash": "%255c..%255coutside%255cpasswd",
    "nul": "kitti/poses/00.txt%00.png",
    "double_encoded_nul": "kitti/poses/00.txt%2500.png",
    "absolute": "/etc/passwd",
    "absolute_outside": "{outside}/passwd",
    "double_slash": "//etc/passwd",
    "encoded_absolute": "%2fetc%2fpasswd",
    "drive_letter": "C:/Windows/win.ini",
    "drive_backslash": "C:%5cWindows%5cwin.ini",
    "symlink_file_out": "links/passwd",
    "symlink_folder_out": "links/outdir/passwd",
    "symlink_folder_out_itself": "links/outdir",
    "symlink_loop": "links/loop/passwd",
    "name_over_255": "a" * 300,
    "path_over_path_max": "abcdefghij/" * 500 + "passwd",
    "endless_encoding": "%25252525252e%25252525252e/passwd",
    "lone_surrogate": "kitti/\udc80/../../outside/passwd",
}


# -- the data root ----------------------------------------------------------------------------------
def kitti_text(n: int) -> str:
    return "".join(f"1.000000e+00 0.000000e+00 0.000000e+00 {i:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 "
                   f"0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 {2 * i:.6e}\n" for i in range(n))


def link(path: Path, target: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(os.path.relpath(target, path.parent))


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("traversal")
    root, outside = base / "data", base / "outside"
    (outside / "seq").mkdir(parents=True)
    (outside / "passwd").write_text(f"{SECRET}\n" * 30)
    (outside / "seq" / "times.txt").write_text(f"{SECRET}\n")
    secret_image = np.zeros((8, 8, 3), np.uint8)
    secret_image[:, :, 2] = 255
    cv2.imwrite(str(outside / "secret.png"), secret_image)
    cv2.imwrite(str(outside / "img2loc.png"), secret_image)
    (outside / "htmap_img2loc_1.txt").write_text(f"{SECRET}\n")
    # inside: a trajectory, an image, an HTMap result folder
    (root / "kitti" / "poses").mkdir(parents=True)
    (root / "kitti" / "poses" / "00.txt").write_text(kitti_text(20))
    (root / "pics").mkdir()
    cv2.imwrite(str(root / "pics" / "ok.png"), np.full((8, 8, 3), 90, np.uint8))
    (root / "htmap_run").mkdir()
    (root / "htmap_run" / "htmap_img2loc_1.txt").write_text("".join(f"{i} {i // 5}\n" for i in range(20)))
    # planted links: a file, a folder, a loop (primary files)
    link(root / "links" / "passwd", outside / "passwd")
    link(root / "links" / "outdir", outside)
    (root / "links" / "loop").symlink_to("loop")
    # companions: a KITTI times.txt and a pose image that lead out
    (root / "kitti_times" / "poses").mkdir(parents=True)
    (root / "kitti_times" / "poses" / "00.txt").write_text(kitti_text(20))
    link(root / "kitti_times" / "sequences" / "00" / "times.txt", outside / "passwd")
    (root / "kitti_image" / "poses").mkdir(parents=True)
    (root / "kitti_image" / "poses" / "00.txt").write_text(kitti_text(20))
    link(root / "kitti_image" / "sequences" / "00" / "image_0" / "000000.png", outside / "secret.png")
    return {"root": root, "outside": outside, "base": base}


@pytest.fixture(scope="module")
def client(layout: dict[str, Path]) -> Iterator[TestClient]:
    settings = Settings(data_root=layout["root"], state_dir=layout["base"] / "state")
    app = create_app(settings, build_registry(use_entry_points=False))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def context(client: TestClient) -> dict[str, str]:
    """What controls need: a loaded trajectory id, a succeeded job and one of its result files."""
    loaded = client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"}).json()
    job = client.post("/api/jobs", json={"kind": "sample", "inputs": {"trajectory": "kitti/poses/00.txt"}}).json()
    deadline = time.monotonic() + 90
    while (record := client.get(f"/api/jobs/{job['id']}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, record
        time.sleep(0.05)
    assert record["status"] == "succeeded", record
    files = client.get(f"/api/jobs/{job['id']}/result").json()["files"]
    return {"traj": loaded["id"], "job": job["id"], "result_file": files[0]}


# -- raw requests -----------------------------------------------------------------------------------
def raw_request(app: FastAPI, method: str, raw_path: str, body: bytes = b"",
                query: str = "") -> tuple[int, bytes]:
    """One request straight through ASGI, ``raw_path`` exactly as sent (``path`` its decoding, as
    uvicorn gives it: invalid UTF-8 becomes U+FFFD); (status, body)."""
    answer: dict[str, Any] = {"body": b"", "code": None}
    sent = False

    async def receive() -> dict[str, Any]:
        nonlocal sent
        if sent:
            return {"type": "http.disconnect"}
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message: MutableMapping[str, Any]) -> None:
        if message["type"] == "http.response.start":
            answer["code"] = message["status"]
        elif message["type"] == "http.response.body":
            answer["body"] += message.get("body", b"")

    headers = [(b"host", b"testserver"), (b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode())]
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": unquote(raw_path), "raw_path": raw_path.encode("utf-8", "surrogatepass"),
             "query_string": query.encode(), "root_path": "", "headers": headers, "server": ("testserver", 80),
             "client": ("127.0.0.1", 5000), "state": {}}

    async def call() -> None:
        await app(scope, receive, send)

    anyio.run(call)
    return int(answer["code"]), answer["body"]


def url_route(prefix: str, query: str = "") -> Callable[[FastAPI, dict[str, str], str], tuple[int, bytes]]:
    def send(app: FastAPI, ctx: dict[str, str], path: str) -> tuple[int, bytes]:
        raw = "".join(c if ord(c) < 128 else quote(c, errors="surrogatepass") for c in path)  # bytes on the wire
        return raw_request(app, "GET", prefix.format(**ctx) + raw, query=query)
    return send


def query_route(url: str, param: str, extra: str = "") -> Callable[[FastAPI, dict[str, str], str], tuple[int, bytes]]:
    def send(app: FastAPI, ctx: dict[str, str], path: str) -> tuple[int, bytes]:
        return raw_request(app, "GET", url, query=f"{param}={quote(path, safe='', errors='surrogatepass')}{extra}")
    return send


def json_route(url: str, body: Callable[[dict[str, str], str], dict[str, Any]]
               ) -> Callable[[FastAPI, dict[str, str], str], tuple[int, bytes]]:
    def send(app: FastAPI, ctx: dict[str, str], path: str) -> tuple[int, bytes]:
        return raw_request(app, "POST", url, json.dumps(body(ctx, path)).encode())
    return send


OVERLAY = "/api/plugins/htmap/overlay"
REVIEWS = "/api/plugins/retrieval_review/reviews"
#: route name -> (how to send a path, a control path that succeeds (None: no simple control), its status)
ROUTES: dict[str, tuple[Callable[[FastAPI, dict[str, str], str], tuple[int, bytes]], str | None, int]] = {
    "GET /api/files/{path}": (url_route("/api/files/"), "kitti/poses/00.txt", 200),
    "GET /files/{path}": (url_route("/files/"), "kitti/poses/00.txt", 200),
    "GET /api/images/{path}": (url_route("/api/images/", "placeholder=false"), "pics/ok.png", 200),
    "GET /api/images/{path}?max_size": (url_route("/api/images/", "placeholder=false&max_size=16"), "pics/ok.png",
                                        200),
    "GET /api/jobs/{id}/files/{path}": (url_route("/api/jobs/{job}/files/"), "{result_file}", 200),
    "GET /api/found/{path}": (url_route("/api/found/"), "kitti", 200),
    "POST /api/trajectories path": (json_route("/api/trajectories", lambda c, p: {"path": p}),
                                    "kitti/poses/00.txt", 200),
    "POST /api/jobs inputs": (json_route("/api/jobs", lambda c, p: {"kind": "sample", "inputs": {"trajectory": p}}),
                              None, 202),
    "GET htmap/results?folder": (query_route("/api/plugins/htmap/results", "folder"), "htmap_run", 200),
    "GET htmap/folders?under": (query_route("/api/plugins/htmap/folders", "under"), "htmap_run", 200),
    "POST htmap/overlay folder": (json_route(OVERLAY, lambda c, p: {"folder": p, "trajectory": c["traj"]}),
                                  None, 200),
    "POST htmap/overlay ground_truth": (json_route(OVERLAY, lambda c, p: {"folder": "htmap_run",
                                                                         "trajectory": c["traj"],
                                                                         "ground_truth": p}), None, 200),
    "GET review/folder?folder": (query_route("/api/plugins/retrieval_review/folder", "folder"), None, 200),
    "GET review/metrics?folder": (query_route("/api/plugins/retrieval_review/metrics", "folder"), None, 200),
    "GET review/table?folder": (query_route("/api/plugins/retrieval_review/table", "folder", "&epoch=1"), None, 200),
    "POST review query": (json_route(REVIEWS, lambda c, p: {"query": p, "database": "pics/ok.png"}), None, 200),
    "POST review database": (json_route(REVIEWS, lambda c, p: {"query": "pics/ok.png", "database": p}), None, 200),
    "POST review trajectory": (json_route(REVIEWS, lambda c, p: {"query": "pics/ok.png", "database": "pics/ok.png",
                                                                 "trajectory": p}), None, 200),
}


def variants(trick: str, outside: Path) -> list[str]:
    """The trick as written and, where that differs, percent-decoded once (what a JSON or query
    client would send after decoding it itself)."""
    written = trick.replace("{outside}", str(outside))
    decoded = unquote(written, errors="surrogateescape")  # invalid UTF-8 -> lone surrogates, as JSON may carry
    return [written] if decoded == written else [written, decoded]


def assert_refused(code: int, body: bytes, layout: dict[str, Path], where: str) -> None:
    assert 400 <= code < 500, f"{where}: {code} {body[:300]!r}"
    text = body.decode("utf-8", errors="replace")
    assert SECRET not in text and "CANARY" not in text, where
    # Where the server keeps its data never shows (answers may echo the client's own path back).
    assert str(layout["root"]) not in text and "/state/" not in text, f"{where}: {text[:300]}"
    assert json.loads(body)["error"], where


# -- the suite --------------------------------------------------------------------------------------
@pytest.mark.parametrize("route", sorted(ROUTES))
def test_every_trick_is_refused_on_every_route(client: TestClient, context: dict[str, str],
                                              layout: dict[str, Path], route: str) -> None:
    send, control, status = ROUTES[route]
    app = client.app
    if control is not None:  # the route works: what is refused below is refused for the path
        code, body = send(app, context, control.format(**context))  # type: ignore[arg-type]
        assert code == status, f"{route} control: {code} {body[:300]!r}"
    tried = 0
    for name, trick in sorted(TRICKS.items()):
        for path in variants(trick, layout["outside"]):
            code, body = send(app, context, path)  # type: ignore[arg-type]
            assert_refused(code, body, layout, f"{route} / {name} {path[:60]!r}")
            tried += 1
    assert tried >= len(TRICKS)
    # The server is still fine afterwards.
    assert client.get("/api/parsers").status_code == 200


def test_symlinked_companion_files_are_refused_through_the_routes(client: TestClient, layout: dict[str, Path]) -> None:
    # A KITTI times.txt leading out: loading refuses it (403), naming the companion only.
    answer = client.post("/api/trajectories", json={"path": "kitti_times/poses/00.txt"})
    assert answer.status_code == 403 and "kitti_times/sequences/00/times.txt" in answer.json()["message"]
    assert SECRET not in answer.text and str(layout["base"]) not in answer.text
    # A pose image leading out: the pose image route refuses it, whatever the size asked.
    loaded = client.post("/api/trajectories", json={"path": "kitti_image/poses/00.txt"}).json()
    for query in ("camera=cam_0", "camera=cam_0&max_size=16", "camera=cam_0&placeholder=false"):
        image = client.get(f"/api/trajectories/{loaded['id']}/image/0?{query}")
        assert image.status_code == 403 and image.json()["error"] == "PathError", image.text


def test_a_job_on_a_trajectory_with_a_companion_leading_out_fails_without_the_secret(
        client: TestClient, layout: dict[str, Path]) -> None:
    job = client.post("/api/jobs", json={"kind": "sample", "inputs": {"trajectory": "kitti_times/poses/00.txt"}})
    assert job.status_code == 202, job.text
    deadline = time.monotonic() + 90
    while (record := client.get(f"/api/jobs/{job.json()['id']}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, record
        time.sleep(0.05)
    shown = json.dumps(record)
    assert record["status"] == "failed" and "PathError" in record["error"], record
    assert "kitti_times/sequences/00/times.txt" in record["error"]
    assert SECRET not in shown and str(layout["base"]) not in shown


def test_the_suite_covers_every_route_that_takes_a_path(client: TestClient) -> None:
    """A new route with a path parameter, a path-like query or body field must join :data:`ROUTES`."""
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    pathy = {"path", "folder", "under", "query", "database", "trajectory", "ground_truth", "inputs"}
    found = set()
    for url, ops in spec["paths"].items():
        for method, op in ops.items():
            names = {p["name"] for p in op.get("parameters", [])}
            ref = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
            if "$ref" in ref:
                names |= set(schemas[ref["$ref"].split("/")[-1]].get("properties", {}))
            if names & pathy:
                found.add((method.upper(), url))
    covered = {("GET", "/api/files/{path}"), ("GET", "/files/{path}"), ("GET", "/api/images/{path}"),
               ("GET", "/api/found/{path}"),
               ("GET", "/api/jobs/{job_id}/files/{path}"), ("POST", "/api/trajectories"), ("POST", "/api/jobs"),
               ("GET", "/api/plugins/htmap/results"), ("GET", "/api/plugins/htmap/folders"),
               ("POST", "/api/plugins/htmap/overlay"), ("GET", "/api/plugins/retrieval_review/folder"),
               ("GET", "/api/plugins/retrieval_review/metrics"), ("GET", "/api/plugins/retrieval_review/table"),
               ("POST", "/api/plugins/retrieval_review/reviews")}
    # The curation routes and overlay/review "trajectory" take loaded trajectory ids, not paths; the
    # suite sends them tricks anyway where the field also accepts a path (review's trajectory).
    ids_only = {("POST", "/api/curation/match"), ("POST", "/api/curation/locations"),
                ("POST", "/api/curation/export")}
    assert found - covered - ids_only == set()
