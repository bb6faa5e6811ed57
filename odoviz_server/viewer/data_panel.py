"""Folder "Data" (a ``ViewerPanel``): browse the data root, load a file, list and remove what is loaded.

Labels are a contract (tests, docs/viewer.md): markdown of the current folder, dropdowns "Folder"
and "Trajectory file" (the files under the folder that a parser recognises, ``model/found.py``, each
shown with its parser and, once loaded, its pose count), text "Path", dropdown "Parser", button
"Load", the status markdown (``Drew N poses of … in T s.``, an error, ``Removed …``, then the
``Loaded:`` list), dropdown "Loaded" and button "Remove". The panel owns opening a file (path
confinement, the shared store, the memoised sampling steps) and saying how it went; drawing it is
the tab's ``add``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

from odoviz_server.curation.pipelines import cached_steps
from odoviz_server.errors import OdovizError
from odoviz_server.model.found import Found, find_trajectories, poses_by_path
from odoviz_server.paths import resolve_in_root
from odoviz_server.viewer.browse import HERE, list_folder, navigate
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.layers import TrajectoryLayer
from odoviz_server.viewer.panels import NONE_LOADED
from odoviz_server.viewer.widgets import set_value

NO_TRAJECTORIES = "(no trajectories found)"


class DataPanel:
    """Folder "Data" of one tab.

    Args:
        context: the tab's panel context.
        parsers: registered parser names ("auto" is added first).
    """

    def __init__(self, context: PanelContext, parsers: Sequence[str]) -> None:
        self.context, self.tab, self.root = context, context.tab, context.data_root
        self._lock = threading.RLock()
        self._listed: tuple[str, ...] = ()
        self._message = ""
        self.listing = list_folder(self.root, "")
        self.found = self._find("")
        self._choices: dict[str, str] = {}
        gui = context.gui
        with gui.add_folder("Data"):
            self.where = gui.add_markdown(self._where_text())
            self.folder = gui.add_dropdown("Folder", self.listing.folder_options(), initial_value=HERE,
                                           hint="open a sub-folder (.. goes up)")
            self.file = gui.add_dropdown("Trajectory file", self._file_options(),
                                         hint="a file under this folder that a parser recognises")
            self.path = gui.add_text("Path", initial_value=self._default_path(),
                                     hint="file to load, relative to the data root")
            self.parser = gui.add_dropdown("Parser", ("auto", *parsers), initial_value="auto")
            self.load_button = gui.add_button("Load", icon=None)
            self.status = gui.add_markdown("Loaded: none")
            self.loaded = gui.add_dropdown("Loaded", (NONE_LOADED,), disabled=True,
                                           hint="a loaded trajectory, to remove from the scene")
            self.remove_button = gui.add_button("Remove", disabled=True)
        self.folder.on_update(lambda _: self._open_folder())
        self.file.on_update(lambda _: self._pick_file())
        self.load_button.on_click(lambda _: self._load_clicked())
        self.remove_button.on_click(lambda _: self._remove_clicked())

    def load(self, relative: str, parser: str | None = None) -> TrajectoryLayer | None:
        """Open the data-root file ``relative`` (with ``parser``, None = auto-detect) and have the
        tab draw it; errors are shown here and as a notification, not raised."""
        started = time.perf_counter()
        try:
            path = resolve_in_root(self.root, relative)
            loaded = self.context.store.open(path, parser)
            steps = cached_steps(self.context.memo, loaded)
        except OdovizError as e:
            self._show_error(f"Could not load `{relative}`: {e.message}")
            return None
        with self.tab.lock:
            layer = self.tab.add(loaded, steps)
            if layer is not None:
                elapsed = time.perf_counter() - started
                self.show(f"Drew {len(loaded.trajectory)} poses of `{relative}` in {elapsed:.2f} s.")
        return layer

    def show(self, message: str | None = None) -> None:
        """List what is loaded under the Load button, after ``message`` (None: the last one)."""
        labels = tuple(layer.label for layer in self.tab.layers)
        self._message = self._message if message is None else message
        listed = "\n".join(f"- {label}" for label in labels) if labels else "none"
        head = f"{self._message}\n\n" if self._message else ""
        text = f"{head}Loaded: {listed}" if not labels else f"{head}Loaded:\n\n{listed}"
        if self.status.content != text:
            self.status.content = text
        options = labels or (NONE_LOADED,)
        if tuple(self.loaded.options) != options:
            self.loaded.options = options
        if self.loaded.value not in options:
            set_value(self.loaded, options[-1])
        self.loaded.disabled = self.remove_button.disabled = not labels
        self._listed = labels

    # -- ViewerPanel -----------------------------------------------------------------------------
    def layers_changed(self) -> None:
        """Keep the list current; say which trajectories went (whoever removed them); the
        Trajectory chooser now knows the pose counts of what was loaded."""
        labels = {layer.label for layer in self.tab.layers}
        gone = [label for label in self._listed if label not in labels]
        self.show(f"Removed {', '.join(gone)}." if gone else None)
        with self._lock:
            options = self._file_options()
            if tuple(self.file.options) != options:
                chosen = self._chosen_path()
                self.file.options = options
                self._select_path(chosen)

    def redraw(self) -> None:
        """Nothing drawn here."""

    def close(self) -> None:
        """No threads."""

    # -- internals -------------------------------------------------------------------------------
    def _show_error(self, message: str) -> None:
        with self.tab.lock:
            self.show(message)
        self.tab.client.add_notification("Load failed", message, color="red", auto_close_seconds=8.0)

    def _load_clicked(self) -> None:
        self.load_button.disabled = True
        try:
            parser = self.parser.value
            self.load(self.path.value.strip(), None if parser == "auto" else parser)
        finally:
            self.load_button.disabled = False

    def _remove_clicked(self) -> None:
        if self.loaded.value != NONE_LOADED:
            self.tab.remove(str(self.loaded.value))

    def _open_folder(self) -> None:
        choice = self.folder.value
        if choice == HERE:  # also what the reset below triggers: viser calls back synchronously
            return
        with self._lock:
            try:
                listing = list_folder(self.root, navigate(self.listing.folder, choice))
            except OdovizError as e:
                self.show(e.message)
                return
            self.listing = listing
            self.found = self._find(listing.folder)
            self.where.content = self._where_text()
            self.folder.options = listing.folder_options()
            set_value(self.folder, HERE)
            self.file.options = self._file_options()
            set_value(self.path, self._default_path())

    def _find(self, folder: str) -> Found:
        try:
            return find_trajectories(self.root, folder, self.context.store.registry,
                                     known_poses=poses_by_path(self.context.store.summaries()))
        except OdovizError:
            return Found(folder, ())

    def _pick_file(self) -> None:
        path = self._choices.get(str(self.file.value))
        if path is not None:
            set_value(self.path, path)

    def _file_options(self) -> tuple[str, ...]:
        """Labels of the found trajectories (pose counts of those loaded meanwhile refreshed)."""
        known = poses_by_path(self.context.store.summaries())
        folder = self.found.folder
        self._choices = {}
        for t in self.found.trajectories:
            label = type(t)(t.path, t.parser, t.dataset, known.get((t.path, t.parser), t.poses)).label(folder)
            self._choices[label] = t.path
        return tuple(self._choices) or (NO_TRAJECTORIES,)

    def _chosen_path(self) -> str | None:
        return self._choices.get(str(self.file.value))

    def _select_path(self, path: str | None) -> None:
        label = next((label for label, p in self._choices.items() if p == path), None)
        if label is not None and self.file.value != label:
            set_value(self.file, label)

    def _default_path(self) -> str:
        found = self.found.trajectories
        return found[0].path if found else ""

    def _where_text(self) -> str:
        more = " (more entries than shown)" if self.listing.truncated or self.found.truncated else ""
        count = len(self.found.trajectories)
        return f"Folder: `/{self.listing.folder}`{more}: {count} trajector{'y' if count == 1 else 'ies'} found"
