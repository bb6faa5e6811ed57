"""Request checks in front of every route: Host and Origin, security headers, per-user rate limits.

Two pure ASGI middlewares (docs/deploy.md says what each protects):

* :class:`HostOriginMiddleware` (the first of the ``add_middleware`` ones to run): a ``Host`` not
  in ``settings.allowed_hosts`` gets 400 ``{"error": "InvalidHost"}`` (DNS rebinding: a page of
  ``attacker.example`` re-pointed at the server still sends ``Host: attacker.example``); a
  websocket handshake or a POST/PUT/PATCH/DELETE whose ``Origin`` is neither the server itself nor
  in ``settings.allowed_origins``, or that a browser marks ``Sec-Fetch-Site: cross-site``, gets 403
  ``{"error": "CrossOriginRequest"}`` (CSRF against a logged-in browser). A request without
  ``Origin`` (the CLI, curl, scripts) passes: browsers always send it on these requests. Every
  HTTP answer gets the security headers (:func:`security_headers`).
* :class:`RateLimitMiddleware` (inside the accounts layer, so ``request.state.user`` is set when it
  runs): the expensive routes (:data:`RATE_LIMITED`) count requests per user, or per client address
  without accounts, in a moving window (the ``limits`` package, in memory: one process); over the
  limit is 429 ``{"error": "RateLimited"}`` with ``Retry-After`` (seconds).

Starlette's TrustedHostMiddleware does the Host part but answers plain text ("Invalid host header"),
not the API's ``{"error": ...}`` shape, so the check is here, with its pattern rules.
"""

from __future__ import annotations

import ipaddress
import math
import re
import socket
import time
from collections.abc import Iterable
from urllib.parse import urlsplit

from fastapi import FastAPI
from limits import RateLimitItem, parse_many
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter
from starlette.datastructures import Headers, MutableHeaders
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from odoviz_server.settings import Settings

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
#: Starlette's TestClient sends ``Host: testserver``; a single-label name no public DNS answers, so an
#: attacker's page cannot be served under it (docs/decisions.md).
TEST_CLIENT_HOST = "testserver"
WILDCARD_BINDS = ("0.0.0.0", "::", "")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "TRACE"})
DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}

_CSP_COMMON = ("default-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
               "font-src 'self' data:; worker-src 'self' blob:; media-src 'self' data: blob:; object-src 'none'; "
               "base-uri 'self'; form-action 'self'; frame-ancestors 'self'")
#: Our own pages (``/``, the login page, plugin pages): scripts only from files of this origin.
CSP_STRICT = f"{_CSP_COMMON}; script-src 'self'; connect-src 'self'"
#: Swagger UI / ReDoc (``/docs``, ``/redoc``): FastAPI's page starts them with an inline script.
CSP_DOCS = f"{_CSP_COMMON}; script-src 'self' 'unsafe-inline'; connect-src 'self'"
#: viser's single-file client (``/viewer``), not ours to change: an inline loader instantiates
#: WebAssembly and inserts the app as an inline module, which evaluates strings as code (Chromium
#: reports the 'unsafe-eval' violation and the GUI breaks without it). Still no foreign sources.
CSP_VIEWER = (f"{_CSP_COMMON}; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
              "connect-src 'self' data: blob:")
#: Path prefix -> policy; everything else gets CSP_STRICT.
CSP_BY_PREFIX = {"/viewer": CSP_VIEWER, "/docs": CSP_DOCS, "/redoc": CSP_DOCS}
HSTS = "max-age=31536000"  # a year; only sent when the request came over TLS (scheme https)

#: Rate-limited routes: Settings.rate_limits group -> (method, path pattern).
RATE_LIMITED: dict[str, tuple[str, re.Pattern[str]]] = {
    "load": ("POST", re.compile(r"/api/trajectories/?")),
    "match": ("POST", re.compile(r"/api/curation/match/?")),
    "reviews": ("POST", re.compile(r"/api/plugins/[^/]+/reviews/?")),
    "job_submit": ("POST", re.compile(r"/api/jobs/?")),
}

