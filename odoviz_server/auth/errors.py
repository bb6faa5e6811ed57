"""Typed errors of the accounts layer (mapped to HTTP by their ``http_status`` like every OdovizError)."""

from __future__ import annotations

from odoviz_server.errors import OdovizError


class AuthenticationRequired(OdovizError):
    """The request carries no valid session cookie or API token (log in, or send ``Authorization: Bearer``)."""

    http_status = 401


class LoginFailed(OdovizError):
    """Wrong user name or password (the message never says which)."""

    http_status = 401


class Forbidden(OdovizError):
    """Logged in, but not allowed to do this (e.g. cancel another user's job without being an admin)."""

    http_status = 403


class AuthModeError(OdovizError):
    """The request needs accounts but the server runs with ``auth none`` (or the reverse)."""

    http_status = 409


class LoginThrottled(OdovizError):
    """Too many failed logins for this user name or from this address: wait ``retry_after`` seconds
    (answered 429 with ``Retry-After``; the password is not checked meanwhile)."""

    http_status = 429

    def __init__(self, retry_after: int) -> None:
        self.retry_after = retry_after
        super().__init__(f"too many failed logins for this user name or from this address: retry in {retry_after} s")

    def to_dict(self) -> dict[str, object]:
        return {**super().to_dict(), "retry_after": self.retry_after}
