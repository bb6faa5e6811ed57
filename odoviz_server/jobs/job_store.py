"""Persistent job records: one SQLite file, ``state_dir/"jobs.sqlite3"`` (WAL mode).

Several processes may share the file (the server and ``odoviz jobs`` on the same state folder): each
runner has a random *owner* token, heartbeats it in the ``runners`` table, and only the owner of a
job changes its execution state; anyone may set ``cancel_requested``, which the owner picks up.
The schema version lives in ``PRAGMA user_version``.
"""

from __future__ import annotations

import builtins
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson

from odoviz_server.errors import ConfError, NotFoundError, OdovizError
from odoviz_server.io.sqlite_db import connect, create_schema, immediate, schema_version

SCHEMA_VERSION = 2  # 2: jobs.submitted_by (the account that submitted it; docs/auth.md)
STATUSES = ("queued", "running", "succeeded", "failed", "cancelled", "interrupted")
ACTIVE = ("queued", "running")
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
LOG_TAIL_LINES = 200
LOG_LINE_CHARS = 2000

_SCHEMA = """
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, params TEXT NOT NULL, inputs TEXT NOT NULL,
    status TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0, message TEXT NOT NULL DEFAULT '',
    log_tail TEXT NOT NULL DEFAULT '[]', created_at REAL NOT NULL, started_at REAL, finished_at REAL,
    result_path TEXT, summary TEXT, error TEXT, owner TEXT, cancel_requested INTEGER NOT NULL DEFAULT 0,
    submitted_by TEXT);
CREATE INDEX jobs_by_created ON jobs (created_at);
CREATE INDEX jobs_by_status ON jobs (status);
CREATE TABLE runners (owner TEXT PRIMARY KEY, host TEXT NOT NULL, pid INTEGER NOT NULL, heartbeat_at REAL NOT NULL);
"""


class JobStateError(OdovizError):
    """The job exists but is not in a state that allows this (e.g. its result while it runs)."""

    http_status = 409


@dataclass(frozen=True)
class JobRecord:
    """One job as stored. Times are UNIX seconds (float) or None; ``result_path`` is relative to the
    state folder and set only for succeeded jobs; ``log_tail`` holds the last lines of the log."""

    id: str
    kind: str
    params: dict[str, Any]
    inputs: dict[str, str]
    status: str
    progress: float
    message: str
    log_tail: list[str]
    created_at: float
    started_at: float | None
    finished_at: float | None
    result_path: str | None
    summary: dict[str, Any] | None
    error: str | None
    owner: str | None
    cancel_requested: bool
    #: The user name of the account that submitted the job; None without accounts (auth none, the
    #: local CLI, jobs from before schema 2). Not the runner ``owner`` token above.
    submitted_by: str | None = None
    #: Where the job ran: the executor (``local``, ``ray``) and its node (a host name or address).
    executor: str | None = None
    node: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: times as ISO 8601 UTC strings, plus ``elapsed_s``; the owner token left out."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "owner"}
        for key in ("created_at", "started_at", "finished_at"):
            out[key] = iso(getattr(self, key))
        end = self.finished_at if self.finished_at is not None else time.time()
        out["elapsed_s"] = None if self.started_at is None else round(max(end - self.started_at, 0.0), 3)
        return out


def iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")


_JSON_COLUMNS = {"params", "inputs", "log_tail", "summary"}


