"""One browser tab's viewer: its model, its panels, and the events between them.

A :class:`Session` is built when a viser client connects and dropped when it disconnects. It holds
the tab's model (the :class:`~odoviz_server.viewer.tab.Tab` protocol: layers, active layer, time on
z, origin and sizes, selection), builds the tab's folders as ``ViewerPanel`` s from one
``PanelContext`` (its own first, then the plugins', then State), and after every change tells the
panels (``layers_changed``, ``redraw``, ``selection_changed``, ``close``); it routes scene clicks
to the selection. It draws only through ``client.scene`` and ``client.gui``, so tabs never see each
other's trajectories or panels; the trajectories themselves are the store's shared, read-only
objects (never copied per tab). viser runs callbacks on its thread pool, possibly several at once,
so every state change holds the session's lock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore
from odoviz_server.registry import Registry
from odoviz_server.viewer import view_state
from odoviz_server.viewer.animate_panel import AnimatePanel
from odoviz_server.viewer.curation_panel import CurationPanel
from odoviz_server.viewer.data_panel import DataPanel
from odoviz_server.viewer.deep_link import DeepLink, open_link
from odoviz_server.viewer.extensions import PanelContext, ViewerPanel, start_panels, tell
from odoviz_server.viewer.geometry import ViewOffsets
from odoviz_server.viewer.layers import TrajectoryLayer, View, sizes_for, warm_up
from odoviz_server.viewer.offsets_panel import OffsetsPanel
from odoviz_server.viewer.panel_jobs import PanelJobs
from odoviz_server.viewer.panels import SamplingPanel, TimePanel
from odoviz_server.viewer.picking import nearest_drawn_pose
from odoviz_server.viewer.playback import step_pose
from odoviz_server.viewer.scene_panel import ScenePanel, scene_extent
from odoviz_server.viewer.selection_panel import SelectionPanel
from odoviz_server.viewer.state import ViewerState
from odoviz_server.viewer.state_panel import StatePanel
from odoviz_server.viewer.tab import STEP_OVER
from odoviz_server.viewer.tiles import TileSource

if TYPE_CHECKING:
    from viser import ClientHandle, SceneClickEvent

    from odoviz_server.auth import User
    from odoviz_server.curation.sampling import Steps
    from odoviz_server.jobs.runner import JobRunner

#: A scene click this soon after a marker click is the same click (viser sends both).
CLICK_DEBOUNCE_S = 0.5


@dataclass(frozen=True)
class ViewerContext:
    """What all sessions of one app share."""

    store: TrajectoryStore
    registry: Registry
    data_root: Path
    memo: Memo
    tiles: TileSource | None = None
    tile_attribution: str | None = None
    jobs: JobRunner | None = None


class Session:
    """The viewer of one connected client (browser tab); implements the ``Tab`` protocol.

    Args:
        client: the viser client; its ``gui`` and ``scene`` are this session's alone.
        context: the app's store, registry, data root and memo.
        user: who opened the tab (the proxy's authenticated user; None without accounts): jobs its
            panels submit are theirs (viewer/panel_jobs.py).
    """

    def __init__(self, client: ClientHandle, context: ViewerContext, user: User | None = None) -> None:
        self.client, self.context, self.user = client, context, user
        self.lock = threading.RLock()
        self.layers: list[TrajectoryLayer] = []
        self.active: TrajectoryLayer | None = None
        self.view = View()
        self.origin: np.ndarray | None = None
        self.sizes: tuple[float, float] | None = None
        self.closed = False
        self.pinned = False
        self.camera_name: str | None = None
        self.step_over = STEP_OVER[0]
        self._slots = 0
        self._last_marker_pick = 0.0
        self.builtin_panels: dict[str, ViewerPanel] = {}
        self.plugin_panels: dict[str, ViewerPanel] = {}
        shared = self.panel_context = self._panel_context()
        if user is not None:  # with accounts: whose tab this is (its jobs are theirs); logging out is on /
            client.gui.add_markdown(f"Logged in as **{_markdown_escape(user.name)}** · [account](/)")
        # The folders in the order the GUI shows them, each a ViewerPanel of the one context plugins get.
        self.data = DataPanel(shared, sorted(context.registry.parsers))
        self.time = TimePanel(shared)
        self.sampling = SamplingPanel(shared)
        self.selection = SelectionPanel(shared, context.tiles, context.tile_attribution)
        self.offsets_panel = OffsetsPanel(shared)
        self.scene_panel = ScenePanel(shared)
        self.curation = CurationPanel(shared)
        client.scene.on_click()(self._scene_click)
        # Shaders compile while the user browses the data root, not after the first Load (layers.warm_up).
        self._warm_up = warm_up(client.scene)
        self.animate = AnimatePanel(shared)
        self.plugin_panels = start_panels(context.registry.viewer_panels, shared)
        self.state_panel = StatePanel(shared)
        self.builtin_panels.update({
            "data": self.data, "time": self.time, "sampling": self.sampling, "selection": self.selection,
            "offsets": self.offsets_panel, "scene": self.scene_panel, "curation": self.curation,
            "animate": self.animate, "state": self.state_panel})

    def _panel_context(self) -> PanelContext:
        client = self.client
        return PanelContext(
            client.gui, client.scene, self.layers_active_first, self.context.data_root, self.context.store,
            self.context.memo, lambda title, message: client.add_notification(title, message, auto_close_seconds=8.0),
            client.send_file_download, self.lock, self.load, self.activate, self.resample,
            None if self.context.jobs is None else PanelJobs(self.context.jobs, self.user, self.context.registry),
            tab=self, user=self.user)

    # -- the model, read (Tab) -------------------------------------------------------------------
    def layers_active_first(self) -> list[TrajectoryLayer]:
        """The loaded layers, the active one (the one the folders edit) first."""
        with self.lock:
            return sorted(self.layers, key=lambda layer: layer is not self.active)

    def extent(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(low (3,), high (3,)) around every drawn layer, scene metres; None when nothing is drawn."""
        return scene_extent([la.extent_m() for la in self.layers])

    def selected(self) -> tuple[TrajectoryLayer | None, int | None]:
        """(layer, pose) of the selection, else (active layer, None)."""
        for layer in self.layers:
            if layer.selected is not None:
                return layer, layer.selected
        return self.active, None

    def sequence(self, layer: TrajectoryLayer) -> np.ndarray:
        """(K,) the poses stepping goes over: the sampled ones, or every valid one."""
        if self.step_over == "all":
            return np.flatnonzero(layer.loaded.trajectory.valid)
        return layer.sampled

    # -- layers (Data, Time on z, Sampling, Offsets) -----------------------------------------------
    def load(self, relative: str, parser: str | None = None) -> TrajectoryLayer | None:
        """Load the data-root file ``relative`` and draw it, as the Data folder's Load button does;
        errors are shown in the tab, not raised."""
        return self.data.load(relative, parser)

    def add(self, loaded: LoadedTrajectory, steps: Steps) -> TrajectoryLayer | None:
        """Draw ``loaded`` as a new layer and make it the active one. The first layer sets the
        scene's origin (its centre) and automatic sizes."""
        with self.lock:
            if self.closed:
                return None
            layer = TrajectoryLayer(self.client.scene, self._slots, loaded, steps, self._pick)
            self._slots += 1
            origin = layer.place(self.view, self.origin)
            self.origin = origin if self.origin is None else self.origin
            if self.sizes is None:
                low, high = layer.extent_m()
                self.sizes = sizes_for(float(np.max(high - low)))
            layer.draw(*self.sizes)
            for handle in self._warm_up:
                handle.remove()
            self._warm_up = []
            self.layers.append(layer)
            self.active = layer
            self._tell("layers_changed")
        return layer

    def remove(self, label: str) -> bool:
        """Take trajectory ``label`` out of the scene (its parsed data stays in the shared store).
        A match involving it, its selection and a replay over it go too (the panels see it gone);
        the next load after the last removal is framed and re-centred as a first one. Returns
        whether it was loaded."""
        with self.lock:
            layer = self._layer(label)
            if layer is None or self.closed:
                return False
            layer.remove()
            self.layers.remove(layer)
            if not self.layers:
                self.active = self.origin = self.sizes = None
            elif layer is self.active:
                self.active = self.layers[-1]
            self._tell("layers_changed")
        return True

    def clear(self) -> None:
        """Remove every layer and forget the origin, sizes and slot numbers."""
        with self.lock:
            for layer in self.layers:
                layer.remove()
            self.layers.clear()
            self.active, self.origin, self.sizes, self._slots = None, None, None, 0
            if not self.closed:
                self._tell("layers_changed")

    def set_view(self, mode: str, rate: float) -> None:
        """Time on z: place every trajectory again and move the existing handles."""
        with self.lock:
            self.view = View(mode, rate)
            self._redraw(self.layers)

    def resample(self, every_m: float, every_deg: float) -> None:
        """Adaptive sampling of the active trajectory with new thresholds (the sliders moved)."""
        with self.lock:
            if self.active is None:
                return
            self.active.resample(every_m, every_deg)
            self._tell("layers_changed")

    def activate(self, label: str) -> None:
        """Make the trajectory shown as ``label`` the one the Sampling and Offsets folders edit."""
        with self.lock:
            layer = self._layer(label)
            if layer is not None:
                self.active = layer
                self._tell("layers_changed")

    def set_offsets(self, offsets: ViewOffsets, label: str | None = None) -> None:
        """Place trajectory ``label`` (None: the active one) with ``offsets`` (rotations snapped to
        45°) and move its drawn handles at once."""
        with self.lock:
            layer = self._layer(label)
            if layer is None or self.closed:
                return
            layer.offsets = offsets.snapped()
            self._redraw([layer])

    # -- selection (Selection, Animate) ----------------------------------------------------------
    def select(self, layer: TrajectoryLayer, pose: int) -> None:
        """Select pose position ``pose`` of ``layer``: highlight it; the Selection folder shows it."""
        with self.lock:
            if self.closed:
                return
            for other in self.layers:
                other.select(pose if other is layer else None)
            self._tell("selection_changed")

    def step(self, delta: int, wrap: bool = False) -> int | None:
        """Select the pose ``delta`` places from the selected one along :meth:`sequence` (the
        selected trajectory, else the active one); clamped at the ends unless ``wrap``. Returns the
        pose selected, or None when there is nothing to step over."""
        with self.lock:
            if self.closed:
                return None
            layer, current = self.selected()
            pose = None if layer is None else step_pose(self.sequence(layer), current, delta, wrap)
            if layer is None or pose is None:
                return None
            self.select(layer, pose)
        return pose

    def set_pinned(self, pinned: bool) -> None:
        """Pin (clicks in the scene keep the selection) or unpin."""
        with self.lock:
            self.pinned = bool(pinned)
            self._tell("selection_changed")

    def set_camera(self, name: str | None) -> None:
        """Show the selected pose's image from camera ``name`` (None: the trajectory's default)."""
        with self.lock:
            self.camera_name = name
            self._tell("selection_changed")

    def set_step_over(self, step_over: str) -> None:
        """Step over the sampled poses ("sampled") or every valid pose ("all")."""
        with self.lock:
            self.step_over = step_over if step_over in STEP_OVER else STEP_OVER[0]
            self._tell("selection_changed")

    def open_link(self, link: DeepLink) -> list[str]:
        """Open a deep link (or the demo's first view): its time on z, its files, then frame them
        all obliquely (the first load framed only the first). Returns the files that did not load."""
        failed = open_link(self, link)
        with self.lock:
            if not self.closed and len(self.layers) > 1:
                self.scene_panel.preset_view("oblique")
        return failed

    # -- save, restore, close ------------------------------------------------------------------------
    def state(self) -> ViewerState:
        """What this tab would save now."""
        return view_state.capture(self, self.builtin_panels.values())

    def restore(self, state: ViewerState) -> list[str]:
        """Replace what this tab shows by ``state``; returns the problems met."""
        return view_state.restore(self, self.builtin_panels.values(), state)

    def close(self) -> None:
        """Forget everything (the client has gone); late callbacks then do nothing. Panels close
        without the lock held, so one can join a thread that is waiting for it."""
        with self.lock:
            self.closed = True
        self._tell("close")
        self.clear()

    # -- internals -------------------------------------------------------------------------------
    def _tell(self, event: str) -> None:
        """Tell the built-in panels, then the plugins' (which then see the built-ins' changes)."""
        tell(self.builtin_panels, event)
        tell(self.plugin_panels, event)

    def _redraw(self, layers: list[TrajectoryLayer]) -> None:
        """Place ``layers`` again for the view and their offsets, move their handles and tell the
        panels, in one client update."""
        for layer in layers:
            layer.place(self.view, self.origin)
        with self.client.atomic():
            for layer in layers:
                layer.move()
            self._tell("redraw")

    def _layer(self, label: str | None) -> TrajectoryLayer | None:
        if label is None:
            return self.active
        return next((la for la in self.layers if la.label == label), None)

    def _pick(self, layer: TrajectoryLayer, pose: int) -> None:
        """A marker click."""
        self._last_marker_pick = time.monotonic()
        self._select_unless_pinned(layer, pose)

    def _scene_click(self, event: SceneClickEvent) -> None:
        """A click anywhere: select the drawn pose nearest the click ray (points are not clickable)."""
        if time.monotonic() - self._last_marker_pick < CLICK_DEBOUNCE_S:
            return
        with self.lock:
            hit = nearest_drawn_pose(self.layers, np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if hit is not None:
            self._select_unless_pinned(*hit)

    def _select_unless_pinned(self, layer: TrajectoryLayer, pose: int) -> None:
        if not self.pinned:
            self.select(layer, pose)


def _markdown_escape(text: str) -> str:
    """``text`` shown literally in viser's markdown (user names may hold ``_``, ``.``, ``-``)."""
    return "".join("\\" + c if c in "\\`*_{}[]()#+-.!|<>~" else c for c in text)
