"""Per-user rate limits on the expensive routes (api/security.py): 429 with Retry-After once a user
spends a group's budget; other users, other groups and cheap routes are not affected."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.types import Receive, Scope, Send

from odoviz_server.api.security import user_key
from odoviz_server.app import create_app
from odoviz_server.errors import ConfError
from odoviz_server.settings import DEFAULT_RATE_LIMITS, Settings, settings_from_env

KITTI = "kitti/poses/00.txt"


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    (tmp_path / "data" / "kitti" / "poses").mkdir(parents=True)
    (tmp_path / "data" / KITTI).write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(5)))
    return tmp_path / "data"


def make_app(root: Path, tmp_path: Path, rates: dict[str, str]) -> FastAPI:
    return create_app(Settings(data_root=root, state_dir=tmp_path / "state", rate_limits=rates))


class FakeAccounts:
    """Stands in for the accounts layer: puts the ``X-Test-User`` header's user in request.state."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            name = dict(scope["headers"]).get(b"x-test-user")
            scope.setdefault("state", {})["user"] = None if name is None else type("User", (), {"name": name.decode()})()
        await self.app(scope, receive, send)


def test_the_third_load_within_the_window_is_429_with_retry_after(root, tmp_path):
    with TestClient(make_app(root, tmp_path, {"load": "2/minute"})) as c:
        assert [c.post("/api/trajectories", json={"path": KITTI}).status_code for _ in range(2)] == [200, 200]
        r = c.post("/api/trajectories", json={"path": KITTI})
        assert r.status_code == 429
        assert r.json()["error"] == "RateLimited"
        assert "load" in r.json()["message"] and "2 per 1 minute" in r.json()["message"]
        assert 1 <= int(r.headers["retry-after"]) <= 60
        # Cheap routes and other groups are untouched.
        assert c.get("/api/trajectories").status_code == 200
        assert c.post("/api/curation/match", json={}).status_code == 422


def test_each_group_is_limited_on_its_route(root, tmp_path):
    rates = {"match": "1/minute", "reviews": "1/minute", "job_submit": "1/minute"}
    routes = ["/api/curation/match", "/api/plugins/retrieval_review/reviews", "/api/jobs"]
    with TestClient(make_app(root, tmp_path, rates)) as c:
        for route in routes:
            first = c.post(route, json={})  # invalid bodies still spend the budget: the work is the parse
            assert first.status_code != 429, route
            assert c.post(route, json={}).status_code == 429, route
        assert c.post("/api/trajectories", json={"path": KITTI}).status_code == 200
        assert c.get("/api/jobs").status_code == 200  # listing is not submitting


def test_users_have_their_own_budgets(root, tmp_path):
    app = make_app(root, tmp_path, {"load": "1/minute"})
    app.add_middleware(FakeAccounts)  # added last: runs first, like the accounts layer
    with TestClient(app) as c:
        def load(user: str) -> int:
            return c.post("/api/trajectories", json={"path": KITTI}, headers={"x-test-user": user}).status_code

        assert (load("ada"), load("bob"), load("ada"), load("bob")) == (200, 200, 429, 429)


def test_off_disables_a_group(root, tmp_path):
    with TestClient(make_app(root, tmp_path, {"load": "off"})) as c:
        assert {c.post("/api/trajectories", json={"path": KITTI}).status_code for _ in range(30)} == {200}


def test_several_rates_in_one_group(root, tmp_path):
    with TestClient(make_app(root, tmp_path, {"load": "100/hour;2/minute"})) as c:
        codes = [c.post("/api/trajectories", json={"path": KITTI}).status_code for _ in range(3)]
    assert codes == [200, 200, 429]


def test_the_key_is_the_user_else_the_client_address():
    assert user_key({"state": {"user": type("U", (), {"name": "ada"})()}, "client": ("10.0.0.1", 5)}) == "user:ada"
    assert user_key({"state": {"user": None}, "client": ("10.0.0.1", 5)}) == "addr:10.0.0.1"
    assert user_key({"client": ("10.0.0.2", 5)}) == "addr:10.0.0.2"
    assert user_key({"state": {"user": "bob"}}) == "user:bob"


def test_defaults_are_set_and_partial_settings_keep_the_others(tmp_path):
    assert Settings(data_root=tmp_path).rate_limits == DEFAULT_RATE_LIMITS
    s = Settings(data_root=tmp_path, rate_limits={"load": "10/second", "match": "none"})
    assert s.rate_limits == {**DEFAULT_RATE_LIMITS, "load": "10/second", "match": "off"}


@pytest.mark.parametrize("rates", [{"loads": "1/minute"}, {"load": "1/fortnight"}, {"load": "many"}])
def test_bad_limits_are_refused(tmp_path, rates):
    with pytest.raises(ValidationError):
        Settings(data_root=tmp_path, rate_limits=rates)


def test_environment_variable(tmp_path):
    s = settings_from_env({"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_RATE_LIMITS": "load=60/minute;5/second job_submit=off"})
    assert s.rate_limits["load"] == "60/minute;5/second" and s.rate_limits["job_submit"] == "off"
    with pytest.raises(ConfError, match="ODOVIZ_RATE_LIMITS"):
        settings_from_env({"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_RATE_LIMITS": "load"})
    with pytest.raises(ConfError, match="ODOVIZ_RATE_LIMITS"):
        settings_from_env({"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_RATE_LIMITS": "upload=1/minute"})
