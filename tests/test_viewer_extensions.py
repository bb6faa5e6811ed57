"""The add_viewer_panel hook: a plugin file's panel is built once per tab, adds its own folder, and
hears of loads, time-on-z changes and the tab closing; a failing plugin panel leaves the tab working."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import test_viewer_offsets_panel as stand_in

from odoviz_server.errors import PluginError
from odoviz_server.registry import Registry, build_registry
from odoviz_server.viewer.session import Session, ViewerContext

PLUGIN = '''
EVENTS = []

class Panel:
    def __init__(self, context):
        self.context = context
        with context.gui.add_folder("Recorder"):
            self.text = context.gui.add_markdown("none")
    def redraw(self):
        EVENTS.append(("redraw", [la.label for la in self.context.layers()]))
    def layers_changed(self):
        EVENTS.append(("layers_changed", [la.label for la in self.context.layers()]))
    def close(self):
        EVENTS.append(("close", []))

def register(registry):
    registry.add_viewer_panel(Panel)
'''
BROKEN = '''
def register(registry):
    registry.add_viewer_panel(lambda context: 1 / 0)
'''


@pytest.fixture()
def plugin_session(tmp_path: Path, context: ViewerContext) -> Iterator[tuple[Session, list]]:
    (tmp_path / "recorder.py").write_text(PLUGIN)
    (tmp_path / "broken.py").write_text(BROKEN)
    registry = build_registry([tmp_path], use_entry_points=False)
    ctx = ViewerContext(context.store, registry, context.data_root, context.memo)
    with stand_in.stand_in_session(ctx) as session:
        panel = session.plugin_panels["recorder"]
        yield session, type(panel).__init__.__globals__["EVENTS"]  # the plugin file's own list


context = stand_in.context


def test_a_plugin_panel_hears_the_session(plugin_session: tuple[Session, list]) -> None:
    session, events = plugin_session
    assert "recorder" in session.plugin_panels and "broken" not in session.plugin_panels  # failed to start
    layer = session.load(stand_in.KITTI)
    assert layer is not None and ("layers_changed", [layer.label]) in events
    events.clear()
    session.set_view("index", 0.1)
    assert events == [("redraw", [layer.label])]
    session.remove(layer.label)
    assert events[-1] == ("layers_changed", [])
    session.close()
    assert events[-1] == ("close", [])


class NoClose:
    def __init__(self, context: object) -> None:
        self.context = context

    def redraw(self) -> None: ...

    def layers_changed(self) -> None: ...


class TwoArguments(NoClose):
    def __init__(self, context: object, extra: object) -> None:
        super().__init__(context)

    def close(self) -> None: ...


def test_the_hook_checks_its_argument() -> None:
    registry = Registry()
    registry._current = "mine"
    with pytest.raises(PluginError, match=r"plugin 'mine': add_viewer_panel needs a callable factory\(context\) "
                                          r"-> ViewerPanel, got 42 \(int\)"):
        registry.add_viewer_panel(42)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match=r"plugin 'mine': add_viewer_panel: the factory .*<lambda>\(\) must take one "
                                          "argument, the tab's PanelContext"):
        registry.add_viewer_panel(lambda: None)  # type: ignore[arg-type,misc]
    with pytest.raises(PluginError, match=r"factory TwoArguments\(context, extra\) must take one"):
        registry.add_viewer_panel(TwoArguments)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match="class NoClose lacks the ViewerPanel method[(]s[)] close"):
        registry.add_viewer_panel(NoClose)  # type: ignore[arg-type]
    assert registry.viewer_panels == {}
    registry.add_viewer_panel(lambda context: None)  # type: ignore[arg-type,return-value]
    with pytest.raises(PluginError, match="two viewer panels"):
        registry.add_viewer_panel(lambda context: None)  # type: ignore[arg-type,return-value]


def test_the_hook_checks_the_methods_of_the_published_protocol() -> None:
    """The registry's class check (PANEL_METHODS) follows ``ViewerPanel``, the published interface."""
    from odoviz_server.registry import PANEL_METHODS
    from odoviz_server.viewer.extensions import ViewerPanel

    assert set(PANEL_METHODS) == {name for name in vars(ViewerPanel) if not name.startswith("_")}
