"""The viewer's GUI folders, one class each, built on one client's ``client.gui``.

Labels are a contract (tests, docs/viewer.md): folder "Data" (markdown of the current folder,
dropdowns "Folder", "File", text "Path", dropdown "Parser", button "Load", markdown of what is
loaded, dropdown "Loaded" and button "Remove"), folder "Time on z" (dropdown "Mode", slider "Rate"), folder "Sampling" (dropdown
"Trajectory", sliders "Every m", "Every deg", markdown "Sampled: N of M poses"), folder "Selection"
(dropdown "Camera", checkbox "Pin", buttons "Previous", "Next", markdown table, images "Image" and
"Mini-map"). Panels hold widgets only; what a change means is the session's business,
reached through the callbacks they are given.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.tiles import TileSource
from odoviz_server.viewer.browse import HERE, list_folder, navigate
from odoviz_server.viewer.minimap import Minimap

MODES = ("time", "index", "flat", "altitude")
NO_FILES = "(no files)"
NONE_LOADED = "(none)"
#: The "Every deg" slider's top value stands for ∞ (never sample by heading).
DEG_INFINITY = 180.0
NO_CAMERA = "(no images)"
#: (width, height) of the selection's mini-map, pixels.
MINIMAP_SIZE = (256, 256)
IDLE_SELECTION = "Click a pose marker (or near a trajectory) to see its details here."


class DataPanel:
    """Folder "Data": browse the data root and load a file.

    Args:
        gui: the client's GUI API.
        root: the data root.
        parsers: registered parser names ("auto" is added first).
        on_load: called with (path relative to the root, parser name or None) when Load is pressed.
        on_remove: called with the label chosen in "Loaded" when Remove is pressed.
    """

    def __init__(self, gui: Any, root: Path, parsers: Sequence[str],
                 on_load: Callable[[str, str | None], object], on_remove: Callable[[str], object]) -> None:
        self.root, self.on_load = root, on_load
        self._lock = threading.RLock()
        self.listing = list_folder(root, "")
        with gui.add_folder("Data"):
            self.where = gui.add_markdown(self._where_text())
            self.folder = gui.add_dropdown("Folder", self.listing.folder_options(), initial_value=HERE,
                                           hint="open a sub-folder (.. goes up)")
            self.file = gui.add_dropdown("File", self._file_options(), hint="a trajectory file of this folder")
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
        self.load_button.on_click(lambda _: self._load())
        self.remove_button.on_click(lambda _: None if self.loaded.value == NONE_LOADED
                                    else on_remove(str(self.loaded.value)))

    def show_loaded(self, labels: Sequence[str], message: str = "") -> None:
        """Show what is loaded (and a status line, e.g. an error) under the Load button."""
        listed = "\n".join(f"- {label}" for label in labels) if labels else "none"
        head = f"{message}\n\n" if message else ""
        self.status.content = f"{head}Loaded: {listed}" if not labels else f"{head}Loaded:\n\n{listed}"
        options = tuple(labels) or (NONE_LOADED,)
        if tuple(self.loaded.options) != options:
            self.loaded.options = options
        if self.loaded.value not in options:
            self.loaded.value = options[-1]
        self.loaded.disabled = self.remove_button.disabled = not labels

    def _open_folder(self) -> None:
        choice = self.folder.value
        if choice == HERE:  # also what the reset below triggers: viser calls back synchronously
            return
        with self._lock:
            try:
                listing = list_folder(self.root, navigate(self.listing.folder, choice))
            except OdovizError as e:
                self.show_loaded([], e.message)
                return
            self.listing = listing
            self.where.content = self._where_text()
            self.folder.options = listing.folder_options()
            self.folder.value = HERE
            self.file.options = self._file_options()
            self.path.value = self._default_path()

    def _pick_file(self) -> None:
        name = self.file.value
        if name != NO_FILES:
            self.path.value = self.listing.file_path(name)

    def _load(self) -> None:
        self.load_button.disabled = True
        try:
            parser = self.parser.value
            self.on_load(self.path.value.strip(), None if parser == "auto" else parser)
        finally:
            self.load_button.disabled = False

    def _file_options(self) -> tuple[str, ...]:
        return self.listing.files or (NO_FILES,)

    def _default_path(self) -> str:
        files = self.listing.files
        return self.listing.file_path(files[0]) if files else ""

    def _where_text(self) -> str:
        more = " (more entries than shown)" if self.listing.truncated else ""
        return f"Folder: `/{self.listing.folder}`{more}"


class TimePanel:
    """Folder "Time on z": ``on_change(mode, rate)`` whenever the mode or the rate changes."""

    def __init__(self, gui: Any, on_change: Callable[[str, float], None], rate: float = 0.5) -> None:
        with gui.add_folder("Time on z"):
            self.mode = gui.add_dropdown("Mode", MODES, initial_value="time",
                                         hint="lift poses by time, by index, not at all, or show altitude")
            self.rate = gui.add_slider("Rate", min=0.0, max=5.0, step=0.01, initial_value=rate,
                                       hint="metres of lift per second (time) or per pose (index)")
        for handle in (self.mode, self.rate):
            handle.on_update(lambda _: on_change(str(self.mode.value), float(self.rate.value)))


class SamplingPanel:
    """Folder "Sampling": the active trajectory's adaptive sampling thresholds and count.

    ``on_change(every_m, every_deg)`` follows the sliders (∞ for the top "Every deg" value);
    ``on_activate(label)`` follows the "Trajectory" dropdown.
    """

    def __init__(self, gui: Any, on_change: Callable[[float, float], None],
                 on_activate: Callable[[str], None]) -> None:
        self._quiet = False
        with gui.add_folder("Sampling"):
            self.trajectory = gui.add_dropdown("Trajectory", (NONE_LOADED,), disabled=True,
                                               hint="the loaded trajectory these settings apply to")
            self.every_m = gui.add_slider("Every m", min=0.5, max=50.0, step=0.5, initial_value=10.0,
                                          hint="keep a pose every this many metres (τ_d)")
            self.every_deg = gui.add_slider("Every deg", min=1.0, max=DEG_INFINITY, step=1.0,
                                            initial_value=DEG_INFINITY,
                                            hint=f"... or after this much turning (τ_θ); {DEG_INFINITY:g} = never")
            self.count = gui.add_markdown("Sampled: —")

        def changed(_: Any) -> None:
            if not self._quiet:
                deg = float(self.every_deg.value)
                on_change(float(self.every_m.value), math.inf if deg >= DEG_INFINITY else deg)

        self.every_m.on_update(changed)
        self.every_deg.on_update(changed)
        self.trajectory.on_update(lambda _: None if self._quiet else on_activate(str(self.trajectory.value)))

    def show(self, labels: Sequence[str], active: str, every_m: float, every_deg: float) -> None:
        """Point the panel at trajectory ``active`` with these thresholds, without calling back."""
        self._quiet = True
        try:
            self.trajectory.options = tuple(labels) or (NONE_LOADED,)
            self.trajectory.value = active
            self.trajectory.disabled = not labels
            self.every_m.value = min(max(every_m, 0.5), 50.0)
            self.every_deg.value = DEG_INFINITY if math.isinf(every_deg) else min(max(every_deg, 1.0), DEG_INFINITY)
        finally:
            self._quiet = False

    def show_count(self, sampled: int, total: int, every_m: float, every_deg: float) -> None:
        deg = "∞" if math.isinf(every_deg) else f"{every_deg:g}"
        self.count.content = f"Sampled: {sampled} of {total} poses (every {every_m:g} m / {deg}°)"


class SelectionPanel:
    """Folder "Selection": dropdown "Camera" (the selected trajectory's cameras), checkbox "Pin",
    buttons "Previous" / "Next", the selected pose's details, its image and the "Mini-map" (the
    trajectory's ground track, north up, the pose marked with its heading; on map tiles from
    ``tiles`` when they can be fetched and the track is lon/lat).

    Callbacks are attached by :meth:`bind`, after the session exists.
    """

    def __init__(self, gui: Any, tiles: TileSource | None = None, attribution: str | None = None) -> None:
        self._quiet = False
        self._maps: dict[Any, Minimap] = {}
        self._tiles, self._attribution = tiles, attribution
        self._shown: tuple[Any, int, float | None] | None = None
        with gui.add_folder("Selection"):
            self.camera = gui.add_dropdown("Camera", (NO_CAMERA,), disabled=True,
                                           hint="whose image the panel shows")
            self.pin = gui.add_checkbox("Pin", initial_value=False,
                                        hint="keep this selection: clicks in the scene do not change it")
            self.previous = gui.add_button("Previous", hint="the previous pose (hotkey P)")
            self.next = gui.add_button("Next", hint="the next pose (hotkey N)")
            self.details = gui.add_markdown(IDLE_SELECTION)
            self.image = gui.add_image(np.full((48, 64, 3), 200, np.uint8), label="Image", format="jpeg",
                                       visible=False)
            self.minimap = gui.add_image(np.full((8, 8, 3), 245, np.uint8), label="Mini-map", format="png",
                                         visible=False)

    def bind(self, on_step: Callable[[int], object], on_pin: Callable[[bool], object],
             on_camera: Callable[[str | None], object]) -> None:
        """``on_step(±1)`` for Previous/Next, ``on_pin(pinned)``, ``on_camera(name or None)``."""
        self.previous.on_click(lambda _: on_step(-1))
        self.next.on_click(lambda _: on_step(1))
        self.pin.on_update(lambda _: None if self._quiet else on_pin(bool(self.pin.value)))

        def camera_changed(_: Any) -> None:
            if not self._quiet:
                value = str(self.camera.value)
                on_camera(None if value == NO_CAMERA else value)

        self.camera.on_update(camera_changed)

    def show(self, markdown: str, image: np.ndarray | None) -> None:
        self.details.content = markdown
        if image is None:
            self.image.visible = False
        else:
            self.image.image = image
            self.image.visible = True

    def show_cameras(self, cameras: Sequence[str], chosen: str | None) -> None:
        """Offer ``cameras`` with ``chosen`` picked, without calling back."""
        self._quiet = True
        try:
            options = tuple(cameras) or (NO_CAMERA,)
            if tuple(self.camera.options) != options:
                self.camera.options = options
            value = chosen if chosen in options else options[0]
            if self.camera.value != value:
                self.camera.value = value
            self.camera.disabled = not cameras
        finally:
            self._quiet = False

    def show_pinned(self, pinned: bool) -> None:
        """Tick or clear "Pin" without calling back."""
        self._quiet = True
        try:
            if bool(self.pin.value) != pinned:
                self.pin.value = pinned
        finally:
            self._quiet = False

    def show_minimap(self, key: Any, xy: Callable[[], np.ndarray], lonlat: bool, pose: int,
                     heading_deg: float | None) -> None:
        """Mark ``pose`` on the track ``key`` names; ``xy()`` (N, 2) is called only the first time a
        key is seen (the track is drawn once and cached, see :class:`~odoviz_server.viewer.minimap.Minimap`)."""
        track = self._maps.get(key)
        if track is None:
            track = self._maps[key] = Minimap(xy(), MINIMAP_SIZE, lonlat=lonlat, tiles=self._tiles,
                                              attribution=self._attribution,
                                              on_ready=lambda: self._tiles_arrived(key))
        self._shown = (key, pose, heading_deg)
        self.minimap.image = track.render(pose, heading_deg)
        self.minimap.visible = True

    def _tiles_arrived(self, key: Any) -> None:
        """Show the tiled map at once if its track is still the one on screen."""
        shown, track = self._shown, self._maps.get(key)
        if shown is not None and shown[0] == key and track is not None and self.minimap.visible:
            self.minimap.image = track.render(shown[1], shown[2])

    def forget_minimaps(self) -> None:
        self._maps.clear()
        self._shown = None

    def clear(self) -> None:
        self._shown = None
        self.details.content = IDLE_SELECTION
        self.image.visible = False
        self.minimap.visible = False
