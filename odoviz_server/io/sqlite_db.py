"""The server's SQLite state files (the jobs and the users databases): one way to open them, to run
one write transaction, and to create or check their schema.

Each store keeps one connection behind its own lock; the connection is in autocommit mode
(``isolation_level=None``), so every statement is its own transaction unless :func:`immediate`
groups them. The schema version lives in ``PRAGMA user_version`` (0: a new, empty file).
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from odoviz_server.errors import ConfError

#: Seconds a statement waits for another process's write lock before failing ("database is locked").
BUSY_TIMEOUT_S = 10.0


def connect(path: Path) -> sqlite3.Connection:
    """An autocommit connection to ``path`` usable from any thread (its store serialises use),
    rows readable by column name, in WAL mode (readers do not wait for a writer)."""
    db = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=BUSY_TIMEOUT_S)
    db.row_factory = sqlite3.Row
    db.execute("PRAGMA journal_mode=WAL")
    return db


@contextlib.contextmanager
def immediate(db: sqlite3.Connection) -> Iterator[None]:
    """One write transaction: ``BEGIN IMMEDIATE`` (the write lock taken at once, so two processes
    setting up one file do not both create it), ``COMMIT`` after the body, ``ROLLBACK`` if it raises."""
    db.execute("BEGIN IMMEDIATE")
    try:
        yield
    except BaseException:
        db.execute("ROLLBACK")
        raise
    db.execute("COMMIT")


def schema_version(db: sqlite3.Connection, path: Path, what: str, known: int) -> int:
    """The file's ``user_version``.

    Raises:
        ConfError: it is newer than ``known``, the newest this server can read (``what`` names the
            database in the message, e.g. "jobs database").
    """
    version = int(db.execute("PRAGMA user_version").fetchone()[0])
    if version > known:
        raise ConfError(f"{path.name}: {what} schema {version} is newer than this server's ({known}); "
                        "upgrade odoviz-server")
    return version


def create_schema(db: sqlite3.Connection, schema: str, version: int) -> None:
    """Run ``schema`` (statements separated by ``;``) and set ``user_version`` to ``version``;
    call it inside :func:`immediate`."""
    for statement in filter(str.strip, schema.split(";")):
        db.execute(statement)
    db.execute(f"PRAGMA user_version={int(version)}")
