"""The htmap plugin's viewer panel (plugins/htmap/htmap_panel.py, the **HTMap** folder) on the real
result set and the real RobotCar run it belongs to, with a stand-in client: it draws the locations
and loops, follows time on z and resampling, clears, and shows errors in its markdown."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import test_viewer_offsets_panel as stand_in
from test_plugin_htmap_routes import NIGHT, REAL, hand_img2loc, hand_pairs

from odoviz_server.htmap.overlay import LOOP_RGB
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.viewer.session import Session, ViewerContext


@pytest.fixture()
def real_session(shared_data: Path, tmp_path: Path) -> Iterator[Session]:
    registry = build_registry(use_entry_points=False)
    context = ViewerContext(TrajectoryStore(registry, tmp_path / "cache", data_root=shared_data), registry,
                            shared_data, Memo())
    with stand_in.stand_in_session(context) as made:
        yield made


def test_panel_draws_follows_time_on_z_and_clears(real_session: Session, shared_data: Path) -> None:
    session = real_session
    panel = session.plugin_panels["htmap"]
    assert panel.folder.value == REAL and panel.result.options == ("45",)  # type: ignore[attr-defined]
    assert panel.show() is None and "load a trajectory" in panel.status.content  # type: ignore[attr-defined]
    layer = session.load(NIGHT)
    assert layer is not None
    answer = panel.show()  # type: ignore[attr-defined]
    assert answer is not None, panel.status.content  # type: ignore[attr-defined]
    cloud, lines = panel._cloud, panel._lines  # type: ignore[attr-defined]
    locs = hand_img2loc(shared_data / REAL / "htmap_img2loc_45.txt")
    pairs = np.array(hand_pairs(shared_data / REAL / "htmap_loops_processed_45.txt", dense=False))
    assert np.array_equal(answer.overlay.locations, locs) and len(cloud.points) == 870
    assert np.array_equal(cloud.colors, answer.overlay.colours_rgb) and cloud.point_size > layer.point_size
    assert np.array_equal(cloud.points, layer.positions[layer.sampled])
    assert lines.points.shape == (21, 2, 3) and (lines.colors == LOOP_RGB).all()
    assert np.array_equal(lines.points, layer.positions[layer.sampled[pairs]])
    assert "| Locations | 84 |" in panel.status.content and "| Loops | 21 |" in panel.status.content  # type: ignore[attr-defined]
    assert panel.histogram.visible  # type: ignore[attr-defined]

    before = np.array(lines.points)
    session.set_view("index", 1.0)
    assert not np.array_equal(lines.points, before)
    assert np.array_equal(cloud.points, layer.positions[layer.sampled])
    assert np.array_equal(lines.points, layer.positions[layer.sampled[pairs]])

    session.resample(11.0, 15.0)
    assert panel.shown is None and panel._cloud is None  # type: ignore[attr-defined]
    assert f"resampled to {len(layer.sampled)} poses" in panel.status.content and "870" in panel.status.content  # type: ignore[attr-defined]
    session.resample(12.0, 15.0)
    assert panel.show() is not None  # type: ignore[attr-defined]
    assert session.remove(layer.label)
    assert panel.shown is None and panel._lines is None and "was removed" in panel.status.content  # type: ignore[attr-defined]


def test_panel_follows_a_resampling_that_keeps_the_count(real_session: Session) -> None:
    session = real_session
    panel = session.plugin_panels["htmap"]
    layer = session.load(NIGHT)
    assert layer is not None and panel.show() is not None  # type: ignore[attr-defined]
    with session.lock:
        layer.sampled = layer.sampled.copy()
        layer.sampled[1] += 1  # another sampling of the same count
        session._tell("layers_changed")
    shown = panel.shown  # type: ignore[attr-defined]
    assert shown is not None and np.array_equal(shown[1].sample_index, layer.sampled)
    assert np.array_equal(panel._cloud.points, layer.positions[layer.sampled])  # type: ignore[attr-defined]


def test_panel_shows_errors_in_its_markdown(real_session: Session) -> None:
    session = real_session
    panel = session.plugin_panels["htmap"]
    assert session.load(NIGHT) is not None
    panel.ground_truth.value = "htmap/htmap_gt_loops/loops_k06.csv"  # type: ignore[attr-defined]
    assert panel.show() is None  # type: ignore[attr-defined]
    text = panel.status.content  # type: ignore[attr-defined]
    assert "1101" in text and "870" in text and "/work" not in text
    panel.ground_truth.value = ""  # type: ignore[attr-defined]
    panel.folder.value = "../etc"  # type: ignore[attr-defined]
    panel.refresh_results()  # type: ignore[attr-defined]
    assert "not allowed" in panel.status.content and panel.result.options == ("(none)",)  # type: ignore[attr-defined]
    assert panel.show() is None and "not allowed" in panel.status.content  # type: ignore[attr-defined]
