"""What loaded: every plugin with its source and what it registered (like datasette's ``/-/plugins``),
and the mounting of what plugins registered: routers under ``/api/plugins/<name>/``, static folders
under ``/plugins/<name>/``."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from odoviz_server.api.deps import RegistryDep
from odoviz_server.registry import STATIC_PREFIX, Registry

router = APIRouter(prefix="/api/plugins", tags=["plugins"])

#: Built-in plugins renamed when each feature became one package (issue 10), old name -> new name.
#: Their old API URLs answer 308 to the new ones (308 keeps the method and the body of a POST).
RENAMED: dict[str, str] = {"htmap_overlay": "htmap"}
#: Pages that moved into a plugin's static folder, old URL -> (plugin, file); the old URL redirects.
MOVED_PAGES: dict[str, tuple[str, str]] = {"/static/review.html": ("retrieval_review", "review.html")}


@router.get("")
def list_plugins(registry: RegistryDep) -> list[dict[str, Any]]:
    """``[{"name", "source", "provides", "static_url", "page"}]`` in load order."""
    return [asdict(record) for record in registry.plugins]


def mount_plugin_routers(app: FastAPI, registry: Registry) -> None:
    """Serve each plugin's router under ``/api/plugins/<plugin name>/`` (and redirect renamed ones)."""
    for name, plugin_router in registry.routers.items():
        app.include_router(plugin_router, prefix=f"/api/plugins/{name}", tags=[f"plugin: {name}"])
    for old, new in RENAMED.items():
        if new in registry.routers and old not in registry.routers:
            _redirect_prefix(app, f"/api/plugins/{old}", f"/api/plugins/{new}")


def mount_plugin_static(app: FastAPI, registry: Registry) -> None:
    """Serve each ``add_static`` folder under ``/plugins/<plugin name>/``.

    Starlette's StaticFiles (``follow_symlink=False``) resolves every request with ``realpath`` and
    answers 404 for anything outside the folder (``..``, a symlink leading out) or missing; a folder
    request serves its ``index.html``. Call before the web UI's ``/static`` mount, so the moved pages'
    old URLs (:data:`MOVED_PAGES`) reach their redirects first.
    """
    for name, folder in registry.static.items():
        app.mount(f"{STATIC_PREFIX}/{name}", StaticFiles(directory=folder, html=True), name=f"plugin-static:{name}")
    for old, (plugin, file) in MOVED_PAGES.items():
        if plugin in registry.static:
            _redirect_page(app, old, f"{STATIC_PREFIX}/{plugin}/{file}")


def _redirect_page(app: FastAPI, old: str, new: str) -> None:
    @app.get(old, include_in_schema=False)
    def moved(request: Request) -> RedirectResponse:
        return RedirectResponse(_with_query(new, request), status_code=308)


def _redirect_prefix(app: FastAPI, old: str, new: str) -> None:
    @app.api_route(old + "/{rest:path}", methods=["GET", "POST", "PUT", "PATCH", "DELETE"], include_in_schema=False)
    def renamed(rest: str, request: Request) -> RedirectResponse:
        return RedirectResponse(_with_query(f"{new}/{rest}", request), status_code=308)


def _with_query(path: str, request: Request) -> str:
    query = request.url.query
    return f"{path}?{query}" if query else path
