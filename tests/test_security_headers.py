"""Security headers on every HTTP answer (api/security.py): nosniff, framing, referrer, a CSP that is
strict for our own pages and allows inline scripts only where viser's client and the API docs need
them, HSTS only over TLS. (tests/browser/test_csp_pages.py loads the pages under it in Chromium.)"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.responses import PlainTextResponse
from fastapi.testclient import TestClient

from odoviz_server.api.security import (
    CSP_DOCS,
    CSP_STRICT,
    CSP_VIEWER,
    HostOriginMiddleware,
    security_headers,
)
from odoviz_server.app import create_app
from odoviz_server.settings import Settings


@pytest.fixture()
def app(tmp_path: Path) -> FastAPI:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "a.txt").write_text("x")
    return create_app(Settings(data_root=tmp_path / "data", state_dir=tmp_path / "state"))


def directives(csp: str) -> dict[str, list[str]]:
    return {d.split()[0]: d.split()[1:] for d in csp.split(";") if d.strip()}


@pytest.mark.parametrize("path,status", [("/", 200), ("/api/files/", 200), ("/files/a.txt", 200),
                                         ("/api/files/missing", 404), ("/static/app.js", 200),
                                         ("/plugins/retrieval_review/review.html", 200), ("/openapi.json", 200)])
def test_every_answer_has_the_headers(app, path, status):
    with TestClient(app) as c:
        r = c.get(path)
    assert r.status_code == status
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["x-frame-options"] == "SAMEORIGIN"
    assert r.headers["referrer-policy"] == "same-origin"
    assert r.headers["content-security-policy"] == CSP_STRICT
    assert "strict-transport-security" not in r.headers  # plain http: HSTS would be ignored or wrong


def test_refusals_of_the_checks_have_them_too(app):
    with TestClient(app) as c:
        refused = c.post("/api/jobs", json={}, headers={"origin": "http://evil.example"})
        bad_host = c.get("/", headers={"host": "attacker.example"})
    assert refused.status_code == 403 and refused.headers["x-content-type-options"] == "nosniff"
    assert bad_host.status_code == 400 and bad_host.headers["content-security-policy"] == CSP_STRICT


def test_the_strict_policy_allows_no_inline_or_foreign_script():
    csp = directives(CSP_STRICT)
    assert csp["script-src"] == ["'self'"]
    assert csp["object-src"] == ["'none'"] and csp["frame-ancestors"] == ["'self'"]
    assert csp["default-src"] == ["'self'"] and csp["base-uri"] == ["'self'"]
    assert not any(source.startswith("http") for sources in csp.values() for source in sources)


def test_viewer_and_docs_get_their_own_policies_and_nothing_else_does():
    for path in ("/viewer", "/viewer/"):
        assert security_headers(path, "http")["Content-Security-Policy"] == CSP_VIEWER, path
    for path in ("/docs", "/docs/oauth2-redirect", "/redoc"):
        assert security_headers(path, "http")["Content-Security-Policy"] == CSP_DOCS, path
    for path in ("/", "/viewerx", "/api/viewer", "/docsx", "/plugins/x/viewer/", "/login"):
        assert security_headers(path, "http")["Content-Security-Policy"] == CSP_STRICT, path
    assert directives(CSP_DOCS)["script-src"] == ["'self'", "'unsafe-inline'"]
    viewer = directives(CSP_VIEWER)
    assert viewer["script-src"] == ["'self'", "'unsafe-inline'", "'unsafe-eval'", "'wasm-unsafe-eval'"]
    assert viewer["frame-ancestors"] == ["'self'"] and viewer["object-src"] == ["'none'"]
    assert not any(s.startswith("http") for policy in (CSP_DOCS, CSP_VIEWER) for s in policy.split())


def test_docs_page_is_served_with_the_inline_policy(app):
    with TestClient(app) as c:
        r = c.get("/docs")
    assert r.status_code == 200 and r.headers["content-security-policy"] == CSP_DOCS


def test_hsts_only_over_tls(app):
    with TestClient(app, base_url="https://testserver") as c:
        r = c.get("/api/files/")
    assert r.headers["strict-transport-security"] == "max-age=31536000"


def test_a_routes_own_header_wins():
    inner = FastAPI()

    @inner.get("/framed")
    def framed() -> PlainTextResponse:
        return PlainTextResponse("x", headers={"X-Frame-Options": "DENY", "Content-Security-Policy": "sandbox"})

    wrapped = HostOriginMiddleware(inner, allowed_hosts=["testserver"], allowed_origins=[])
    r = TestClient(wrapped).get("/framed")  # type: ignore[arg-type]
    assert r.headers["x-frame-options"] == "DENY" and r.headers["content-security-policy"] == "sandbox"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers.get_list("x-frame-options") == ["DENY"]  # not doubled
