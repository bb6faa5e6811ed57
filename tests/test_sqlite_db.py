"""The shared SQLite helpers of the jobs and users stores (odoviz_server/io/sqlite_db.py)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from odoviz_server.errors import ConfError
from odoviz_server.io.sqlite_db import connect, create_schema, immediate, schema_version
from odoviz_server.jobs.kinds import numbered_file_inputs

SCHEMA = "CREATE TABLE things (name TEXT PRIMARY KEY); CREATE INDEX things_name ON things (name);"


def test_connect_is_autocommit_wal_with_named_rows(tmp_path: Path) -> None:
    db = connect(tmp_path / "state.sqlite3")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    create_schema(db, SCHEMA, 3)
    db.execute("INSERT INTO things VALUES ('a')")
    # autocommit: another connection sees the row without a commit
    other = sqlite3.connect(tmp_path / "state.sqlite3")
    assert other.execute("SELECT name FROM things").fetchall() == [("a",)]
    assert db.execute("SELECT name FROM things").fetchone()["name"] == "a"
    assert schema_version(db, tmp_path / "state.sqlite3", "things database", 3) == 3


def test_immediate_commits_or_rolls_back(tmp_path: Path) -> None:
    db = connect(tmp_path / "state.sqlite3")
    create_schema(db, SCHEMA, 1)
    with immediate(db):
        db.execute("INSERT INTO things VALUES ('kept')")
    with pytest.raises(RuntimeError), immediate(db):
        db.execute("INSERT INTO things VALUES ('dropped')")
        raise RuntimeError("fails half-way")
    assert [r["name"] for r in db.execute("SELECT name FROM things")] == ["kept"]
    assert not db.in_transaction


def test_a_newer_schema_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite3"
    db = connect(path)
    create_schema(db, SCHEMA, 7)
    with pytest.raises(ConfError, match=r"state.sqlite3: things database schema 7 is newer than this server's \(6\)"):
        schema_version(db, path, "things database", 6)


def test_numbered_file_inputs() -> None:
    specs = numbered_file_inputs("trajectory", "the first", "one more", 3)
    assert [(s.name, s.required, s.type, s.description) for s in specs] == [
        ("trajectory", True, "file", "the first"), ("trajectory_2", False, "file", "one more"),
        ("trajectory_3", False, "file", "one more")]
    assert len(numbered_file_inputs("other", "a", "b", 1)) == 1
