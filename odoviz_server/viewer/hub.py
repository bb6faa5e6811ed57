"""The viser server behind one app's ``/viewer``: started on first use, stopped at app shutdown.

viser owns its socket and asyncio loop (docs/viser_notes.md §1), so it listens on the loopback interface at a
port the OS picks (``port=0``) and the FastAPI proxy (``proxy.py``) is the only way in. Each
connected browser tab is a viser client and gets its own :class:`~odoviz_server.viewer.session.Session`,
built in ``on_client_connect`` and dropped on disconnect. Parsed trajectories are shared through the
app's :class:`~odoviz_server.model.trajectory_store.TrajectoryStore`.

Loopback is not private on a shared machine (every local account can connect to 127.0.0.1), so
viser also demands a per-hub secret: the proxy sends it in the :data:`KEY_HEADER` of its upstream
handshake, and a websocket without it is closed (1008) before any frame goes out and gets no
session (docs/auth.md). viser's HTTP side on that port serves only its own static client files.
"""

from __future__ import annotations

import contextlib
import hmac
import io
import logging
import secrets
import threading
import time
from typing import TYPE_CHECKING, Any

import viser

from odoviz_server.errors import OdovizError
from odoviz_server.viewer.deep_link import DeepLink, parse_link
from odoviz_server.viewer.session import Session, ViewerContext

if TYPE_CHECKING:
    from viser import ClientHandle

    from odoviz_server.auth import User

log = logging.getLogger(__name__)

#: Only the proxy on this host talks to viser.
VISER_HOST = "127.0.0.1"
#: The handshake header carrying the hub's secret (only the proxy knows it).
KEY_HEADER = "X-Odoviz-Viewer-Key"
#: The handshake header carrying the tab's deep link query (deep_link.py), set by the proxy.
LINK_HEADER = "X-Odoviz-Viewer-Link"
#: The handshake header carrying a one-time ticket for the tab's logged-in user (:meth:`ViewerHub.upstream_headers`).
USER_HEADER = "X-Odoviz-Viewer-User"
#: A ticket not claimed by a connection this soon is dropped (the proxy connects at once).
TICKET_TTL_S = 60.0


