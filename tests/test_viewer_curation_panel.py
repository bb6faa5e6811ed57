"""The viewer's Curation folder on two real RobotCar runs: the same matches as the pipeline, one
line per match at the layers' scene positions, and exports a data loader reads back."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import orjson
import pytest

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.matching import MatchParams
from odoviz_server.curation.pipelines import cached_steps
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.viewer.curation_panel import NONE, CurationPanel, match_segments
from odoviz_server.viewer.layers import TrajectoryLayer, View

DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"


class Fake:
    """Records every ``add_*`` call of a viser GUI or scene API and returns settable handles."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def add_folder(self, label: str, **kwargs: Any) -> Any:
        return contextlib.nullcontext()

    def __getattr__(self, name: str) -> Any:
        def add(*args: Any, **kwargs: Any) -> Any:
            self.calls.append((name, {"args": args, **kwargs}))
            handle = SimpleNamespace(value=kwargs.get("initial_value"), options=kwargs.get("options"), content="",
                                     remove=lambda: self.calls.append(("remove", {})))
            handle.on_click = lambda fn: fn
            handle.on_update = lambda fn: fn
            return handle
        return add


def curation_panel(gui: Any, scene: Any, layers: Callable[[], list[TrajectoryLayer]],
                   download: Callable[[str, bytes], object], data_root: Path) -> CurationPanel:
    """The Curation folder on stand-ins for the parts of a tab's PanelContext it uses."""
    context = SimpleNamespace(gui=gui, scene=scene, layers=layers, download=download, data_root=data_root)
    return CurationPanel(context)  # type: ignore[arg-type]


def test_match_segments_join_matched_queries_only() -> None:
    ref = np.arange(12.0).reshape(4, 3)
    tgt = -np.arange(9.0).reshape(3, 3)
    seg = match_segments(ref, np.array([0, 2, 3]), tgt, np.array([2, -1, 0]))
    assert seg.shape == (2, 2, 3) and seg.dtype == np.float32
    assert seg[0].tolist() == [ref[0].tolist(), tgt[2].tolist()] and seg[1].tolist() == [ref[3].tolist(), tgt[0].tolist()]


@pytest.fixture()
def layers(shared_data: Path, tmp_path: Path) -> list[TrajectoryLayer]:
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=shared_data)
    memo, scene, made = Memo(), Fake(), []
    origin = None
    for slot, relative in enumerate((DAY, NIGHT)):
        loaded = store.open(shared_data / relative)
        layer = TrajectoryLayer(scene, slot, loaded, cached_steps(memo, loaded), lambda *_: None)
        origin = layer.place(View(), origin)
        layer.draw(0.5, 1.0)
        made.append(layer)
    return made