class JobStore:
    """Thread-safe access to the jobs database (one connection, one lock).

    Args:
        path: the SQLite file; its folder is created.
    Raises:
        ConfError: the file holds a newer schema than this server knows.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # autocommit (isolation_level=None): every statement is its own transaction unless BEGIN'd.
        self._db = connect(self.path)
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._migrate()

    def _migrate(self) -> None:
        db = self._db
        with self._lock, immediate(db):
            version = schema_version(db, self.path, "jobs database", SCHEMA_VERSION)
            if version == 0:
                create_schema(db, _SCHEMA, SCHEMA_VERSION)
            elif version == 1:  # a database from before accounts: its jobs have no submitter
                db.execute("ALTER TABLE jobs ADD COLUMN submitted_by TEXT")
                db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            # Where a job ran (docs/cluster.md): added when missing rather than by a schema version,
            # so an older server still opens the file (it never reads these columns).
            have = {row[1] for row in db.execute("PRAGMA table_info(jobs)")}
            for column in ("executor", "node"):
                if column not in have:
                    db.execute(f"ALTER TABLE jobs ADD COLUMN {column} TEXT")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- records ---------------------------------------------------------------------------------
    def create(self, kind: str, params: dict[str, Any], inputs: dict[str, str], owner: str | None,
               submitted_by: str | None = None) -> JobRecord:
        """A new queued job with a fresh uuid4 hex id (``submitted_by``: the account, if any)."""
        job_id = uuid.uuid4().hex
        with self._lock:
            self._db.execute(
                "INSERT INTO jobs (id, kind, params, inputs, status, created_at, owner, submitted_by) "
                "VALUES (?,?,?,?,?,?,?,?)",
                (job_id, kind, _dumps(params), _dumps(inputs), "queued", time.time(), owner, submitted_by))
        return self.get(job_id)

    def get(self, job_id: str) -> JobRecord:
        """The record of ``job_id``; NotFoundError when there is none."""
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no job with id {job_id!r}")
        return _record(row)

    def list(self, status: Sequence[str] = (), kind: str | None = None, limit: int = 100) -> builtins.list[JobRecord]:
        """Records, newest first, optionally only those with one of ``status`` and of ``kind``."""
        bad = [s for s in status if s not in STATUSES]
        if bad:
            raise ConfError(f"status: unknown {bad} (known: {', '.join(STATUSES)})")
        where, args = [], []  # type: ignore[var-annotated]
        if status:
            where.append(f"status IN ({','.join('?' * len(status))})")
            args.extend(status)
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        sql = "SELECT * FROM jobs" + (f" WHERE {' AND '.join(where)}" if where else "")
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY created_at DESC, rowid DESC LIMIT ?", (*args, limit)).fetchall()
        return [_record(r) for r in rows]

    def update(self, job_id: str, *, only_if: Iterable[str] = (), **values: Any) -> bool:
        """Set columns of one job; with ``only_if``, only while its status is one of those.

        Returns:
            Whether a row changed (False: the job was already in another state).
        """
        unknown = set(values) - {f.name for f in fields(JobRecord)}
        if unknown:
            raise ConfError(f"unknown job columns {sorted(unknown)}")
        cols = ", ".join(f"{k} = ?" for k in values)
        args = [_dumps(v) if k in _JSON_COLUMNS else v for k, v in values.items()]
        sql = f"UPDATE jobs SET {cols} WHERE id = ?"
        states = tuple(only_if)
        if states:
            sql += f" AND status IN ({','.join('?' * len(states))})"
        with self._lock:
            return self._db.execute(sql, (*args, job_id, *states)).rowcount > 0

    def delete(self, job_id: str, only_if: Iterable[str]) -> bool:
        """Remove the record of ``job_id`` while its status is one of ``only_if``; whether it went."""
        states = tuple(only_if)
        with self._lock:
            return self._db.execute(f"DELETE FROM jobs WHERE id = ? AND status IN ({','.join('?' * len(states))})",
                                    (job_id, *states)).rowcount > 0

    def request_cancel(self, job_id: str) -> JobRecord:
        """Flag an active job for cancellation (its owner acts on it); a finished job is left as it is."""
        record = self.get(job_id)
        if record.status in ACTIVE:
            self.update(job_id, only_if=ACTIVE, cancel_requested=1)
        return self.get(job_id)

    def cancel_requests(self, owner: str) -> builtins.list[str]:
        """Ids of ``owner``'s active jobs that someone asked to cancel."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM jobs WHERE owner = ? AND cancel_requested = 1 AND status IN "
                                    "('queued','running')", (owner,)).fetchall()
        return [r[0] for r in rows]

    # -- runners ---------------------------------------------------------------------------------
    def heartbeat(self, owner: str, host: str, pid: int) -> None:
        with self._lock:
            self._db.execute("INSERT INTO runners (owner, host, pid, heartbeat_at) VALUES (?,?,?,?) "
                             "ON CONFLICT(owner) DO UPDATE SET heartbeat_at = excluded.heartbeat_at",
                             (owner, host, pid, time.time()))

    def remove_runner(self, owner: str) -> None:
        with self._lock:
            self._db.execute("DELETE FROM runners WHERE owner = ?", (owner,))

    def runners(self) -> builtins.list[dict[str, Any]]:
        with self._lock:
            return [dict(r) for r in self._db.execute("SELECT * FROM runners").fetchall()]

    def orphans(self, live_owners: set[str]) -> builtins.list[JobRecord]:
        """Active jobs whose owner is not in ``live_owners``."""
        return [r for r in self.list(ACTIVE, limit=1_000_000) if r.owner not in live_owners]


def _dumps(value: Any) -> str:
    try:
        return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY).decode()
    except orjson.JSONEncodeError as e:  # e.g. an integer beyond 64 bits: the caller's input, never a 500
        raise ConfError(f"cannot store the job: {e}") from None


def _record(row: sqlite3.Row) -> JobRecord:
    values = {k: row[k] for k in row.keys()}  # noqa: SIM118 (sqlite3.Row has no items())
    for key in _JSON_COLUMNS:
        values[key] = None if values[key] is None else orjson.loads(values[key])
    values["cancel_requested"] = bool(values["cancel_requested"])
    return JobRecord(**values)
