"""Password hashing with argon2id (argon2-cffi). Only the encoded hash is ever stored: it carries the
algorithm, its parameters and the salt (``$argon2id$v=19$m=65536,t=3,p=4$<salt>$<hash>``).

argon2-cffi's defaults are RFC 9106's second recommended profile (64 MiB, 3 passes, 4 lanes), about
50 ms per hash on a laptop core: cheap for one login, expensive for guessing. Each hash holds its
64 MiB while it runs, so at most :data:`HASHES_AT_ONCE` run at a time in a process: a flood of login
requests queues instead of taking gigabytes (the thread pool would otherwise run 40).
"""

from __future__ import annotations

import threading
from functools import cache

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from odoviz_server.errors import ConfError

MIN_PASSWORD_CHARS = 8
MAX_PASSWORD_CHARS = 1024  # bounds the work one login request can ask for

HASHES_AT_ONCE = 2
_SLOTS = threading.BoundedSemaphore(HASHES_AT_ONCE)
_HASHER = PasswordHasher()


@cache
def _dummy_hash() -> str:
    """Verified against when the user name is unknown, so a wrong name costs as long as a wrong
    password (made on first use: importing this module stays cheap)."""
    return _HASHER.hash("not a password of anyone")


def check_password_rules(password: str) -> None:
    """ConfError unless ``password`` has MIN..MAX characters."""
    if not MIN_PASSWORD_CHARS <= len(password) <= MAX_PASSWORD_CHARS:
        raise ConfError(f"password: needs {MIN_PASSWORD_CHARS} to {MAX_PASSWORD_CHARS} characters")


def hash_password(password: str) -> str:
    """The argon2id encoded hash of ``password`` (a fresh random salt each call)."""
    check_password_rules(password)
    with _SLOTS:
        return _HASHER.hash(password)


def verify_password(encoded: str | None, password: str) -> bool:
    """Whether ``password`` matches ``encoded``; None (unknown user) is checked against a dummy hash
    so both failures take the same time. Never raises for a wrong or malformed hash."""
    if len(password) > MAX_PASSWORD_CHARS:
        return False
    try:
        with _SLOTS:
            return _HASHER.verify(encoded or _dummy_hash(), password) and encoded is not None
    except (VerifyMismatchError, VerificationError, InvalidHashError):
        return False


def needs_rehash(encoded: str) -> bool:
    """Whether ``encoded`` was made with weaker parameters than today's (rehash at the next login)."""
    return _HASHER.check_needs_rehash(encoded)
