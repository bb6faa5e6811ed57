"""Folder "Scene": preset views, grid, light, sizes, camera frustums and the NVM point cloud
(METHODS.md §5), plus the two scene nodes it owns (the grid and the directional light).

Labels are a contract (tests, docs/viewer.md): buttons "Oblique view" and "Top view", checkbox
"Grid", sliders "Light", "Point size" and "Marker scale" (× the automatic sizes), checkbox "Cameras
around selection" and number "Window" (sampled poses each side), checkbox "Point cloud" and slider
"Depth percentile" (shown only once a trajectory with a point cloud is loaded). Every change calls
``on_change(SceneSettings)`` with all the settings; the view buttons call ``on_view(name)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Most poses each side of the selection that get a camera frustum (2·24 + 1 = 49 frustums).
MAX_WINDOW = 24
VIEWS = ("oblique", "top")
GRID_NAME = "/scene/grid"
LIGHT_NAME = "/scene/light"


@dataclass(frozen=True)
class SceneSettings:
    """What the Scene folder sets.

    Attributes:
        grid: show the ground grid. light: directional light intensity (0 = off).
        point_scale, marker_scale: factors on the automatic point size and marker size.
        cameras: draw camera frustums around the selection; window: sampled poses each side.
        cloud: draw trajectories' point clouds; percentile: depth percentile at the top of the
            viridis range (points deeper get the top colour).
    """

    grid: bool = True
    light: float = 1.0
    point_scale: float = 1.0
    marker_scale: float = 1.0
    cameras: bool = False
    window: int = 5
    cloud: bool = True
    percentile: float = 90.0

    @property
    def frustum_window(self) -> int:
        """Poses each side to draw as frustums; 0 = none."""
        return self.window if self.cameras else 0


def scene_extent(extents: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """(low (3,), high (3,)) corners around all the given (low, high) extents; None for none."""
    if not extents:
        return None
    low = np.min([np.asarray(lo, np.float64) for lo, _ in extents], axis=0)
    high = np.max([np.asarray(hi, np.float64) for _, hi in extents], axis=0)
    return low, high


def top_camera(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look_at) (3,) looking straight down at the extent, north (+y) up on the
    screen, shifted like the oblique view so the scene sits left of the GUI panel."""
    size = float(np.max(high[:2] - low[:2])) or 10.0
    centre = (low + high) / 2 + np.array([0.2 * size, 0.0, 0.0])
    # A tiny southward tilt: looking exactly along the up direction leaves the orbit undefined.
    return centre + np.array([0.0, -1e-3 * size, 1.4 * size]), centre


def grid_cell(size_m: float) -> float:
    """Grid cell size (m): a power of ten giving 10 to 100 cells across ``size_m``."""
    return 10.0 ** math.floor(math.log10(max(size_m, 1.0) / 10.0)) if size_m >= 10.0 else 1.0


class ScenePanel:
    """Folder "Scene" of one client's GUI and its grid and light in ``scene``.

    Args:
        gui: the client's GUI API. scene: the client's scene API.
        on_change: called with the new :class:`SceneSettings` after any widget change.
        on_view: called with "oblique" or "top" when a view button is pressed.
    """

    def __init__(self, gui: Any, scene: Any, on_change: Callable[[SceneSettings], None],
                 on_view: Callable[[str], None]) -> None:
        self.scene = scene
        defaults = SceneSettings()
        with gui.add_folder("Scene", expand_by_default=False):
            self.oblique = gui.add_button("Oblique view")
            self.top = gui.add_button("Top view")
            self.grid = gui.add_checkbox("Grid", defaults.grid, hint="ground grid under the drawn extent")
            self.light = gui.add_slider("Light", min=0.0, max=3.0, step=0.1, initial_value=defaults.light,
                                        hint="directional light intensity (markers and frustums)")
            self.point_scale = gui.add_slider("Point size", min=0.1, max=5.0, step=0.1,
                                              initial_value=defaults.point_scale, hint="× the automatic size")
            self.marker_scale = gui.add_slider("Marker scale", min=0.1, max=5.0, step=0.1,
                                               initial_value=defaults.marker_scale, hint="× the automatic size")
            self.cameras = gui.add_checkbox("Cameras around selection", defaults.cameras,
                                            hint="camera frustums at the sampled poses around the selection")
            self.window = gui.add_number("Window", defaults.window, min=0, max=MAX_WINDOW, step=1,
                                         hint=f"sampled poses each side (at most {MAX_WINDOW})")
            self.cloud = gui.add_checkbox("Point cloud", defaults.cloud, visible=False,
                                          hint="the trajectory's point cloud, viridis by depth")
            self.percentile = gui.add_slider("Depth percentile", min=50.0, max=100.0, step=1.0,
                                             initial_value=defaults.percentile, visible=False,
                                             hint="depths above this percentile get the top colour")
        for handle in (self.grid, self.light, self.point_scale, self.marker_scale, self.cameras, self.window,
                       self.cloud, self.percentile):
            handle.on_update(lambda _: on_change(self.read()))
        self.oblique.on_click(lambda _: on_view("oblique"))
        self.top.on_click(lambda _: on_view("top"))
        self._grid: Any = None
        self._light: Any = None

    def read(self) -> SceneSettings:
        """The settings the widgets show (the window clamped to 0..MAX_WINDOW)."""
        window = int(min(max(round(float(self.window.value)), 0), MAX_WINDOW))
        return SceneSettings(grid=bool(self.grid.value), light=float(self.light.value),
                             point_scale=float(self.point_scale.value),
                             marker_scale=float(self.marker_scale.value), cameras=bool(self.cameras.value),
                             window=window, cloud=bool(self.cloud.value), percentile=float(self.percentile.value))

    def show_cloud_controls(self, shown: bool) -> None:
        """Show "Point cloud" and "Depth percentile" (once a trajectory with a point cloud is loaded)."""
        self.cloud.visible = self.percentile.visible = shown

    def fit(self, extent: tuple[np.ndarray, np.ndarray] | None, settings: SceneSettings) -> None:
        """Size the grid to the drawn ``extent`` (scene frame; None: nothing drawn) at its lowest z,
        and place the light above it with the settings' intensity."""
        if self._grid is not None:
            self._grid.remove()
            self._grid = None
        if extent is None:
            return
        low, high = extent
        size = float(np.max(high[:2] - low[:2])) * 1.2 or 10.0
        centre = (low + high) / 2
        if settings.grid:
            cell = grid_cell(size)
            self._grid = self.scene.add_grid(
                GRID_NAME, width=size, height=size, plane="xy", cell_size=cell, section_size=10 * cell,
                position=(float(centre[0]), float(centre[1]), float(low[2])), fade_distance=10 * size)
        # A directional light shines from its position towards the scene origin.
        position = (float(centre[0] - 0.3 * size), float(centre[1] - 0.5 * size), float(high[2] + size))
        if self._light is None:
            self._light = self.scene.add_light_directional(LIGHT_NAME, intensity=settings.light,
                                                           position=position, visible=settings.light > 0)
        else:
            self._light.position = position
        self.light_intensity(settings.light)

    def light_intensity(self, intensity: float) -> None:
        """Set the directional light's intensity (0 hides it)."""
        if self._light is not None:
            self._light.intensity = intensity
            self._light.visible = intensity > 0
