"""Accounts over HTTP: login/logout/me, the session cookie's flags (HttpOnly, SameSite, Secure behind
TLS), bearer tokens, 401 for the API and a redirect to the login page for browsers, the auth modes
chosen by create_app, and Settings built in code keeping auth off."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import Request
from fastapi.testclient import TestClient

from odoviz_server.api.auth_routes import SESSION_COOKIE, current_user
from odoviz_server.app import create_app
from odoviz_server.auth import UserStore, users_path
from odoviz_server.errors import ConfError
from odoviz_server.settings import Settings

ANN, BOB = ("ann", "ann's password"), ("bob", "bob's password")


def make_users(state: Path) -> None:
    """ann (admin) and bob (user) in the store of ``state``."""
    store = UserStore(users_path(state))
    store.add(*ANN, role="admin")
    store.add(*BOB, role="user")
    store.close()


def password_app(root: Path, state: Path, **settings: Any) -> Any:
    """An app with auth password over ``root`` (users from :func:`make_users` must exist in ``state``)."""
    return create_app(Settings(data_root=root, state_dir=state, auth="password", **settings))


def log_in(client: TestClient, user: tuple[str, str]) -> dict[str, Any]:
    answer = client.post("/api/auth/login", json={"username": user[0], "password": user[1]})
    assert answer.status_code == 200, answer.text
    return answer.json()  # type: ignore[no-any-return]


def set_cookie_attrs(answer: Any) -> dict[str, str]:
    """The attributes of the session cookie in ``answer``'s Set-Cookie (lower-case names)."""
    header = next(h for h in answer.headers.get_list("set-cookie") if h.startswith(SESSION_COOKIE + "="))
    attrs: dict[str, str] = {}
    for part in header.split(";")[1:]:
        key, _, value = part.strip().partition("=")
        attrs[key.lower()] = value
    return attrs


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    (root / "notes.txt").write_text("hello\n")
    return root


@pytest.fixture(scope="module")
def state(tmp_path_factory: pytest.TempPathFactory) -> Path:
    state = tmp_path_factory.mktemp("state")
    make_users(state)
    return state


@pytest.fixture()
def client(root: Path, state: Path) -> Iterator[TestClient]:
    with TestClient(password_app(root, state)) as c:
        yield c


def test_login_me_logout(client: TestClient) -> None:
    assert client.get("/api/auth/me").status_code == 401
    body = log_in(client, BOB)
    assert body["user"]["name"] == "bob" and body["user"]["role"] == "user" and body["expires_at"]
    assert "password" not in str(body) and "hash" not in str(body)
    assert client.get("/api/auth/me").json() == {"auth": "password", "user": body["user"], "via": "session"}
    assert client.get("/api/files").status_code == 200
    old = client.cookies.get(SESSION_COOKIE)
    out = client.post("/api/auth/logout")
    assert out.status_code == 200 and set_cookie_attrs(out)["max-age"] == "0"
    assert client.get("/api/auth/me").status_code == 401
    client.cookies.set(SESSION_COOKIE, old or "")  # the old cookie is dead on the server too
    assert client.get("/api/files").status_code == 401


def test_wrong_password_or_user_is_401_with_the_error_shape(client: TestClient) -> None:
    for name, password in (("bob", "nope nope"), ("nobody", "whatever1")):
        answer = client.post("/api/auth/login", json={"username": name, "password": password})
        assert answer.status_code == 401
        assert answer.json() == {"error": "LoginFailed", "message": "wrong user name or password"}
        assert SESSION_COOKIE not in answer.cookies
    for body in ({"username": "bob"}, {"username": 3, "password": "x"}, [1]):
        assert client.post("/api/auth/login", json=body).json()["error"] == "ConfError"
    assert client.post("/api/auth/login", content=b"{not json",
                       headers={"content-type": "application/json"}).status_code == 422


def test_the_session_cookie_is_httponly_samesite_and_not_secure_over_plain_http(client: TestClient) -> None:
    answer = client.post("/api/auth/login", json={"username": BOB[0], "password": BOB[1]})
    attrs = set_cookie_attrs(answer)
    assert "httponly" in attrs and attrs["samesite"].lower() == "lax" and attrs["path"] == "/"
    assert "secure" not in attrs and int(attrs["max-age"]) == 7 * 24 * 3600