class ViewerHub:
    """One lazily started viser server and the sessions of its connected clients.

    Args:
        context: what sessions share (store, registry, data root, memo).
    """

    def __init__(self, context: ViewerContext) -> None:
        self.context = context
        self._server: viser.ViserServer | None = None
        self._lock = threading.Lock()
        self._sessions: dict[int, Session] = {}
        self._key = secrets.token_urlsafe(32)
        self._refused: set[int] = set()  # client ids closed for a missing key: never given a session
        self._tickets: dict[str, tuple[float, User]] = {}  # ticket -> (monotonic time issued, user)
        #: What a tab opened without a deep link shows (``odoviz serve`` on the demo sets the demo's).
        self.first_view = DeepLink()
        self._ws_layer: Any = None  # viser's websocket server (viser.infra.WebsockServer), once started

    @property
    def started(self) -> bool:
        """Whether the viser server is running."""
        return self._server is not None

    def port(self) -> int:
        """The loopback port viser listens on, starting it first if needed (blocks ~0.1 s then)."""
        with self._lock:
            if self._server is None:
                self._server = self._start()
            return self._server.get_port()

    def set_first_view(self, query: str) -> None:
        """Open tabs without a deep link on ``query`` (a deep link's query, deep_link.py).

        Raises:
            ConfError: the query does not parse.
        """
        self.first_view = parse_link(query)

    def upstream_headers(self, user: User | None = None) -> dict[str, str]:
        """Headers a connection to viser's port must send to be served (the proxy's handshake), and
        for a logged-in ``user`` a one-time ticket: the session made for that connection is theirs
        (its panels submit jobs as them). A ticket, not the name, so the session gets the very
        ``User`` the proxy authenticated (with its role)."""
        headers = {KEY_HEADER: self._key}
        if user is not None:
            ticket, now = secrets.token_urlsafe(16), time.monotonic()
            with self._lock:
                self._tickets = {t: v for t, v in self._tickets.items() if now - v[0] < TICKET_TTL_S}
                self._tickets[ticket] = (now, user)
            headers[USER_HEADER] = ticket
        return headers

    def sessions(self) -> dict[int, Session]:
        """A copy of client id -> session, for the connected clients."""
        with self._lock:
            return dict(self._sessions)

    def stop(self) -> None:
        """Close every session and stop viser (idempotent)."""
        with self._lock:
            server, self._server = self._server, None
            sessions, self._sessions = list(self._sessions.values()), {}
        for session in sessions:
            session.close()
        if server is not None:
            server.stop()

    # -- viser callbacks ------------------------------------------------------------------------
    def _start(self) -> viser.ViserServer:
        # viser prints a banner on stdout even with verbose=False; the CLI prints the one URL that matters.
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host=VISER_HOST, port=0, verbose=False)
        server.gui.configure_theme(show_share_button=False, control_width="large")
        # viser 1.1.1's websocket layer awaits these inline, after the handshake and before it
        # starts sending frames or reading messages: the one point to refuse a connection.
        self._ws_layer = server._websock_server
        self._ws_layer.on_client_connect(self._check_key)
        self._ws_layer.on_client_disconnect(lambda conn: self._refused.discard(conn.client_id))
        # viser listens from its constructor on: whoever connected before the check was attached
        # cannot be the proxy (it connects only after this returns), so they go.
        self._refused.update(self._ws_layer._live_connections)
        self._ws_layer.disconnect_all_clients()
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        log.info("viewer: viser %s on %s:%d", viser.__version__, VISER_HOST, server.get_port())
        return server

    async def _check_key(self, conn: Any) -> None:
        """Close a connection whose handshake lacks the key (runs on viser's event loop)."""
        live = self._ws_layer._live_connections.get(conn.client_id)
        request = getattr(live, "request", None)
        given = "" if request is None else request.headers.get(KEY_HEADER, "")
        if live is not None and hmac.compare_digest(given.encode(), self._key.encode()):
            return
        self._refused.add(conn.client_id)
        log.warning("viewer: refused a websocket to viser's port without the key (client %d)", conn.client_id)
        if live is not None:
            await live.close(1008, "connect through the server's /viewer")

    def _connect(self, client: ClientHandle) -> None:
        if client.client_id in self._refused:  # its first message slipped in before the close
            return
        link = self._link_of(client.client_id)
        session = Session(client, self.context, self._user_of(client.client_id))
        with self._lock:
            if self._server is None:  # stopped while this client was connecting
                session.close()
                return
            self._sessions[client.client_id] = session
        link = self.first_view if link.empty else link
        if not link.empty:
            # Loading parses files (seconds the first time): not on viser's event loop, which runs this.
            threading.Thread(target=session.open_link, args=(link,), name=f"viewer-link-{client.client_id}",
                             daemon=True).start()

    def _handshake_header(self, client_id: int, name: str) -> str:
        server = self._server
        live = None if server is None else server._websock_server._live_connections.get(client_id)
        request = getattr(live, "request", None)
        return "" if request is None else str(request.headers.get(name, ""))

    def _user_of(self, client_id: int) -> User | None:
        """The user whose ticket the proxy put in this client's handshake (claimed once), or None."""
        ticket = self._handshake_header(client_id, USER_HEADER)
        with self._lock:
            issued = self._tickets.pop(ticket, None) if ticket else None
        return None if issued is None else issued[1]

    def _link_of(self, client_id: int) -> DeepLink:
        """The deep link the proxy put in this client's handshake (:data:`LINK_HEADER`); empty when
        there is none or it does not parse (the tab then opens as without one)."""
        try:
            return parse_link(self._handshake_header(client_id, LINK_HEADER))
        except OdovizError as e:
            log.warning("viewer: ignored a deep link: %s", e.message)
            return DeepLink()

    def _disconnect(self, client: ClientHandle) -> None:
        with self._lock:
            session = self._sessions.pop(client.client_id, None)
        if session is not None:
            session.close()
