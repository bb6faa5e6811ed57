"""Failed logins are limited per user name and per client address: over the budget the answer is 429
with Retry-After (the password is not even checked, a right one included), the wait grows with the
tiers, and a success clears the name's failures."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_auth_api import ANN, BOB, make_users, password_app

from odoviz_server.auth import LoginLimiter, LoginThrottled
from odoviz_server.auth.login_limit import PER_ADDRESS, PER_NAME


class Clock:
    """``time.time`` under the test's control (the ``limits`` storage and the limiter both read it)."""

    def __init__(self) -> None:
        self.now = 1_000_000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture()
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    fake = Clock()
    monkeypatch.setattr(time, "time", fake)
    return fake


def test_the_wait_grows_with_the_tiers(clock: Clock) -> None:
    limiter = LoginLimiter("2/minute;3/hour", "100/minute")
    limiter.attempt("bob", "10.0.0.1")
    limiter.attempt("bob", "10.0.0.1")
    with pytest.raises(LoginThrottled) as first:
        limiter.attempt("bob", "10.0.0.1")
    assert 55 <= first.value.retry_after <= 60  # the minute tier
    with pytest.raises(LoginThrottled):  # a refused attempt is not counted, other cases share the name
        limiter.attempt("BOB", "10.0.0.2")
    clock.now += 61
    limiter.attempt("bob", "10.0.0.1")  # the minute has passed: the third of the hour
    with pytest.raises(LoginThrottled) as second:
        limiter.attempt("bob", "10.0.0.1")
    assert 3400 < second.value.retry_after <= 3600  # now the hour tier holds it
    limiter.attempt("ann", "10.0.0.1")  # another name from the same address is not held


def test_a_success_clears_the_names_failures_not_the_addresses(clock: Clock) -> None:
    limiter = LoginLimiter("2/minute", "3/minute")
    limiter.attempt("bob", "10.0.0.1")
    limiter.succeeded("bob")
    limiter.attempt("bob", "10.0.0.1")
    limiter.attempt("bob", "10.0.0.1")  # two since the success: fine
    with pytest.raises(LoginThrottled):  # but the address has made three attempts
        limiter.attempt("ann", "10.0.0.1")
    limiter.attempt("ann", "10.0.0.9")


def test_the_default_budgets_parse() -> None:
    limiter = LoginLimiter()
    assert [str(i) for i in limiter.per_name] == [str(i) for i in LoginLimiter(PER_NAME).per_name]
    assert len(limiter.per_name) == 3 and len(LoginLimiter(per_address=PER_ADDRESS).per_address) == 3


def test_login_answers_429_with_retry_after_after_the_budget(tmp_path: Path) -> None:
    root, state = tmp_path / "data", tmp_path / "state"
    root.mkdir()
    make_users(state)
    app = password_app(root, state)
    with TestClient(app) as client:
        app.state.auth.login_limiter = LoginLimiter("2/minute", "4/minute")  # fewer argon2 checks to reach it
        for _ in range(2):
            wrong = client.post("/api/auth/login", json={"username": BOB[0], "password": "guess"})
            assert wrong.status_code == 401
        held = client.post("/api/auth/login", json={"username": BOB[0], "password": BOB[1]})  # even the right one
        assert held.status_code == 429 and held.json()["error"] == "LoginThrottled"
        assert 1 <= int(held.headers["retry-after"]) <= 60
        assert held.json()["retry_after"] == int(held.headers["retry-after"])
        assert "odoviz_session" not in held.cookies
        form = client.post("/api/auth/login", data={"username": BOB[0], "password": BOB[1], "next": "/"},
                           follow_redirects=False)
        assert form.status_code == 429 and "retry-after" in form.headers and "retry in" in form.text
        # ann is another name, but the address has made 2 attempts (the refused ones are not counted)
        assert client.post("/api/auth/login", json={"username": ANN[0], "password": ANN[1]}).status_code == 200
        assert client.post("/api/auth/login", json={"username": ANN[0], "password": "guess"}).status_code == 401
        by_address = client.post("/api/auth/login", json={"username": ANN[0], "password": ANN[1]})
        assert by_address.status_code == 429  # the address's fifth attempt within the minute
