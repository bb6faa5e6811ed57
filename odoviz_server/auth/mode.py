"""Which auth mode a server runs in, and who may change a job.

Modes (docs/auth.md, docs/decisions.md):

* ``password``: every route but the login page needs a user (session cookie or API token).
* ``none``: no accounts (one person on their own machine); refused on a non-loopback host unless forced.
* ``auto`` (what ``odoviz serve`` uses when ``--auth`` is not given): ``password`` as soon as one user
  exists in the state folder; ``none`` when there is none and the host is loopback; refused otherwise.
"""

from __future__ import annotations

import ipaddress
from typing import Literal

from odoviz_server.auth.store import User, UserStore, users_path
from odoviz_server.errors import ConfError
from odoviz_server.settings import Settings

AuthMode = Literal["none", "password"]


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the server on this machine (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


def resolve_mode(requested: str, host: str, has_users: bool, force_no_auth: bool = False) -> AuthMode:
    """The effective mode for ``requested`` ("auto", "none" or "password") on ``host``.

    Raises:
        ConfError: ``none`` (asked for, or what ``auto`` would pick) on a non-loopback host without
            ``force_no_auth``: anyone who reaches the port could read the data and run jobs.
    """
    if requested == "password" or (requested == "auto" and has_users):
        return "password"
    if requested not in ("auto", "none"):
        raise ConfError(f"auth: {requested!r} is not one of auto, none, password")
    if is_loopback(host) or force_no_auth:
        return "none"
    if requested == "auto":
        raise ConfError(f"serving on {host} with no user accounts: add one with `odoviz users add NAME --role admin` "
                        "(then it asks for a login), or pass --auth none --force-no-auth to serve without accounts")
    raise ConfError(f"--auth none on host {host} (not loopback) lets anyone who reaches the port read the data and "
                    "run jobs; use --auth password, or add --force-no-auth if this network is trusted")


def may_modify(user: User | None, submitted_by: str | None) -> bool:
    """Whether ``user`` may cancel or delete a job submitted by ``submitted_by``. ``user`` None means
    auth is off (everyone may); an admin may change any job; a user only their own (a job with no
    submitter, from before accounts or the local CLI, only an admin)."""
    if user is None or user.is_admin:
        return True
    return submitted_by is not None and submitted_by == user.name


def mode_for_settings(settings: Settings) -> AuthMode:
    """:func:`resolve_mode` for ``settings`` (auth, host, force_no_auth) and the users in its state
    folder: what ``create_app`` will choose, for ``odoviz serve`` to check before it starts anything."""
    path = users_path(settings.state_dir)
    has_users = False
    if settings.auth != "none" and path.is_file():
        store = UserStore(path)
        try:
            has_users = store.has_users()
        finally:
            store.close()
    return resolve_mode(settings.auth, settings.host, has_users, settings.force_no_auth)
