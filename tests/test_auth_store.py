"""The accounts core: argon2 hashes (never the password) in the user store, tokens and sessions
stored as digests, removal and password changes ending access, the auth mode rules, job ownership."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from odoviz_server.auth import (
    AuthenticationRequired,
    AuthGate,
    LoginFailed,
    User,
    UserStore,
    is_loopback,
    may_modify,
    resolve_mode,
    users_path,
)
from odoviz_server.auth.passwords import hash_password, verify_password
from odoviz_server.errors import ConfError, NotFoundError

PASSWORD = "correct horse battery"


@pytest.fixture()
def store(tmp_path: Path) -> UserStore:
    s = UserStore(users_path(tmp_path))
    s.add("ann", PASSWORD, "admin")
    s.add("bob", "bobs password", "user")
    return s


def test_the_store_keeps_an_argon2id_hash_never_the_password(store: UserStore, tmp_path: Path) -> None:
    store.close()
    row = sqlite3.connect(users_path(tmp_path)).execute("SELECT password_hash FROM users WHERE name='ann'").fetchone()
    assert row[0].startswith("$argon2id$v=19$m=65536,t=3,p=4$") and PASSWORD not in row[0]
    for file in tmp_path.iterdir():  # nor anywhere in the database files (WAL included)
        assert PASSWORD.encode() not in file.read_bytes()
    assert users_path(tmp_path).stat().st_mode & 0o077 == 0  # owner-only


def test_two_hashes_of_one_password_differ_and_both_verify() -> None:
    a, b = hash_password(PASSWORD), hash_password(PASSWORD)
    assert a != b and verify_password(a, PASSWORD) and verify_password(b, PASSWORD)
    assert not verify_password(a, PASSWORD + "x") and not verify_password("not a hash", PASSWORD)
    assert not verify_password(None, PASSWORD)  # unknown user: checked against a dummy hash, still False


def test_authenticate_accepts_the_password_and_refuses_the_rest(store: UserStore) -> None:
    assert store.authenticate("ann", PASSWORD) == store.get("ann")
    for name, password in (("ann", "wrong password"), ("nobody", PASSWORD), ("bob", PASSWORD)):
        with pytest.raises(LoginFailed, match="wrong user name or password"):
            store.authenticate(name, password)


@pytest.mark.parametrize(("name", "password", "role", "match"), [
    ("bad name", PASSWORD, "user", "user name"), ("../x", PASSWORD, "user", "user name"),
    ("carl", "short", "user", "8 to 1024"), ("carl", PASSWORD, "root", "role"), ("ann", PASSWORD, "user", "exists")])
def test_bad_accounts_are_refused_with_a_reason(store: UserStore, name: str, password: str, role: str,
                                                match: str) -> None:
    with pytest.raises(ConfError, match=match):
        store.add(name, password, role)


def test_users_list_and_roles(store: UserStore) -> None:
    assert [(u.name, u.role, u.is_admin) for u in store.list()] == [("ann", "admin", True), ("bob", "user", False)]
    assert store.has_users()


def test_tokens_are_stored_as_digests_and_can_be_revoked(store: UserStore, tmp_path: Path) -> None:
    token_id, token = store.create_token("bob", "laptop")
    assert token.startswith("odv_") and len(token) > 40
    assert store.user_for_token(token) == store.get("bob")
    assert store.user_for_token(token + "x") is None
    listed = store.tokens("bob")
    assert [(t["id"], t["label"]) for t in listed] == [(token_id, "laptop")] and listed[0]["last_used_at"]
    raw = sqlite3.connect(users_path(tmp_path)).execute("SELECT token_hash FROM tokens").fetchone()[0]
    assert token not in raw and len(raw) == 64
    store.revoke_token("bob", token_id)
    assert store.user_for_token(token) is None
    with pytest.raises(NotFoundError):
        store.revoke_token("bob", token_id)


def test_sessions_end_on_logout_expiry_password_change_and_removal(store: UserStore) -> None:
    sid = store.create_session("bob")
    assert store.user_for_session(sid) == store.get("bob")
    store.end_session(sid)
    assert store.user_for_session(sid) is None
    assert store.user_for_session(store.create_session("bob", ttl_s=-1)) is None  # expired
    sid = store.create_session("bob")
    store.set_password("bob", "a new password")
    assert store.user_for_session(sid) is None
    sid, (_, token) = store.create_session("bob"), store.create_token("bob")
    store.remove("bob")
    assert store.user_for_session(sid) is None and store.user_for_token(token) is None
    with pytest.raises(NotFoundError):
        store.remove("bob")


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = users_path(tmp_path)
    UserStore(path).close()
    sqlite3.connect(path).execute("PRAGMA user_version=99")
    with pytest.raises(ConfError, match="newer"):
        UserStore(path)


@pytest.mark.parametrize(("host", "loop"), [("127.0.0.1", True), ("127.1.2.3", True), ("::1", True),
                                            ("localhost", True), ("0.0.0.0", False), ("::", False),
                                            ("192.168.1.5", False), ("lab.example.org", False)])
def test_loopback_hosts(host: str, loop: bool) -> None:
    assert is_loopback(host) is loop


def test_auth_modes() -> None:
    assert resolve_mode("auto", "127.0.0.1", has_users=False) == "none"  # a fresh machine: works at once
    assert resolve_mode("auto", "127.0.0.1", has_users=True) == "password"
    assert resolve_mode("auto", "0.0.0.0", has_users=True) == "password"
    assert resolve_mode("password", "127.0.0.1", has_users=False) == "password"
    assert resolve_mode("none", "0.0.0.0", has_users=True, force_no_auth=True) == "none"
    with pytest.raises(ConfError, match="--force-no-auth"):
        resolve_mode("none", "0.0.0.0", has_users=True)
    with pytest.raises(ConfError, match="odoviz users add"):
        resolve_mode("auto", "0.0.0.0", has_users=False)


def test_who_may_change_a_job() -> None:
    ann, bob = User("ann", "admin", 0.0), User("bob", "user", 0.0)
    assert may_modify(None, "bob") and may_modify(None, None)  # no accounts: everyone
    assert may_modify(bob, "bob") and not may_modify(bob, "ann") and not may_modify(bob, None)
    assert may_modify(ann, "bob") and may_modify(ann, None)


def test_the_gate_prefers_the_token_and_refuses_a_bad_one(store: UserStore) -> None:
    gate = AuthGate("password", store, frozenset({"10.0.0.1"}))
    _, token = store.create_token("bob")
    sid = store.create_session("ann")
    assert gate.identify(None, None) is None and gate.identify(None, "nonsense") is None
    assert gate.identify(None, sid).user.name == "ann"  # type: ignore[union-attr]
    identity = gate.identify(f"Bearer {token}", sid)
    assert identity is not None and (identity.user.name, identity.via) == ("bob", "token")
    for header in ("Bearer nope", "Basic YW5uOng=", "Bearer "):
        with pytest.raises(AuthenticationRequired):
            gate.identify(header, sid)
    assert AuthGate("none").identify(f"Bearer {token}", sid) is None
    assert gate.is_tls("https", None, None) and not gate.is_tls("http", "10.0.0.2", "https")
    assert gate.is_tls("http", "10.0.0.1", "https, http") and not gate.is_tls("http", "10.0.0.1", "http")


def test_at_most_two_hashes_run_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each argon2 hash holds 64 MiB: a burst of logins must queue, not run all at once."""
    import threading
    import time

    from odoviz_server.auth import passwords

    active, peak, lock = [0], [0], threading.Lock()

    class Slow:
        def verify(self, encoded: str, password: str) -> bool:
            with lock:
                active[0] += 1
                peak[0] = max(peak[0], active[0])
            time.sleep(0.05)  # long enough for the other threads to pile up behind the gate
            with lock:
                active[0] -= 1
            return True

    monkeypatch.setattr(passwords, "_HASHER", Slow())
    threads = [threading.Thread(target=passwords.verify_password, args=("$argon2id$x", "password1"))
               for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert 1 <= peak[0] <= passwords.HASHES_AT_ONCE == 2
