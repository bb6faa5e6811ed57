"""The viser server behind one app's ``/viewer``: started on first use, stopped at app shutdown.

viser owns its socket and asyncio loop (docs/viser_notes.md §1), so it listens on the loopback interface at a
port the OS picks (``port=0``) and the FastAPI proxy (``proxy.py``) is the only way in. Each
connected browser tab is a viser client and gets its own :class:`~odoviz_server.viewer.session.Session`,
built in ``on_client_connect`` and dropped on disconnect. Parsed trajectories are shared through the
app's :class:`~odoviz_server.model.trajectory_store.TrajectoryStore`.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
from typing import TYPE_CHECKING

import viser

from odoviz_server.viewer.session import Session, ViewerContext

if TYPE_CHECKING:
    from viser import ClientHandle

log = logging.getLogger(__name__)

#: Only the proxy on this host talks to viser.
VISER_HOST = "127.0.0.1"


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
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        log.info("viewer: viser %s on %s:%d", viser.__version__, VISER_HOST, server.get_port())
        return server

    def _connect(self, client: ClientHandle) -> None:
        session = Session(client, self.context)
        with self._lock:
            if self._server is None:  # stopped while this client was connecting
                session.close()
                return
            self._sessions[client.client_id] = session

    def _disconnect(self, client: ClientHandle) -> None:
        with self._lock:
            session = self._sessions.pop(client.client_id, None)
        if session is not None:
            session.close()
