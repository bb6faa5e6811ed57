"""The user store: one SQLite file, ``state_dir/"users.sqlite3"`` (WAL mode), shared by the server and
``odoviz users`` on the same state folder.

Tables: ``users`` (name, argon2 hash, role), ``tokens`` (API tokens for the CLI and scripts) and
``sessions`` (browser logins). Tokens and session ids are 256-bit random strings shown once; only
their SHA-256 is stored, so a copy of the file (a backup) holds no usable credential. A plain hash
is enough for them (unlike passwords) because they are random, not guessable.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from odoviz_server.auth.errors import LoginFailed
from odoviz_server.auth.passwords import hash_password, needs_rehash, verify_password
from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.io.sqlite_db import connect, create_schema, immediate, schema_version

SCHEMA_VERSION = 1
ROLES = ("user", "admin")
SESSION_TTL_S = 7 * 24 * 3600  # a browser login lasts a week, then asks again
TOKEN_PREFIX = "odv_"  # makes a leaked token easy to recognise (secret scanners, logs)
_TOUCH_EVERY_S = 60.0  # last_used_at of a token is written at most once a minute (no write per request)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$")

_SCHEMA = """
CREATE TABLE users (name TEXT PRIMARY KEY, password_hash TEXT NOT NULL, role TEXT NOT NULL,
                    created_at REAL NOT NULL);
CREATE TABLE tokens (id TEXT PRIMARY KEY, user TEXT NOT NULL, label TEXT NOT NULL, token_hash TEXT NOT NULL UNIQUE,
                     created_at REAL NOT NULL, last_used_at REAL);
CREATE TABLE sessions (id_hash TEXT PRIMARY KEY, user TEXT NOT NULL, created_at REAL NOT NULL,
                       expires_at REAL NOT NULL);
