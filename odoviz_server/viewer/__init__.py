"""The browser viewer: viser's 3D scene and GUI on the app's own origin at ``/viewer/``.

``mount_viewer(app)`` adds the routes (``proxy.py``) and a shutdown handler; viser itself starts on
the first ``/viewer`` request (``hub.py``), so apps that never serve the viewer (most tests) never
start it. See docs/viewer.md.
"""

from __future__ import annotations

from fastapi import FastAPI

from odoviz_server.viewer.hub import ViewerHub
from odoviz_server.viewer.proxy import add_viewer_routes
from odoviz_server.viewer.session import ViewerContext
from odoviz_server.viewer.tiles import TileSource

__all__ = ["ViewerHub", "mount_viewer"]


def mount_viewer(app: FastAPI) -> ViewerHub:
    """Serve the viewer from ``app`` (which must come from ``create_app``: it reads ``app.state``);
    returns the hub, also kept as ``app.state.viewer``."""
    state = app.state
    settings = state.settings
    tiles = None if settings.tile_url is None else TileSource(settings.tile_url, settings.state_dir / "tiles")
    context = ViewerContext(store=state.store, registry=state.registry, data_root=settings.data_root,
                            memo=state.memo, tiles=tiles, tile_attribution=settings.tile_attribution,
                            jobs=getattr(state, "jobs", None))
    hub = ViewerHub(context)
    state.viewer = hub
    add_viewer_routes(app, hub)
    app.state.on_shutdown.append(hub.stop)
    return hub
