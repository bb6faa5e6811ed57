"""Folder "Scene" (a ``ViewerPanel``): preset views, grid, light, sizes, camera frustums and the NVM point cloud
(docs/methods.md §5), plus the two scene nodes it owns (the grid and the directional light).

Labels are a contract (tests, docs/viewer.md): buttons "Oblique view" and "Top view", checkbox
"Grid", sliders "Light", "Point size" and "Marker scale" (× the automatic sizes), checkbox "Cameras
around selection" and number "Window" (sampled poses each side), checkbox "Point cloud" and slider
"Depth percentile" (shown only once a trajectory with a point cloud is loaded). The panel owns
these settings (saved with the tab's state) and applies them to every trajectory, to each new one
when it is loaded, and to the grid and light, which follow what is drawn; it owns the camera
presets too, the oblique one also framing the first trajectory loaded.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.layers import TrajectoryLayer, sizes_for
from odoviz_server.viewer.state import ViewerState
from odoviz_server.viewer.widgets import set_value

if TYPE_CHECKING:
    from viser import DirectionalLightHandle, GridHandle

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


def oblique_camera(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look_at) (3,) looking obliquely from the south at the extent, shifted so
    the scene sits left of the GUI panel (looking along +y, +x is screen right)."""
    size = float(np.max(high - low)) or 10.0
    centre = (low + high) / 2 + np.array([0.2 * size, 0.0, 0.0])
    return centre + np.array([0.0, -0.9, 0.7]) * size, centre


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
    """Folder "Scene" of one tab and its grid and light in the tab's scene.

    Args:
        context: the tab's panel context.
    """

    def __init__(self, context: PanelContext) -> None:
        self.tab, self.scene = context.tab, context.scene
        self._styled: set[TrajectoryLayer] = set()  # the layers the settings were applied to
        defaults = SceneSettings()
        gui = context.gui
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
            handle.on_update(lambda _: self.apply(self.read()))
        self.oblique.on_click(lambda _: self.preset_view("oblique"))
        self.top.on_click(lambda _: self.preset_view("top"))
        self._grid: GridHandle | None = None
        self._light: DirectionalLightHandle | None = None

    def read(self) -> SceneSettings:
        """The settings the widgets show (the window clamped to 0..MAX_WINDOW)."""
        window = int(min(max(round(float(self.window.value)), 0), MAX_WINDOW))
        return SceneSettings(grid=bool(self.grid.value), light=float(self.light.value),
                             point_scale=float(self.point_scale.value),
                             marker_scale=float(self.marker_scale.value), cameras=bool(self.cameras.value),
                             window=window, cloud=bool(self.cloud.value), percentile=float(self.percentile.value))

    def apply(self, settings: SceneSettings) -> None:
        """Apply ``settings`` to the grid, light and every trajectory, in one client update."""
        with self.tab.lock:
            if self.tab.closed:
                return
            with self.tab.client.atomic():
                self.fit(self.tab.extent(), settings)
                for layer in self.tab.layers:
                    self._style(layer, settings)

    def preset_view(self, name: str) -> None:
        """Camera preset around everything drawn: "oblique" (the view after the first load) or
        "top" (straight down, north up). Nothing happens before a load.

        Raises:
            ConfError: ``name`` is not one of :data:`VIEWS`.
        """
        if name not in VIEWS:
            raise ConfError(f"camera preset {name!r} is not one of {', '.join(VIEWS)}")
        with self.tab.lock:
            extent = self.tab.extent()
            if extent is None:
                return
            position, look_at = (oblique_camera if name == "oblique" else top_camera)(*extent)
            size = float(np.max(extent[1] - extent[0])) or 10.0
            camera = self.tab.client.camera
            with self.tab.client.atomic():
                # viser's default far plane (1 km) would clip a city-sized run seen whole.
                camera.far = max(1000.0, 20.0 * size)
                if name == "oblique":
                    camera.near = max(0.01, size / 20000.0)
                camera.up_direction = (0.0, 0.0, 1.0)
                camera.position = tuple(position)
                camera.look_at = tuple(look_at)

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

    # -- ViewerPanel and the saved state -----------------------------------------------------------
    def layers_changed(self) -> None:
        """Give new trajectories the settings, fit the grid to what is drawn now, and frame the
        camera obliquely when the first trajectory arrived in an empty scene."""
        layers = self.tab.layers
        first = not self._styled and bool(layers)
        settings = self.read()
        fresh = [layer for layer in layers if layer not in self._styled]
        self._styled = set(layers)
        if first:
            self.preset_view("oblique")
        for layer in fresh:
            self._style(layer, settings)
        self.show_cloud_controls(any(la.loaded.trajectory.point_cloud is not None for la in layers))
        self.fit(self.tab.extent(), settings)

    def redraw(self) -> None:
        """The grid follows the drawn extent (offsets, time on z)."""
        self.fit(self.tab.extent(), self.read())

    def close(self) -> None:
        """No threads; the grid and light go with the client."""

    def save_state(self) -> dict[str, Any]:
        return {"scene": dataclasses.asdict(self.read())}

    def restore_state(self, state: ViewerState, problems: list[str]) -> None:
        """Set the widgets to the state's scene settings (None: keep them) and apply them."""
        if state.scene is None:
            return
        try:
            settings = SceneSettings(**state.scene)
        except TypeError as e:
            problems.append(f"scene settings: {e}")
            return
        for name, value in dataclasses.asdict(settings).items():
            set_value(getattr(self, name), value)
        self.apply(self.read())

    def _style(self, layer: TrajectoryLayer, settings: SceneSettings) -> None:
        point, marker = self.tab.sizes or sizes_for(0.0)
        layer.set_point_size(point * settings.point_scale)
        layer.set_marker_size(marker * settings.marker_scale)
        layer.set_cloud(settings.cloud, settings.percentile)
        if layer.frustum_window != settings.frustum_window:
            layer.set_frustum_window(settings.frustum_window)
