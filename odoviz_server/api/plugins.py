"""What loaded: every plugin with its source and what it registered (like datasette's ``/-/plugins``)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, FastAPI

from odoviz_server.api.deps import RegistryDep
from odoviz_server.registry import Registry

router = APIRouter(prefix="/api/plugins", tags=["plugins"])


@router.get("")
def list_plugins(registry: RegistryDep) -> list[dict[str, Any]]:
    """``[{"name", "source", "provides"}]`` in load order."""
    return [asdict(record) for record in registry.plugins]


def mount_plugin_routers(app: FastAPI, registry: Registry) -> None:
    """Serve each plugin's router under ``/api/plugins/<plugin name>/``."""
    for name, plugin_router in registry.routers.items():
        app.include_router(plugin_router, prefix=f"/api/plugins/{name}", tags=[f"plugin: {name}"])
