"""Accounts for a shared server: users with argon2 password hashes, API tokens, login sessions and
the auth mode (docs/auth.md). Core code: no FastAPI here; ``api/auth_routes.py`` is the HTTP edge.
"""

from __future__ import annotations

from odoviz_server.auth.errors import (
    AuthenticationRequired,
    AuthModeError,
    Forbidden,
    LoginFailed,
    LoginThrottled,
)
from odoviz_server.auth.gate import AuthGate, Identity
from odoviz_server.auth.login_limit import LoginLimiter
from odoviz_server.auth.mode import AuthMode, is_loopback, may_modify, mode_for_settings, resolve_mode
from odoviz_server.auth.store import ROLES, SESSION_TTL_S, User, UserStore, users_path

__all__ = ["ROLES", "SESSION_TTL_S", "AuthGate", "AuthMode", "AuthModeError", "AuthenticationRequired", "Forbidden",
           "Identity", "LoginFailed", "LoginLimiter", "LoginThrottled", "User", "UserStore", "is_loopback",
           "may_modify", "mode_for_settings", "resolve_mode", "users_path"]
