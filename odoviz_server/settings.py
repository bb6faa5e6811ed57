"""Server settings: where the data lives, where the cache goes, which plugin folders to load.

Read from the environment by :func:`settings_from_env` (the CLI passes its flags instead); the app
keeps its own :class:`Settings` on ``app.state`` and hands it out through ``api/deps.py``, so tests
build an app with whatever settings they need and never touch process-wide state.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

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
#: The resource limits (docs/limits.md): field -> variable. Byte sizes take K, M or G (x 1024^n) suffixes.
LIMIT_ENV_NAMES = {"max_body_bytes": "ODOVIZ_MAX_BODY_BYTES", "max_image_pixels": "ODOVIZ_MAX_IMAGE_PIXELS",
                   "max_parser_input_bytes": "ODOVIZ_MAX_PARSER_INPUT_BYTES",
                   "parser_input_bytes": "ODOVIZ_PARSER_INPUT_BYTES",
                   "memory_trajectory_bytes": "ODOVIZ_MEMORY_TRAJECTORY_BYTES",
                   "max_queued_jobs": "ODOVIZ_MAX_QUEUED_JOBS", "max_job_params_bytes": "ODOVIZ_MAX_JOB_PARAMS_BYTES"}
ENV_NAMES.update(LIMIT_ENV_NAMES)
DEFAULT_MAX_BODY_BYTES = 16 << 20  # request bodies are small JSON; a few MiB of indices at most
DEFAULT_MAX_IMAGE_PIXELS = 50_000_000  # 50 MP: ~150 MB as decoded RGB; cameras of the datasets are ~1-12 MP
DEFAULT_MAX_PARSER_INPUT_BYTES = 128 << 20  # parsers peak at up to ~9x their input in memory
DEFAULT_MEMORY_TRAJECTORY_BYTES = 512 << 20
DEFAULT_MAX_QUEUED_JOBS = 32
DEFAULT_MAX_JOB_PARAMS_BYTES = 64 << 10
#: Host/Origin checks and rate limits (docs/deploy.md): field -> variable.
SECURITY_ENV_NAMES = {"allowed_hosts": "ODOVIZ_ALLOWED_HOSTS", "allowed_origins": "ODOVIZ_ALLOWED_ORIGINS",
                      "rate_limits": "ODOVIZ_RATE_LIMITS"}
ENV_NAMES.update(SECURITY_ENV_NAMES)
#: Accounts (docs/auth.md): field -> variable.
AUTH_ENV_NAMES = {"auth": "ODOVIZ_AUTH", "force_no_auth": "ODOVIZ_FORCE_NO_AUTH",
                  "trusted_proxies": "ODOVIZ_TRUSTED_PROXIES"}
ENV_NAMES.update(AUTH_ENV_NAMES)
#: Where jobs run (docs/cluster.md): field -> variable.
EXECUTOR_ENV_NAMES = {"executor": "ODOVIZ_EXECUTOR", "ray_address": "ODOVIZ_RAY_ADDRESS"}
ENV_NAMES.update(EXECUTOR_ENV_NAMES)
#: Requests per user (or client address without accounts) on the expensive routes, in the ``limits``
#: package's notation ("N/second|minute|hour", several joined by ";"); "off" for none. Generous: a
#: person using the UI never meets them, a script flooding one route does (docs/deploy.md).
DEFAULT_RATE_LIMITS = {"load": "6000/minute", "match": "6000/minute", "reviews": "600/minute",
                       "job_submit": "120/minute"}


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
        executor: where jobs run: ``"local"`` (worker processes of this machine) or ``"ray"`` (the
            nodes of a Ray cluster, docs/cluster.md; needs ``odoviz-server[cluster]``).
        ray_address: the Ray cluster (``host:6379``, ``ray://host:10001`` or ``auto``: the one started
            on this machine); None = ``auto``. Used only with ``executor`` ``"ray"``.
        max_body_bytes: the largest request body (bytes) the server reads; more is refused with 413
            while it streams in (docs/limits.md, like every limit below).
        max_image_pixels: the most pixels (width x height, read from the file's header) an image
            may have to be decoded; larger ones are refused with 413 before decoding.
        max_parser_input_bytes: the largest file (and companion file) a parser is given, for every
            parser without its own limit; larger ones are refused with 413 before it reads.
        parser_input_bytes: parser name -> its own input limit (bytes), overriding the default.
        memory_trajectory_bytes: the bytes of numpy arrays the in-memory trajectory LRU may hold
            (besides ``memory_trajectories``); a trajectory larger than this is served from disk.
        max_queued_jobs: how many queued jobs one user (or, without accounts, everyone) may have.
        max_job_params_bytes: the largest job ``params`` (bytes of its JSON).
        allowed_hosts: the names a request's ``Host`` may carry (``*.example.org`` matches its
            subdomains, ``*`` any); the loopback names are always allowed. None: the loopback names,
            ``host`` and ``testserver`` (Starlette's test client; never a DNS name an attacker can
            point at the server), plus the machine's name when ``host`` is a wildcard address.
        allowed_origins: origins (``https://name[:port]``) besides the server's own whose browser
            pages may open websockets and send POST/PUT/PATCH/DELETE.
        rate_limits: route group (``load``, ``match``, ``reviews``, ``job_submit``) -> requests per
            user, e.g. ``"60/minute;5/second"`` or ``"off"``; groups not given keep their default.
        auth: ``"password"`` (every route but the login page needs a user), ``"none"`` (no accounts;
            the default in code, so tests and scripts work as before) or ``"auto"`` (what
            ``settings_from_env`` and ``odoviz serve`` use: password once a user exists, else none on
            loopback, else refused). Resolved by ``create_app`` (docs/auth.md).
        force_no_auth: allow ``auth`` none on a non-loopback ``host`` (a trusted network only).
        trusted_proxies: client addresses whose ``X-Forwarded-Proto: https`` marks a request as TLS
            (session cookies get ``Secure``): the reverse proxy in front of the server.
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
    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    max_body_bytes: int = Field(default=DEFAULT_MAX_BODY_BYTES, ge=1024)
    max_image_pixels: int = Field(default=DEFAULT_MAX_IMAGE_PIXELS, ge=1)
    max_parser_input_bytes: int = Field(default=DEFAULT_MAX_PARSER_INPUT_BYTES, ge=1)
    parser_input_bytes: dict[str, int] = Field(default_factory=dict)
    memory_trajectory_bytes: int = Field(default=DEFAULT_MEMORY_TRAJECTORY_BYTES, ge=0)
    max_queued_jobs: int = Field(default=DEFAULT_MAX_QUEUED_JOBS, ge=1)
    max_job_params_bytes: int = Field(default=DEFAULT_MAX_JOB_PARAMS_BYTES, ge=2)
    allowed_hosts: list[str] | None = None
    allowed_origins: list[str] = Field(default_factory=list)
    rate_limits: dict[str, str] = Field(default_factory=lambda: dict(DEFAULT_RATE_LIMITS))
    auth: Literal["auto", "none", "password"] = "none"
    force_no_auth: bool = False
    trusted_proxies: list[str] = Field(default_factory=lambda: ["127.0.0.1", "::1"])

    @field_validator("data_root", "state_dir")
    @classmethod
    def _expand(cls, value: Path) -> Path:
        return value.expanduser()

    @field_validator("allowed_hosts")
    @classmethod
    def _host_patterns(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return None
        patterns = [v.strip().lower() for v in value if v.strip()]
        for pattern in patterns:
            if "*" in pattern[1:] or (pattern.startswith("*") and pattern != "*" and not pattern.startswith("*.")):
                raise ValueError(f"{pattern!r}: a wildcard must be '*' or lead like '*.example.org'")
            if "/" in pattern or (":" in pattern and not pattern.startswith("[")):
                raise ValueError(f"{pattern!r}: give a host name without scheme or port ([::1] for IPv6)")
        return [p.strip("[]") for p in patterns]  # compared with Host names, whose brackets are dropped

    @field_validator("allowed_origins")
    @classmethod
    def _origins(cls, value: list[str]) -> list[str]:
        origins = [v.strip().lower().rstrip("/") for v in value if v.strip()]
        for origin in origins:
            scheme, _, rest = origin.partition("://")
            if scheme not in ("http", "https") or not rest or "/" in rest:
                raise ValueError(f"{origin!r}: an origin is http(s)://name[:port]")
        return origins

    @field_validator("rate_limits")
    @classmethod
    def _rate_limits(cls, value: dict[str, str]) -> dict[str, str]:
        from limits import parse_many  # only here: the rest of this module needs no third-party package

        unknown = sorted(set(value) - set(DEFAULT_RATE_LIMITS))
        if unknown:
            raise ValueError(f"unknown rate limit group(s) {unknown}; known: {sorted(DEFAULT_RATE_LIMITS)}")
        merged = {**DEFAULT_RATE_LIMITS, **{k: v.strip() for k, v in value.items()}}
        for group, text in merged.items():
            if text.lower() in ("off", "none"):
                merged[group] = "off"
                continue
            try:
                parse_many(text)
            except ValueError:
                raise ValueError(f"{group}: {text!r} is not a rate like '60/minute' or '5/second;100/hour'") from None
        return merged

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
        "executor": (env.get("ODOVIZ_EXECUTOR") or "local").strip().lower(),
        "ray_address": env.get("ODOVIZ_RAY_ADDRESS") or None,
    }
    tiles = env.get("ODOVIZ_TILES")
    if tiles is not None:
        values["tile_url"] = None if tiles.strip().lower() in ("", "off", "none") else tiles.strip()
        values["tile_attribution"] = env.get("ODOVIZ_TILES_ATTRIBUTION") or None
    elif "ODOVIZ_TILES_ATTRIBUTION" in env:
        values["tile_attribution"] = env["ODOVIZ_TILES_ATTRIBUTION"] or None
    values.update(_limits_from_env(env))
    values.update(_security_from_env(env))
    values.update(_auth_from_env(env))
    values.update(overrides)
    try:
        return Settings(**values)
    except ValidationError as e:
        problems = "; ".join(f"{ENV_NAMES.get(str(err['loc'][0]), err['loc'][0])}: {err['msg']}"
                             for err in e.errors())
        raise ConfError(f"invalid settings: {problems}") from None


def _limits_from_env(env: Mapping[str, str]) -> dict[str, Any]:
    """The limit fields set in ``env`` (:data:`LIMIT_ENV_NAMES`); byte counts may end in K, M or G,
    ``ODOVIZ_PARSER_INPUT_BYTES`` is ``name=size,name=size``. Raises ConfError naming the variable."""
    values: dict[str, Any] = {}
    for field_name, variable in LIMIT_ENV_NAMES.items():
        text = (env.get(variable) or "").strip()
        if not text:
            continue
        try:
            if field_name == "parser_input_bytes":
                pairs = [item.split("=", 1) for item in text.split(",") if item.strip()]
                values[field_name] = {name.strip(): byte_count(size) for name, size in pairs}
            else:
                values[field_name] = byte_count(text)
        except ValueError:
            raise ConfError(f"invalid settings: {variable}: not a count or name=size list: {text!r}") from None
    return values


def byte_count(text: str) -> int:
    """``"16M"`` -> 16777216: an integer with an optional K, M or G (powers of 1024) suffix; ValueError else."""
    text = text.strip().upper().removesuffix("B").removesuffix("I")
    scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(text[-1:], 1)
    return int(text[:-1] if scale > 1 else text) * scale


def _security_from_env(env: Mapping[str, str]) -> dict[str, Any]:
    """``ODOVIZ_ALLOWED_HOSTS`` and ``ODOVIZ_ALLOWED_ORIGINS`` (comma-separated) and
    ``ODOVIZ_RATE_LIMITS`` (``group=rate`` pairs separated by spaces, e.g.
    ``"load=60/minute job_submit=10/minute;100/day"``), where set. Raises ConfError naming the variable."""
    values: dict[str, Any] = {}
    for field_name in ("allowed_hosts", "allowed_origins"):
        text = env.get(SECURITY_ENV_NAMES[field_name])
        if text is not None and text.strip():
            values[field_name] = [item.strip() for item in text.split(",") if item.strip()]
    text = (env.get("ODOVIZ_RATE_LIMITS") or "").strip()
    if text:
        pairs = [item.split("=", 1) for item in text.split()]
        if any(len(pair) != 2 for pair in pairs):
            raise ConfError(f"invalid settings: ODOVIZ_RATE_LIMITS: not group=rate pairs: {text!r}")
        values["rate_limits"] = {group.strip(): rate.strip() for group, rate in pairs}
    return values


def _auth_from_env(env: Mapping[str, str]) -> dict[str, Any]:
    """``ODOVIZ_AUTH`` (default ``auto``: from the environment the server decides by its users and
    host), ``ODOVIZ_FORCE_NO_AUTH`` (1/true/yes) and ``ODOVIZ_TRUSTED_PROXIES`` (comma-separated)."""
    values: dict[str, Any] = {"auth": (env.get("ODOVIZ_AUTH") or "auto").strip().lower()}
    force = (env.get("ODOVIZ_FORCE_NO_AUTH") or "").strip().lower()
    if force:
        values["force_no_auth"] = force in ("1", "true", "yes", "on")
    proxies = env.get("ODOVIZ_TRUSTED_PROXIES")
    if proxies is not None:
        values["trusted_proxies"] = [p.strip() for p in proxies.split(",") if p.strip()]
    return values
