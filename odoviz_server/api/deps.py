"""Typed dependencies: every route gets settings, registry and store through these aliases.

Everything lives on ``app.state`` (set by :func:`odoviz_server.app.create_app`), never in module
globals, so two apps in one process (tests) never share anything; tests may still swap one out with
``app.dependency_overrides[get_settings] = ...``.

They are ``async`` because they only read ``app.state``: FastAPI runs a plain ``def`` dependency in
its thread pool, a thread hand-off (and GIL contention with the workers) on every request for an
attribute lookup.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from odoviz_server.api.auth_routes import current_user
from odoviz_server.auth import User
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import Registry
from odoviz_server.settings import Settings


async def get_settings(request: Request) -> Settings:
    """The settings of the app serving ``request``."""
    settings: Settings = request.app.state.settings
    return settings


async def get_registry(request: Request) -> Registry:
    """The plugin registry of the app serving ``request``."""
    registry: Registry = request.app.state.registry
    return registry


async def get_store(request: Request) -> TrajectoryStore:
    """The trajectory store of the app serving ``request``."""
    store: TrajectoryStore = request.app.state.store
    return store


async def get_memo(request: Request) -> Memo:
    """Values derived from loaded trajectories (sampling prefix sums, dense matches)."""
    memo: Memo = request.app.state.memo
    return memo


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[Registry, Depends(get_registry)]
StoreDep = Annotated[TrajectoryStore, Depends(get_store)]
MemoDep = Annotated[Memo, Depends(get_memo)]
#: The logged-in user (docs/auth.md); None when the server runs with auth none.
UserDep = Annotated[User | None, Depends(current_user)]
