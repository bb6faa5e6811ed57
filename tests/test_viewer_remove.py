"""Removing a loaded trajectory from a tab: its scene nodes, selection and match go, the other
trajectories stay, and a load after the last removal is framed as a first one. Driven through the
Data folder's "Loaded" dropdown and "Remove" button on the stand-in client of
test_viewer_offsets_panel.py."""

from __future__ import annotations

import numpy as np
import test_viewer_offsets_panel as stand_in

from odoviz_server.viewer.panels import NONE_LOADED
from odoviz_server.viewer.session import Session

INS, KITTI = stand_in.INS, stand_in.KITTI
DUSK = "oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv"
context, session = stand_in.context, stand_in.session


def press_remove(session: Session, label: str) -> None:
    """Choose ``label`` in "Loaded" and run the Remove button's callbacks as a click would."""
    session.data.loaded.value = label
    for callback in session.data.remove_button._impl.update_cb:
        callback(None)


def test_remove_keeps_the_others_and_forgets_the_match(session: Session) -> None:
    day, dusk = session.load(INS), session.load(DUSK)
    assert day is not None and dusk is not None
    assert session.data.loaded.options == (day.label, dusk.label) and not session.data.remove_button.disabled
    session.activate(day.label)
    session.curation.refresh_targets()
    assert session.curation.match() is not None and session.curation._lines is not None
    session.select(dusk, 10)
    press_remove(session, dusk.label)
    assert session.layers == [day] and session.active is day
    assert session.curation.result is None and session.curation._lines is None
    assert session.curation.target.options == ("(none)",)
    assert session.selection.details.content.startswith("Click a pose")
    assert session.data.loaded.options == (day.label,) and f"Removed {dusk.label}" in session.data.status.content
    assert session.sampling.trajectory.options == (day.label,)
    assert day.selected is None and np.isfinite(day.positions).all()


def test_removing_the_last_one_resets_the_scene(session: Session) -> None:
    first = session.load(KITTI)
    assert first is not None
    origin = session.origin.copy()  # type: ignore[union-attr]
    assert session.remove(first.label) and not session.remove(first.label)
    assert session.layers == [] and session.active is None and session.origin is None
    assert session.data.loaded.options == (NONE_LOADED,) and session.data.remove_button.disabled
    assert session.sampling.trajectory.disabled and session.scene_panel._grid is None
    again = session.load(INS)  # a new first load: its own origin, its own framing
    assert again is not None and session.layers == [again]
    assert session.origin is not None and not np.allclose(session.origin, origin)
