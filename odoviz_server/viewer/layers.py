"""Drawing one loaded trajectory in one client's scene: its poses as a point cloud, its sampled poses
as clickable markers.

* Points: every valid pose, decimated to at most :data:`MAX_POINTS` (the full data stays on the
  server), re-centred on the session's origin and sent as float32 (VISER.md §3: float16 quantises
  far from the origin), coloured by a gradient along time (``trajectory_palette``).
* Markers: the adaptively sampled poses (at most :data:`MAX_MARKERS`), small boxes pointing along
  the direction of travel, one ``add_batched_meshes_simple`` call; a click gives ``instance_index``.

Moving the time-on-z controls reassigns the handles' positions (same sizes, so the client updates
in place); resampling changes the marker count, so the marker batch is replaced.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.parser import Parser
from odoviz_server.sampling import sample_steps
from odoviz_server.store import LoadedTrajectory
from odoviz_server.viewer.geometry import (
    ViewOffsets,
    decimate,
    gradient_colors,
    scene_positions,
    trajectory_palette,
)

if TYPE_CHECKING:
    from viser import SceneApi

    from odoviz_server.sampling import Steps

#: Most points drawn per trajectory; 1,000,000 poses load without freezing the browser.
MAX_POINTS = 200_000
#: Most pose markers drawn per trajectory (each is an instanced mesh).
MAX_MARKERS = 20_000
SELECTED_RGB = (30, 110, 255)
#: A unit box along +x (length 1, width and height 0.5): 8 vertices, 12 triangles.
BOX_VERTICES = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.25, 0.25) for z in (-0.25, 0.25)],
                        np.float32)
BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.uint32)

PickHandler = Callable[["TrajectoryLayer", int], None]


@dataclass(frozen=True)
class View:
    """Time-on-z settings (METHODS.md §5): ``mode`` in time|index|flat|altitude, ``rate`` the lift per
    second (time) or per pose (index), metres."""

    mode: str = "time"
    rate: float = 0.5


class TrajectoryLayer:
    """One trajectory in one client's scene.

    Args:
        scene: the client's scene (``client.scene``).
        slot: the session's running number of this layer (names the scene nodes, picks the palette).
        loaded: the shared, read-only trajectory.
        steps: its memoised sampling prefix sums.
        on_pick: called with (layer, pose position) when one of its markers is clicked.
    """

    def __init__(self, scene: SceneApi, slot: int, loaded: LoadedTrajectory, steps: Steps,
                 on_pick: PickHandler) -> None:
        self.scene, self.slot, self.loaded, self.steps, self.on_pick = scene, slot, loaded, steps, on_pick
        trajectory = loaded.trajectory
        self.offsets = view_offsets(loaded.parser)
        defaults = loaded.parser.default_sampling
        self.every_m, self.every_deg = float(defaults.every_m), float(defaults.every_deg)
        #: (P,) positions in the trajectory of the poses drawn as points (set by the first ``place``).
        self.drawn = np.zeros(0, np.int64)
        start, end = trajectory_palette(slot)
        self.colors = gradient_colors(len(trajectory), start, end)
        self.positions = np.zeros((len(trajectory), 3), np.float32)
        self.sampled = np.zeros(0, np.int64)
        self.markers = np.zeros(0, np.int64)
        self.selected: int | None = None
        self._cloud: Any = None
        self._marker_handle: Any = None
        self.marker_size = 1.0

    @property
    def name(self) -> str:
        return f"/trajectories/{self.slot}"

    @property
    def label(self) -> str:
        """What the GUI calls this trajectory: its path relative to the data root."""
        return f"{self.slot + 1}: {self.loaded.summary.get('path', self.loaded.path.name)}"

    def place(self, view: View, origin: np.ndarray | None) -> np.ndarray:
        """Compute scene positions for ``view`` about ``origin`` (None: this trajectory's own);
        returns the origin used."""
        positions, used = scene_positions(self.loaded.trajectory, self.offsets, view.mode, view.rate, origin)
        # NaN rows (invalid poses) must never reach viser; a pose NaN in one mode is kept at 0 in others.
        finite = np.isfinite(positions).all(axis=1)
        if self._cloud is None:
            shown = np.flatnonzero(finite)
            self.drawn = shown[decimate(len(shown), MAX_POINTS)]
        self.positions = np.where(finite[:, None], positions, 0.0).astype(np.float32)
        return np.asarray(used)

    def extent_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners (3,) of the drawn points in the scene."""
        shown = self.positions[self.drawn]
        if len(shown) == 0:
            return np.zeros(3), np.zeros(3)
        return shown.min(axis=0), shown.max(axis=0)

    def draw(self, point_size: float, marker_size: float) -> None:
        """Add the point cloud and the markers to the scene (the positions must be placed)."""
        self.marker_size = marker_size
        self._cloud = self.scene.add_point_cloud(
            f"{self.name}/poses", points=self.positions[self.drawn], colors=self.colors[self.drawn],
            point_size=point_size, point_shape="circle", precision="float32")
        self.resample(self.every_m, self.every_deg)

    def move(self) -> None:
        """Send the newly placed positions to the existing handles."""
        if self._cloud is not None:
            self._cloud.points = self.positions[self.drawn]
        if self._marker_handle is not None and len(self.markers):
            self._marker_handle.batched_positions = self.positions[self.markers]
            self._marker_handle.batched_wxyzs = self._orientations()

    def resample(self, every_m: float, every_deg: float) -> int:
        """Adaptive sampling with these thresholds and the markers redrawn; returns how many poses
        are sampled."""
        self.every_m, self.every_deg = every_m, every_deg
        self.sampled = sample_steps(self.steps, every_m, every_deg)
        self.markers = self.sampled[decimate(len(self.sampled), MAX_MARKERS)]
        self._draw_markers()
        return len(self.sampled)

    def select(self, pose: int | None) -> None:
        """Colour the marker of pose position ``pose`` as selected (None: no selection)."""
        self.selected = pose
        if self._marker_handle is not None and len(self.markers):
            self._marker_handle.batched_colors = self._marker_colors()

    def remove(self) -> None:
        """Take this trajectory out of the scene."""
        for handle in (self._cloud, self._marker_handle):
            if handle is not None:
                handle.remove()
        self._cloud = self._marker_handle = None

    # -- internals -------------------------------------------------------------------------------
    def _draw_markers(self) -> None:
        if self._marker_handle is not None:
            self._marker_handle.remove()
            self._marker_handle = None
        if len(self.markers) == 0:
            return
        handle = self.scene.add_batched_meshes_simple(
            f"{self.name}/markers", BOX_VERTICES * self.marker_size, BOX_FACES,
            batched_wxyzs=self._orientations(), batched_positions=self.positions[self.markers],
            batched_colors=self._marker_colors(), lod="off", cast_shadow=False, receive_shadow=False)
        markers = self.markers

        @handle.on_click
        def _(event: Any) -> None:
            index = event.instance_index
            if index is not None and 0 <= index < len(markers):
                self.on_pick(self, int(markers[index]))

        self._marker_handle = handle

    def _marker_colors(self) -> np.ndarray:
        """(K, 3) uint8: the trajectory's gradient, darker, and the selected pose in blue."""
        colors = (self.colors[self.markers].astype(np.float32) * 0.7).astype(np.uint8)
        if self.selected is not None:
            colors[self.markers == self.selected] = SELECTED_RGB
        return colors

    def _orientations(self) -> np.ndarray:
        """(K, 4) wxyz: each marker turned about z towards the next drawn marker (travel direction)."""
        points = self.positions[self.markers].astype(np.float64)
        if len(points) < 2:
            return np.tile([1.0, 0.0, 0.0, 0.0], (len(points), 1))
        delta = np.diff(points, axis=0)
        delta = np.vstack([delta, delta[-1:]])
        yaw = np.arctan2(delta[:, 1], delta[:, 0])
        return np.column_stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)])


def view_offsets(parser: type[Parser]) -> ViewOffsets:
    """How a parser's poses are placed in the z-up scene: its ``default_offsets`` (which are given
    for this z-up scene, see docs/decisions.md)."""
    return ViewOffsets.from_parser(parser.default_offsets)


def sizes_for(extent: float) -> tuple[float, float]:
    """(point size, marker size) in metres for a scene ``extent`` metres across."""
    marker = min(max(extent / 120.0, 0.2), 40.0)
    return marker / 2.5, marker