def test_match_draws_one_line_per_match_and_exports(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    gui, scene, downloads = Fake(), Fake(), []
    panel = curation_panel(gui, scene, lambda: layers, lambda name, data: downloads.append((name, data)), shared_data)
    assert panel.match() is None and "second traversal" in panel.status.content  # no target chosen yet
    panel.refresh_targets()
    assert panel.target.options == (layers[1].label,) and panel.target.value == layers[1].label
    found = panel.match()
    assert found is not None
    reference, target = layers
    (direct,) = curation.match(Traversal.of(reference.loaded), reference.sampled, [Traversal.of(target.loaded)],
                               MatchParams())
    assert found.matches.tolist() == direct.matches.tolist() and found.matched.sum() > 0
    (name, kwargs), = [c for c in scene.calls if c[0] == "add_line_segments"]
    assert len(kwargs["points"]) == int(found.matched.sum())
    first = int(np.flatnonzero(found.matched)[0])
    np.testing.assert_allclose(kwargs["points"][0], [reference.positions[found.queries[first]],
                                                     target.positions[found.matches[first]]])
    assert f"Matched: {int(found.matched.sum())} of {len(found.queries)}" in panel.status.content

    pairs = orjson.loads(panel.export_correspondences() or b"")
    assert pairs["kind"] == "correspondences" and pairs["provenance"]["traversals"][0]["source"] == DAY
    samples = orjson.loads(panel.export_samples() or b"")
    assert samples["count"] == len(reference.sampled)
    classes = orjson.loads(panel.export_location_classes() or b"")
    assert classes["kind"] == "location_classes" and classes["n_classes"] > 0
    assert "Location classes:" in panel.status.content
    assert [n for n, _ in downloads] == [f"correspondences_{reference.loaded.id}.json",
                                         f"sampled_poses_{reference.loaded.id}.json",
                                         f"location_classes_{reference.loaded.id}.json"]


def test_without_a_second_trajectory_nothing_is_drawn(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    gui, scene = Fake(), Fake()
    panel = curation_panel(gui, scene, lambda: layers[:1], lambda *_: None, shared_data)
    panel.refresh_targets()
    assert panel.target.options == (NONE,) and panel.match() is None
    assert panel.export_correspondences() is None and panel.export_location_classes() is None
    assert not [c for c in scene.calls if c[0] == "add_line_segments"]


def test_lines_follow_time_on_z(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    scene = Fake()
    panel = curation_panel(Fake(), scene, lambda: layers, lambda *_: None, shared_data)
    panel.refresh_targets()
    found = panel.match()
    assert found is not None
    origin = layers[0].place(View("index", 0.01), None)
    layers[1].place(View("index", 0.01), origin)
    panel.redraw()
    *_, (name, kwargs) = [c for c in scene.calls if c[0] == "add_line_segments"]
    first = int(np.flatnonzero(found.matched)[0])
    assert kwargs["points"][0][1][2] == pytest.approx(layers[1].positions[found.matches[first]][2])
    assert ("remove", {}) in scene.calls  # the old lines went first


def test_match_settings_change_the_match_and_the_export(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    panel = curation_panel(Fake(), Fake(), lambda: layers, lambda *_: None, shared_data)
    panel.refresh_targets()
    assert panel.params() == MatchParams()
    loose = panel.match()
    panel.settings["tau_loss"].value = 1.0
    panel.settings["radius_m"].value = 5.0
    strict = panel.match()
    assert loose is not None and strict is not None
    assert 0 < strict.matched.sum() < loose.matched.sum()
    reference, target = layers
    (direct,) = curation.match(Traversal.of(reference.loaded), reference.sampled, [Traversal.of(target.loaded)],
                               MatchParams(tau_loss=1.0, radius_m=5.0))
    assert strict.matches.tolist() == direct.matches.tolist()
    pairs = orjson.loads(panel.export_correspondences() or b"")
    used = pairs["provenance"]["parameters"]["matching"]
    assert used["tau_loss"] == 1.0 and used["radius_m"] == 5.0


def test_match_settings_read_infinity_and_reject_bad_values(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    panel = curation_panel(Fake(), Fake(), lambda: layers, lambda *_: None, shared_data)
    panel.refresh_targets()
    panel.settings["tau_loss"].value = 1e9
    assert panel.params().tau_loss == float("inf")
    panel.settings["radius_m"].value = 0.0
    assert panel.match() is None and "radius_m" in panel.status.content


def test_clear_forgets_the_match_and_its_lines(layers: list[TrajectoryLayer], shared_data: Path) -> None:
    scene = Fake()
    panel = curation_panel(Fake(), scene, lambda: layers, lambda *_: None, shared_data)
    panel.refresh_targets()
    assert panel.match() is not None
    panel.clear()
    assert panel.result is None and panel.status.content == "Matched: —" and ("remove", {}) in scene.calls


def test_export_format_choice_sends_tum_kitti_and_csv(layers: list[TrajectoryLayer], shared_data: Path,
                                                      tmp_path: Path) -> None:
    """"Export format" beside the downloads: TUM and KITTI (poses + times) files evo reads, CSV, and a
    clear status for location classes, which are not poses."""
    from evo.tools import file_interface as evo_io  # a test dependency

    gui, downloads = Fake(), []
    panel = curation_panel(gui, Fake(), lambda: layers, lambda name, data: downloads.append((name, data)),
                           shared_data)
    (_, dropdown), = [c for c in gui.calls if c[0] == "add_dropdown" and c[1]["args"] == ("Export format",)]
    assert dropdown["options"] == ("json", "tum", "kitti", "csv") and panel.format.value == "json"
    reference = layers[0]
    stem = f"sampled_poses_{reference.loaded.id}"

    panel.format.value = "tum"
    panel.export_samples()
    (name, data), = downloads
    assert name == f"{stem}.tum"
    (tmp_path / name).write_bytes(data)
    evo = evo_io.read_tum_trajectory_file(str(tmp_path / name))
    np.testing.assert_allclose(evo.positions_xyz, reference.loaded.trajectory.positions_xyz_m[reference.sampled],
                               atol=1e-6)

    downloads.clear()
    panel.format.value = "kitti"
    panel.export_samples()
    assert [n for n, _ in downloads] == [f"{stem}.txt", f"{stem}_times.txt"]
    assert len(downloads[0][1].splitlines()) == len(downloads[1][1].splitlines()) == len(reference.sampled)

    downloads.clear()
    panel.refresh_targets()
    panel.format.value = "tum"
    panel.export_correspondences()
    pairs = f"correspondences_{reference.loaded.id}"
    assert [n for n, _ in downloads] == [f"{pairs}_t0_reference.tum", f"{pairs}_t0_target.tum"]

    downloads.clear()
    assert panel.export_location_classes() is None and "choose json or csv" in panel.status.content
    panel.format.value = "csv"
    data = panel.export_location_classes()
    assert data is not None and data.startswith(b"class,location,traversal,pose,image\n")
    assert [n for n, _ in downloads] == [f"location_classes_{reference.loaded.id}.csv"]
