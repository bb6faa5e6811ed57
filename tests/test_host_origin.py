"""Host and Origin checks (api/security.py): foreign Hosts get 400, cross-site browser requests 403,
requests without Origin (CLI, curl, scripts) pass; websockets are checked the same way."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import viser
import websockets
from fastapi.testclient import TestClient
from live_server import served_in_thread
from pydantic import ValidationError
from starlette.testclient import WebSocketDenialResponse

from odoviz_server.api.security import (
    allowed_host_patterns,
    host_allowed,
    origin_key,
    same_origin,
    split_host,
)
from odoviz_server.app import create_app
from odoviz_server.errors import ConfError
from odoviz_server.settings import Settings, settings_from_env

KITTI = "kitti/poses/00.txt"


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    (tmp_path / "data" / "kitti" / "poses").mkdir(parents=True)
    pose = "1 0 0 {x} 0 1 0 0 0 0 1 0\n"
    (tmp_path / "data" / KITTI).write_text("".join(pose.format(x=i) for i in range(5)))
    return tmp_path / "data"


def client(root: Path, tmp_path: Path, **settings: Any) -> TestClient:
    return TestClient(create_app(Settings(data_root=root, state_dir=tmp_path / "state", **settings)))


# -- Host ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("host", ["testserver", "localhost:8000", "127.0.0.1", "127.0.0.1:9", "[::1]:8000",
                                  "LOCALHOST"])
def test_default_settings_answer_loopback_names_and_the_test_client(root, tmp_path, host):
    with client(root, tmp_path) as c:
        assert c.get("/api/parsers", headers={"host": host}).status_code == 200


@pytest.mark.parametrize("host", ["attacker.example", "attacker.example:8000", "127.0.0.1.nip.io",
                                  "localhost.attacker.example", "a b", "example.org:99999", "[::zz]", ""])
def test_a_foreign_or_malformed_host_is_400_in_the_error_shape(root, tmp_path, host):
    with client(root, tmp_path) as c:
        r = c.get("/api/parsers", headers={"host": host})
    assert r.status_code == 400
    assert r.json()["error"] == "InvalidHost" and "allowed_hosts" in r.json()["message"]
    assert r.headers["content-type"] == "application/json"


def test_configured_names_and_wildcards_replace_the_default_but_loopback_stays(root, tmp_path):
    with client(root, tmp_path, allowed_hosts=["Lab.Example", "*.uni.edu"]) as c:
        for host, status in [("lab.example", 200), ("lab.example:443", 200), ("gpu1.cs.uni.edu", 200),
                             ("127.0.0.1:8000", 200), ("localhost", 200),
                             ("uni.edu", 400), ("testserver", 400), ("evil-lab.example", 400)]:
            assert c.get("/api/parsers", headers={"host": host}).status_code == status, host


def test_star_allows_any_host(root, tmp_path):
    with client(root, tmp_path, allowed_hosts=["*"]) as c:
        assert c.get("/api/parsers", headers={"host": "anything.example"}).status_code == 200


def test_the_default_list_follows_the_bind_host(tmp_path):
    named = Settings(data_root=tmp_path, host="gpu-box.lab")
    assert allowed_host_patterns(named) == ["localhost", "127.0.0.1", "::1", "testserver", "gpu-box.lab"]
    wildcard = Settings(data_root=tmp_path, host="0.0.0.0")
    assert socket.gethostname().lower() in allowed_host_patterns(wildcard)
    assert "0.0.0.0" not in allowed_host_patterns(wildcard)
    explicit = Settings(data_root=tmp_path, allowed_hosts=["lab.example"])
    assert allowed_host_patterns(explicit) == ["localhost", "127.0.0.1", "::1", "lab.example"]


def test_host_parsing_and_matching():
    assert split_host("Example.ORG:8000") == ("example.org", 8000)
    assert split_host("[::1]") == ("::1", None)
    assert split_host(None) is None and split_host("x/y") is None and split_host("a:0") is None
    assert host_allowed("a.b.example", ["*.example"]) and not host_allowed("example", ["*.example"])
    assert not host_allowed("badexample", ["*.example"])


@pytest.mark.parametrize("bad", [["*lab.example"], ["lab.*.example"], ["http://lab.example"], ["lab.example:80"]])
def test_malformed_host_patterns_are_refused(tmp_path, bad):
    with pytest.raises(ValidationError):
        Settings(data_root=tmp_path, allowed_hosts=bad)


def test_environment_variables(tmp_path):
    s = settings_from_env({"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_ALLOWED_HOSTS": "lab.example, *.uni.edu",
                           "ODOVIZ_ALLOWED_ORIGINS": "https://front.example"})
    assert s.allowed_hosts == ["lab.example", "*.uni.edu"] and s.allowed_origins == ["https://front.example"]
    with pytest.raises(ConfError, match="ODOVIZ_ALLOWED_ORIGINS"):
        settings_from_env({"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_ALLOWED_ORIGINS": "front.example"})


# -- Origin on state-changing requests -------------------------------------------------------------

def test_cross_site_origin_on_post_is_403_and_the_route_never_runs(root, tmp_path):
    with client(root, tmp_path) as c:
        r = c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": "http://evil.example"})
        assert r.status_code == 403 and r.json()["error"] == "CrossOriginRequest"
        assert "evil.example" in r.json()["message"]
        assert c.get("/api/trajectories").json() == []  # nothing was loaded


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE"])
@pytest.mark.parametrize("headers", [{"origin": "http://evil.example"}, {"origin": "null"},
                                     {"origin": "http://testserver.evil.example"},
                                     {"origin": "http://testserver:8080"},  # another port: another origin
                                     {"sec-fetch-site": "cross-site"},
                                     {"origin": "http://testserver", "sec-fetch-site": "cross-site"}])
def test_every_state_changing_method_is_checked(root, tmp_path, method, headers):
    with client(root, tmp_path) as c:
        r = c.request(method, "/api/jobs/0123", headers=headers)
    assert r.status_code == 403 and r.json()["error"] == "CrossOriginRequest"


@pytest.mark.parametrize("headers", [{}, {"origin": "http://testserver"}, {"sec-fetch-site": "same-origin"},
                                     {"origin": "http://testserver", "sec-fetch-site": "same-origin"},
                                     {"authorization": "Bearer abc"}])
def test_same_origin_and_non_browser_posts_pass(root, tmp_path, headers):
    with client(root, tmp_path) as c:
        r = c.post("/api/trajectories", json={"path": KITTI}, headers=headers)
    assert r.status_code == 200 and r.json()["poses"] == 5


def test_safe_methods_are_not_origin_checked(root, tmp_path):
    # Reading is protected by the browser's same-origin policy (no CORS headers are sent).
    with client(root, tmp_path) as c:
        r = c.get("/api/parsers", headers={"origin": "http://evil.example", "sec-fetch-site": "cross-site"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


def test_configured_origins_pass(root, tmp_path):
    with client(root, tmp_path, allowed_origins=["https://front.example"]) as c:
        ok = c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": "https://front.example"})
        other = c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": "http://front.example"})
    assert ok.status_code == 200 and other.status_code == 403


def test_origin_behind_a_tls_proxy_matches_the_forwarded_host():
    # nginx forwards Host $http_host; the page is https, the server may see http.
    assert same_origin(origin_key("https://lab.example"), ("lab.example", None))
    assert same_origin(origin_key("https://lab.example:8443"), ("lab.example", 8443))
    assert not same_origin(origin_key("https://lab.example:8443"), ("lab.example", None))
    assert not same_origin(origin_key("http://lab.example:8080"), ("lab.example", None))
    assert origin_key("null") is None and origin_key("https://lab.example/path") is None
    assert origin_key("https://lab.example:99999") is None


# -- websockets --------------------------------------------------------------------------------------

@pytest.mark.parametrize("headers,status", [({"origin": "http://evil.example"}, 403),
                                            ({"host": "attacker.example"}, 400)])
def test_a_cross_site_viewer_websocket_is_refused_before_viser_starts(root, tmp_path, headers, status):
    with client(root, tmp_path) as c:
        with pytest.raises(WebSocketDenialResponse) as denied, c.websocket_connect("/viewer", headers=headers):
            pass
        assert denied.value.status_code == status
        assert denied.value.json()["error"] in ("CrossOriginRequest", "InvalidHost")
        assert c.app.state.viewer._server is None  # type: ignore[attr-defined]  # viser never started


@pytest.fixture()
def served(root: Path, tmp_path: Path) -> Iterator[tuple[Any, int]]:
    """(app, port) under a real uvicorn: its websocket denial is a real HTTP answer to the handshake."""
    app = create_app(Settings(data_root=root, state_dir=tmp_path / "state", tile_url=None))
    with served_in_thread(app) as port:
        yield app, port


def test_real_websockets_same_origin_connects_cross_site_gets_403(served):
    _, port = served
    protocol = [websockets.Subprotocol(f"viser-v{viser.__version__}")]

    async def connect(origin: str) -> Any:
        async with websockets.connect(f"ws://127.0.0.1:{port}/viewer", subprotocols=protocol,
                                      origin=websockets.Origin(origin), open_timeout=30) as ws:
            return await asyncio.wait_for(ws.recv(), 30)

    assert asyncio.run(connect(f"http://127.0.0.1:{port}"))  # viser's first message came through
    with pytest.raises(websockets.InvalidStatus) as refused:
        asyncio.run(connect("http://evil.example"))
    assert refused.value.response.status_code == 403
    assert b"CrossOriginRequest" in refused.value.response.body
