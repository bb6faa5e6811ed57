"""Folder "State" (a ``ViewerPanel``): save the tab in this browser's local storage, download it as
a file, import a file, offer "Restore last session" when the browser holds a saved state, and show
whether the tab changed since the last save.

Labels are a contract (tests, docs/viewer.md): button "Restore last session" (hidden until the
browser's storage answers with a state), buttons "Save" and "Download state", upload "Import
state", the indicator markdown and a message line. What a state holds and how it is put back is
view_state.py's (through ``tab.state()`` and ``tab.restore()``); this panel owns the widgets, the
local-storage round trip, the last saved state and two threads: the one-off storage probe at
connect and the :class:`Watcher` comparing the tab with the last save.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from odoviz_server.errors import ConfError
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.state import DOWNLOAD_NAME, NOT_SAVED, SAVED, STORAGE_KEY, SaveTracker, ViewerState

log = logging.getLogger(__name__)

#: How often the State folder compares the tab's state with the last save, seconds.
WATCH_PERIOD_S = 0.5
#: How long a new tab waits for the browser's local storage to answer, seconds.
STORAGE_TIMEOUT_S = 10.0


class StatePanel:
    """Folder "State" of one tab.

    Args:
        context: the tab's panel context (``context.tab`` saves and restores).
    """

    def __init__(self, context: PanelContext) -> None:
        self.tab = context.tab
        self.tracker = SaveTracker()
        self._stored: ViewerState | None = None
        gui = context.gui
        with gui.add_folder("State"):
            self.restore_saved = gui.add_button("Restore last session", visible=False,
                                                hint="load the files and settings saved in this browser")
            self.save_button = gui.add_button("Save", hint="keep this view, its files and settings in this browser")
            self.download = gui.add_button("Download state", hint="the same state as a JSON file")
            self.upload = gui.add_upload_button("Import state", mime_type="application/json",
                                                hint="restore a downloaded state file")
            self.indicator = gui.add_markdown(NOT_SAVED)
            self.message = gui.add_markdown("")
        self.save_button.on_click(lambda _: self._report_save())
        self.download.on_click(lambda _: self.download_state())
        self.restore_saved.on_click(lambda _: self.restore_last())
        self.upload.on_upload(lambda _: self.import_state(bytes(self.upload.value.content)))
        self.watcher = Watcher(self._watch)
        threading.Thread(target=self._probe_storage, name="odoviz-storage-probe", daemon=True).start()

    # -- the buttons -----------------------------------------------------------------------------
    def _report_save(self) -> None:
        self.save()

    def save(self) -> ViewerState:
        """The Save button: keep the state in this browser's local storage."""
        state = self.tab.state()
        self.tab.client.local_storage.set_item(STORAGE_KEY, state.to_json())
        self.tracker.mark_saved(state)
        self.show(SAVED)
        self.say(f"Saved in this browser at {time.strftime('%H:%M:%S')}.")
        return state

    def download_state(self) -> None:
        """The Download state button: the state as a JSON file."""
        text = self.tab.state().model_dump_json(indent=2)
        self.tab.client.send_file_download(DOWNLOAD_NAME, text.encode(), save_immediately=True)

    def import_state(self, content: bytes) -> None:
        """The Import state upload: restore a downloaded state file."""
        try:
            state = ViewerState.from_json(content)
        except ConfError as e:
            self.say(f"Could not import: {e.message}")
            return
        self._report("Imported", self.tab.restore(state))

    def restore_last(self) -> None:
        """The Restore last session button: the state this browser saved."""
        stored = self._stored
        if stored is None:
            return
        problems = self.tab.restore(stored)
        self.tracker.mark_saved(stored)
        self._report("Restored", problems)

    def show(self, indicator: str) -> None:
        if self.indicator.content != indicator:
            self.indicator.content = indicator

    def say(self, message: str) -> None:
        self.message.content = message

    # -- ViewerPanel -----------------------------------------------------------------------------
    def redraw(self) -> None:
        """Nothing to move: the watcher sees the change."""

    def layers_changed(self) -> None:
        """Nothing to show: the watcher sees the change."""

    def close(self) -> None:
        self.watcher.close()

    # -- internals -------------------------------------------------------------------------------
    def _report(self, verb: str, problems: list[str]) -> None:
        text = f"{verb} {len(self.tab.layers)} trajectories."
        self.say(text + ("" if not problems else " Problems: " + "; ".join(problems)))

    def _probe_storage(self) -> None:
        """On connect: offer "Restore last session" when this browser saved a state (never
        restore silently)."""
        try:
            text = self.tab.client.local_storage.get_item(STORAGE_KEY, timeout=STORAGE_TIMEOUT_S)
        except (RuntimeError, TimeoutError):
            return
        if not text or self.tab.closed:
            return
        try:
            stored = ViewerState.from_json(text)
        except ConfError as e:
            self.say(f"The state saved in this browser cannot be restored: {e.message}")
            return
        self._stored = stored
        self.tracker.mark_saved(stored)
        self.restore_saved.visible = True

    def _watch(self) -> None:
        if not self.tab.closed:
            self.show(self.tracker.indicator(self.tab.state()))


class Watcher:
    """A daemon thread calling ``tick()`` every ``period_s`` until :meth:`close` (the session ended)."""

    def __init__(self, tick: Callable[[], None], period_s: float = WATCH_PERIOD_S) -> None:
        self._stop = threading.Event()
        self._tick, self._period = tick, period_s
        self.thread = threading.Thread(target=self._run, name="odoviz-state-watch", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self._tick()
            except Exception:  # e.g. the client went away mid-update; close() ends the loop
                if self._stop.is_set():
                    return
                log.exception("viewer: state watcher tick failed")

    def close(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self.thread is not threading.current_thread():
            self.thread.join(timeout_s)
