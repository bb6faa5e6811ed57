"""Folder "Offsets" (a ``ViewerPanel``): how the active trajectory's data frame is placed in the z-up view frame
(docs/methods.md §5; the order of the steps is :func:`~odoviz_server.viewer.geometry.apply_offsets`'s).

Labels are a contract (tests, docs/viewer.md): markdown ``Offsets of: <trajectory>``, vectors
"Position m" and "Rotation deg" (step 45°; rotations snap to multiples of 45°), checkboxes
"Invert x", "Invert y", "Invert z" (position) and "Invert rx", "Invert ry", "Invert rz" (rotation
angles), dropdowns "Swap position" and "Swap rotation" (none, x↔y, y↔z, x↔z), number "Scale",
button "Reset to parser defaults". Every change places the active trajectory again at once
(``tab.set_offsets``), the button gives it its parser's offsets again; when the tab's active
trajectory changes the panel shows its offsets, without calling back.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from odoviz_server.errors import ConfError
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.geometry import SNAP_DEG, ViewOffsets
from odoviz_server.viewer.widgets import set_value

if TYPE_CHECKING:
    from viser import GuiInputHandle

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
    """Folder "Offsets" of one tab.

    Args:
        context: the tab's panel context.
    """

    def __init__(self, context: PanelContext) -> None:
        self.tab = context.tab
        self._quiet = False
        self._shown: tuple[str | None, ViewOffsets] | None = None
        gui = context.gui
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
        inputs: tuple[GuiInputHandle[Any], ...] = (
            self.position, self.rotation, *self.invert_position, *self.invert_rotation, self.swap_position,
            self.swap_rotation, self.scale)
        for handle in inputs:
            handle.on_update(lambda _: self._changed())
        self.reset.on_click(lambda _: None if self._quiet else self.reset_offsets())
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
        self._shown = (label, offsets)
        self._quiet = True
        try:
            self.target.content = NO_TRAJECTORY if label is None else f"Offsets of: `{label}`"
            set_value(self.position, offsets.position_m)
            set_value(self.rotation, offsets.rotation_deg)
            for box, flag in zip(self.invert_position, offsets.invert_position, strict=True):
                set_value(box, flag)
            for box, flag in zip(self.invert_rotation, offsets.invert_rotation, strict=True):
                set_value(box, flag)
            set_value(self.swap_position, swap_label(offsets.swap_position))
            set_value(self.swap_rotation, swap_label(offsets.swap_rotation))
            set_value(self.scale, offsets.scale)
            self._set_disabled(label is None)
        finally:
            self._quiet = False

    def reset_offsets(self, label: str | None = None) -> None:
        """Give trajectory ``label`` (None: the active one) its parser's default offsets again."""
        with self.tab.lock:
            layer = self.tab.active if label is None else next(
                (la for la in self.tab.layers if la.label == label), None)
            if layer is None:
                return
            self.tab.set_offsets(layer.default_offsets, layer.label)
            if layer is self.tab.active:
                self.show(layer.label, layer.offsets)

    # -- ViewerPanel -----------------------------------------------------------------------------
    def layers_changed(self) -> None:
        """Show the active trajectory's offsets (or nothing loaded)."""
        layer = self.tab.active
        shown = (None, ViewOffsets()) if layer is None else (layer.label, layer.offsets)
        if shown != self._shown:
            self.show(*shown)

    def redraw(self) -> None:
        """The widgets already show what was set."""

    def close(self) -> None:
        """No threads."""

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
                set_value(self.rotation, offsets.rotation_deg)  # show the snapped angles
            finally:
                self._quiet = False
        self.tab.set_offsets(offsets)

    def _set_disabled(self, disabled: bool) -> None:
        for handle in (self.position, self.rotation, *self.invert_position, *self.invert_rotation,
                       self.swap_position, self.swap_rotation, self.scale, self.reset):
            handle.disabled = disabled
