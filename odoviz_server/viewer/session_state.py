"""Save and restore of one tab's viewer (the **State** folder): what the tab would save, putting a
saved state back, and the browser's local storage and file round trips. Functions of a
:class:`~odoviz_server.viewer.session.Session`, kept apart so that the session stays about drawing
and selecting."""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Any, cast

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.viewer.geometry import ViewOffsets
from odoviz_server.viewer.layers import TrajectoryLayer, View
from odoviz_server.viewer.scene_panel import SceneSettings
from odoviz_server.viewer.state import (
    DOWNLOAD_NAME,
    SAVED,
    STORAGE_KEY,
    LoadedFile,
    Mode,
    SelectionState,
    StepOver,
    ViewerState,
    camera_view,
    deg_from_json,
    deg_to_json,
)

if TYPE_CHECKING:
    from odoviz_server.viewer.session import Session

#: How long a new tab waits for the browser's local storage to answer, seconds.
STORAGE_TIMEOUT_S = 10.0


def state_of(session: Session) -> ViewerState:
    """What this tab would save now."""
    with session.lock:
        files, selection = [], None
        for i, layer in enumerate(session.layers):
            offsets = None if layer.offsets == layer.default_offsets else layer.offsets.to_dict()
            files.append(LoadedFile(path=str(layer.loaded.summary.get("path", layer.loaded.path)),
                                    parser=layer.loaded.parser.name, every_m=layer.every_m,
                                    every_deg=deg_to_json(layer.every_deg), offsets=offsets))
            if layer.selected is not None:
                selection = SelectionState(file=i, pose=layer.selected)
        active = session.layers.index(session.active) if session.active in session.layers else None
        view = camera_view(session.client.camera.position, session.client.camera.look_at) if session.layers else None
        return ViewerState(files=files, mode=cast(Mode, session.view.mode), rate=session.view.rate, active=active,
                           selection=selection, camera=session.camera_name, pinned=session.pinned,
                           step_over=cast(StepOver, session.animate.step_over), view=view,
                           scene=dataclasses.asdict(session.scene_panel.read()))



def restore(session: Session, state: ViewerState) -> list[str]:
    """Replace what this tab shows by ``state``: drop the loaded trajectories, load the state's
    files again through :meth:`load`, re-apply offsets, sampling, time on z, selection and camera.
    Returns the problems met (files that no longer load, bad offsets); the rest is restored."""
    session.player.pause()
    session.animate.show_playing(False)
    with session.lock:
        if session.closed:
            return []
        for layer in session.layers:
            layer.remove()
        session.layers.clear()
        session.active, session.origin, session.sizes, session._slots = None, None, None, 0
        session.selection.forget_minimaps()
        session.selection.clear()
        session.view = View(state.mode, state.rate)
    session.time.mode.value, session.time.rate.value = state.mode, state.rate
    problems: list[str] = []
    if state.scene is not None:
        restore_scene(session, state.scene, problems)
    layers: list[TrajectoryLayer | None] = []
    for f in state.files:
        drawn = session.load(f.path, f.parser)
        layers.append(drawn)
        if drawn is None:
            problems.append(f"`{f.path}` did not load")
            continue
        try:
            if f.offsets is not None:
                session.set_offsets(ViewOffsets.from_dict(f.offsets), drawn.label)
        except OdovizError as e:
            problems.append(f"offsets of `{f.path}`: {e.message}")
        with session.lock:
            drawn.resample(f.every_m, deg_from_json(f.every_deg))
    session.set_view(state.mode, state.rate)
    with session.lock:
        active = layers[state.active] if state.active is not None else None
        if active is not None or session.layers:
            session._activate(active or session.layers[-1])
        session.animate.over.value = state.step_over
        session.camera_name = state.camera
    chosen = layers[state.selection.file] if state.selection is not None else None
    if chosen is not None and state.selection is not None and state.selection.pose < len(chosen.loaded.trajectory):
        session.select(chosen, state.selection.pose)
    session.set_pinned(state.pinned)
    if state.view is not None and session.layers:
        with session.client.atomic():
            session.client.camera.position = state.view.position
            session.client.camera.look_at = state.view.look_at
    return problems



def save(session: Session) -> ViewerState:
    """The Save button: keep the state in this browser's local storage."""
    state = state_of(session)
    session.client.local_storage.set_item(STORAGE_KEY, state.to_json())
    session.tracker.mark_saved(state)
    session.state_panel.show(SAVED)
    session.state_panel.say(f"Saved in this browser at {time.strftime('%H:%M:%S')}.")
    return state



def download_state(session: Session) -> None:
    """The Download state button: the state as a JSON file."""
    text = state_of(session).model_dump_json(indent=2)
    session.client.send_file_download(DOWNLOAD_NAME, text.encode(), save_immediately=True)



def import_state(session: Session, content: bytes) -> None:
    """The Import state upload: restore a downloaded state file."""
    try:
        state = ViewerState.from_json(content)
    except ConfError as e:
        session.state_panel.say(f"Could not import: {e.message}")
        return
    report_restore(session, "Imported", restore(session, state))



def restore_saved(session: Session) -> None:
    """The Restore last session button: the state this browser saved."""
    stored = session._stored
    if stored is None:
        return
    problems = restore(session, stored)
    session.tracker.mark_saved(stored)
    report_restore(session, "Restored", problems)



def report_restore(session: Session, verb: str, problems: list[str]) -> None:
    text = f"{verb} {len(session.layers)} trajectories."
    session.state_panel.say(text + ("" if not problems else " Problems: " + "; ".join(problems)))



def restore_scene(session: Session, scene: dict[str, Any], problems: list[str]) -> None:
    """Set the Scene folder's widgets to ``scene`` (``SceneSettings`` fields) and apply them."""
    try:
        settings = SceneSettings(**scene)
    except TypeError as e:
        problems.append(f"scene settings: {e}")
        return
    for name, value in dataclasses.asdict(settings).items():
        getattr(session.scene_panel, name).value = value
    session.set_scene(session.scene_panel.read())



def probe_storage(session: Session) -> None:
    """On connect: offer "Restore last session" when this browser saved a state (never
    restore silently)."""
    try:
        text = session.client.local_storage.get_item(STORAGE_KEY, timeout=STORAGE_TIMEOUT_S)
    except (RuntimeError, TimeoutError):
        return
    if not text or session.closed:
        return
    try:
        stored = ViewerState.from_json(text)
    except ConfError as e:
        session.state_panel.say(f"The state saved in this browser cannot be restored: {e.message}")
        return
    session._stored = stored
    session.tracker.mark_saved(stored)
    session.state_panel.restore_saved.visible = True



def watch(session: Session) -> None:
    if not session.closed:
        session.state_panel.show(session.tracker.indicator(state_of(session)))
