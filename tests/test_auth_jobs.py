"""Jobs belong to their submitter: everyone logged in sees every job (read-only), only the submitter
or an admin cancels or deletes (403 otherwise); a jobs database from before accounts is migrated."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_auth_api import ANN, BOB, make_users, password_app
from test_jobs_runner import StepsKind

from odoviz_server.app import create_app
from odoviz_server.auth import UserStore, users_path
from odoviz_server.jobs.job_store import SCHEMA_VERSION, JobStore
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

CAT = ("cat", "cat's password")
DEADLINE_S = 60.0


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, dict[str, dict[str, str]]]]:
    """(app with the steps kind, user name -> bearer headers) for ann (admin), bob and cat."""
    root, state = tmp_path_factory.mktemp("data"), tmp_path_factory.mktemp("state")
    make_users(state)
    store = UserStore(users_path(state))
    store.add(*CAT)
    headers = {name: {"Authorization": f"Bearer {store.create_token(name)[1]}"} for name in ("ann", "bob", "cat")}
    store.close()
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    app = create_app(Settings(data_root=root, state_dir=state, auth="password"), registry)
    with TestClient(app) as c:  # one client: a job runner is started once per app
        app.state.test_client = c
        yield app, headers


@pytest.fixture()
def client(setup: tuple[Any, dict[str, dict[str, str]]]) -> TestClient:
    client: TestClient = setup[0].state.test_client
    return client


def submit(client: TestClient, headers: dict[str, str], **params: Any) -> dict[str, Any]:
    answer = client.post("/api/jobs", json={"kind": "steps", "params": params}, headers=headers)
    assert answer.status_code == 202, answer.text
    return answer.json()  # type: ignore[no-any-return]


def wait_final(client: TestClient, job_id: str, headers: dict[str, str]) -> dict[str, Any]:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        record = client.get(f"/api/jobs/{job_id}", headers=headers).json()
        if record["status"] not in ("queued", "running"):
            return record
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish")


def test_a_job_records_its_submitter_and_everyone_sees_it(client: TestClient, setup: Any) -> None:
    headers = setup[1]
    job = submit(client, headers["bob"], n=1)
    assert job["submitted_by"] == "bob" and "owner" not in job
    for name in ("ann", "cat"):
        listed = {r["id"]: r for r in client.get("/api/jobs", headers=headers[name]).json()}
        assert listed[job["id"]]["submitted_by"] == "bob"
        assert client.get(f"/api/jobs/{job['id']}", headers=headers[name]).status_code == 200
    assert wait_final(client, job["id"], headers["cat"])["status"] == "succeeded"
    assert client.get(f"/api/jobs/{job['id']}/result", headers=headers["cat"]).status_code == 200
    assert client.get(f"/api/jobs/{job['id']}/files/count.txt", headers=headers["cat"]).text == "1"
    assert client.get("/api/jobs").status_code == 401  # read-only still means logged in


def test_only_the_submitter_or_an_admin_cancels(client: TestClient, setup: Any) -> None:
    headers = setup[1]
    job = submit(client, headers["bob"], n=1, block=True)
    refused = client.post(f"/api/jobs/{job['id']}/cancel", headers=headers["cat"])
    assert refused.status_code == 403 and refused.json()["error"] == "Forbidden"
    assert "bob's job" in refused.json()["message"]
    assert client.get(f"/api/jobs/{job['id']}", headers=headers["cat"]).json()["cancel_requested"] is False
    assert client.post(f"/api/jobs/{job['id']}/cancel", headers=headers["bob"]).status_code == 200
    assert wait_final(client, job["id"], headers["bob"])["status"] == "cancelled"

    other = submit(client, headers["cat"], n=1, block=True)
    assert client.post(f"/api/jobs/{other['id']}/cancel", headers=headers["ann"]).status_code == 200  # admin
    assert wait_final(client, other["id"], headers["ann"])["status"] == "cancelled"


def test_only_the_submitter_or_an_admin_deletes(client: TestClient, setup: Any) -> None:
    headers = setup[1]
    jobs = [submit(client, headers["bob"], n=1) for _ in range(2)]
    for job in jobs:
        wait_final(client, job["id"], headers["bob"])
    first, second = (j["id"] for j in jobs)
    assert client.delete(f"/api/jobs/{first}", headers=headers["cat"]).status_code == 403
    assert client.get(f"/api/jobs/{first}", headers=headers["cat"]).status_code == 200  # still there
    assert client.delete(f"/api/jobs/{first}", headers=headers["bob"]).status_code == 204
    assert client.delete(f"/api/jobs/{second}", headers=headers["ann"]).status_code == 204
    assert client.delete(f"/api/jobs/{second}", headers=headers["ann"]).status_code == 404


def test_without_accounts_anyone_may_change_any_job(tmp_path: Path) -> None:
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    with TestClient(create_app(Settings(data_root=tmp_path, state_dir=tmp_path / "state"), registry)) as c:
        job = c.post("/api/jobs", json={"kind": "steps", "params": {"n": 1}}).json()
        assert job["submitted_by"] is None
        wait_final(c, job["id"], {})
        assert c.delete(f"/api/jobs/{job['id']}").status_code == 204


def test_a_version_1_jobs_database_gains_the_submitter_column(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite3"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE jobs (id TEXT PRIMARY KEY, kind TEXT NOT NULL, params TEXT NOT NULL, inputs TEXT NOT NULL,
            status TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0, message TEXT NOT NULL DEFAULT '',
            log_tail TEXT NOT NULL DEFAULT '[]', created_at REAL NOT NULL, started_at REAL, finished_at REAL,
            result_path TEXT, summary TEXT, error TEXT, owner TEXT, cancel_requested INTEGER NOT NULL DEFAULT 0);
        CREATE TABLE runners (owner TEXT PRIMARY KEY, host TEXT NOT NULL, pid INTEGER NOT NULL,
            heartbeat_at REAL NOT NULL);
        INSERT INTO jobs (id, kind, params, inputs, status, created_at) VALUES ('old', 'steps', '{}', '{}',
            'succeeded', 1.0);
        PRAGMA user_version=1;""")
    db.close()
    store = JobStore(path)
    assert store.get("old").submitted_by is None  # from before accounts: only an admin may change it
    assert store.create("steps", {}, {}, None, "bob").submitted_by == "bob"
    store.close()
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2


