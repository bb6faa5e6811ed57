"""Accounts at the HTTP edge: the login page, ``/api/auth/{login,logout,me}``, and the middleware
that puts the current user on every request and turns away anonymous ones (docs/auth.md).

* :func:`current_user` (``request.state.user``): the :class:`~odoviz_server.auth.User` of a request
  or websocket, None when auth is ``none`` (or nobody is logged in yet, which the middleware refuses
  in ``password`` mode). ``request.state.auth_via`` says how: ``"token"``, ``"session"`` or None.
* :class:`AuthMiddleware` (ASGI, http and websocket): with ``password`` mode, anonymous requests get
  401 ``{"error": "AuthenticationRequired", ...}``, browser page requests (GET/HEAD accepting
  text/html) a 303 to ``/login?next=...``, websockets (the viewer's ``/viewer``) a close before
  accept (1008, which servers answer as HTTP 403). Only :data:`PUBLIC_PATHS` pass without a user.
  Answers to a logged-in user are marked ``Cache-Control: private`` (and ``no-cache`` where the
  route set nothing), so no shared cache keeps them and a browser re-asks after logout.
* ``POST /api/auth/login`` counts attempts per user name and client address first
  (:class:`~odoviz_server.auth.LoginLimiter`): over the budget, 429 with ``Retry-After``, no hashing.
"""

from __future__ import annotations

import html
import importlib
import logging
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.datastructures import MutableHeaders
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket

from odoviz_server.auth import (
    SESSION_TTL_S,
    AuthenticationRequired,
    AuthGate,
    AuthModeError,
    LoginFailed,
    LoginThrottled,
    User,
    UserStore,
    resolve_mode,
    users_path,
)
from odoviz_server.errors import ConfError
from odoviz_server.settings import Settings

log = logging.getLogger("odoviz_server.auth")

SESSION_COOKIE = "odoviz_session"
#: What an anonymous client may fetch in password mode: the login page, its stylesheet and the auth routes.
PUBLIC_PATHS = frozenset({"/login", "/api/auth/login", "/api/auth/logout", "/static/style.css", "/favicon.ico"})
_MAX_LOGIN_BODY = 16 << 10  # a name and a password; nothing bigger is read

router = APIRouter(tags=["auth"])


# -- who is asking ---------------------------------------------------------------------------------

def current_user(conn: HTTPConnection) -> User | None:
    """The user of ``conn`` (a Request or WebSocket), cached in ``conn.state.user``.

    None when the app runs with auth ``none`` or the request carries no valid credential; a bad
    bearer token leaves its message in ``conn.state.auth_error``. Safe to call from any middleware,
    before or after :class:`AuthMiddleware` (the first call resolves, later calls read the cache).
    """
    state = conn.scope.setdefault("state", {})
    if "user" in state:
        user: User | None = state["user"]
        return user
    gate: AuthGate | None = getattr(conn.app.state, "auth", None)
    identity, state["auth_error"] = None, None
    if gate is not None and gate.mode == "password":
        try:
            identity = gate.identify(conn.headers.get("authorization"), conn.cookies.get(SESSION_COOKIE))
        except AuthenticationRequired as e:
            state["auth_error"] = e.message
    state["user"] = None if identity is None else identity.user
    state["auth_via"] = None if identity is None else identity.via
    return state["user"]


def auth_gate(conn: HTTPConnection) -> AuthGate:
    """The app's gate (a ``none`` gate for an app built without :func:`install_auth`)."""
    gate: AuthGate | None = getattr(conn.app.state, "auth", None)
    return gate if gate is not None else AuthGate("none")


def request_is_tls(conn: HTTPConnection) -> bool:
    """Whether ``conn`` came over TLS (directly, or per a trusted proxy's X-Forwarded-Proto)."""
    client = conn.client.host if conn.client else None
    return auth_gate(conn).is_tls(conn.url.scheme, client, conn.headers.get("x-forwarded-proto"))


