"""Folder "Selection" (a ``ViewerPanel``): what the selected pose is and looks like.

Labels are a contract (tests, docs/viewer.md): dropdown "Camera" (the selected trajectory's
cameras), checkbox "Pin", buttons "Previous" / "Next", the pose's details (a markdown table, see
selection.py), image "Image" (the pose's image from the chosen camera) and image "Mini-map" (the
trajectory's ground track, north up, the pose marked with its heading; on map tiles when they can be
fetched and the track is lon/lat). The selection itself (pose, Pin, camera) is the tab's; this panel
owns the widgets, turns them into ``tab.step`` / ``set_pinned`` / ``set_camera``, shows the
selection when told it changed, and keeps each shown track's mini-map (drawn once, re-marked per pose).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import Any

import numpy as np

from odoviz_server.model.pose_images import cameras_of, default_camera
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.layers import TrajectoryLayer
from odoviz_server.viewer.minimap import Minimap
from odoviz_server.viewer.picking import camera_picture, gps_track, scene_heading, scene_track
from odoviz_server.viewer.selection import details_markdown
from odoviz_server.viewer.tiles import TileSource
from odoviz_server.viewer.widgets import set_value

NO_CAMERA = "(no images)"
#: (width, height) of the selection's mini-map, pixels.
MINIMAP_SIZE = (256, 256)
IDLE_SELECTION = "Click a pose marker (or near a trajectory) to see its details here."


class SelectionPanel:
    """Folder "Selection" of one tab.

    Args:
        context: the tab's panel context.
        tiles: where the mini-map's tiles come from (None: the bare track only).
        attribution: text for the tiles' corner, or None.
    """

    def __init__(self, context: PanelContext, tiles: TileSource | None = None,
                 attribution: str | None = None) -> None:
        self.tab, self.data_root = context.tab, context.data_root
        self._quiet = False
        self._maps: dict[Hashable, Minimap] = {}
        self._tiles, self._attribution = tiles, attribution
        #: What the panel shows: (layer, pose, camera, offsets) — a new one is drawn again.
        self._showing: tuple[TrajectoryLayer, int, str | None, Any] | None = None
        self._marked: tuple[Hashable, int, float | None] | None = None
        gui = context.gui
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
        self.previous.on_click(lambda _: self._step(-1))
        self.next.on_click(lambda _: self._step(1))
        self.pin.on_update(lambda _: None if self._quiet else self.tab.set_pinned(bool(self.pin.value)))
        self.camera.on_update(lambda _: None if self._quiet else self._camera_chosen())

    # -- ViewerPanel -----------------------------------------------------------------------------
    def selection_changed(self) -> None:
        """Show the Pin and, when the selection (or its camera or offsets) changed, the pose."""
        self._show_pinned(self.tab.pinned)
        layer, pose = self.tab.selected()
        if layer is None or pose is None:
            self.clear()
            return
        camera_choice = self.tab.camera_name
        showing = (layer, pose, camera_choice, layer.offsets)
        if showing != self._showing:
            self._showing = showing
            self._show(layer, pose, camera_choice)

    def layers_changed(self) -> None:
        """Forget the mini-maps of removed trajectories; clear when the selected one went."""
        layers = self.tab.layers
        for key in [key for key in self._maps if isinstance(key, tuple) and key[0] not in layers]:
            del self._maps[key]
        if self._showing is not None and self.tab.selected()[1] is None:
            self.clear()

    def redraw(self) -> None:
        """The image and details do not move; a new offset is drawn at the next selection."""

    def close(self) -> None:
        """No threads of its own (tile fetches are daemons that end by themselves)."""

    def clear(self) -> None:
        self._showing = self._marked = None
        self.details.content = IDLE_SELECTION
        self.image.visible = False
        self.minimap.visible = False

    # -- internals -------------------------------------------------------------------------------
    def _step(self, delta: int) -> None:
        self.tab.step(delta)

    def _camera_chosen(self) -> None:
        value = str(self.camera.value)
        self.tab.set_camera(None if value == NO_CAMERA else value)

    def _show(self, layer: TrajectoryLayer, pose: int, camera_choice: str | None) -> None:
        """Fill the folder: cameras, the image of the chosen one, details, the mini-map."""
        cameras = cameras_of(layer.loaded) if default_camera(layer.loaded) is not None else ()
        camera = camera_choice if camera_choice in cameras else default_camera(layer.loaded)
        self._show_cameras(cameras, camera)
        self.details.content = details_markdown(layer.loaded, pose, layer.label)
        image = camera_picture(layer, pose, camera, self.data_root)
        if image is None:
            self.image.visible = False
        else:
            self.image.image = image
            self.image.visible = True
        t = layer.loaded.trajectory
        if t.gps_lla is not None:
            heading = None if t.headings_deg is None else float(t.headings_deg[pose])
            self._show_minimap((layer, "gps"), lambda: gps_track(layer), True, pose, heading)
        else:
            self._show_minimap((layer, layer.offsets), lambda: scene_track(layer), False, pose,
                               scene_heading(layer, pose))

    def _show_cameras(self, cameras: Sequence[str], chosen: str | None) -> None:
        """Offer ``cameras`` with ``chosen`` picked, without calling back."""
        self._quiet = True
        try:
            options = tuple(cameras) or (NO_CAMERA,)
            if tuple(self.camera.options) != options:
                self.camera.options = options
            value = chosen if chosen in options else options[0]
            if self.camera.value != value:
                set_value(self.camera, value)
            self.camera.disabled = not cameras
        finally:
            self._quiet = False

    def _show_pinned(self, pinned: bool) -> None:
        """Tick or clear "Pin" without calling back."""
        self._quiet = True
        try:
            if bool(self.pin.value) != pinned:
                set_value(self.pin, pinned)
        finally:
            self._quiet = False

    def _show_minimap(self, key: Hashable, xy: Callable[[], np.ndarray], lonlat: bool, pose: int,
                      heading_deg: float | None) -> None:
        """Mark ``pose`` on the track ``key`` names; ``xy()`` (N, 2) is called only the first time a
        key is seen (the track is drawn once and cached, see :class:`~odoviz_server.viewer.minimap.Minimap`)."""
        track = self._maps.get(key)
        if track is None:
            track = self._maps[key] = Minimap(xy(), MINIMAP_SIZE, lonlat=lonlat, tiles=self._tiles,
                                              attribution=self._attribution,
                                              on_ready=lambda: self._tiles_arrived(key))
        self._marked = (key, pose, heading_deg)
        self.minimap.image = track.render(pose, heading_deg)
        self.minimap.visible = True

    def _tiles_arrived(self, key: Hashable) -> None:
        """Show the tiled map at once if its track is still the one on screen."""
        marked, track = self._marked, self._maps.get(key)
        if marked is not None and marked[0] == key and track is not None and self.minimap.visible:
            self.minimap.image = track.render(marked[1], marked[2])
