"""The SQLite job records: CRUD, filters, conditional updates, schema versioning, restart recovery."""

from __future__ import annotations

import os
import socket
import sqlite3
import time

import pytest

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.jobs import JobRunner, JobStore
from odoviz_server.jobs.job_store import SCHEMA_VERSION
from odoviz_server.settings import Settings


@pytest.fixture()
def store(tmp_path):
    s = JobStore(tmp_path / "jobs.sqlite3")
    yield s
    s.close()


def test_create_get_update_round_trip(store):
    record = store.create("sample", {"every_m": 5.0, "every_deg": "inf"}, {"trajectory": "a/b.txt"}, "me")
    assert len(record.id) == 32 and record.status == "queued" and record.progress == 0.0
    assert record.params == {"every_m": 5.0, "every_deg": "inf"} and record.inputs == {"trajectory": "a/b.txt"}
    assert record.log_tail == [] and record.started_at is None and not record.cancel_requested
    assert store.update(record.id, status="running", started_at=1.5, progress=0.25, message="half",
                        log_tail=["a", "b"], summary={"n": [1, 2]})
    again = store.get(record.id)
    assert (again.status, again.progress, again.message, again.log_tail, again.summary) == \
        ("running", 0.25, "half", ["a", "b"], {"n": [1, 2]})
    shown = again.to_dict()
    assert shown["started_at"] == "1970-01-01T00:00:01.500+00:00" and "owner" not in shown
    with pytest.raises(NotFoundError):
        store.get("nope")
    with pytest.raises(ConfError, match="unknown job columns"):
        store.update(record.id, colour="red")


def test_conditional_update_only_changes_matching_states(store):
    record = store.create("k", {}, {}, None)
    store.update(record.id, status="succeeded")
    assert not store.update(record.id, only_if=("queued", "running"), status="failed")
    assert store.get(record.id).status == "succeeded"
    assert not store.request_cancel(record.id).cancel_requested  # finished: nothing to cancel


def test_list_newest_first_with_filters(store):
    ids = [store.create(kind, {}, {}, "me").id for kind in ("a", "b", "a")]
    store.update(ids[1], status="failed")
    assert [r.id for r in store.list()] == ids[::-1]
    assert [r.id for r in store.list(kind="a")] == [ids[2], ids[0]]
    assert [r.id for r in store.list(["failed"])] == [ids[1]]
    assert [r.id for r in store.list(limit=1)] == [ids[2]]
    with pytest.raises(ConfError, match="unknown"):
        store.list(["weird"])


def test_cancel_requests_are_per_owner(store):
    mine, theirs = store.create("k", {}, {}, "me"), store.create("k", {}, {}, "them")
    store.request_cancel(mine.id)
    store.request_cancel(theirs.id)
    assert store.cancel_requests("me") == [mine.id]


def test_schema_is_versioned_and_a_newer_one_is_refused(tmp_path):
    path = tmp_path / "jobs.sqlite3"
    JobStore(path).close()
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    db.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    db.close()
    with pytest.raises(ConfError, match="newer than this server"):
        JobStore(path)


def test_restart_marks_jobs_of_dead_runners_interrupted(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    running = store.create("sample", {}, {}, "dead-runner")
    store.update(running.id, status="running", started_at=time.time())
    queued = store.create("sample", {}, {}, "dead-runner")
    done = store.create("sample", {}, {}, "dead-runner")
    store.update(done.id, status="succeeded")
    stale = store.create("sample", {}, {}, "stale-runner")
    store.heartbeat("stale-runner", socket.gethostname(), os.getpid())
    store._db.execute("UPDATE runners SET heartbeat_at = 0 WHERE owner = 'stale-runner'")
    alive = store.create("sample", {}, {}, "live-runner")
    store.update(alive.id, status="running")
    store.heartbeat("live-runner", socket.gethostname(), os.getpid())  # this very process: alive
    runner = JobRunner(Settings(data_root=tmp_path, state_dir=tmp_path))
    try:
        runner.start()
        assert runner.get(running.id).status == "interrupted"
        assert "while it ran" in (runner.get(running.id).error or "")
        assert runner.get(queued.id).status == "interrupted"  # not re-queued (docs/jobs.md)
        assert runner.get(done.id).status == "succeeded"
        assert runner.get(stale.id).status == "interrupted"
        assert runner.get(alive.id).status == "running"  # another live runner's job is left alone
        assert {r["owner"] for r in store.runners()} == {"live-runner", runner.owner}
        # Cancelling a job whose runner is gone ends it at once.
        orphan = store.create("sample", {}, {}, "gone")
        assert runner.cancel(orphan.id).status == "cancelled"
    finally:
        runner.stop()
        store.close()