def test_a_job_without_submitter_is_an_admins(setup: Any, client: TestClient) -> None:
    """A job from before accounts (or the local CLI) has no submitter: users cannot change it, admins can."""
    app, headers = setup
    job = app.state.jobs.submit("steps", {"n": 1})
    wait_final(client, job.id, headers["bob"])
    assert client.delete(f"/api/jobs/{job.id}", headers=headers["bob"]).status_code == 403
    assert client.delete(f"/api/jobs/{job.id}", headers=headers["ann"]).status_code == 204


def test_the_login_users_of_test_auth_api_are_shared(tmp_path: Path) -> None:
    """The password app helper gives a working login for both fixture users (guards the helpers)."""
    make_users(tmp_path / "s")
    with TestClient(password_app(tmp_path, tmp_path / "s")) as c:
        for name, password in (ANN, BOB):
            assert c.post("/api/auth/login", json={"username": name, "password": password}).status_code == 200


def test_the_queue_cap_counts_each_accounts_own_jobs(tmp_path: Path) -> None:
    """With accounts, ``max_queued_jobs`` is per submitter: bob's full queue does not hold ann's."""
    root, state = tmp_path / "data", tmp_path / "state"
    root.mkdir()
    make_users(state)
    store = UserStore(users_path(state))
    headers = {name: {"Authorization": f"Bearer {store.create_token(name)[1]}"} for name in ("ann", "bob")}
    store.close()
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    settings = Settings(data_root=root, state_dir=state, auth="password", max_queued_jobs=1, job_workers=1)
    with TestClient(create_app(settings, registry)) as c:
        blocking = {"kind": "steps", "params": {"n": 1, "block": True}}
        first = submit(c, headers["bob"], n=1, block=True)
        end = time.monotonic() + DEADLINE_S  # bob's first job takes the one worker; the next one queues
        while c.get(f"/api/jobs/{first['id']}", headers=headers["bob"]).json()["status"] == "queued":
            assert time.monotonic() < end, "the first job never started"
            time.sleep(0.05)
        queued = submit(c, headers["bob"], n=1, block=True)
        full = c.post("/api/jobs", json=blocking, headers=headers["bob"])
        assert full.status_code == 429 and full.json()["error"] == "QueueFullError" and "'bob'" in full.json()["message"]
        anns = submit(c, headers["ann"], n=1, block=True)  # ann's queue is her own
        assert anns["submitted_by"] == "ann"
        for job in (first, queued, anns):
            c.post(f"/api/jobs/{job['id']}/cancel", headers=headers["ann"])
