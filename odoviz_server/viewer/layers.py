"""Drawing one loaded trajectory in one client's scene: its poses as a point cloud, its sampled poses
as clickable markers.

* Points: every valid pose, decimated to at most :data:`MAX_POINTS` (the full data stays on the
  server), re-centred on the session's origin and sent as float32 (docs/viser_notes.md §3: float16 quantises
  far from the origin), coloured by a gradient along time (``trajectory_palette``).
* Markers: the adaptively sampled poses (at most :data:`MAX_MARKERS`), small boxes pointing along
  the direction of travel, one ``add_batched_meshes_simple`` call; a click gives ``instance_index``.

* Point cloud (a trajectory's ``point_cloud``, e.g. NVM): the same offsets, decimated to
  :data:`MAX_POINTS`, coloured by viridis of depth (:func:`cloud_depths`) with the colour range
  ending at a percentile.
* Camera frustums at the sampled poses around the selected one (at most 2·window + 1), looking
  along the direction of travel.

Moving the time-on-z or offset controls reassigns the handles' positions (same sizes, so the client
updates in place); resampling changes the marker count, so the marker batch is replaced.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.curation.sampling import sample_steps
from odoviz_server.model.parser_base import Parser
from odoviz_server.model.rotations import matrix_to_wxyz
from odoviz_server.model.trajectory_store import LoadedTrajectory
from odoviz_server.viewer.geometry import (
    ViewOffsets,
    apply_offsets,
    decimate,
    gradient_colors,
    scene_positions,
    trajectory_palette,
    viridis_colors,
)

if TYPE_CHECKING:
    from viser import (
        BatchedMeshHandle,
        CameraFrustumHandle,
        PointCloudHandle,
        SceneApi,
        SceneNodeHandle,
        SceneNodePointerEvent,
    )

    from odoviz_server.curation.sampling import Steps
    from odoviz_server.model.trajectory import Trajectory

#: Most points drawn per trajectory; 1,000,000 poses load without freezing the browser.
MAX_POINTS = 200_000
#: Most pose markers drawn per trajectory (each is an instanced mesh).
MAX_MARKERS = 20_000
SELECTED_RGB = (30, 110, 255)
FRUSTUM_RGB = (40, 40, 40)
#: Vertical field of view (radians) and aspect of the camera frustums drawn around the selection.
FRUSTUM_FOV = math.radians(50.0)
FRUSTUM_ASPECT = 4 / 3
#: A unit box along +x (length 1, width and height 0.5): 8 vertices, 12 triangles.
BOX_VERTICES = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.25, 0.25) for z in (-0.25, 0.25)],
                        np.float32)
BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.uint32)

PickHandler = Callable[["TrajectoryLayer", int], None]


@dataclass(frozen=True)
class View:
    """Time-on-z settings (docs/methods.md §5): ``mode`` in time|index|flat|altitude, ``rate`` the lift per
    second (time) or per pose (index), metres."""

    mode: str = "time"
    rate: float = 0.5


def warm_up(scene: SceneApi) -> list[SceneNodeHandle]:
    """Draw one tiny point and one tiny marker, of the kinds a trajectory uses, before anything is
    loaded: the browser compiles their shaders now (seconds under software GL), not after the first
    Load click. The caller removes them once a trajectory is drawn."""
    at = np.zeros((1, 3), np.float32)
    return [
        scene.add_point_cloud("/warm_up/poses", points=at, colors=(255, 255, 255), point_size=1e-4,
                              point_shape="circle", precision="float32"),
        scene.add_batched_meshes_simple("/warm_up/markers", BOX_VERTICES * 1e-4, BOX_FACES,
                                        batched_wxyzs=np.array([[1.0, 0, 0, 0]]), batched_positions=at,
                                        batched_colors=np.array([[255, 255, 255]], np.uint8), lod="off",
                                        cast_shadow=False, receive_shadow=False),
    ]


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
        #: The parser's offsets (what "Reset to parser defaults" restores) and the ones in use.
        self.default_offsets = view_offsets(loaded.parser, loaded.conf)
        self.offsets = self.default_offsets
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
        self._cloud: PointCloudHandle | None = None
        self._marker_handle: BatchedMeshHandle | None = None
        self.marker_size = 1.0
        self.point_size = 0.1
        #: Sampled poses each side of the selection drawn as camera frustums (0 = none).
        self.frustum_window = 0
        self._frustums: list[CameraFrustumHandle] = []
        #: Point cloud shown (when the trajectory has one) and its colour range's top percentile.
        self.cloud_shown, self.cloud_percentile = True, 90.0
        self._depth_cloud: PointCloudHandle | None = None
        self._cloud_drawn = np.zeros(0, np.int64)
        self._view, self._origin = View(), np.zeros(3)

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
        self._view, self._origin = view, np.asarray(used, np.float64)
        return np.asarray(used)

    def extent_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners (3,) of the drawn points in the scene."""
        shown = self.positions[self.drawn]
        if len(shown) == 0:
            return np.zeros(3), np.zeros(3)
        return shown.min(axis=0), shown.max(axis=0)

    def draw(self, point_size: float, marker_size: float) -> None:
        """Add the point cloud and the markers to the scene (the positions must be placed)."""
        self.marker_size, self.point_size = marker_size, point_size
        self._cloud = self.scene.add_point_cloud(
            f"{self.name}/poses", points=self.positions[self.drawn], colors=self.colors[self.drawn],
            point_size=point_size, point_shape="circle", precision="float32")
        self.resample(self.every_m, self.every_deg)
        self._draw_point_cloud()

    def move(self) -> None:
        """Send the newly placed positions to the existing handles."""
        if self._cloud is not None:
            self._cloud.points = self.positions[self.drawn]
        if self._marker_handle is not None and len(self.markers):
            self._marker_handle.batched_positions = self.positions[self.markers]
            self._marker_handle.batched_wxyzs = self._orientations()
        if self._depth_cloud is not None:
            self._depth_cloud.points = self._cloud_points()
        self._draw_frustums()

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
        self._draw_frustums()

    def remove(self) -> None:
        """Take this trajectory out of the scene."""
        for handle in (self._cloud, self._marker_handle, self._depth_cloud, *self._frustums):
            if handle is not None:
                handle.remove()
        self._cloud = self._marker_handle = self._depth_cloud = None
        self._frustums = []

    # -- Scene folder settings -------------------------------------------------------------------
    def set_point_size(self, size: float) -> None:
        """Point size (m) of the poses and of the point cloud."""
        self.point_size = size
        for handle in (self._cloud, self._depth_cloud):
            if handle is not None:
                handle.point_size = size

    def set_marker_size(self, size: float) -> None:
        """Marker length (m); the marker batch and the frustums are redrawn."""
        if size != self.marker_size:
            self.marker_size = size
            if self._cloud is not None:
                self._draw_markers()
                self._draw_frustums()

    def set_frustum_window(self, window: int) -> None:
        """Draw camera frustums at ``window`` sampled poses each side of the selection (0: none)."""
        self.frustum_window = max(int(window), 0)
        self._draw_frustums()

    def set_cloud(self, shown: bool, percentile: float) -> None:
        """Show or hide the point cloud; recolour it when the percentile changes."""
        changed = percentile != self.cloud_percentile
        self.cloud_shown, self.cloud_percentile = shown, percentile
        if self._depth_cloud is None:
            self._draw_point_cloud()
            return
        self._depth_cloud.visible = shown
        if changed:
            self._depth_cloud.colors = self._cloud_colors()

    @property
    def frustum_poses(self) -> np.ndarray:
        """Pose positions that have a frustum now (see :func:`frustum_window`)."""
        return frustum_window(self.sampled, self.selected, self.frustum_window)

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
        def _(event: SceneNodePointerEvent[BatchedMeshHandle]) -> None:
            index = event.instance_index
            if index is not None and 0 <= index < len(markers):
                self.on_pick(self, int(markers[index]))

        self._marker_handle = handle

    def _draw_point_cloud(self) -> None:
        cloud = self.loaded.trajectory.point_cloud
        if self._depth_cloud is not None or cloud is None or len(cloud) == 0 or not self.cloud_shown \
                or self._cloud is None:
            return
        self._cloud_drawn = decimate(len(cloud), MAX_POINTS)
        self._depth_cloud = self.scene.add_point_cloud(
            f"{self.name}/cloud", points=self._cloud_points(), colors=self._cloud_colors(),
            point_size=self.point_size, point_shape="rounded", precision="float32")

    def _cloud_points(self) -> np.ndarray:
        points = cloud_scene_positions(self.loaded.trajectory, self.offsets, self._view.mode, self._origin)
        return points[self._cloud_drawn]

    def _cloud_colors(self) -> np.ndarray:
        depths = cloud_depths(self.loaded.trajectory, self.offsets)[self._cloud_drawn]
        return viridis_colors(depths, self.cloud_percentile)

    def _draw_frustums(self) -> None:
        for handle in self._frustums:
            handle.remove()
        self._frustums = []
        poses = self.frustum_poses
        if len(poses) == 0 or self._cloud is None:
            return
        wxyzs = frustum_wxyzs(self.positions, poses)
        for k, (pose, wxyz) in enumerate(zip(poses, wxyzs, strict=True)):
            self._frustums.append(self.scene.add_camera_frustum(
                f"{self.name}/cameras/{k}", FRUSTUM_FOV, FRUSTUM_ASPECT, scale=2.0 * self.marker_size,
                thickness=0.05 * self.marker_size, color=SELECTED_RGB if pose == self.selected else FRUSTUM_RGB,
                wxyz=wxyz, position=self.positions[pose].astype(np.float64), cast_shadow=False,
                receive_shadow=False))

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


