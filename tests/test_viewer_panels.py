"""The tab's composition: every built-in folder is a ViewerPanel of the same PanelContext a plugin
gets, panels hear the optional selection event, close() comes without the tab's lock, and a change
made by anyone (a restore, a plugin, a direct call) reaches every folder. Runs on the stand-in
client of test_viewer_offsets_panel.py."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import test_viewer_offsets_panel as stand_in

from odoviz_server.errors import ConfError
from odoviz_server.registry import PANEL_METHODS, build_registry
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.session import Session, ViewerContext

INS, KITTI = stand_in.INS, stand_in.KITTI
context, session = stand_in.context, stand_in.session

PLUGIN = '''
import threading

HEARD = []

class Panel:
    def __init__(self, context):
        self.context = context
    def redraw(self):
        pass
    def layers_changed(self):
        pass
    def selection_changed(self):
        layer, pose = self.context.tab.selected()
        HEARD.append(("selection_changed", pose))
    def close(self):
        # A thread of the panel's own that needs the tab's lock must be able to finish.
        got = []

        def work():
            got.append(self.context.lock.acquire(timeout=2.0))
            if got[0]:
                self.context.lock.release()

        worker = threading.Thread(target=work)
        worker.start()
        worker.join()
        HEARD.append(("close", got[0]))

def register(registry):
    registry.add_viewer_panel(Panel)
'''


@pytest.fixture()
def listening(tmp_path: Path, context: ViewerContext) -> Iterator[tuple[Session, list]]:
    (tmp_path / "listener.py").write_text(PLUGIN)
    registry = build_registry([tmp_path], use_entry_points=False)
    with stand_in.stand_in_session(ViewerContext(context.store, registry, context.data_root, context.memo)) as made:
        panel = made.plugin_panels["listener"]
        yield made, type(panel).__init__.__globals__["HEARD"]


def test_built_in_folders_are_viewer_panels_of_the_plugin_context(session: Session) -> None:
    panels = session.builtin_panels
    assert list(panels) == ["data", "time", "sampling", "selection", "offsets", "scene", "curation", "animate",
                            "state"]
    for name, panel in panels.items():
        assert all(callable(getattr(panel, method, None)) for method in PANEL_METHODS), name
    plugin_context = session._panel_context()
    assert isinstance(plugin_context, PanelContext) and plugin_context.tab is session


def test_plugins_hear_the_selection_and_close_without_the_lock(listening: tuple[Session, list]) -> None:
    made, heard = listening
    layer = made.load(KITTI)
    assert layer is not None
    made.select(layer, 5)
    assert heard[-1] == ("selection_changed", 5)
    made.set_pinned(True)
    assert heard[-1] == ("selection_changed", 5)
    made.close()
    assert heard[-1] == ("close", True)


def test_a_removal_by_anyone_reaches_every_folder(session: Session) -> None:
    day, kitti = session.load(INS), session.load(KITTI)
    assert day is not None and kitti is not None
    session.select(kitti, 3)
    session.clear()  # what a restore does first
    assert session.layers == [] and session.active is None
    assert f"Removed {day.label}, {kitti.label}." in session.data.status.content
    assert session.data.loaded.options == ("(none)",) and session.sampling.trajectory.disabled
    assert session.selection.details.content.startswith("Click a pose") and not session.selection._maps
    assert session.offsets_panel.target.content == "Offsets of: (none loaded)"
    assert session.scene_panel._grid is None
    again = session.load(KITTI)
    assert again is not None and again.label.startswith("1: ")  # slot numbers start again


def test_the_grid_follows_time_on_z(session: Session) -> None:
    layer = session.load(INS)
    assert layer is not None
    session.set_view("altitude", 0.0)
    low, _ = layer.extent_m()
    assert session.scene_panel._grid is not None
    assert float(session.scene_panel._grid.position[2]) == pytest.approx(float(low[2]), abs=1e-3)
    session.set_view("index", 2.0)  # lifted: the lowest pose stays the first one
    assert session.time.mode.value == "index" and session.time.rate.value == 2.0  # the folder follows
    assert float(session.scene_panel._grid.position[2]) == pytest.approx(float(layer.extent_m()[0][2]), abs=1e-3)


def test_step_over_is_the_tabs_and_the_dropdown_follows(session: Session) -> None:
    layer = session.load(INS)
    assert layer is not None
    session.set_step_over("all")
    assert session.animate.over.value == "all"
    first = session.step(1)
    assert first is not None and session.step(1) == first + 1
    session.set_step_over("sideways")  # unknown: back to the sampled poses
    assert session.step_over == "sampled" and session.animate.over.value == "sampled"
    assert np.isin(session.step(1), layer.sampled)


def test_unknown_camera_preset_is_refused(session: Session) -> None:
    with pytest.raises(ConfError, match="oblique, top"):
        session.scene_panel.preset_view("sideways")


def test_closing_stops_the_tabs_threads(session: Session) -> None:
    assert session.load(KITTI) is not None
    session.animate.delay.value = 10.0
    session.animate.toggle_play()
    thread = session.animate.player._thread
    session.close()
    assert thread is not None and not thread.is_alive() and not session.state_panel.watcher.thread.is_alive()
    assert session.layers == [] and session.step(1) is None
