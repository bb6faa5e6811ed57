"""Who a request is: the one place a bearer token or a session cookie value becomes a :class:`User`.

The HTTP edge (``api/auth_routes.py``) reads the header and the cookie and asks :meth:`AuthGate.identify`;
the viewer's websocket goes through the same call, so there is one rule for every way in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from odoviz_server.auth.errors import AuthenticationRequired
from odoviz_server.auth.login_limit import LoginLimiter
from odoviz_server.auth.mode import AuthMode
from odoviz_server.auth.store import User, UserStore


@dataclass(frozen=True)
class Identity:
    """A known user and how they proved it (``via``: ``"token"`` or ``"session"``)."""

    user: User
    via: str


@dataclass
class AuthGate:
    """The auth mode of one app and, in ``password`` mode, its user store.

    Args:
        mode: ``"none"`` (nobody is identified, everything is allowed) or ``"password"``.
        store: the user store (required in ``password`` mode).
        trusted_proxies: client addresses whose ``X-Forwarded-Proto`` is believed.
        login_limiter: the budgets of login attempts per user name and client address.
    """

    mode: AuthMode
    store: UserStore | None = None
    trusted_proxies: frozenset[str] = field(default_factory=frozenset)
    login_limiter: LoginLimiter = field(default_factory=LoginLimiter)

    def __post_init__(self) -> None:
        if self.mode == "password" and self.store is None:
            raise ValueError("password mode needs a user store")

    def identify(self, authorization: str | None, session_id: str | None) -> Identity | None:
        """The user behind an ``Authorization`` header value and/or a session cookie value.

        A bearer token wins over the cookie (scripts may share a browser's cookie jar).

        Returns:
            None when neither is given, the session is unknown or expired, or the mode is ``none``.
        Raises:
            AuthenticationRequired: an ``Authorization`` header that is not a valid bearer token (a
                script should hear that its token is wrong, not be treated as logged out).
        """
        if self.mode == "none" or self.store is None:
            return None
        if authorization:
            scheme, _, token = authorization.strip().partition(" ")
            if scheme.lower() != "bearer" or not token.strip():
                raise AuthenticationRequired("Authorization: send 'Bearer <token>' (make one with `odoviz users token`)")
            user = self.store.user_for_token(token.strip())
            if user is None:
                raise AuthenticationRequired("invalid or revoked API token")
            return Identity(user, "token")
        if session_id:
            user = self.store.user_for_session(session_id)
            return None if user is None else Identity(user, "session")
        return None

    def is_tls(self, scheme: str, client_host: str | None, forwarded_proto: str | None) -> bool:
        """Whether the request came over TLS: an https/wss scheme, or ``X-Forwarded-Proto: https``
        from a trusted proxy (the first value, as the proxy nearest the client set it)."""
        if scheme in ("https", "wss"):
            return True
        if client_host is None or client_host not in self.trusted_proxies or not forwarded_proto:
            return False
        return forwarded_proto.split(",")[0].strip().lower() == "https"
