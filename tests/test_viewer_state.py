"""Save and restore: the state model's JSON round trip and checks, the saved/changed indicator, and a
real session's state restored into another session (files re-loaded, settings re-applied)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import pytest
import test_viewer_playback as playback

from odoviz_server.errors import ConfError
from odoviz_server.model.thresholds import threshold_from_json, threshold_to_json
from odoviz_server.viewer.geometry import ViewOffsets
from odoviz_server.viewer.session import Session
from odoviz_server.viewer.state import (
    CHANGED,
    NOT_SAVED,
    SAVED,
    CameraView,
    LoadedFile,
    SaveTracker,
    SelectionState,
    ViewerState,
    camera_view,
)

INS, KITTI, wait = playback.INS, playback.KITTI, playback.wait
#: The live-session fixtures of test_viewer_playback (a viser server and raw websocket clients).
demo, live_session = playback.demo, playback.live_session


def sample_state() -> ViewerState:
    return ViewerState(
        files=[LoadedFile(path=INS, parser="robotcar_ins", every_m=12.0, every_deg=None,
                          offsets={"position_m": [1.0, 2.0, 3.0]}),
               LoadedFile(path=KITTI, every_m=5.0, every_deg=30.0)],
        mode="index", rate=0.2, active=0, selection=SelectionState(file=1, pose=7), camera="stereo_left",
        pinned=True, step_over="all", view=CameraView(position=(1.0, 2.0, 3.0), look_at=(0.0, 0.0, 0.0)),
        scene={"grid": False})


def test_state_round_trips_through_json() -> None:
    state = sample_state()
    text = state.to_json()
    assert ViewerState.from_json(text) == state
    assert ViewerState.from_json(text).to_json() == text  # canonical
    assert ViewerState.from_json(json.dumps(json.loads(text), indent=2)) == state  # a downloaded file
    assert ViewerState.from_json(ViewerState().to_json()) == ViewerState()


@pytest.mark.parametrize("change", [
    {"version": 99}, {"surprise": 1}, {"mode": "sideways"}, {"rate": -1}, {"active": 5},
    {"selection": {"file": 2, "pose": 0}}, {"files": [{"path": INS, "every_m": 0}]}])
def test_bad_states_are_refused(change: dict[str, object]) -> None:
    data = {**json.loads(sample_state().to_json()), **change}
    with pytest.raises(ConfError):
        ViewerState.from_json(json.dumps(data))
    with pytest.raises(ConfError):
        ViewerState.from_json("not json")


def test_infinity_and_camera_rounding() -> None:
    assert threshold_to_json(math.inf) is None and threshold_from_json(None) == math.inf
    assert threshold_from_json(threshold_to_json(15.0)) == 15.0
    view = camera_view((1.00001, -0.0000001, 2.5), (0, 0, 0))
    assert view.position == (1.0, 0.0, 2.5)


def test_indicator_follows_the_last_save() -> None:
    tracker = SaveTracker()
    state = sample_state()
    assert tracker.indicator(state) == NOT_SAVED
    tracker.mark_saved(state)
    assert tracker.indicator(state) == SAVED
    moved = state.model_copy(update={"rate": 0.3})
    assert tracker.indicator(moved) == CHANGED
    assert tracker.indicator(state.model_copy()) == SAVED  # back to what was saved
    tracker.mark_saved(moved)
    assert tracker.indicator(moved) == SAVED


def test_session_state_restores_into_another_session(live_session: Callable[[], Session]) -> None:
    one, two = live_session(), live_session()
    ins, kitti = one.load(INS), one.load(KITTI)
    assert ins is not None and kitti is not None
    one.resample(30.0, 45.0)  # the active (last loaded) one: KITTI
    one.set_view("index", 0.1)
    one.set_offsets(ViewOffsets(position_m=(5.0, 0.0, 0.0), rotation_deg=(-90.0, 0.0, 0.0)), kitti.label)
    one.activate(ins.label)
    one.select(ins, 40)
    one.set_pinned(True)
    saved = one.state()
    assert [f.path for f in saved.files] == [INS, KITTI] and saved.active == 0
    assert saved.files[0].offsets is None and saved.files[1].offsets is not None
    assert saved.selection == SelectionState(file=0, pose=40) and saved.view is not None

    problems = two.restore(ViewerState.from_json(saved.to_json()))
    assert problems == []
    assert two.state().model_copy(update={"view": None}) == saved.model_copy(update={"view": None})
    assert two.state().view == saved.view
    assert two.layers[1].every_deg == 45.0 and two.layers[1].offsets == one.layers[1].offsets
    assert two.time.mode.value == "index" and two.selection.pin.value is True
    assert two.sampling.trajectory.value == two.layers[0].label


def test_restore_reports_files_that_no_longer_load(live_session: Callable[[], Session]) -> None:
    session = live_session()
    state = ViewerState(files=[LoadedFile(path="no/such/file.csv", every_m=10.0),
                               LoadedFile(path=KITTI, every_m=10.0)], active=1)
    problems = session.restore(state)
    assert len(problems) == 1 and "no/such/file.csv" in problems[0]
    assert len(session.layers) == 1 and session.active is session.layers[0]


def test_save_marks_saved_then_a_change_shows(live_session: Callable[[], Session]) -> None:
    session = live_session()
    session.load(KITTI)
    session.state_panel.save()
    wait(lambda: session.state_panel.indicator.content == SAVED)
    session.set_view("index", 1.0)
    wait(lambda: session.state_panel.indicator.content == CHANGED)
    session.state_panel.import_state(b"{}")  # a valid, empty state: nothing loaded
    assert not session.layers and "Imported 0" in session.state_panel.message.content
    session.state_panel.import_state(b"nonsense")
    assert "Could not import" in session.state_panel.message.content
