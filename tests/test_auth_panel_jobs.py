"""Jobs from the viewer's panels belong to the tab's user: the proxy carries the logged-in user into
the viser session, ``PanelContext.jobs`` submits as them, and others may not cancel or delete those
jobs (403 on the API, Forbidden in their own tab), with no change in any panel."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import viser
import websockets
from live_server import served_in_thread
from test_auth_api import make_users
from test_jobs_runner import StepsKind
from test_viewer_proxy import hello, read_until, wait_sessions

from odoviz_server.api.auth_routes import SESSION_COOKIE
from odoviz_server.app import create_app
from odoviz_server.auth import Forbidden, User, UserStore, users_path
from odoviz_server.errors import QueueFullError
from odoviz_server.jobs import JobRunner
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings
from odoviz_server.viewer.hub import USER_HEADER
from odoviz_server.viewer.panel_jobs import PanelJobs

SUBPROTOCOL = websockets.Subprotocol(f"viser-v{viser.__version__}")
ALICE = ("alice", "alice's password")
DEADLINE_S = 60.0


@pytest.fixture()
def served(tmp_path: Path) -> Iterator[tuple[Any, str, dict[str, str]]]:
    """(app, "127.0.0.1:<port>", {"alice": session id, "bob": bearer token, "ann": token}) of a
    password-mode app with the ``steps`` job kind, under uvicorn in a thread."""
    root, state = tmp_path / "data", tmp_path / "state"
    root.mkdir()
    make_users(state)  # ann (admin), bob
    store = UserStore(users_path(state))
    store.add(*ALICE)
    creds = {"alice": store.create_session("alice"), "bob": store.create_token("bob")[1],
             "ann": store.create_token("ann")[1]}
    store.close()
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    app = create_app(Settings(data_root=root, state_dir=state, auth="password"), registry)
    with served_in_thread(app) as port:
        yield app, f"127.0.0.1:{port}", creds


def wait_final(runner: JobRunner, job_id: str) -> str:
    return runner.wait(job_id, timeout=DEADLINE_S).status


def test_a_job_submitted_from_alices_tab_is_alices(served: tuple[Any, str, dict[str, str]]) -> None:
    app, host, creds = served
    seen: dict[str, Any] = {}

    async def go() -> None:
        async with websockets.connect(f"ws://{host}/viewer", subprotocols=[SUBPROTOCOL], max_size=None,
                                      additional_headers={"Cookie": f"{SESSION_COOKIE}={creds['alice']}"}) as ws:
            await hello(ws)
            await read_until(ws, b"Logged in as **alice**")  # the tab says whose it is, above its folders
            (session,) = await asyncio.to_thread(wait_sessions, app, 1)
            seen["user"] = session.user
            context = session.panel_context
            seen["context_user"] = context.user
            # What a panel does (the HTMap and Training folders call exactly this), in viser's pool.
            record = await asyncio.to_thread(context.jobs.submit, "steps", {"n": 1, "block": True})
            seen["record"] = record
            seen["jobs"] = context.jobs

    asyncio.run(go())
    assert seen["user"].name == "alice" and seen["context_user"] is seen["user"]
    record = seen["record"]
    assert record.submitted_by == "alice"
    api = httpx.Client(base_url=f"http://{host}")
    as_bob = {"Authorization": f"Bearer {creds['bob']}"}
    assert api.get(f"/api/jobs/{record.id}", headers=as_bob).json()["submitted_by"] == "alice"
    refused = api.post(f"/api/jobs/{record.id}/cancel", headers=as_bob)
    assert refused.status_code == 403 and "alice's job" in refused.json()["message"]
    bobs_tab = PanelJobs(app.state.jobs, User("bob", "user", 0.0))
    with pytest.raises(Forbidden):
        bobs_tab.cancel(record.id)
    assert app.state.jobs.get(record.id).cancel_requested is False
    seen["jobs"].cancel(record.id)  # alice's own tab may
    assert wait_final(app.state.jobs, record.id) == "cancelled"
    with pytest.raises(Forbidden):
        bobs_tab.delete(record.id)
    admin = {"Authorization": f"Bearer {creds['ann']}"}
    assert api.delete(f"/api/jobs/{record.id}", headers=admin).status_code == 204


def test_a_ticket_names_the_user_once_and_only_through_the_key(served: tuple[Any, str, dict[str, str]]) -> None:
    """The hub hands a session the user only for the ticket the proxy drew, once: a replayed or
    made-up ticket gives a session without a user (whose jobs then only an admin may change)."""
    app, _, _ = served
    hub_app, hub = app, app.state.viewer
    port = hub.port()
    alice = User("alice", "user", 0.0)
    headers = hub.upstream_headers(alice)
    assert headers[USER_HEADER] and "alice" not in headers[USER_HEADER]

    async def session_user(handshake: dict[str, str]) -> Any:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None,
                                      additional_headers=handshake) as ws:
            await hello(ws)
            seen = await read_until(ws, b"Data")
            (session,) = await asyncio.to_thread(wait_sessions, hub_app, 1)
            user = session.user
            assert (b"Logged in as" in seen) == (user is not None)
        for _ in range(200):  # the session goes with the connection: the next one is then the only one
            if not hub.sessions():
                break
            await asyncio.sleep(0.02)
        return user

    assert asyncio.run(session_user(headers)) is alice
    assert asyncio.run(session_user(headers)) is None  # claimed already
    forged = {**hub.upstream_headers(), USER_HEADER: "made-up"}
    assert asyncio.run(session_user(forged)) is None


def test_panel_jobs_forwards_every_runner_method_and_caps_the_queue(tmp_path: Path) -> None:
    settings = Settings(data_root=tmp_path, state_dir=tmp_path / "state", max_queued_jobs=1)
    # No executor runs the job: it stays queued, so the second submission meets the cap.
    runner = JobRunner(settings, [StepsKind], executor_factory=lambda sink: _Idle())
    try:
        tab = PanelJobs(runner, User("alice", "user", 0.0))
        assert tab.kinds() == runner.kinds() and tab.settings is settings
        first = tab.submit("steps", {"n": 1}, submitted_by="mallory")  # a panel cannot submit for another
        assert first.submitted_by == "alice"
        assert runner.store is not None and "store" not in vars(tab)  # start() ran on the runner, not the view
        with pytest.raises(QueueFullError):
            tab.submit("steps", {"n": 1})
        other = PanelJobs(runner, User("bob", "user", 0.0)).submit("steps", {"n": 1})  # bob's own queue
        assert other.submitted_by == "bob"
        anonymous = PanelJobs(runner, None)  # auth none: anyone may change any job
        anonymous.cancel(first.id)
    finally:
        runner.stop()
    own = {name for name in vars(PanelJobs) if not name.startswith("__")}
    for name, member in vars(JobRunner).items():
        if callable(member) and not name.startswith("__"):
            assert name in own, f"JobRunner.{name} would run with the view as self"


class _Idle:
    """An executor that accepts jobs and never runs them."""

    name = "idle"

    def submit(self, job_id: str, task: Any) -> Any:
        return object()

    def cancel(self, handle: Any) -> None:
        pass

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None
