"""Folder "Animate" (a ``ViewerPanel``): replay the poses one by one, the camera following.

Labels are a contract (tests, docs/viewer.md): button "Play" / "Pause", number "Delay (ms)",
checkbox "Follow camera", dropdown "Step over" (the tab's ``step_over``: the sampled poses or every
valid pose, for Previous/Next too); and the hotkeys N (next pose) and P (previous pose), listed in
viser's command palette. The panel owns the tab's replay thread (a :class:`~odoviz_server.viewer.playback.Player`):
Play pins the selection and steps it on every tick; the replay stops when paused, when its
trajectory is removed, and when the tab closes.
"""

from __future__ import annotations

from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.geometry import follow_camera
from odoviz_server.viewer.picking import scene_heading
from odoviz_server.viewer.playback import MIN_DELAY_MS, Player
from odoviz_server.viewer.tab import STEP_OVER
from odoviz_server.viewer.widgets import set_value

DEFAULT_DELAY_MS = 200.0
PLAY, PAUSE = "Play", "Pause"


class AnimatePanel:
    """Folder "Animate" of one tab and its replay.

    Args:
        context: the tab's panel context.
    """

    def __init__(self, context: PanelContext) -> None:
        self.tab = context.tab
        self._heading = 0.0
        gui = context.gui
        with gui.add_folder("Animate"):
            self.button = gui.add_button(PLAY, hint="replay pose by pose (the selection is pinned)")
            self.delay = gui.add_number("Delay (ms)", initial_value=DEFAULT_DELAY_MS, min=MIN_DELAY_MS,
                                        max=10_000.0, step=10.0, hint="time between two poses")
            self.follow_camera = gui.add_checkbox("Follow camera", initial_value=True,
                                                  hint="the camera chases the replayed pose")
            self.over = gui.add_dropdown("Step over", STEP_OVER, initial_value=self.tab.step_over,
                                         hint="the sampled poses or every valid pose (also for Next/Previous)")
        self.button.on_click(lambda _: self.toggle_play())
        self.over.on_update(lambda _: self.tab.set_step_over(str(self.over.value)))
        nxt = gui.add_command("Next pose", description="select the next pose", hotkey="N")
        prev = gui.add_command("Previous pose", description="select the previous pose", hotkey="P")
        nxt.on_trigger(lambda _: self._step(1))
        prev.on_trigger(lambda _: self._step(-1))
        self.player = Player(self._play_step, lambda: self.delay_ms / 1000.0, lambda: self.show_playing(False))

    @property
    def delay_ms(self) -> float:
        return max(float(self.delay.value), MIN_DELAY_MS)

    @property
    def follow(self) -> bool:
        return bool(self.follow_camera.value)

    def toggle_play(self) -> None:
        """The Play/Pause button: replay from the selection, pinned, or pause."""
        if self.player.playing:
            self.player.pause()
        elif not self.tab.closed:
            self.tab.set_pinned(True)
            self.player.play()
        self.show_playing(self.player.playing)

    def show_playing(self, playing: bool) -> None:
        self.button.label = PAUSE if playing else PLAY

    # -- ViewerPanel -----------------------------------------------------------------------------
    def selection_changed(self) -> None:
        """Show the tab's "Step over" (a widget set to its own value calls nothing back)."""
        set_value(self.over, self.tab.step_over)

    def layers_changed(self) -> None:
        """Stop replaying when the replayed trajectory (the selected one) is gone."""
        if self.player.playing and self.tab.selected()[1] is None:
            self.player.pause()
            self.show_playing(False)

    def redraw(self) -> None:
        """The next tick follows the moved pose."""

    def close(self) -> None:
        """Stop the replay thread for good and wait for it."""
        self.player.close()

    # -- internals -------------------------------------------------------------------------------
    def _step(self, delta: int) -> None:
        self.tab.step(delta)

    def _play_step(self) -> bool:
        """One replay tick: the next pose (wrapping), the camera following when asked."""
        pose = self.tab.step(1, wrap=True)
        if pose is None or self.tab.closed:
            return False
        if not self.follow:
            return True
        with self.tab.lock:
            layer, _ = self.tab.selected()
            if layer is None:
                return True
            marker = self.tab.sizes[1] if self.tab.sizes else 1.0
            heading = scene_heading(layer, pose, self.tab.sequence(layer))
            if heading is not None:
                self._heading = heading
            eye, target = follow_camera(layer.positions[pose], self._heading, max(10.0 * marker, 5.0),
                                        max(4.0 * marker, 2.0))
        camera = self.tab.client.camera
        with self.tab.client.atomic():
            camera.up_direction = (0.0, 0.0, 1.0)
            camera.position = tuple(eye)
            camera.look_at = tuple(target)
        return True
