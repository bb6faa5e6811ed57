"""Stepping through poses, pinning, the camera choice and the replay thread: the pure stepping rule,
the Player thread, and real sessions of a viser server driven by a raw websocket client."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
from websockets.sync.client import connect

from odoviz_server.app import create_app
from odoviz_server.demo import generate
from odoviz_server.settings import Settings
from odoviz_server.viewer.playback import Player, step_pose
from odoviz_server.viewer.session import Session

INS = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"
KITTI = "kitti/poses/00.txt"


def wait(predicate: Callable[[], Any], timeout_s: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.01)
    return value


# -- the stepping rule ------------------------------------------------------------------------------
SEQ = np.array([0, 10, 20, 30])


def test_step_moves_along_the_sequence() -> None:
    assert step_pose(SEQ, 10, 1) == 20
    assert step_pose(SEQ, 10, -1) == 0
    assert step_pose(SEQ, 10, 2) == 30


def test_step_clamps_or_wraps_at_the_ends() -> None:
    assert step_pose(SEQ, 30, 1) == 30
    assert step_pose(SEQ, 0, -1) == 0
    assert step_pose(SEQ, 30, 1, wrap=True) == 0
    assert step_pose(SEQ, 0, -1, wrap=True) == 30


def test_step_without_selection_or_from_outside_the_sequence() -> None:
    assert step_pose(SEQ, None, 1) == 0 and step_pose(SEQ, None, -1) == 30
    assert step_pose(SEQ, 15, 1) == 20 and step_pose(SEQ, 15, -1) == 10
    assert step_pose(SEQ, 35, 1) == 30 and step_pose(SEQ, 35, 1, wrap=True) == 0
    assert step_pose(np.zeros(0, np.int64), 3, 1) is None


# -- the replay thread ------------------------------------------------------------------------------
def test_player_steps_until_paused_and_stops_on_close() -> None:
    ticks: list[int] = []
    player = Player(lambda: ticks.append(1) is None, lambda: 0.005)
    assert player.play()
    wait(lambda: len(ticks) >= 3)
    player.pause()
    wait(lambda: not player.playing)
    assert player.play()  # resumes after a pause
    n = len(ticks)
    wait(lambda: len(ticks) > n)
    thread = player._thread
    player.close()
    assert thread is not None and not thread.is_alive()
    assert not player.play()  # closed for good


def test_player_stops_when_nothing_is_left() -> None:
    stopped = threading.Event()
    player = Player(lambda: False, lambda: 0.005, stopped.set)
    player.play()
    assert stopped.wait(5)
    wait(lambda: not player.playing)
    player.close()


# -- real sessions ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("playback-demo") / "demo", images=False)


def _hello(ws: Any) -> None:
    """A browser's first message (its camera); viser builds the session only after it."""
    ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -10.0, 5.0), "fov": 1.3,
        "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
        "up_direction": (0.0, 0.0, 1.0)}))


@pytest.fixture()
def live_session(demo: Path, tmp_path: Path) -> Iterator[Callable[[], Session]]:
    """A function connecting one more raw websocket client straight to the app's viser server
    (frames drained on a thread) and returning its Session."""
    app = create_app(Settings(data_root=demo, state_dir=tmp_path / "state"))
    hub = app.state.viewer
    port = hub.port()
    sockets: list[Any] = []
    stop = threading.Event()

    def drain(ws: Any) -> None:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return

    def open_session() -> Session:
        known = set(hub.sessions())
        ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,  # type: ignore[list-item]
                     additional_headers=hub.upstream_headers())  # viser's port wants the proxy's key
        sockets.append(ws)
        _hello(ws)
        threading.Thread(target=drain, args=(ws,), daemon=True).start()
        new = wait(lambda: set(hub.sessions()) - known)
        return hub.sessions()[next(iter(new))]

    yield open_session
    stop.set()
    for ws in sockets:
        ws.close()
    hub.stop()


def index_shown(session: Session) -> int:
    text = session.selection.details.content
    row = next(line for line in text.splitlines() if line.startswith("| Index |"))
    return int(row.split("|")[2].split()[0])


def test_next_and_previous_step_over_the_sampled_poses(live_session: Callable[[], Session]) -> None:
    session = live_session()
    layer = session.load(INS)
    assert layer is not None
    first = session.step(1)  # nothing selected: the first sampled pose
    assert first == int(layer.sampled[0]) and index_shown(session) == first
    second = session.step(1)
    assert second == int(layer.sampled[1]) and index_shown(session) == second
    assert session.step(-1) == first
    assert session.step(-1) == first  # clamped at the start
    session.animate.over.value = "all"
    assert session.step(1) == first + 1  # every valid pose
    assert layer.selected == first + 1


def test_pin_keeps_the_selection_against_clicks(live_session: Callable[[], Session]) -> None:
    session = live_session()
    layer = session.load(INS)
    assert layer is not None
    session.select(layer, 100)
    session.set_pinned(True)
    assert session.selection.pin.value is True
    session._pick(layer, 200)  # a marker click
    target = layer.positions[300].astype(np.float64)
    origin = target + np.array([0.0, -50.0, 50.0])
    session._last_marker_pick = 0.0
    session._scene_click(SimpleNamespace(ray_origin=origin, ray_direction=target - origin))
    assert layer.selected == 100
    session.set_pinned(False)
    session._pick(layer, 200)
    assert layer.selected == 200


def test_selection_offers_cameras_and_draws_the_minimap(live_session: Callable[[], Session]) -> None:
    session = live_session()
    layer = session.load(INS)
    assert layer is not None
    session.select(layer, 50)
    cameras = tuple(session.selection.camera.options)
    assert cameras and cameras[0] != "(no images)" and not session.selection.camera.disabled
    assert session.selection.minimap.visible
    before = session.selection.minimap.image.copy()
    session.select(layer, 3000)
    assert not np.array_equal(before, session.selection.minimap.image)  # the marker moved
    session.set_camera(cameras[-1])
    assert session.camera_name == cameras[-1] and session.selection.camera.value == cameras[-1]
    kitti = session.load(KITTI)  # no GPS: the minimap is the scene's ground track
    assert kitti is not None
    session.select(kitti, 10)
    assert session.selection.minimap.visible and session.selection.minimap.image.shape == (256, 256, 3)


def test_play_pins_advances_follows_and_stops_on_close(live_session: Callable[[], Session]) -> None:
    session = live_session()
    layer = session.load(INS)
    assert layer is not None
    session.animate.delay.value = 10.0
    start = session.client.camera.position.copy()
    session.animate.toggle_play()
    assert session.pinned and session.animate.player.playing and session.animate.button.label == "Pause"
    wait(lambda: layer.selected is not None and layer.selected >= int(layer.sampled[3]))
    wait(lambda: not np.allclose(session.client.camera.position, start))
    session.animate.toggle_play()
    wait(lambda: not session.animate.player.playing)
    assert session.animate.button.label == "Play"
    session.animate.toggle_play()
    thread = session.animate.player._thread
    session.close()
    assert thread is not None and not thread.is_alive()
    assert not session.state_panel.watcher.thread.is_alive()