def view_offsets(parser: type[Parser], conf: Mapping[str, Any] | None = None) -> ViewOffsets:
    """How a parser's poses are placed in the z-up scene: its ``default_offsets`` (which are given
    for this z-up scene, see docs/decisions.md), turned for the conf's up axis where the format takes
    one (``Parser.default_offsets_of``: a TUM camera-frame estimate is shown as KITTI is)."""
    return ViewOffsets.from_parser(parser.default_offsets_of(conf))


def sizes_for(extent: float) -> tuple[float, float]:
    """(point size, marker size) in metres for a scene ``extent`` metres across."""
    marker = min(max(extent / 120.0, 0.2), 40.0)
    return marker / 2.5, marker


# -- point cloud and frustums (pure) ----------------------------------------------------------------
def _camera_height(trajectory: Trajectory, offsets: ViewOffsets) -> float:
    """Mean view-frame z of the valid poses (0 when none)."""
    view = apply_offsets(trajectory.positions_xyz_m, offsets)
    good = np.asarray(trajectory.valid, bool) & np.isfinite(view).all(axis=1)
    return float(view[good, 2].mean()) if good.any() else 0.0


def cloud_depths(trajectory: Trajectory, offsets: ViewOffsets) -> np.ndarray:
    """(M,) depth of each point-cloud point, metres: its distance along the view frame's z from the
    mean height of the trajectory's cameras (so a street-level model colours by height above or below
    the cameras, both ways counting as deeper). Empty when the trajectory has no point cloud."""
    cloud = trajectory.point_cloud
    if cloud is None:
        return np.zeros(0)
    return np.abs(apply_offsets(cloud.xyz_m, offsets)[:, 2] - _camera_height(trajectory, offsets))


