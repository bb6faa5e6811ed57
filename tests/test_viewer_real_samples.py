"""A walk through the viewer on every real trajectory sample in ../shared/data: each loads with the
parser auto-detected, draws, is selected and stepped with its info panel filled, gets a mini-map
(on tiles from a local tile server where it has lon/lat), samples, changes time-on-z mode, matches
another traversal where there is one, and is removed. The stand-in client of
test_viewer_offsets_panel.py replaces the browser; tests/browser covers the same on the demo."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import test_viewer_offsets_panel as stand_in
from tile_server import serve_tiles

from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.viewer.panels import MODES
from odoviz_server.viewer.session import Session, ViewerContext
from odoviz_server.viewer.tiles import TileSource

#: Every real trajectory file there is, with the parser auto-detection must pick.
SAMPLES = {
    "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv": "robotcar_ins",
    "oxford_robotcar/2014-12-02-15-30-08/gps/gps.csv": "robotcar_gps",
    "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv": "robotcar_ins",
    "oxford_robotcar/2014-12-10-18-10-50/gps/gps.csv": "robotcar_gps",
    "kitti_odometry/KITTI_00_gt.txt": "kitti",
    "kitti_odometry/anecjong_seq04_first3/poses/04.txt": "kitti",
    "new_college/ImageCollectionCoordinates.txt": "new_college",
    "bdd100k/info/0000f77c-6257be58.json": "bdd100k",
    "cmu_seasons_nvm_substitute/model.nvm": "nvm",
    "cmu_seasons_nvm_substitute/kapture_aachen_excerpt/aachen_two_parts.nvm": "nvm",
    "cmu_seasons_nvm_substitute/kapture_aachen_excerpt/aachen_cvpr2018_db.nvm": "nvm",
}


@pytest.fixture(scope="module")
def real_context(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ViewerContext]:
    registry = build_registry(use_entry_points=False)
    state = tmp_path_factory.mktemp("real-viewer")
    with serve_tiles() as tiles:
        yield ViewerContext(TrajectoryStore(registry, state / "cache", data_root=shared_data), registry,
                            shared_data, Memo(), TileSource(tiles.url, state / "tiles"), "(c) test")


@pytest.fixture()
def real_session(real_context: ViewerContext) -> Iterator[Session]:
    with stand_in.stand_in_session(real_context) as made:
        yield made


@pytest.mark.parametrize("relative", sorted(SAMPLES))
def test_walk_through(real_session: Session, relative: str) -> None:
    session = real_session
    layer = session.load(relative)
    assert layer is not None, session.data.status.content
    assert layer.loaded.parser.name == SAMPLES[relative]
    assert f"Drew {len(layer.loaded.trajectory)} poses" in session.data.status.content
    assert np.isfinite(layer.positions[layer.loaded.trajectory.valid]).all()

    first = int(np.flatnonzero(layer.loaded.trajectory.valid)[0])
    session.select(layer, first)
    details = session.selection.details.content
    assert f"| Index | {first}" in details and "| Timestamp |" in details
    assert session.selection.minimap.visible
    has_gps = layer.loaded.trajectory.gps_lla is not None
    assert ("| Lat | — |" not in details) == has_gps and ("OpenStreetMap" in details) == has_gps
    session.animate.over.value = "all"  # a three-pose file keeps one pose at the default sampling
    stepped = session.step(1)
    assert stepped is not None and stepped > first and layer.selected == stepped
    if has_gps:  # the mini-map's tiles arrive in the background and replace the bare track
        track = session.selection._maps[(layer, "gps")]
        assert track.tiled.wait(10)

    count = layer.resample(5.0, 10.0)
    assert 1 <= count <= len(layer.loaded.trajectory) and len(layer.sampled) == count
    before = layer.positions.copy()
    for mode in MODES:
        session.set_view(mode, 0.5)
        assert np.isfinite(layer.positions[layer.loaded.trajectory.valid]).all()
    assert layer.positions.shape == before.shape
    assert session.remove(layer.label) and session.layers == []


def test_two_real_traversals_match_and_one_is_removed(real_session: Session) -> None:
    session = real_session
    day = session.load("oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv")
    night = session.load("oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv")
    assert day is not None and night is not None
    session.activate(day.label)
    found = session.curation.match()
    assert found is not None and found.matched.sum() > 100, session.curation.status.content
    assert session.remove(night.label)
    assert session.curation.result is None and session.layers == [day]