_HOST_RE = re.compile(r"(?P<name>\[[0-9a-f:.]+\]|[a-z0-9_.-]+)(?::(?P<port>[0-9]{1,5}))?")


def install_host_origin_checks(app: FastAPI, settings: Settings) -> None:
    """Add :class:`HostOriginMiddleware`; call it after every other ``add_middleware`` so it runs first."""
    app.add_middleware(HostOriginMiddleware, allowed_hosts=allowed_host_patterns(settings),
                       allowed_origins=settings.allowed_origins)


def install_rate_limits(app: FastAPI, settings: Settings) -> None:
    """Add :class:`RateLimitMiddleware` (before the accounts middleware, so it runs inside it)."""
    app.add_middleware(RateLimitMiddleware, rates=settings.rate_limits)


def allowed_host_patterns(settings: Settings) -> list[str]:
    """The Host patterns ``settings`` allows: the loopback names always, then ``allowed_hosts`` or,
    when that is None, ``host``, ``testserver`` and (for a wildcard bind) this machine's name."""
    extra = settings.allowed_hosts
    if extra is None:
        extra = [TEST_CLIENT_HOST]
        if settings.host in WILDCARD_BINDS:
            extra.append(socket.gethostname().lower())
        else:
            extra.append(settings.host.lower().strip("[]"))
    return list(dict.fromkeys([*LOOPBACK_NAMES, *extra]))


def split_host(value: str | None) -> tuple[str, int | None] | None:
    """``"Example.org:8000"`` -> ``("example.org", 8000)``, ``"[::1]"`` -> ``("::1", None)``; None
    when ``value`` is missing or not a host[:port]."""
    if value is None:
        return None
    match = _HOST_RE.fullmatch(value.strip().lower())
    if match is None:
        return None
    name, port = match["name"], match["port"]
    if name.startswith("["):
        name = name[1:-1]
        try:
            ipaddress.IPv6Address(name)
        except ValueError:
            return None
    if port is not None and not 0 < int(port) <= 65535:
        return None
    return name, None if port is None else int(port)


def host_allowed(name: str, patterns: Iterable[str]) -> bool:
    """Whether host ``name`` (lower case, no port) matches one of ``patterns`` (``*``, ``*.domain``,
    or an exact name)."""
    for pattern in patterns:
        if pattern == "*" or name == pattern or (pattern.startswith("*.") and name.endswith(pattern[1:])):
            return True
    return False


def origin_key(origin: str) -> tuple[str, str, int] | None:
    """``"https://Lab.example"`` -> ``("https", "lab.example", 443)``; None for ``null`` or malformed."""
    try:
        parts = urlsplit(origin.strip().lower())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname or parts.path not in ("", "/"):
        return None
    return parts.scheme, parts.hostname, port if port is not None else DEFAULT_PORTS[parts.scheme]


def same_origin(origin: tuple[str, str, int], host: tuple[str, int | None]) -> bool:
    """Whether the page at ``origin`` is this server reached as ``host`` (the request's Host). The
    scheme is not compared: behind a TLS proxy the server sees http while the page is https."""
    scheme, name, port = origin
    return name == host[0] and port == (host[1] if host[1] is not None else DEFAULT_PORTS[scheme])


def security_headers(path: str, scheme: str) -> dict[str, str]:
    """The headers every HTTP answer to ``path`` carries (a route's own values win)."""
    csp = next((policy for prefix, policy in CSP_BY_PREFIX.items()
                if path == prefix or path.startswith(prefix + "/")), CSP_STRICT)
    headers = {"X-Content-Type-Options": "nosniff", "X-Frame-Options": "SAMEORIGIN",
               "Referrer-Policy": "same-origin", "Content-Security-Policy": csp}
    if scheme in ("https", "wss"):
        headers["Strict-Transport-Security"] = HSTS
    return headers


