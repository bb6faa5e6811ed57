"""The Offsets folder: edits re-place the active trajectory at once, rotations snap to 45°, reset
restores the parser's defaults. viser's server-level GUI and scene stand in for a client's (same
handle classes, no browser), so the widgets' callbacks run as they do for a tab."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import viser

from odoviz_server.demo import generate
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.viewer.geometry import ViewOffsets, apply_offsets
from odoviz_server.viewer.layers import TrajectoryLayer
from odoviz_server.viewer.offsets_panel import SWAPS, swap_label
from odoviz_server.viewer.session import Session, ViewerContext

KITTI = "kitti/poses/00.txt"
INS = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"


class _Anything:
    """Stands in for client features these tests do not look at (local storage, downloads, ...):
    every attribute is itself, every call returns None."""

    def __getattr__(self, _: str) -> _Anything:
        return self

    def __call__(self, *_: Any, **__: Any) -> None:
        return None


class ServerAsClient:
    """A viser server's GUI and scene in place of one client's; the camera records what is set."""

    def __getattr__(self, _: str) -> _Anything:
        return _Anything()

    def __init__(self, server: viser.ViserServer) -> None:
        self.gui, self.scene, self.atomic = server.gui, server.scene, server.atomic
        self.camera = SimpleNamespace()
        self.notifications: list[tuple[Any, ...]] = []

    def add_notification(self, *args: Any, **_: Any) -> None:
        self.notifications.append(args)


@pytest.fixture(scope="module")
def context(tmp_path_factory: pytest.TempPathFactory) -> ViewerContext:
    root = generate(tmp_path_factory.mktemp("offsets") / "demo", images=False)
    registry = build_registry(use_entry_points=False)
    return ViewerContext(TrajectoryStore(registry, root.parent / "cache"), registry, root, Memo())


@contextlib.contextmanager
def stand_in_session(context: ViewerContext) -> Iterator[Session]:
    """A Session on a fresh viser server's GUI and scene (no browser); closed and stopped after."""
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = Session(ServerAsClient(server), context)  # type: ignore[arg-type]
    try:
        yield session
    finally:
        session.close()
        server.stop()


@pytest.fixture()
def session(context: ViewerContext) -> Iterator[Session]:
    with stand_in_session(context) as made:
        yield made


def view_xy(layer: TrajectoryLayer, session: Session, offsets: ViewOffsets) -> tuple[np.ndarray, np.ndarray]:
    """(drawn scene x, y; expected x, y from apply_offsets minus the session origin)."""
    t = layer.loaded.trajectory
    good = t.valid & np.isfinite(t.positions_xyz_m).all(axis=1)
    expected = apply_offsets(t.positions_xyz_m[good], offsets) - session.origin
    return layer.positions[good, :2].astype(np.float64), expected[:, :2]


def test_rotation_edit_snaps_and_replaces_the_layer(session: Session) -> None:
    layer = session.load(KITTI)
    assert layer is not None
    panel = session.offsets_panel
    assert tuple(panel.rotation.value) == (-90.0, 0.0, 0.0)  # the parser's default is shown
    assert f"`{layer.label}`" in panel.target.content
    panel.rotation.value = (-90.0, 0.0, 30.0)  # the widget callback runs as for a browser edit
    assert layer.offsets.rotation_deg == (-90.0, 0.0, 45.0)
    assert tuple(panel.rotation.value) == (-90.0, 0.0, 45.0)  # the snapped angle is shown back
    drawn, expected = view_xy(layer, session, layer.offsets)
    np.testing.assert_allclose(drawn, expected, atol=1e-3)
    np.testing.assert_allclose(layer._cloud.points, layer.positions[layer.drawn])  # handles moved


def test_invert_swap_and_scale_in_altitude_mode(session: Session) -> None:
    layer = session.load(INS)
    assert layer is not None
    session.set_view("altitude", 0.0)
    panel = session.offsets_panel
    panel.invert_position[0].value = True
    panel.swap_position.value = "x↔y"
    panel.scale.value = 2.0
    panel.position.value = (5.0, 0.0, 1.0)
    want = ViewOffsets(position_m=(5.0, 0.0, 1.0), invert_position=(True, False, False),
                       swap_position=(0, 1), scale=2.0)
    assert layer.offsets == want
    t = layer.loaded.trajectory
    good = t.valid & np.isfinite(t.positions_xyz_m).all(axis=1)
    expected = apply_offsets(t.positions_xyz_m[good], want) - session.origin
    np.testing.assert_allclose(layer.positions[good], expected, atol=2e-3)
    markers = layer._marker_handle.batched_positions
    np.testing.assert_allclose(markers, layer.positions[layer.markers])


def test_reset_restores_the_parser_defaults(session: Session) -> None:
    layer = session.load(KITTI)
    assert layer is not None
    before = layer.positions.copy()
    session.offsets_panel.invert_rotation[2].value = True
    session.offsets_panel.swap_rotation.value = "x↔z"  # -90° about x becomes +90° about z
    assert layer.offsets.swap_rotation == (0, 2) and layer.offsets.invert_rotation == (False, False, True)
    assert not np.allclose(layer.positions, before)
    session.offsets_panel.reset_offsets()
    assert layer.offsets == layer.default_offsets
    np.testing.assert_allclose(layer.positions, before)
    assert session.offsets_panel.swap_rotation.value == "none"
    assert not session.offsets_panel.invert_rotation[2].value


def test_offsets_act_on_the_active_trajectory_only(session: Session) -> None:
    first, second = session.load(INS), session.load(KITTI)
    assert first is not None and second is not None
    assert session.active is second
    session.activate(first.label)
    assert tuple(session.offsets_panel.rotation.value) == (0.0, 0.0, 0.0)  # RobotCar INS: none
    kept = second.positions.copy()
    session.offsets_panel.rotation.value = (0.0, 0.0, 90.0)
    assert first.offsets.rotation_deg == (0.0, 0.0, 90.0)
    np.testing.assert_array_equal(second.positions, kept)
    drawn, expected = view_xy(first, session, first.offsets)
    np.testing.assert_allclose(drawn, expected, atol=2e-3)


def test_set_offsets_by_label_and_snapping() -> None:
    assert ViewOffsets(rotation_deg=(100.0, -22.0, 200.0)).snapped().rotation_deg == (90.0, 0.0, 180.0)
    for label, pair in SWAPS.items():
        assert swap_label(pair) == label
        if pair is not None:
            assert swap_label((pair[1], pair[0])) == label


def test_panel_is_disabled_until_a_load(session: Session) -> None:
    assert session.offsets_panel.rotation.disabled
    session.set_offsets(ViewOffsets(scale=3.0))  # nothing loaded: nothing happens
    assert session.load(KITTI) is not None
    assert not session.offsets_panel.rotation.disabled