CREATE INDEX tokens_by_user ON tokens (user);
CREATE INDEX sessions_by_user ON sessions (user);
"""


def users_path(state_dir: Path) -> Path:
    """Where the user store of a state folder lives."""
    return Path(state_dir) / "users.sqlite3"


@dataclass(frozen=True)
class User:
    """An account. ``created_at`` in UNIX seconds; ``role`` is ``"user"`` or ``"admin"``."""

    name: str
    role: str
    created_at: float

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


class UserStore:
    """Thread-safe access to the users database (one connection, one lock).

    Args:
        path: the SQLite file; its folder is created, the file made owner-only (0600: it holds hashes).
    Raises:
        ConfError: the file holds a newer schema than this server knows.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None
        db = self._conn()
        with contextlib.suppress(OSError):  # e.g. a file another account owns: leave its mode
            self.path.chmod(0o600)
        with self._lock:
            if schema_version(db, self.path, "users database", SCHEMA_VERSION) == 0:
                with immediate(db):
                    if schema_version(db, self.path, "users database", SCHEMA_VERSION) == 0:  # no other process won
                        create_schema(db, _SCHEMA, SCHEMA_VERSION)

    def _conn(self) -> sqlite3.Connection:
        """The connection, opened again after :meth:`close` (an app may be started and stopped
        several times, e.g. by test clients; its shutdown closes the store)."""
        if self._db is None:
            self._db = connect(self.path)
        return self._db

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def _one(self, sql: str, args: tuple[Any, ...] = ()) -> sqlite3.Row | None:
        with self._lock:
            row: sqlite3.Row | None = self._conn().execute(sql, args).fetchone()
            return row

    def _run(self, sql: str, args: tuple[Any, ...] = ()) -> int:
        with self._lock:
            return self._conn().execute(sql, args).rowcount

    # -- users -----------------------------------------------------------------------------------
    def add(self, name: str, password: str, role: str = "user") -> User:
        """A new account. ConfError for a bad name, role or password, or a name already taken."""
        if not _NAME.match(name):
            raise ConfError(f"user name {name!r}: use 1-64 letters, digits, '_', '.', '@' or '-'")
        if role not in ROLES:
            raise ConfError(f"role {role!r}: must be one of {', '.join(ROLES)}")
        encoded = hash_password(password)
        try:
            self._run("INSERT INTO users (name, password_hash, role, created_at) VALUES (?,?,?,?)",
                      (name, encoded, role, time.time()))
        except sqlite3.IntegrityError:
            raise ConfError(f"user {name!r} already exists") from None
        return self.get(name)

    def get(self, name: str) -> User:
        row = self._one("SELECT name, role, created_at FROM users WHERE name = ?", (name,))
        if row is None:
            raise NotFoundError(f"no user {name!r}")
        return User(row["name"], row["role"], row["created_at"])

    def list(self) -> builtins.list[User]:
        with self._lock:
            rows = self._conn().execute("SELECT name, role, created_at FROM users ORDER BY name").fetchall()
        return [User(r["name"], r["role"], r["created_at"]) for r in rows]

    def has_users(self) -> bool:
        return self._one("SELECT 1 FROM users LIMIT 1") is not None

    def set_password(self, name: str, password: str) -> None:
        """Replace ``name``'s password and end its sessions (tokens stay)."""
        self.get(name)
        encoded = hash_password(password)
        with self._lock:
            self._conn().execute("UPDATE users SET password_hash = ? WHERE name = ?", (encoded, name))
            self._conn().execute("DELETE FROM sessions WHERE user = ?", (name,))

    def remove(self, name: str) -> None:
        """Delete an account with its tokens and sessions (NotFoundError when there is none)."""
        with self._lock:
            db = self._conn()
            db.execute("BEGIN IMMEDIATE")
            try:
                gone = db.execute("DELETE FROM users WHERE name = ?", (name,)).rowcount
                db.execute("DELETE FROM tokens WHERE user = ?", (name,))
                db.execute("DELETE FROM sessions WHERE user = ?", (name,))
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        if not gone:
            raise NotFoundError(f"no user {name!r}")

    def authenticate(self, name: str, password: str) -> User:
        """The user whose name and password these are; LoginFailed otherwise (same message and, through
        the dummy hash, about the same time for an unknown name and a wrong password)."""
        row = self._one("SELECT password_hash FROM users WHERE name = ?", (name,))
        encoded = None if row is None else str(row["password_hash"])
        if not verify_password(encoded, password) or encoded is None:
            raise LoginFailed("wrong user name or password")
        if needs_rehash(encoded):  # parameters got stronger since this hash was made
            self._run("UPDATE users SET password_hash = ? WHERE name = ?", (hash_password(password), name))
        return self.get(name)

    # -- API tokens --------------------------------------------------------------------------------
    def create_token(self, name: str, label: str = "") -> tuple[str, str]:
        """A new API token for ``name``: ``(token id, token)``. The token is shown only now."""
        self.get(name)
        token_id, token = secrets.token_hex(4), TOKEN_PREFIX + secrets.token_urlsafe(32)
        self._run("INSERT INTO tokens (id, user, label, token_hash, created_at) VALUES (?,?,?,?,?)",
                  (token_id, name, label[:200], _digest(token), time.time()))
        return token_id, token

    def tokens(self, name: str) -> builtins.list[dict[str, Any]]:
        """``name``'s tokens (id, label, created_at, last_used_at), never the tokens themselves."""
        self.get(name)
        with self._lock:
            rows = self._conn().execute("SELECT id, label, created_at, last_used_at FROM tokens WHERE user = ? "
                                    "ORDER BY created_at", (name,)).fetchall()
        return [dict(r) for r in rows]

    def revoke_token(self, name: str, token_id: str) -> None:
        if not self._run("DELETE FROM tokens WHERE user = ? AND id = ?", (name, token_id)):
            raise NotFoundError(f"user {name!r} has no token {token_id!r}")

    def user_for_token(self, token: str) -> User | None:
        """The owner of API token ``token``, or None for an unknown or revoked one."""
        row = self._one("SELECT t.id, t.last_used_at, u.name, u.role, u.created_at FROM tokens t "
                        "JOIN users u ON u.name = t.user WHERE t.token_hash = ?", (_digest(token),))
        if row is None:
            return None
        now = time.time()
        if row["last_used_at"] is None or now - row["last_used_at"] > _TOUCH_EVERY_S:
            self._run("UPDATE tokens SET last_used_at = ? WHERE id = ?", (now, row["id"]))
        return User(row["name"], row["role"], row["created_at"])

    # -- browser sessions ----------------------------------------------------------------------------
    def create_session(self, name: str, ttl_s: float = SESSION_TTL_S) -> str:
        """A new login session for ``name``; returns its id (the cookie value). Expired ones are purged."""
        self.get(name)
        sid, now = secrets.token_urlsafe(32), time.time()
        with self._lock:
            self._conn().execute("DELETE FROM sessions WHERE expires_at < ?", (now,))
            self._conn().execute("INSERT INTO sessions (id_hash, user, created_at, expires_at) VALUES (?,?,?,?)",
                             (_digest(sid), name, now, now + ttl_s))
        return sid

    def user_for_session(self, sid: str) -> User | None:
        """The user of session ``sid``, or None for an unknown, ended or expired one."""
        row = self._one("SELECT u.name, u.role, u.created_at FROM sessions s JOIN users u ON u.name = s.user "
                        "WHERE s.id_hash = ? AND s.expires_at > ?", (_digest(sid), time.time()))
        return None if row is None else User(row["name"], row["role"], row["created_at"])

    def end_session(self, sid: str) -> None:
        self._run("DELETE FROM sessions WHERE id_hash = ?", (_digest(sid),))
