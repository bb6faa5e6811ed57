"""Writing a viser widget's value, type-checked.

viser 1.1.1 defines a method between the getter and the setter of ``GuiInputHandle.value``, which
hides the setter from mypy (``handle.value = x`` reads as assigning a read-only property).
:func:`set_value` is the one place that assigns it, so every other line keeps mypy's checks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    # The base of every handle with a value (GuiInputHandle, and the progress bar, which is not one).
    from viser._gui_handles import _GuiInputHandle

T = TypeVar("T")


def set_value(handle: _GuiInputHandle[T], value: T) -> None:
    """``handle.value = value``: viser sends it to the client and calls ``on_update`` callbacks,
    unless the value is already the handle's."""
    handle.value = value  # type: ignore[misc]