def test_the_cookie_is_secure_over_tls(root: Path, state: Path) -> None:
    with TestClient(password_app(root, state), base_url="https://testserver") as c:
        assert "secure" in set_cookie_attrs(c.post("/api/auth/login", json={"username": BOB[0], "password": BOB[1]}))


def test_x_forwarded_proto_counts_only_from_a_trusted_proxy(root: Path, state: Path) -> None:
    login = {"username": BOB[0], "password": BOB[1]}
    tls = {"X-Forwarded-Proto": "https"}
    with TestClient(password_app(root, state)) as c:  # the test client's address is not trusted
        assert "secure" not in set_cookie_attrs(c.post("/api/auth/login", json=login, headers=tls))
    with TestClient(password_app(root, state, trusted_proxies=["testclient"])) as c:
        assert "secure" in set_cookie_attrs(c.post("/api/auth/login", json=login, headers=tls))
        assert "secure" not in set_cookie_attrs(c.post("/api/auth/login", json=login))


def test_anonymous_api_requests_get_401_and_browsers_the_login_page(client: TestClient) -> None:
    for method, path in (("GET", "/api/files"), ("GET", "/api/parsers"), ("POST", "/api/jobs"),
                         ("GET", "/files/notes.txt"), ("GET", "/openapi.json"), ("DELETE", "/api/jobs/x")):
        answer = client.request(method, path)
        assert answer.status_code == 401, path
        assert answer.json()["error"] == "AuthenticationRequired" and "log in" in answer.json()["message"]
        assert answer.headers["www-authenticate"].startswith("Bearer")
    page = {"accept": "text/html,application/xhtml+xml"}
    for path in ("/", "/viewer/", "/docs", "/api/files?path=a"):
        answer = client.get(path, headers=page, follow_redirects=False)
        assert answer.status_code == 303 and answer.headers["location"].startswith("/login?next=%2F"), path
    assert client.get("/?x=1", headers=page, follow_redirects=False).headers["location"] == "/login?next=%2F%3Fx%3D1"


def test_the_login_page_and_its_stylesheet_are_public(client: TestClient) -> None:
    page = client.get("/login?next=/viewer/")
    assert page.status_code == 200 and 'action="/api/auth/login"' in page.text
    assert 'name="next" value="/viewer/"' in page.text and 'type="password"' in page.text
    assert client.get("/static/style.css").status_code == 200
    assert client.get("/static/app.js").status_code == 401  # only what the login page needs is public


def test_the_login_form_sets_the_cookie_and_redirects_to_next(client: TestClient) -> None:
    form = {"username": BOB[0], "password": BOB[1], "next": "/viewer/"}
    answer = client.post("/api/auth/login", data=form, follow_redirects=False)
    assert answer.status_code == 303 and answer.headers["location"] == "/viewer/"
    assert "httponly" in set_cookie_attrs(answer)
    assert client.get("/login", follow_redirects=False).headers["location"] == "/"  # logged in already
    out = client.post("/api/auth/logout", data={"logout": "1"}, follow_redirects=False)
    assert out.status_code == 303 and out.headers["location"] == "/login"


@pytest.mark.parametrize("target", ["https://evil.example/", "//evil.example/x", "/\\evil.example", "javascript:x"])
def test_the_form_never_redirects_off_site(client: TestClient, target: str) -> None:
    form = {"username": BOB[0], "password": BOB[1], "next": target}
    assert client.post("/api/auth/login", data=form, follow_redirects=False).headers["location"] == "/"


def test_a_wrong_password_in_the_form_shows_the_page_again(client: TestClient) -> None:
    answer = client.post("/api/auth/login", data={"username": "bob", "password": "<b>nope</b>", "next": "/x"})
    assert answer.status_code == 401 and "wrong user name or password" in answer.text
    assert "<b>nope" not in answer.text and 'value="/x"' in answer.text


