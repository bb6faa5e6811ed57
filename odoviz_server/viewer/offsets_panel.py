"""Folder "Offsets": how the active trajectory's data frame is placed in the z-up view frame
(METHODS.md §5; the order of the steps is :func:`~odoviz_server.viewer.geometry.apply_offsets`'s).

Labels are a contract (tests, docs/viewer.md): markdown ``Offsets of: <trajectory>``, vectors
"Position m" and "Rotation deg" (step 45°; rotations snap to multiples of 45°), checkboxes
"Invert x", "Invert y", "Invert z" (position) and "Invert rx", "Invert ry", "Invert rz" (rotation
angles), dropdowns "Swap position" and "Swap rotation" (none, x↔y, y↔z, x↔z), number "Scale",
button "Reset to parser defaults". The panel holds widgets only: every change calls
``on_change(ViewOffsets)`` (the session re-places the active trajectory at once), the button calls
``on_reset()``; :meth:`OffsetsPanel.show` points it at a trajectory without calling back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from odoviz_server.errors import ConfError
from odoviz_server.viewer.geometry import SNAP_DEG, ViewOffsets

#: Swap dropdown options and the axis pairs they stand for.
SWAPS: dict[str, tuple[int, int] | None] = {"none": None, "x↔y": (0, 1), "y↔z": (1, 2), "x↔z": (0, 2)}
NO_TRAJECTORY = "Offsets of: (none loaded)"
POSITION_INVERTS = ("Invert x", "Invert y", "Invert z")
ROTATION_INVERTS = ("Invert rx", "Invert ry", "Invert rz")
#: The smallest scale the "Scale" box accepts (ViewOffsets needs > 0).
MIN_SCALE = 1e-3


def swap_label(pair: tuple[int, int] | None) -> str:
    """The dropdown option of an axis pair (either order)."""
    if pair is None:
        return "none"
    key = tuple(sorted(pair))
    return next(label for label, p in SWAPS.items() if p == key)


class OffsetsPanel:
    """Folder "Offsets" of one client's GUI.

    Args:
        gui: the client's GUI API (``client.gui``).
        on_change: called with the edited offsets (rotations already snapped to 45°).
        on_reset: called when "Reset to parser defaults" is pressed.
    """

    def __init__(self, gui: Any, on_change: Callable[[ViewOffsets], None],
                 on_reset: Callable[[], None]) -> None:
        self.on_change = on_change
        self._quiet = False
        with gui.add_folder("Offsets", expand_by_default=False):
            self.target = gui.add_markdown(NO_TRAJECTORY)
            self.position = gui.add_vector3("Position m", (0.0, 0.0, 0.0), step=0.1,
                                            hint="added last, metres of the view frame")
            self.rotation = gui.add_vector3("Rotation deg", (0.0, 0.0, 0.0), step=SNAP_DEG,
                                            hint="about x, then y, then z; snaps to 45°")
            self.invert_position = [gui.add_checkbox(label, False, hint="negate this data coordinate")
                                    for label in POSITION_INVERTS]
            self.invert_rotation = [gui.add_checkbox(label, False, hint="negate this rotation angle")
                                    for label in ROTATION_INVERTS]
            self.swap_position = gui.add_dropdown("Swap position", tuple(SWAPS), initial_value="none")
            self.swap_rotation = gui.add_dropdown("Swap rotation", tuple(SWAPS), initial_value="none")
            self.scale = gui.add_number("Scale", 1.0, min=MIN_SCALE, step=0.01, hint="uniform scale, > 0")
            self.reset = gui.add_button("Reset to parser defaults")
        for handle in (self.position, self.rotation, *self.invert_position, *self.invert_rotation,
                       self.swap_position, self.swap_rotation, self.scale):
            handle.on_update(lambda _: self._changed())
        self.reset.on_click(lambda _: None if self._quiet else on_reset())
        self._set_disabled(True)

    def read(self) -> ViewOffsets:
        """The offsets the widgets show, rotations snapped to multiples of 45°.

        Raises:
            ConfError: a value ViewOffsets refuses (e.g. a non-finite number).
        """
        return ViewOffsets(
            position_m=tuple(float(v) for v in self.position.value),  # type: ignore[arg-type]
            rotation_deg=tuple(float(v) for v in self.rotation.value),  # type: ignore[arg-type]
            invert_position=tuple(bool(c.value) for c in self.invert_position),  # type: ignore[arg-type]
            invert_rotation=tuple(bool(c.value) for c in self.invert_rotation),  # type: ignore[arg-type]
            swap_position=SWAPS[str(self.swap_position.value)],
            swap_rotation=SWAPS[str(self.swap_rotation.value)],
            scale=max(float(self.scale.value), MIN_SCALE)).snapped()

    def show(self, label: str | None, offsets: ViewOffsets) -> None:
        """Show ``offsets`` of trajectory ``label`` (None: nothing loaded) without calling back."""
        self._quiet = True
        try:
            self.target.content = NO_TRAJECTORY if label is None else f"Offsets of: `{label}`"
            self.position.value = offsets.position_m
            self.rotation.value = offsets.rotation_deg
            for box, flag in zip(self.invert_position, offsets.invert_position, strict=True):
                box.value = flag
            for box, flag in zip(self.invert_rotation, offsets.invert_rotation, strict=True):
                box.value = flag
            self.swap_position.value = swap_label(offsets.swap_position)
            self.swap_rotation.value = swap_label(offsets.swap_rotation)
            self.scale.value = offsets.scale
            self._set_disabled(label is None)
        finally:
            self._quiet = False

    def _changed(self) -> None:
        if self._quiet:
            return
        try:
            offsets = self.read()
        except ConfError:
            return  # a half-typed value: wait for the next one
        if offsets.rotation_deg != tuple(float(v) for v in self.rotation.value):
            self._quiet = True
            try:
                self.rotation.value = offsets.rotation_deg  # show the snapped angles
            finally:
                self._quiet = False
        self.on_change(offsets)

    def _set_disabled(self, disabled: bool) -> None:
        for handle in (self.position, self.rotation, *self.invert_position, *self.invert_rotation,
                       self.swap_position, self.swap_rotation, self.scale, self.reset):
            handle.disabled = disabled
