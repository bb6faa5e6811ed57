"""The FastAPI application: one router module per resource, joined here."""

from __future__ import annotations

import importlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from odoviz_server import __version__
from odoviz_server.api import (
    curation_routes,
    file_routes,
    found_routes,
    image_routes,
    job_routes,
    parser_routes,
    plugin_routes,
    trajectory_routes,
)
from odoviz_server.api.answers import ANSWERS_MAX_BYTES
from odoviz_server.api.auth_routes import install_auth
from odoviz_server.api.error_responses import install_error_handlers
from odoviz_server.api.limits import install_limits
from odoviz_server.api.security import install_host_origin_checks, install_rate_limits
from odoviz_server.errors import NotFoundError
from odoviz_server.jobs import JobRunner
from odoviz_server.model.bytes_lru import BytesLRU
from odoviz_server.model.memo import Memo
from odoviz_server.model.pose_images import ImageCache
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import Registry, build_registry
from odoviz_server.settings import Settings
from odoviz_server.viewer import mount_viewer


def create_app(settings: Settings, registry: Registry | None = None) -> FastAPI:
    """A new app serving ``settings.data_root``.

    Args:
        settings: data root, state folder, plugin folders.
        registry: the plugins to use; None builds a fresh one from ``settings.plugin_dirs`` (each app
            has its own, so apps in one process never share state).
    Raises:
        NotFoundError: when the data root is not a directory.
        PluginError: when a plugin fails to load.
    """
    if not settings.data_root.is_dir():
        raise NotFoundError(f"data root {settings.data_root} is not a directory")
    registry = build_registry(settings.plugin_dirs) if registry is None else registry
    # FastAPIOffline: /docs and /redoc load Swagger UI / ReDoc from the package, not a CDN (offline labs).
    app = FastAPIOffline(title="odoviz-server", version=__version__,
                  description="Browse, inspect and curate trajectories of driving datasets.", lifespan=_lifespan)
    app.state.settings = settings
    app.state.registry = registry
    app.state.store = TrajectoryStore.from_settings(registry, settings)
    app.state.memo = Memo()
    app.state.answers = BytesLRU(ANSWERS_MAX_BYTES)  # encoded JSON answers (api/answers.py)
    app.state.image_cache = ImageCache()  # encoded JPEGs (api/image_routes.py)
    #: Called at shutdown, last added first (with a lifespan, Starlette runs no "shutdown" handlers).
    app.state.on_shutdown = []
    # Started on startup (or lazily on first use), stopped on shutdown: see _lifespan.
    app.state.jobs = JobRunner(settings, registry.job_kinds.values(), registry_factory=build_registry)
    install_error_handlers(app)
    install_limits(app, settings.max_body_bytes)  # outermost: body size, and no exception reaches the server
    # Middleware added last runs first: rate limits inside the accounts layer (they read
    # request.state.user), Host/Origin outermost (docs/deploy.md). Add others between the two.
    install_rate_limits(app, settings)
    install_auth(app, settings)  # request.state.user; refuses anonymous requests in password mode (docs/auth.md)
    install_host_origin_checks(app, settings)
    for module in (file_routes, found_routes, parser_routes, plugin_routes, trajectory_routes, curation_routes,
                   image_routes, job_routes):
        app.include_router(module.router)
    plugin_routes.mount_plugin_routers(app, registry)
    plugin_routes.mount_plugin_static(app, registry)  # before /static: moved pages redirect
    mount_web_ui(app)
    mount_viewer(app)
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the job runner (orphaned jobs become interrupted); on shutdown stop it (running ones
    too) and run ``app.state.on_shutdown`` (e.g. the viewer's viser server)."""
    app.state.jobs.start()
    try:
        yield
    finally:
        try:
            for stop in reversed(app.state.on_shutdown):
                stop()
        finally:
            app.state.jobs.stop()


def mount_web_ui(app: FastAPI) -> None:
    """Serve the browser UI (package ``odoviz_server.web``): ``/`` is its page, ``/static/`` its files."""
    web = Path(importlib.import_module("odoviz_server.web").__file__ or "").parent
    index = web / "index.html"
    if not index.is_file():
        return
    app.mount("/static", StaticFiles(directory=web), name="static")

    @app.get("/", include_in_schema=False)
    def home() -> FileResponse:
        return FileResponse(index)
