"""One browser tab's viewer state: what it loaded, how it looks, what it selected.

A :class:`Session` is built when a viser client connects and dropped when it disconnects. It draws
only through ``client.scene`` and ``client.gui``, so tabs never see each other's trajectories or
panels; the trajectories themselves are the store's shared, read-only objects (never copied per
tab). viser runs callbacks on its thread pool, possibly several at once, so every state change
holds the session's lock.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.api.curation import cached_steps
from odoviz_server.errors import OdovizError
from odoviz_server.images import cameras_of, default_camera
from odoviz_server.memo import Memo
from odoviz_server.paths import resolve_in_root
from odoviz_server.registry import Registry
from odoviz_server.store import TrajectoryStore
from odoviz_server.tiles import TileSource
from odoviz_server.viewer import session_state
from odoviz_server.viewer.curation_panel import CurationPanel
from odoviz_server.viewer.extensions import PanelContext, ViewerPanel, start_panels, tell
from odoviz_server.viewer.geometry import ViewOffsets, follow_camera
from odoviz_server.viewer.layers import TrajectoryLayer, View, sizes_for, warm_up
from odoviz_server.viewer.offsets_panel import OffsetsPanel
from odoviz_server.viewer.panels import NONE_LOADED, DataPanel, SamplingPanel, SelectionPanel, TimePanel
from odoviz_server.viewer.picking import (
    camera_picture,
    gps_track,
    nearest_drawn_pose,
    scene_heading,
    scene_track,
)
from odoviz_server.viewer.playback import AnimatePanel, Player, add_step_keys, step_pose
from odoviz_server.viewer.scene_panel import ScenePanel, SceneSettings, scene_extent, top_camera
from odoviz_server.viewer.selection import details_markdown
from odoviz_server.viewer.state import (
    SaveTracker,
    StatePanel,
    ViewerState,
    Watcher,
)

if TYPE_CHECKING:
    from viser import ClientHandle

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
    jobs: Any = None


class Session:
    """The viewer of one connected client (browser tab).

    Args:
        client: the viser client; its ``gui`` and ``scene`` are this session's alone.
        context: the app's store, registry, data root and memo.
    """

    def __init__(self, client: ClientHandle, context: ViewerContext) -> None:
        self.client, self.context = client, context
        self.lock = threading.RLock()
        self.layers: list[TrajectoryLayer] = []
        self.active: TrajectoryLayer | None = None
        self.view = View()
        self.origin: np.ndarray | None = None
        self.sizes: tuple[float, float] | None = None
        self.closed = False
        self._slots = 0
        self._last_marker_pick = 0.0
        gui = client.gui
        self.data = DataPanel(gui, context.data_root, sorted(context.registry.parsers), self.load, self.remove)
        self.time = TimePanel(gui, self.set_view, rate=self.view.rate)
        self.sampling = SamplingPanel(gui, self.resample, self.activate)
        self.selection = SelectionPanel(gui, context.tiles, context.tile_attribution)
        self.offsets_panel = OffsetsPanel(gui, self.set_offsets, self.reset_offsets)
        self.scene_panel = ScenePanel(gui, client.scene, self.set_scene, self.preset_view)
        self.curation = CurationPanel(gui, client.scene, self.layers_active_first, client.send_file_download,
                                      context.data_root)
        client.scene.on_click()(self._scene_click)
        self._warm_up = warm_up(client.scene)
        self.pinned = False
        self.camera_name: str | None = None
        self._heading = 0.0
        self.selection.bind(self.step, self.set_pinned, self.set_camera)
        self.animate = AnimatePanel(gui, self.toggle_play)
        self.player = Player(self._play_step, lambda: self.animate.delay_ms / 1000.0,
                             lambda: self.animate.show_playing(False))
        self.step_keys = add_step_keys(gui, self.step)
        self.plugin_panels = self._plugin_panels()
        self.tracker = SaveTracker()
        self._stored: ViewerState | None = None
        self.state_panel = StatePanel(gui, self.save, self.download_state, self.import_state, self.restore_saved)
        self.watcher = Watcher(lambda: session_state.watch(self))
        threading.Thread(target=session_state.probe_storage, args=(self,), name="odoviz-storage-probe",
                         daemon=True).start()

    # -- actions (GUI callbacks; also called directly by tests) -----------------------------------
    def load(self, relative: str, parser: str | None = None) -> TrajectoryLayer | None:
        """Load the data-root file ``relative`` and draw it; errors are shown, not raised."""
        started = time.perf_counter()
        try:
            path = resolve_in_root(self.context.data_root, relative)
            loaded = self.context.store.open(path, parser)
            steps = cached_steps(self.context.memo, loaded)
        except OdovizError as e:
            self._show_error(f"Could not load `{relative}`: {e.message}")
            return None
        with self.lock:
            if self.closed:
                return None
            layer = TrajectoryLayer(self.client.scene, self._slots, loaded, steps, self._pick)
            self._slots += 1
            origin = layer.place(self.view, self.origin)
            first = self.origin is None
            self.origin = origin if first else self.origin
            if self.sizes is None:
                low, high = layer.extent_m()
                self.sizes = sizes_for(float(np.max(high - low)))
            layer.draw(*self.sizes)
            for handle in self._warm_up:
                handle.remove()
            self._warm_up = []
            self.layers.append(layer)
            self._activate(layer)
            if first:
                self._frame_camera()
            self._scene_loaded(layer)
            elapsed = time.perf_counter() - started
            self.data.show_loaded([la.label for la in self.layers],
                                  f"Drew {len(loaded.trajectory)} poses of `{relative}` in {elapsed:.2f} s.")
        return layer

    def remove(self, label: str) -> bool:
        """Take trajectory ``label`` out of the scene (its parsed data stays in the shared store).
        A match involving it, its selection and a replay over it go too; the next load after the
        last removal is framed and re-centred as a first one. Returns whether it was loaded."""
        with self.lock:
            layer = self._layer(label)
            if layer is None or self.closed:
                return False
            if self.curation.result is not None and layer in self.curation.result[:2]:
                self.curation.clear()
            if layer.selected is not None:
                self.player.pause()
                self.animate.show_playing(False)
                self.selection.clear()
            layer.remove()
            self.layers.remove(layer)
            if not self.layers:
                self.active = self.origin = self.sizes = None
                self.curation.refresh_targets()
                self.sampling.show([], NONE_LOADED, 10.0, math.inf)
                self.offsets_panel.show(None, ViewOffsets())
            elif layer is self.active:
                self._activate(self.layers[-1])
            else:
                self._activate(self.active or self.layers[-1])
            self.scene_panel.show_cloud_controls(any(la.loaded.trajectory.point_cloud is not None
                                                     for la in self.layers))
            self.scene_panel.fit(self._extent(), self.scene_panel.read())
            self.data.show_loaded([la.label for la in self.layers], f"Removed {label}.")
            if not self.layers:
                self._tell("layers_changed")
        return True

    def set_view(self, mode: str, rate: float) -> None:
        """Time on z: place every trajectory again and move the existing handles."""
        with self.lock:
            self.view = View(mode, rate)
            for layer in self.layers:
                layer.place(self.view, self.origin)
            with self.client.atomic():
                for layer in self.layers:
                    layer.move()
                self.curation.redraw()
                self._tell("redraw")

    def resample(self, every_m: float, every_deg: float) -> None:
        """Adaptive sampling of the active trajectory with new thresholds (the sliders moved)."""
        with self.lock:
            layer = self.active
            if layer is None:
                return
            count = layer.resample(every_m, every_deg)
            self._tell("layers_changed")
            self.sampling.show_count(count, len(layer.loaded.trajectory), every_m, every_deg)

    def activate(self, label: str) -> None:
        """Make the trajectory shown as ``label`` the one the Sampling folder edits."""
        with self.lock:
            for layer in self.layers:
                if layer.label == label:
                    self._activate(layer)

    def select(self, layer: TrajectoryLayer, pose: int) -> None:
        """Select pose position ``pose`` of ``layer``: highlight it, fill the Selection folder."""
        with self.lock:
            if self.closed:
                return
            for other in self.layers:
                other.select(pose if other is layer else None)
            markdown = details_markdown(layer.loaded, pose, layer.label)
        self._show_selection(layer, pose, markdown)

    def close(self) -> None:
        """Forget everything (the client has gone); late callbacks then do nothing."""
        self._stop_threads()
        with self.lock:
            self.closed = True
            self._tell("close")
            for layer in self.layers:
                layer.remove()
            self.layers.clear()
            self.active = None

    # -- internals -------------------------------------------------------------------------------
    def _activate(self, layer: TrajectoryLayer) -> None:
        self.active = layer
        self.curation.refresh_targets()
        self.offsets_panel.show(layer.label, layer.offsets)
        self.sampling.show([la.label for la in self.layers] or [layer.label], layer.label,
                           layer.every_m, layer.every_deg)
        self.sampling.show_count(len(layer.sampled), len(layer.loaded.trajectory), layer.every_m,
                                 layer.every_deg)
        self._tell("layers_changed")

    def _plugin_panels(self) -> dict[str, ViewerPanel]:
        client = self.client
        context = PanelContext(client.gui, client.scene, self.layers_active_first, self.context.data_root,
                               self.context.store, self.context.memo,
                               lambda title, message: client.add_notification(title, message,
                                                                             auto_close_seconds=8.0),
                               client.send_file_download, self.lock, self.load, self.activate, self.resample,
                               self.context.jobs)
        return start_panels(self.context.registry.viewer_panels, context)

    def _tell(self, event: str) -> None:
        tell(self.plugin_panels, event)

    def _pick(self, layer: TrajectoryLayer, pose: int) -> None:
        self._last_marker_pick = time.monotonic()
        self._select_unless_pinned(layer, pose)

    def _scene_click(self, event: Any) -> None:
        """A click anywhere: select the drawn pose nearest the click ray (points are not clickable)."""
        if time.monotonic() - self._last_marker_pick < CLICK_DEBOUNCE_S:
            return
        with self.lock:
            hit = nearest_drawn_pose(self.layers, np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if hit is not None:
            self._select_unless_pinned(*hit)

    def _frame_camera(self) -> None:
        """Look at the drawn trajectories obliquely from the south, all in view."""
        low, high = (np.array(c) for c in zip(*(la.extent_m() for la in self.layers), strict=True))
        low, high = low.min(axis=0), high.max(axis=0)
        size = float(np.max(high - low)) or 10.0
        # Looking along +y, +x is screen right: shift the view so the scene sits left of the GUI panel.
        centre = (low + high) / 2 + np.array([0.2 * size, 0.0, 0.0])
        with self.client.atomic():
            # viser's default far plane (1 km) would clip a city-sized run seen whole.
            self.client.camera.far = max(1000.0, 20.0 * size)
            self.client.camera.near = max(0.01, size / 20000.0)
            self.client.camera.up_direction = (0.0, 0.0, 1.0)
            self.client.camera.position = tuple(centre + np.array([0.0, -0.9, 0.7]) * size)
            self.client.camera.look_at = tuple(centre)

    def _show_error(self, message: str) -> None:
        with self.lock:
            self.data.show_loaded([la.label for la in self.layers], message)
        self.client.add_notification("Load failed", message, color="red", auto_close_seconds=8.0)

    # -- Offsets and Scene folders ---------------------------------------------------------------
    def set_offsets(self, offsets: ViewOffsets, label: str | None = None) -> None:
        """Place trajectory ``label`` (None: the active one) with ``offsets`` (rotations snapped to
        45°) and move its drawn handles at once; the grid follows the new extent."""
        with self.lock:
            layer = self._layer(label)
            if layer is None or self.closed:
                return
            layer.offsets = offsets.snapped()
            layer.place(self.view, self.origin)
            with self.client.atomic():
                layer.move()
                self.curation.redraw()
                self._tell("redraw")
            self.scene_panel.fit(self._extent(), self.scene_panel.read())

    def reset_offsets(self, label: str | None = None) -> None:
        """Give trajectory ``label`` (None: the active one) its parser's default offsets again."""
        with self.lock:
            layer = self._layer(label)
            if layer is None:
                return
            self.set_offsets(layer.default_offsets, layer.label)
            if layer is self.active:
                self.offsets_panel.show(layer.label, layer.offsets)

    def set_scene(self, settings: SceneSettings) -> None:
        """Apply the Scene folder's settings to the grid, light and every trajectory."""
        with self.lock:
            if self.closed:
                return
            with self.client.atomic():
                self.scene_panel.fit(self._extent(), settings)
                for layer in self.layers:
                    self._apply_scene(layer, settings)

    def preset_view(self, name: str) -> None:
        """Camera preset around everything drawn: "oblique" (the view after the first load) or
        "top" (straight down, north up). Nothing happens before a load."""
        with self.lock:
            extent = self._extent()
            if extent is None:
                return
            if name == "oblique":
                self._frame_camera()
                return
            position, look_at = top_camera(*extent)
            size = float(np.max(extent[1] - extent[0])) or 10.0
            with self.client.atomic():
                self.client.camera.far = max(1000.0, 20.0 * size)
                self.client.camera.up_direction = (0.0, 0.0, 1.0)
                self.client.camera.position = tuple(position)
                self.client.camera.look_at = tuple(look_at)

    def _layer(self, label: str | None) -> TrajectoryLayer | None:
        if label is None:
            return self.active
        return next((la for la in self.layers if la.label == label), None)

    def _extent(self) -> tuple[np.ndarray, np.ndarray] | None:
        return scene_extent([la.extent_m() for la in self.layers])

    def _scene_loaded(self, layer: TrajectoryLayer) -> None:
        """A new trajectory is drawn: give it the Scene folder's settings, fit the grid to all."""
        settings = self.scene_panel.read()
        self._apply_scene(layer, settings)
        self.scene_panel.show_cloud_controls(any(la.loaded.trajectory.point_cloud is not None for la in self.layers))
        self.scene_panel.fit(self._extent(), settings)

    def _apply_scene(self, layer: TrajectoryLayer, settings: SceneSettings) -> None:
        point, marker = self.sizes or sizes_for(0.0)
        layer.set_point_size(point * settings.point_scale)
        layer.set_marker_size(marker * settings.marker_scale)
        layer.set_cloud(settings.cloud, settings.percentile)
        if layer.frustum_window != settings.frustum_window:
            layer.set_frustum_window(settings.frustum_window)

    # -- selection extras, replay, save/restore (playback.py, state.py) --------------------------
    def step(self, delta: int, wrap: bool = False) -> int | None:
        """Select the pose ``delta`` places from the selected one along the "Step over" sequence
        (the selected trajectory, else the active one); clamped at the ends unless ``wrap``. Returns
        the pose selected, or None when there is nothing to step over."""
        with self.lock:
            if self.closed:
                return None
            layer, current = self._selected()
            pose = None if layer is None else step_pose(self._sequence(layer), current, delta, wrap)
        if layer is None or pose is None:
            return None
        self.select(layer, pose)
        return pose

    def set_pinned(self, pinned: bool) -> None:
        """Pin (clicks in the scene keep the selection) or unpin."""
        with self.lock:
            self.pinned = bool(pinned)
        self.selection.show_pinned(self.pinned)

    def set_camera(self, name: str | None) -> None:
        """Show the selected pose's image from camera ``name`` (None: the trajectory's default)."""
        with self.lock:
            self.camera_name = name
            layer, pose = self._selected()
        if layer is not None and pose is not None:
            self.select(layer, pose)

    def toggle_play(self) -> None:
        """The Play/Pause button: replay from the selection, pinned, or pause."""
        if self.player.playing:
            self.player.pause()
        elif not self.closed:
            self.set_pinned(True)
            self.player.play()
        self.animate.show_playing(self.player.playing)

    def _select_unless_pinned(self, layer: TrajectoryLayer, pose: int) -> None:
        if not self.pinned:
            self.select(layer, pose)

    def _selected(self) -> tuple[TrajectoryLayer | None, int | None]:
        """(layer, pose) of the selection, else (active layer, None)."""
        for layer in self.layers:
            if layer.selected is not None:
                return layer, layer.selected
        return self.active, None

    def _sequence(self, layer: TrajectoryLayer) -> np.ndarray:
        """(K,) the poses stepping goes over: the sampled ones, or every valid one."""
        if self.animate.step_over == "all":
            return np.flatnonzero(layer.loaded.trajectory.valid)
        return layer.sampled

    def _show_selection(self, layer: TrajectoryLayer, pose: int, markdown: str) -> None:
        """Fill the Selection folder: cameras, the image of the chosen one, details, the mini-map."""
        cameras = cameras_of(layer.loaded) if default_camera(layer.loaded) is not None else ()
        camera = self.camera_name if self.camera_name in cameras else default_camera(layer.loaded)
        self.selection.show_cameras(cameras, camera)
        self.selection.show(markdown, camera_picture(layer, pose, camera, self.context.data_root))
        t = layer.loaded.trajectory
        if t.gps_lla is not None:
            heading = None if t.headings_deg is None else float(t.headings_deg[pose])
            self.selection.show_minimap((layer, "gps"), lambda: gps_track(layer), True, pose, heading)
        else:
            self.selection.show_minimap((layer, layer.offsets), lambda: scene_track(layer), False, pose,
                                        scene_heading(layer, pose))

    def _play_step(self) -> bool:
        """One replay tick: the next pose (wrapping), the camera following when asked."""
        pose = self.step(1, wrap=True)
        if pose is None or self.closed:
            return False
        if self.animate.follow:
            with self.lock:
                layer, _ = self._selected()
                marker = self.sizes[1] if self.sizes else 1.0
                if layer is None:
                    return True
                heading = scene_heading(layer, pose, self._sequence(layer))
                if heading is not None:
                    self._heading = heading
                eye, target = follow_camera(layer.positions[pose], self._heading, max(10.0 * marker, 5.0),
                                            max(4.0 * marker, 2.0))
            with self.client.atomic():
                self.client.camera.up_direction = (0.0, 0.0, 1.0)
                self.client.camera.position = tuple(eye)
                self.client.camera.look_at = tuple(target)
        return True

    def _stop_threads(self) -> None:
        self.player.close()
        self.watcher.close()

    # -- save and restore (session_state.py) --------------------------------------------------
    def state(self) -> ViewerState:
        """What this tab would save now."""
        return session_state.state_of(self)

    def restore(self, state: ViewerState) -> list[str]:
        """Replace what this tab shows by ``state``; returns the problems met."""
        return session_state.restore(self, state)

    def save(self) -> ViewerState:
        """The Save button: keep the state in this browser's local storage."""
        return session_state.save(self)

    def download_state(self) -> None:
        session_state.download_state(self)

    def import_state(self, content: bytes) -> None:
        session_state.import_state(self, content)

    def restore_saved(self) -> None:
        session_state.restore_saved(self)

    def layers_active_first(self) -> list[TrajectoryLayer]:
        """The loaded layers, the active one (the one the folders edit) first."""
        with self.lock:
            return sorted(self.layers, key=lambda layer: layer is not self.active)


