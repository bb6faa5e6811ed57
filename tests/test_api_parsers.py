"""GET /api/parsers and /api/plugins, plugin routers under /api/plugins/<name>/, OpenAPI docs, 500s."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.errors import NotFoundError
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

PLUGIN = '''
from fastapi import APIRouter

router = APIRouter()

@router.get("/hello")
def hello() -> dict:
    return {"hello": "world"}

@router.get("/boom")
def boom() -> dict:
    raise RuntimeError("secret internals at /srv/data")

def register(registry):
    registry.add_router(router)
'''


@pytest.fixture()
def client(tmp_path: Path) -> TestClient:
    (tmp_path / "data").mkdir()
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "greeter.py").write_text(PLUGIN)
    settings = Settings(data_root=tmp_path / "data", state_dir=tmp_path / "state", plugin_dirs=[plugins])
    return TestClient(create_app(settings), raise_server_exceptions=False)


def test_parsers_list_with_defaults(client: TestClient) -> None:
    parsers = client.get("/api/parsers").json()
    names = [p["name"] for p in parsers]
    assert names == sorted(names) and "tum" in names
    tum = next(p for p in parsers if p["name"] == "tum")
    assert tum["default_sampling"] == {"every_m": 1.0, "every_deg": None}
    assert tum["default_offsets"]["scale"] == 1.0 and tum["plugin"] == "tum"
    assert {"description", "dataset", "version", "default_conf", "file_patterns", "cameras"} <= set(tum)


def test_one_parser(client: TestClient) -> None:
    assert client.get("/api/parsers/tum").json()["dataset"] == "TUM"
    r = client.get("/api/parsers/nope")
    assert r.status_code == 422 and "tum" in r.json()["message"]


def test_plugins_list(client: TestClient) -> None:
    plugins = {p["name"]: p for p in client.get("/api/plugins").json()}
    assert plugins["tum"] == {"name": "tum", "source": "builtin", "provides": ["parser:tum"], "static_url": "",
                              "page": ""}
    assert plugins["greeter"]["provides"] == ["router"] and plugins["greeter"]["source"].endswith("greeter.py")


def test_plugin_router_is_mounted_under_its_name(client: TestClient) -> None:
    assert client.get("/api/plugins/greeter/hello").json() == {"hello": "world"}


def test_unexpected_error_is_500_json_without_traceback(client: TestClient) -> None:
    r = client.get("/api/plugins/greeter/boom")
    assert r.status_code == 500
    assert r.json()["error"] == "InternalError"
    assert "Traceback" not in r.text and "/srv/data" not in r.text and "RuntimeError" not in r.text
    assert client.get("/api/plugins/greeter/hello").status_code == 200  # still serving


def test_openapi_docs(client: TestClient) -> None:
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/api/files/{path}", "/files/{path}", "/api/parsers", "/api/plugins", "/api/trajectories",
            "/api/trajectories/{traj_id}", "/api/trajectories/{traj_id}/poses"} <= set(paths)


def test_each_app_has_its_own_registry(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    a = create_app(Settings(data_root=tmp_path / "data", state_dir=tmp_path / "s"))
    b = create_app(Settings(data_root=tmp_path / "data", state_dir=tmp_path / "s"))
    assert a.state.registry is not b.state.registry and a.state.store is not b.state.store


def test_explicit_registry_is_used(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    registry = build_registry(builtins=False, use_entry_points=False)
    app = create_app(Settings(data_root=tmp_path / "data", state_dir=tmp_path / "s"), registry)
    assert TestClient(app).get("/api/parsers").json() == []


def test_missing_data_root_fails_at_start(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError):
        create_app(Settings(data_root=tmp_path / "nope", state_dir=tmp_path / "s"))
