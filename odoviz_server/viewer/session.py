"""One browser tab's viewer state: what it loaded, how it looks, what it selected.

A :class:`Session` is built when a viser client connects and dropped when it disconnects. It draws
only through ``client.scene`` and ``client.gui``, so tabs never see each other's trajectories or
panels; the trajectories themselves are the store's shared, read-only objects (never copied per
tab). viser runs callbacks on its thread pool, possibly several at once, so every state change
holds the session's lock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.api.curation import cached_steps
from odoviz_server.errors import OdovizError
from odoviz_server.images import default_camera, pose_image
from odoviz_server.memo import Memo
from odoviz_server.paths import resolve_in_root
from odoviz_server.registry import Registry
from odoviz_server.store import TrajectoryStore
from odoviz_server.viewer.geometry import nearest_pose_to_ray
from odoviz_server.viewer.layers import TrajectoryLayer, View, sizes_for
from odoviz_server.viewer.panels import DataPanel, SamplingPanel, SelectionPanel, TimePanel
from odoviz_server.viewer.selection import details_markdown

if TYPE_CHECKING:
    from viser import ClientHandle

#: Largest side of the image shown in the selection panel, pixels.
IMAGE_MAX_SIZE = 480
#: A scene click this soon after a marker click is the same click (viser sends both).
CLICK_DEBOUNCE_S = 0.5
#: A click selects the nearest drawn pose only within this angle of the click ray (radians).
PICK_MAX_ANGLE = 0.03


@dataclass(frozen=True)
class ViewerContext:
    """What all sessions of one app share."""

    store: TrajectoryStore
    registry: Registry
    data_root: Path
    memo: Memo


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
        self.data = DataPanel(gui, context.data_root, sorted(context.registry.parsers), self.load)
        self.time = TimePanel(gui, self.set_view, rate=self.view.rate)
        self.sampling = SamplingPanel(gui, self.resample, self.activate)
        self.selection = SelectionPanel(gui)
        client.scene.on_click()(self._scene_click)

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
            self.layers.append(layer)
            self._activate(layer)
            if first:
                self._frame_camera()
            elapsed = time.perf_counter() - started
            self.data.show_loaded([la.label for la in self.layers],
                                  f"Drew {len(loaded.trajectory)} poses of `{relative}` in {elapsed:.2f} s.")
        return layer

    def set_view(self, mode: str, rate: float) -> None:
        """Time on z: place every trajectory again and move the existing handles."""
        with self.lock:
            self.view = View(mode, rate)
            for layer in self.layers:
                layer.place(self.view, self.origin)
            with self.client.atomic():
                for layer in self.layers:
                    layer.move()

    def resample(self, every_m: float, every_deg: float) -> None:
        """Adaptive sampling of the active trajectory with new thresholds (the sliders moved)."""
        with self.lock:
            layer = self.active
            if layer is None:
                return
            count = layer.resample(every_m, every_deg)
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
        self.selection.show(markdown, pose_picture(layer, pose, self.context.data_root))

    def close(self) -> None:
        """Forget everything (the client has gone); late callbacks then do nothing."""
        with self.lock:
            self.closed = True
            for layer in self.layers:
                layer.remove()
            self.layers.clear()
            self.active = None

    # -- internals -------------------------------------------------------------------------------
    def _activate(self, layer: TrajectoryLayer) -> None:
        self.active = layer
        self.sampling.show([la.label for la in self.layers] or [layer.label], layer.label,
                           layer.every_m, layer.every_deg)
        self.sampling.show_count(len(layer.sampled), len(layer.loaded.trajectory), layer.every_m,
                                 layer.every_deg)

    def _pick(self, layer: TrajectoryLayer, pose: int) -> None:
        self._last_marker_pick = time.monotonic()
        self.select(layer, pose)

    def _scene_click(self, event: Any) -> None:
        """A click anywhere: select the drawn pose nearest the click ray (points are not clickable)."""
        if time.monotonic() - self._last_marker_pick < CLICK_DEBOUNCE_S:
            return
        with self.lock:
            hit = nearest_drawn_pose(self.layers, np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if hit is not None:
            self.select(*hit)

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


def nearest_drawn_pose(layers: list[TrajectoryLayer], origin: np.ndarray,
                       direction: np.ndarray) -> tuple[TrajectoryLayer, int] | None:
    """The (layer, pose position) of the drawn point nearest a click ray, within
    :data:`PICK_MAX_ANGLE` of it as seen from the ray's origin; None when nothing is that close."""
    unit = direction / (np.linalg.norm(direction) or 1.0)
    best: tuple[float, TrajectoryLayer, int] | None = None
    for layer in layers:
        points = layer.positions[layer.drawn].astype(np.float64)
        i = nearest_pose_to_ray(points, origin, unit)
        if i is None:
            continue
        v = points[i] - origin
        along = float(v @ unit)
        angle = float(np.linalg.norm(v - along * unit)) / max(along, 1e-9)
        if angle <= PICK_MAX_ANGLE and (best is None or angle < best[0]):
            best = (angle, layer, int(layer.drawn[i]))
    return None if best is None else (best[1], best[2])


def pose_picture(layer: TrajectoryLayer, pose: int, data_root: Path) -> np.ndarray | None:
    """The pose's image (default camera; a placeholder naming a missing file) for the Selection
    folder, or None when the trajectory has no images or the file cannot be read."""
    if default_camera(layer.loaded) is None:
        return None
    try:
        return pose_image(layer.loaded, pose, None, IMAGE_MAX_SIZE, data_root=data_root)
    except OdovizError:
        return None
