"""What one browser tab of the viewer is, as every panel sees it: the :class:`Tab` protocol.

The tab's model is small: the loaded trajectories (``TrajectoryLayer`` s, in load order), the active
one (the one the Sampling and Offsets folders edit), time on z (``View``), the shared origin and
automatic sizes of the scene, and the selection (a pose of one layer, the Pin, the camera whose
image is shown, what stepping goes over). ``Session`` (session.py) holds it and is the only class
implementing this protocol; panels, built-in or a plugin's, change it only through these actions,
and hear of every change through the ``ViewerPanel`` events (extensions.py). Members are read-only
here: a panel never assigns the tab's attributes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import threading

    import numpy as np
    from viser import ClientHandle

    from odoviz_server.auth import User
    from odoviz_server.curation.sampling import Steps
    from odoviz_server.model.trajectory_store import LoadedTrajectory
    from odoviz_server.viewer.geometry import ViewOffsets
    from odoviz_server.viewer.layers import TrajectoryLayer, View
    from odoviz_server.viewer.state import ViewerState

#: Values of :attr:`Tab.step_over`: the sampled poses, or every valid pose.
STEP_OVER = ("sampled", "all")


class Tab(Protocol):
    """One tab's viewer state and actions. Every action takes the tab's lock itself; after the tab
    closed (``closed``) the actions do nothing."""

    @property
    def client(self) -> ClientHandle:
        """The viser client: ``gui``, ``scene``, ``camera``, ``atomic()``, notifications, storage."""

    @property
    def lock(self) -> threading.RLock:
        """Held by every action and while panels hear events; hold it to read the model from a thread."""

    @property
    def closed(self) -> bool: ...

    @property
    def user(self) -> User | None:
        """The logged-in user of this tab (None without accounts); jobs its panels submit are theirs."""

    @property
    def layers(self) -> list[TrajectoryLayer]:
        """The drawn trajectories in load order (``layer.slot`` increases along it)."""

    @property
    def active(self) -> TrajectoryLayer | None:
        """The layer the Sampling and Offsets folders edit; None when nothing is loaded."""

    @property
    def view(self) -> View:
        """Time on z: mode and rate."""

    @property
    def sizes(self) -> tuple[float, float] | None:
        """(point size, marker size) in metres for the scene's extent, set by the first load."""

    @property
    def pinned(self) -> bool:
        """While True, clicks in the scene keep the selection."""

    @property
    def camera_name(self) -> str | None:
        """The camera whose image the Selection folder shows (None: the trajectory's default)."""

    @property
    def step_over(self) -> str:
        """What Previous/Next and the replay step over: one of :data:`STEP_OVER`."""

    def layers_active_first(self) -> list[TrajectoryLayer]:
        """The loaded layers, the active one first."""

    def extent(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(low (3,), high (3,)) corners of everything drawn, scene metres; None when nothing is."""

    def selected(self) -> tuple[TrajectoryLayer | None, int | None]:
        """(layer, pose position) of the selection, else (active layer, None)."""

    def sequence(self, layer: TrajectoryLayer) -> np.ndarray:
        """(K,) the pose positions of ``layer`` that stepping goes over (see :attr:`step_over`)."""

    # -- actions ---------------------------------------------------------------------------------
    def load(self, relative: str, parser: str | None = None) -> TrajectoryLayer | None:
        """Load and draw the data-root file ``relative`` as the Data folder does (it becomes the
        active layer); None when it did not load (the error is shown in the tab)."""

    def add(self, loaded: LoadedTrajectory, steps: Steps) -> TrajectoryLayer | None:
        """Draw an opened trajectory as a new active layer; None when the tab has closed."""

    def remove(self, label: str) -> bool:
        """Take layer ``label`` out of the scene; returns whether it was loaded."""

    def clear(self) -> None:
        """Remove every layer; the next load is re-centred and framed as a first one."""

    def set_view(self, mode: str, rate: float) -> None:
        """Time on z: place every layer again."""

    def resample(self, every_m: float, every_deg: float) -> None:
        """Adaptive sampling of the active layer with these thresholds (metres, degrees; ∞ allowed)."""

    def activate(self, label: str) -> None:
        """Make layer ``label`` the active one."""

    def set_offsets(self, offsets: ViewOffsets, label: str | None = None) -> None:
        """Place layer ``label`` (None: the active one) with ``offsets`` (rotations snapped to 45°)."""

    def select(self, layer: TrajectoryLayer, pose: int) -> None:
        """Select pose position ``pose`` of ``layer``."""

    def step(self, delta: int, wrap: bool = False) -> int | None:
        """Select the pose ``delta`` places from the selection along :meth:`sequence`."""

    def set_pinned(self, pinned: bool) -> None: ...

    def set_camera(self, name: str | None) -> None: ...

    def set_step_over(self, step_over: str) -> None: ...

    def state(self) -> ViewerState:
        """What the tab would save now (view_state.py)."""

    def restore(self, state: ViewerState) -> list[str]:
        """Replace what the tab shows by ``state``; returns the problems met."""