def test_bearer_tokens(client: TestClient, state: Path) -> None:
    store = UserStore(users_path(state))
    token_id, token = store.create_token("bob", "test")
    try:
        headers = {"Authorization": f"Bearer {token}"}
        assert client.get("/api/files", headers=headers).status_code == 200
        assert client.get("/api/auth/me", headers=headers).json()["via"] == "token"
        bad = client.get("/api/files", headers={"Authorization": "Bearer odv_wrong"})
        assert bad.status_code == 401 and bad.json()["message"] == "invalid or revoked API token"
        store.revoke_token("bob", token_id)
        assert client.get("/api/files", headers=headers).status_code == 401  # at once, no restart
    finally:
        store.close()


def test_settings_in_code_keep_auth_off(root: Path, state: Path) -> None:
    """The existing suite builds Settings(data_root=..., state_dir=...): no login, whatever users exist."""
    with TestClient(create_app(Settings(data_root=root, state_dir=state))) as c:
        assert c.get("/api/files").status_code == 200
        assert c.get("/api/auth/me").json() == {"auth": "none", "user": None, "via": None}
        answer = c.post("/api/auth/login", json={"username": BOB[0], "password": BOB[1]})
        assert answer.status_code == 409 and answer.json()["error"] == "AuthModeError"
        assert c.get("/login", follow_redirects=False).headers["location"] == "/"


def test_auto_mode_follows_the_users_and_the_host(root: Path, state: Path, tmp_path: Path) -> None:
    assert create_app(Settings(data_root=root, state_dir=state, auth="auto")).state.auth.mode == "password"
    fresh = tmp_path / "fresh"
    app = create_app(Settings(data_root=root, state_dir=fresh, auth="auto"))
    assert app.state.auth.mode == "none" and not users_path(fresh).exists()  # first minute: no setup
    with pytest.raises(ConfError, match="odoviz users add"):
        create_app(Settings(data_root=root, state_dir=fresh, auth="auto", host="0.0.0.0"))
    with pytest.raises(ConfError, match="--force-no-auth"):
        create_app(Settings(data_root=root, state_dir=fresh, auth="none", host="0.0.0.0"))
    forced = create_app(Settings(data_root=root, state_dir=fresh, auth="none", host="0.0.0.0", force_no_auth=True))
    assert forced.state.auth.mode == "none"


def test_request_state_user_is_what_other_middleware_reads(root: Path, state: Path) -> None:
    """The security middleware reads request.state.user (a User with .name) and current_user()."""
    app = password_app(root, state)

    @app.get("/api/test-whoami")
    def whoami(request: Request) -> dict[str, Any]:
        user = current_user(request)
        return {"state": request.state.user.name, "func": None if user is None else user.name,
                "via": request.state.auth_via}

    with TestClient(app) as c:
        log_in(c, ANN)
        assert c.get("/api/test-whoami").json() == {"state": "ann", "func": "ann", "via": "session"}


def test_the_schema_documents_401_in_password_mode(client: TestClient, root: Path, state: Path) -> None:
    store = UserStore(users_path(state))
    headers = {"Authorization": f"Bearer {store.create_token('bob')[1]}"}
    store.close()
    paths = client.get("/openapi.json", headers=headers).json()["paths"]
    assert "401" in paths["/api/files/{path}"]["get"]["responses"]
    assert "401" in paths["/api/jobs/{job_id}/cancel"]["post"]["responses"]
    assert "403" in paths["/api/jobs/{job_id}/cancel"]["post"]["responses"]
    assert "401" in paths["/api/auth/login"]["post"]["responses"]  # its own: wrong password
    with TestClient(create_app(Settings(data_root=root, state_dir=state))) as c:  # auth none: never 401
        assert "401" not in c.get("/openapi.json").json()["paths"]["/api/files/{path}"]["get"]["responses"]


def test_answers_to_a_logged_in_user_are_private_and_revalidated(client: TestClient) -> None:
    """A shared cache (the reverse proxy) must not keep them, and a browser must ask again before
    reusing one: after logout a cached page would otherwise still show."""
    anonymous = client.get("/login")
    assert anonymous.headers["cache-control"] == "no-store"  # the route's own value stays
    log_in(client, BOB)
    page = client.get("/")
    assert page.status_code == 200 and page.headers["cache-control"] == "private, no-cache"
    assert "private" in client.get("/api/auth/me").headers["cache-control"]
    client.post("/api/auth/logout")
    assert client.get("/", headers={"accept": "text/html"}, follow_redirects=False).status_code == 303
