"""Save and restore of one tab: what it would save (:func:`capture`) and putting a saved state back
(:func:`restore`).

Both work on the tab's public model and actions (the :class:`~odoviz_server.viewer.tab.Tab`
protocol), never on the session's internals, plus what panels keep in their own widgets: a
:class:`StatefulPanel` contributes its fields of the saved ``ViewerState`` and restores them (the
Scene folder's settings are saved this way). The tab itself holds the rest: the loaded files with
their parser, sampling and offsets, time on z, the active layer, the selection, camera, Pin, what
stepping goes over, and the camera view.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol, cast, runtime_checkable

from odoviz_server.errors import OdovizError
from odoviz_server.model.thresholds import threshold_from_json, threshold_to_json
from odoviz_server.viewer.geometry import ViewOffsets
from odoviz_server.viewer.layers import TrajectoryLayer
from odoviz_server.viewer.state import (
    LoadedFile,
    Mode,
    SelectionState,
    StepOver,
    ViewerState,
    camera_view,
)
from odoviz_server.viewer.tab import Tab


@runtime_checkable
class StatefulPanel(Protocol):
    """A panel whose widgets hold part of the saved state."""

    def save_state(self) -> dict[str, Any]:
        """Its fields of ``ViewerState`` (e.g. ``{"scene": {...}}``), as JSON-ready values."""

    def restore_state(self, state: ViewerState, problems: list[str]) -> None:
        """Show and apply its fields of ``state`` (before the files load); append what failed."""


def capture(tab: Tab, panels: Iterable[object]) -> ViewerState:
    """What ``tab`` would save now; ``panels`` that are :class:`StatefulPanel` add their fields."""
    with tab.lock:
        files, selection = [], None
        for i, layer in enumerate(tab.layers):
            files.append(_file_of(layer))
            if layer.selected is not None:
                selection = SelectionState(file=i, pose=layer.selected)
        active = tab.layers.index(tab.active) if tab.active in tab.layers else None
        camera = tab.client.camera
        view = camera_view(camera.position, camera.look_at) if tab.layers else None
        contributed: dict[str, Any] = {}
        for panel in panels:
            if isinstance(panel, StatefulPanel):
                contributed.update(panel.save_state())
        return ViewerState(files=files, mode=cast(Mode, tab.view.mode), rate=tab.view.rate, active=active,
                           selection=selection, camera=tab.camera_name, pinned=tab.pinned,
                           step_over=cast(StepOver, tab.step_over), view=view, **contributed)


def restore(tab: Tab, panels: Iterable[object], state: ViewerState) -> list[str]:
    """Replace what ``tab`` shows by ``state``: drop the loaded trajectories, apply time on z and
    the panels' fields, load the state's files again through ``tab.load``, re-apply offsets and
    sampling, then the active layer, selection and camera. Returns the problems met (files that no
    longer load, bad offsets or settings); the rest is restored."""
    if tab.closed:
        return []
    tab.clear()
    tab.set_view(state.mode, state.rate)
    problems: list[str] = []
    for panel in panels:
        if isinstance(panel, StatefulPanel):
            panel.restore_state(state, problems)
    layers = [_load_file(tab, f, problems) for f in state.files]
    tab.set_view(state.mode, state.rate)
    with tab.lock:
        active = layers[state.active] if state.active is not None else None
        if active is not None or tab.layers:
            tab.activate((active or tab.layers[-1]).label)
        tab.set_step_over(state.step_over)
        tab.set_camera(state.camera)
    chosen = layers[state.selection.file] if state.selection is not None else None
    if chosen is not None and state.selection is not None and state.selection.pose < len(chosen.loaded.trajectory):
        tab.select(chosen, state.selection.pose)
    tab.set_pinned(state.pinned)
    if state.view is not None and tab.layers:
        with tab.client.atomic():
            tab.client.camera.position = state.view.position
            tab.client.camera.look_at = state.view.look_at
    return problems


def _file_of(layer: TrajectoryLayer) -> LoadedFile:
    offsets = None if layer.offsets == layer.default_offsets else layer.offsets.to_dict()
    return LoadedFile(path=str(layer.loaded.summary.get("path", layer.loaded.path)),
                      parser=layer.loaded.parser.name, every_m=layer.every_m,
                      every_deg=threshold_to_json(layer.every_deg), offsets=offsets)


def _load_file(tab: Tab, file: LoadedFile, problems: list[str]) -> TrajectoryLayer | None:
    """Load one saved file with its offsets and sampling; None (and a problem) when it does not load."""
    drawn = tab.load(file.path, file.parser)
    if drawn is None:
        problems.append(f"`{file.path}` did not load")
        return None
    try:
        if file.offsets is not None:
            tab.set_offsets(ViewOffsets.from_dict(file.offsets), drawn.label)
    except OdovizError as e:
        problems.append(f"offsets of `{file.path}`: {e.message}")
    with tab.lock:
        drawn.resample(file.every_m, threshold_from_json(file.every_deg))
    return drawn