def _error(status: int, error: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": error, "message": message}, status_code=status, headers=headers)


class HostOriginMiddleware:
    """Refuses foreign Hosts and cross-site Origins, adds the security headers (module docstring)."""

    def __init__(self, app: ASGIApp, allowed_hosts: list[str], allowed_origins: list[str]) -> None:
        self.app = app
        self.allowed_hosts = allowed_hosts
        self.allowed_origins = {key for key in map(origin_key, allowed_origins) if key is not None}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "http":
            send = self._adding_headers(send, security_headers(scope["path"], scope.get("scheme", "http")))
        refusal = self.refusal(scope)
        if refusal is not None:
            await refusal(scope, receive, send)
            return
        await self.app(scope, receive, send)

    @staticmethod
    def _adding_headers(send: Send, extra: dict[str, str]) -> Send:
        """``send`` that adds ``extra`` to the answer's headers, except those the answer already has."""

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in extra.items():
                    if name not in headers:
                        headers[name] = value
            await send(message)

        return send_with_headers

    def refusal(self, scope: Scope) -> JSONResponse | None:
        """The 400/403 answer for ``scope``, or None when it may pass."""
        headers = Headers(scope=scope)
        host = split_host(headers.get("host"))
        if host is None or not host_allowed(host[0], self.allowed_hosts):
            shown = (headers.get("host") or "")[:100]
            return _error(400, "InvalidHost", f"Host {shown!r} is not a name this server answers to "
                          "(settings.allowed_hosts, ODOVIZ_ALLOWED_HOSTS)")
        if scope["type"] == "http" and scope["method"] in SAFE_METHODS:
            return None
        if headers.get("sec-fetch-site", "").lower() == "cross-site":
            return _error(403, "CrossOriginRequest", "cross-site request refused (Sec-Fetch-Site: cross-site)")
        origin = headers.get("origin")
        if origin is None:
            return None  # not a browser page (CLI, curl, scripts): no ambient cookies to abuse
        key = origin_key(origin)
        if key is not None and (same_origin(key, host) or key in self.allowed_origins):
            return None
        return _error(403, "CrossOriginRequest", f"Origin {origin[:100]!r} may not use this server "
                      "(settings.allowed_origins, ODOVIZ_ALLOWED_ORIGINS)")


def user_key(scope: Scope) -> str:
    """Whose budget a request spends: the user the accounts layer put in ``request.state.user``, else
    the client address (with uvicorn's proxy headers, the address the trusted proxy forwarded)."""
    user = (scope.get("state") or {}).get("user")
    if user is not None:
        for attr in ("name", "username", "id"):
            value = getattr(user, attr, None)
            if value is not None:
                return f"user:{value}"
        return f"user:{user}"
    client = scope.get("client")
    return f"addr:{client[0] if client else 'unknown'}"


class RateLimitMiddleware:
    """429 with Retry-After once a user spends a route group's budget (module docstring)."""

    def __init__(self, app: ASGIApp, rates: dict[str, str]) -> None:
        self.app = app
        self.rules: list[tuple[str, str, re.Pattern[str], list[RateLimitItem]]] = [
            (group, method, pattern, parse_many(rates[group]))
            for group, (method, pattern) in RATE_LIMITED.items() if rates.get(group, "off") != "off"]
        self._limiter: MovingWindowRateLimiter | None = None  # made on first use: its storage starts a timer

    @property
    def limiter(self) -> MovingWindowRateLimiter:
        if self._limiter is None:
            self._limiter = MovingWindowRateLimiter(MemoryStorage())
        return self._limiter

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            path = scope["path"].removeprefix(scope.get("root_path", "") or "") or "/"
            for group, method, pattern, items in self.rules:
                if scope["method"] == method and pattern.fullmatch(path):
                    refusal = self.spend(group, items, user_key(scope))
                    if refusal is not None:
                        await refusal(scope, receive, send)
                        return
                    break
        await self.app(scope, receive, send)

    def spend(self, group: str, items: list[RateLimitItem], key: str) -> JSONResponse | None:
        """Count one request of ``key`` against each of the group's rates; the 429 if one is spent."""
        for item in items:
            if not self.limiter.hit(item, group, key):
                reset_at = self.limiter.get_window_stats(item, group, key).reset_time
                retry = max(1, math.ceil(reset_at - time.time()))
                return _error(429, "RateLimited", f"too many {group} requests: at most {item} "
                              f"(settings.rate_limits[{group!r}]); retry in {retry} s",
                              headers={"Retry-After": str(retry)})
        return None

