"""Folders "Time on z" and "Sampling" (``ViewerPanel`` s), and labels the folders share.

Labels are a contract (tests, docs/viewer.md): folder "Time on z" (dropdown "Mode", slider "Rate"),
folder "Sampling" (dropdown "Trajectory", sliders "Every m", "Every deg", markdown "Sampled: N of M
poses"). Each panel turns its widgets' changes into the tab's actions (``set_view``, ``resample``,
``activate``) and shows the tab's model again when told it changed, without calling back.
"""

from __future__ import annotations

import math
from typing import Any

from odoviz_server.model.thresholds import threshold_text
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.widgets import set_value

MODES = ("time", "index", "flat", "altitude")
NONE_LOADED = "(none)"
#: The "Every deg" slider's top value stands for ∞ (never sample by heading).
DEG_INFINITY = 180.0
#: What the Sampling folder shows with nothing loaded: the sliders' starting values.
IDLE_EVERY_M, IDLE_COUNT = 10.0, "Sampled: —"


class TimePanel:
    """Folder "Time on z": owns the Mode and Rate widgets; a change places every trajectory again
    (``tab.set_view``), and the widgets follow the tab's view (e.g. after a restore)."""

    def __init__(self, context: PanelContext) -> None:
        self.tab = context.tab
        self._quiet = False
        gui = context.gui
        with gui.add_folder("Time on z"):
            self.mode = gui.add_dropdown("Mode", MODES, initial_value=self.tab.view.mode,
                                         hint="lift poses by time, by index, not at all, or show altitude")
            self.rate = gui.add_slider("Rate", min=0.0, max=5.0, step=0.01, initial_value=self.tab.view.rate,
                                       hint="metres of lift per second (time) or per pose (index)")
        for handle in (self.mode, self.rate):
            handle.on_update(lambda _: None if self._quiet else self.tab.set_view(str(self.mode.value),
                                                                                  float(self.rate.value)))

    def redraw(self) -> None:
        """Show the tab's view without calling back."""
        self._quiet = True
        try:
            set_value(self.mode, self.tab.view.mode)
            set_value(self.rate, self.tab.view.rate)
        finally:
            self._quiet = False

    def layers_changed(self) -> None:
        """Nothing to show."""

    def close(self) -> None:
        """No threads."""


class SamplingPanel:
    """Folder "Sampling": owns the active trajectory's chooser and its adaptive sampling
    thresholds. The sliders resample the active trajectory (∞ for the top "Every deg" value), the
    "Trajectory" dropdown activates another; both show the tab's active layer when told."""

    def __init__(self, context: PanelContext) -> None:
        self.tab = context.tab
        self._quiet = False
        gui = context.gui
        with gui.add_folder("Sampling"):
            self.trajectory = gui.add_dropdown("Trajectory", (NONE_LOADED,), disabled=True,
                                               hint="the loaded trajectory these settings apply to")
            self.every_m = gui.add_slider("Every m", min=0.5, max=50.0, step=0.5, initial_value=IDLE_EVERY_M,
                                          hint="keep a pose every this many metres (τ_d)")
            self.every_deg = gui.add_slider("Every deg", min=1.0, max=DEG_INFINITY, step=1.0,
                                            initial_value=DEG_INFINITY,
                                            hint=f"... or after this much turning (τ_θ); {DEG_INFINITY:g} = never")
            self.count = gui.add_markdown(IDLE_COUNT)

        def changed(_: Any) -> None:
            if not self._quiet:
                deg = float(self.every_deg.value)
                self.tab.resample(float(self.every_m.value), math.inf if deg >= DEG_INFINITY else deg)

        self.every_m.on_update(changed)
        self.every_deg.on_update(changed)
        self.trajectory.on_update(lambda _: None if self._quiet else self.tab.activate(str(self.trajectory.value)))

    def show(self, labels: tuple[str, ...], active: str, every_m: float, every_deg: float) -> None:
        """Point the panel at trajectory ``active`` with these thresholds, without calling back."""
        self._quiet = True
        try:
            options = labels or (NONE_LOADED,)
            if tuple(self.trajectory.options) != options:
                self.trajectory.options = options
            set_value(self.trajectory, active)
            self.trajectory.disabled = not labels
            set_value(self.every_m, min(max(every_m, 0.5), 50.0))
            set_value(self.every_deg, DEG_INFINITY if math.isinf(every_deg) else min(max(every_deg, 1.0), DEG_INFINITY))
        finally:
            self._quiet = False

    def show_count(self, sampled: int, total: int, every_m: float, every_deg: float) -> None:
        deg = threshold_text(every_deg)
        self.count.content = f"Sampled: {sampled} of {total} poses (every {every_m:g} m / {deg}°)"

    # -- ViewerPanel -----------------------------------------------------------------------------
    def layers_changed(self) -> None:
        """Show the active layer (loaded, removed, activated or resampled) and its count."""
        layer = self.tab.active
        if layer is None:
            self.show((), NONE_LOADED, IDLE_EVERY_M, math.inf)
            self.count.content = IDLE_COUNT
            return
        self.show(tuple(la.label for la in self.tab.layers), layer.label, layer.every_m, layer.every_deg)
        self.show_count(len(layer.sampled), len(layer.loaded.trajectory), layer.every_m, layer.every_deg)

    def redraw(self) -> None:
        """Positions do not change the sampling."""

    def close(self) -> None:
        """No threads."""
