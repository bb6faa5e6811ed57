"""Server settings: where the data lives, where the cache goes, which plugin folders to load.

Read from the environment by :func:`settings_from_env` (the CLI passes its flags instead); the app
keeps its own :class:`Settings` on ``app.state`` and hands it out through ``api/deps.py``, so tests
build an app with whatever settings they need and never touch process-wide state.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from odoviz_server.errors import ConfError

DEFAULT_HOST = "127.0.0.1"  # never 0.0.0.0 by default: exposing the data is an explicit choice
DEFAULT_PORT = 8000
#: Map tiles under the viewer's mini-map (OpenStreetMap's standard tiles; their usage policy asks for
#: an identifying User-Agent, caching and the attribution, all of which the viewer does).
OSM_TILES = "https://tile.openstreetmap.org/{z}/{x}/{y}.png"
OSM_ATTRIBUTION = "(c) OpenStreetMap contributors"


DEFAULT_JOB_WORKERS = 2
#: Each field's environment variable (read only by :func:`settings_from_env`, named in its errors).
ENV_NAMES = {"data_root": "ODOVIZ_DATA", "state_dir": "ODOVIZ_STATE_DIR", "plugin_dirs": "ODOVIZ_PLUGINS_DIR",
             "host": "ODOVIZ_HOST", "port": "ODOVIZ_PORT", "tile_url": "ODOVIZ_TILES",
             "tile_attribution": "ODOVIZ_TILES_ATTRIBUTION", "job_workers": "ODOVIZ_JOB_WORKERS"}


def default_state_dir(environ: Mapping[str, str] | None = None) -> Path:
    """``ODOVIZ_STATE_DIR`` of ``environ`` if set there, else ``~/.cache/odoviz-server``.

    Only :func:`settings_from_env` passes an environment; a :class:`Settings` built in code never
    looks at the process environment (``environ`` None = empty).
    """
    value = (environ or {}).get("ODOVIZ_STATE_DIR")
    return Path(value).expanduser() if value else Path.home() / ".cache" / "odoviz-server"


class Settings(BaseModel):
    """Everything a server instance needs to know (immutable; ``model_copy(update=...)`` for variants).

    Attributes:
        data_root: folder whose files the server may list, download and load; nothing outside it.
        state_dir: folder for the server's own state; the trajectory cache lives in ``state_dir/"cache"``.
        plugin_dirs: extra folders whose ``*.py`` files are loaded as plugins.
        host / port: where ``odoviz serve`` listens (loopback by default).
        memory_trajectories: how many loaded trajectories the in-memory LRU keeps.
        tile_url: XYZ tile URL template for the mini-map (``{z}/{x}/{y}``; http(s):// or file://),
            None for no tiles (the bare track only).
        tile_attribution: text drawn in the mini-map's corner over the tiles, or None.
        job_workers: how many compute jobs run at once (worker processes of the job runner, >= 1).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    data_root: Path
    state_dir: Path = Field(default_factory=default_state_dir)
    plugin_dirs: list[Path] = Field(default_factory=list)
    host: str = DEFAULT_HOST
    port: int = Field(default=DEFAULT_PORT, ge=1, le=65535)
    memory_trajectories: int = Field(default=8, ge=1)
    tile_url: str | None = OSM_TILES
    tile_attribution: str | None = OSM_ATTRIBUTION
    job_workers: int = Field(default=DEFAULT_JOB_WORKERS, ge=1)

    @field_validator("data_root", "state_dir")
    @classmethod
    def _expand(cls, value: Path) -> Path:
        return value.expanduser()

    @property
    def cache_dir(self) -> Path:
        """Where parsed trajectories are cached on disk."""
        return self.state_dir / "cache"


def settings_from_env(environ: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
    """Settings from ``ODOVIZ_DATA`` (default: the current folder), ``ODOVIZ_STATE_DIR``,
    ``ODOVIZ_PLUGINS_DIR`` (folders separated by ``os.pathsep``), ``ODOVIZ_HOST``, ``ODOVIZ_PORT``,
    ``ODOVIZ_TILES`` (a tile URL template, or ``off``), ``ODOVIZ_TILES_ATTRIBUTION`` and
    ``ODOVIZ_JOB_WORKERS``; keyword ``overrides`` (e.g. the CLI's flags) win over the environment.
    This is the one place the environment is read (the CLI and the app's entry points call it).

    Raises:
        ConfError: for a malformed value, naming the variable.
    """
    env = os.environ if environ is None else environ
    values: dict[str, Any] = {
        "data_root": env.get("ODOVIZ_DATA") or ".",
        "state_dir": default_state_dir(env),
        "plugin_dirs": [p for p in env.get("ODOVIZ_PLUGINS_DIR", "").split(os.pathsep) if p],
        "host": env.get("ODOVIZ_HOST") or DEFAULT_HOST,
        "port": env.get("ODOVIZ_PORT") or DEFAULT_PORT,
        "job_workers": env.get("ODOVIZ_JOB_WORKERS") or DEFAULT_JOB_WORKERS,
    }
    tiles = env.get("ODOVIZ_TILES")
    if tiles is not None:
        values["tile_url"] = None if tiles.strip().lower() in ("", "off", "none") else tiles.strip()
        values["tile_attribution"] = env.get("ODOVIZ_TILES_ATTRIBUTION") or None
    elif "ODOVIZ_TILES_ATTRIBUTION" in env:
        values["tile_attribution"] = env["ODOVIZ_TILES_ATTRIBUTION"] or None
    values.update(overrides)
    try:
        return Settings(**values)
    except ValidationError as e:
        problems = "; ".join(f"{ENV_NAMES.get(str(err['loc'][0]), err['loc'][0])}: {err['msg']}"
                             for err in e.errors())
        raise ConfError(f"invalid settings: {problems}") from None