def cloud_scene_positions(trajectory: Trajectory, offsets: ViewOffsets, mode: str,
                          origin: np.ndarray) -> np.ndarray:
    """(M, 3) float32 scene positions of the point cloud: offsets applied, minus ``origin``; in the
    modes that lift poses (time, index, flat) the cameras' mean height goes to z = 0 (the grid),
    in ``altitude`` mode z is kept. Non-finite points come out at 0."""
    cloud = trajectory.point_cloud
    if cloud is None:
        return np.zeros((0, 3), np.float32)
    view = apply_offsets(cloud.xyz_m, offsets)
    shift = np.asarray(origin, np.float64).reshape(3).copy()
    if mode != "altitude":
        shift[2] = _camera_height(trajectory, offsets)
    view -= shift
    return np.nan_to_num(view, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def frustum_window(sampled: np.ndarray, selected: int | None, window: int) -> np.ndarray:
    """Sorted pose positions to draw frustums at: the selected pose and up to ``window`` sampled
    poses before and after it (at most 2·window + 1); empty when nothing is selected or window <= 0."""
    if selected is None or window <= 0:
        return np.zeros(0, np.int64)
    s = np.asarray(sampled, np.int64)
    before, after = s[s < selected][-window:], s[s > selected][:window]
    return np.concatenate([before, [selected], after]).astype(np.int64)


def frustum_wxyzs(positions: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(K, 4) wxyz of camera frustums at ``poses`` looking horizontally along the direction of
    travel (viser frustums use the OpenCV convention: +z forward, +x right, +y down; the scene is z-up).

    The travel direction at each pose is towards the next pose of ``poses`` (the last looks on from
    the one before); with one pose, from its previous to its next position in ``positions`` (N, 3).
    A pose that does not move looks along +x.
    """
    p = np.asarray(positions, np.float64)
    idx = np.asarray(poses, np.int64)
    if len(idx) >= 2:
        delta = np.diff(p[idx], axis=0)
        delta = np.vstack([delta, delta[-1:]])
    elif len(idx) == 1:
        i = int(idx[0])
        delta = p[min(i + 1, len(p) - 1)][None] - p[max(i - 1, 0)][None]
    else:
        return np.zeros((0, 4))
    yaw = np.arctan2(delta[:, 1], delta[:, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    forward = np.column_stack([c, s, np.zeros_like(c)])
    right = np.column_stack([s, -c, np.zeros_like(c)])
    down = np.tile([0.0, 0.0, -1.0], (len(c), 1))
    return matrix_to_wxyz(np.stack([right, down, forward], axis=-1))