class AuthMiddleware:
    """Sets ``state.user`` on every http/websocket scope and refuses anonymous ones in password mode."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        conn = HTTPConnection(scope)
        user = current_user(conn)
        if user is not None and scope["type"] == "http":
            await self.app(scope, receive, _private(send))
            return
        if user is not None or auth_gate(conn).mode == "none" or scope["path"] in PUBLIC_PATHS:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await WebSocket(scope, receive, send).close(code=1008, reason="log in first")
            return
        answer = refusal(conn, scope.get("method", "GET"))
        await answer(scope, receive, send)


def _private(send: Send) -> Send:
    """``send`` marking answers to a logged-in user ``private`` (no shared cache, e.g. the reverse
    proxy, keeps them) and, where the route said nothing, ``no-cache`` (the browser asks again
    before reusing one, so after logging out a cached page is not shown: the server refuses it)."""

    async def send_private(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = MutableHeaders(scope=message)
            given = headers.get("cache-control")
            if given is None:
                headers["Cache-Control"] = "private, no-cache"
            elif "private" not in given and "no-store" not in given:
                rest = [d for d in (p.strip() for p in given.split(",")) if d and d.lower() != "public"]
                headers["Cache-Control"] = ", ".join(["private", *rest])
        await send(message)

    return send_private


def refusal(conn: HTTPConnection, method: str) -> Response:
    """A 303 to the login page for a browser asking for a page, else 401 with the error body."""
    if method in ("GET", "HEAD") and "text/html" in conn.headers.get("accept", ""):
        target = conn.url.path + (f"?{conn.url.query}" if conn.url.query else "")
        return RedirectResponse("/login?" + urllib.parse.urlencode({"next": target}), status_code=303)
    message = conn.state.auth_error or ("log in first: POST /api/auth/login for a session cookie, or send "
                                        "'Authorization: Bearer <token>' (make one with `odoviz users token`)")
    return JSONResponse({"error": "AuthenticationRequired", "message": message}, status_code=401,
                        headers={"WWW-Authenticate": 'Bearer realm="odoviz"'})


def install_auth(app: FastAPI, settings: Settings) -> AuthGate:
    """Resolve the auth mode (``Settings.auth``; docs/auth.md), keep the gate on ``app.state.auth``,
    add the auth routes and :class:`AuthMiddleware`.

    Raises:
        ConfError: auth ``none`` (asked for, or chosen by ``auto``) on a non-loopback host unless
            ``force_no_auth``.
    """
    path = users_path(settings.state_dir)
    store = None
    if settings.auth == "password" or (settings.auth == "auto" and path.is_file()):
        store = UserStore(path)
    mode = resolve_mode(settings.auth, settings.host, store is not None and store.has_users(), settings.force_no_auth)
    if mode == "none" and store is not None:
        store.close()
        store = None
    elif mode == "password" and store is not None and not store.has_users():
        log.warning("auth password but no users yet: add one with `odoviz users add NAME --role admin`")
    gate = AuthGate(mode, store, frozenset(settings.trusted_proxies))
    app.state.auth = gate
    if store is not None:
        app.state.on_shutdown.append(store.close)
    app.include_router(router)
    app.add_middleware(AuthMiddleware)
    if mode == "password":
        _document_401(app)
    return gate


def _document_401(app: FastAPI) -> None:
    """Every operation but the public ones may answer 401 in password mode: say so in the schema
    (clients generated from it, and schema-driven tests, expect only documented statuses)."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            for path, operations in schema.get("paths", {}).items():
                if path in PUBLIC_PATHS:
                    continue
                for operation in operations.values():
                    operation.setdefault("responses", {}).setdefault(
                        "401", {"description": "not logged in: no valid session cookie or bearer token (docs/auth.md)"})
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


# -- routes -------------------------------------------------------------------------------------------

def _login_page() -> str:
    web = Path(importlib.import_module("odoviz_server.web").__file__ or "").parent
    return (web / "login.html").read_text(encoding="utf-8")


def safe_next(target: str | None) -> str:
    """``target`` if it is a path on this server (``/...``), else ``/`` (no open redirect to another site)."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    parts = urllib.parse.urlsplit(target)
    return "/" if parts.scheme or parts.netloc else target


def render_login(message: str = "", next_path: str = "/", status_code: int = 200,
                 headers: dict[str, str] | None = None) -> HTMLResponse:
    page = _login_page().replace("{{message}}", html.escape(message)).replace("{{next}}", html.escape(next_path))
    return HTMLResponse(page, status_code=status_code, headers={"Cache-Control": "no-store", **(headers or {})})


@router.get("/login", include_in_schema=False)
def login_page(request: Request, next: str = "/") -> Response:  # noqa: A002 (the query parameter's name)
    """The login form; straight on to ``next`` when auth is off or the browser is logged in already."""
    if auth_gate(request).mode == "none" or current_user(request) is not None:
        return RedirectResponse(safe_next(next), status_code=303)
    return render_login(next_path=safe_next(next))


_LOGIN_BODY = {"content": {
    "application/json": {"schema": {"type": "object", "required": ["username", "password"],
                                    "properties": {"username": {"type": "string"}, "password": {"type": "string"}}}},
    "application/x-www-form-urlencoded": {"schema": {"type": "object", "required": ["username", "password"],
                                                     "properties": {"username": {"type": "string"},
                                                                    "password": {"type": "string"},
                                                                    "next": {"type": "string"}}}}}}


@router.post("/api/auth/login", openapi_extra={"requestBody": _LOGIN_BODY},
             responses={401: {"description": "wrong user name or password"},
                        429: {"description": "too many failed logins for the name or address (LoginThrottled; "
                                             "Retry-After)"},
                        409: {"description": "the server runs without accounts"}, 422: {"description": "bad body"}})
async def login(request: Request) -> Response:
    """Log in with a user name and password; sets the session cookie (HttpOnly, SameSite=Lax,
    Secure over TLS). JSON bodies get 200 ``{"user": ..., "expires_at": ...}``; the login page's
    form gets a 303 to its ``next`` (or the page again with the error, 401). Too many attempts for
    the name or from the address: 429 ``LoginThrottled`` with ``Retry-After`` (docs/auth.md)."""
    form = "application/x-www-form-urlencoded" in request.headers.get("content-type", "")
    fields = await _login_fields(request, form)
    gate = auth_gate(request)
    if gate.mode == "none" or gate.store is None:
        raise AuthModeError("this server runs without accounts (auth none): there is nothing to log in to")
    next_path = safe_next(fields.get("next"))
    name, address = fields["username"], request.client.host if request.client else None
    try:
        gate.login_limiter.attempt(name, address)  # before the hash: a refused guess costs no argon2
        user = await run_in_threadpool(gate.store.authenticate, name, fields["password"])
    except LoginThrottled as e:
        log.warning("login: throttled %r from %s (%d s)", name[:64], address, e.retry_after)
        headers = {"Retry-After": str(e.retry_after)}
        if form:
            return render_login(e.message, next_path, status_code=429, headers=headers)
        return JSONResponse(e.to_dict(), status_code=429, headers=headers)
    except LoginFailed as e:
        if form:
            return render_login(e.message, next_path, status_code=401)
        raise
    gate.login_limiter.succeeded(user.name)
    sid = gate.store.create_session(user.name)
    answer: Response
    if form:
        answer = RedirectResponse(next_path, status_code=303)
    else:
        expires = datetime.fromtimestamp(datetime.now(UTC).timestamp() + SESSION_TTL_S, UTC)
        answer = JSONResponse({"user": user.to_dict(), "expires_at": expires.isoformat(timespec="seconds")})
    answer.set_cookie(SESSION_COOKIE, sid, max_age=SESSION_TTL_S, path="/", httponly=True, samesite="lax",
                      secure=request_is_tls(request))
    return answer


async def _login_fields(request: Request, form: bool) -> dict[str, str]:
    body = await request.body()
    if len(body) > _MAX_LOGIN_BODY:
        raise ConfError(f"login body: more than {_MAX_LOGIN_BODY} bytes")
    try:
        if form:
            raw: Any = {k: v[0] for k, v in urllib.parse.parse_qs(body.decode(), keep_blank_values=True).items()}
        else:
            raw = orjson.loads(body)
    except (UnicodeDecodeError, orjson.JSONDecodeError):
        raise ConfError("login body: expected JSON {\"username\": ..., \"password\": ...}") from None
    if not isinstance(raw, dict) or not all(isinstance(raw.get(k), str) and raw.get(k) for k in ("username", "password")):
        raise ConfError("login body: needs 'username' and 'password' (non-empty strings)")
    return {k: v for k, v in raw.items() if isinstance(v, str)}


@router.post("/api/auth/logout", responses={303: {"description": "from the page's form: to the login page"}})
async def logout(request: Request) -> Response:
    """End this browser's session (if any) and clear its cookie; 200 ``{"ok": true}`` (a form post: 303 to /login)."""
    gate, sid = auth_gate(request), request.cookies.get(SESSION_COOKIE)
    if sid and gate.store is not None:
        gate.store.end_session(sid)
    form = "application/x-www-form-urlencoded" in request.headers.get("content-type", "")
    answer: Response = RedirectResponse("/login", status_code=303) if form else JSONResponse({"ok": True})
    answer.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="lax", secure=request_is_tls(request))
    return answer


@router.get("/api/auth/me", responses={401: {"description": "not logged in (password mode)"}})
def me(request: Request) -> dict[str, Any]:
    """The auth mode and who is asking: ``{"auth": "none"|"password", "user": {name, role,
    created_at} | null, "via": "session"|"token"|null}``."""
    user = current_user(request)
    return {"auth": auth_gate(request).mode, "user": None if user is None else user.to_dict(),
            "via": request.state.auth_via}

