"""The viewer's savable state (docs/methods.md §5, "Save and restore"): the JSON model and the
saved/changed rule.

:class:`ViewerState` is what a tab can save and restore: the loaded files with their parser,
sampling thresholds and offsets, time-on-z mode and rate, the active trajectory, the selection
(trajectory, pose, camera, pin, what stepping goes over), the Scene folder's settings and the
camera view. It is plain JSON (pydantic, extra keys refused,
a ``version`` number) so the same text goes to the browser's local storage (one key per origin, so
per user and browser), to a downloaded file and back from an uploaded one.

:class:`SaveTracker` decides the indicator ("saved" / "changed since last save") by comparing the
canonical JSON of the current state with the last saved one. What goes in and comes out of a tab
is view_state.py's business; the folder "State" is state_panel.py.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from odoviz_server.errors import ConfError

#: Bumped when the layout changes incompatibly; older or newer states are refused with a message.
STATE_VERSION = 1
#: The browser local-storage key (viser prefixes it with its own namespace).
STORAGE_KEY = "odoviz-viewer-state"
DOWNLOAD_NAME = "odoviz-viewer-state.json"
#: Camera coordinates are kept to this many decimals (metres): enough to restore a view, and the
#: indicator does not flicker on float noise.
CAMERA_DECIMALS = 3
NOT_SAVED = "State: not saved yet"
SAVED = "State: saved"
CHANGED = "State: changed since last save"


Mode = Literal["time", "index", "flat", "altitude"]
StepOver = Literal["sampled", "all"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoadedFile(_Model):
    """One loaded trajectory: ``path`` relative to the data root, ``parser`` (None = auto-detected),
    sampling thresholds (``every_deg`` None = ∞, JSON has no infinity), offsets as
    ``ViewOffsets.to_dict()`` (None = the parser's defaults)."""

    path: str
    parser: str | None = None
    every_m: float = Field(gt=0)
    every_deg: float | None = Field(default=None, gt=0)
    offsets: dict[str, Any] | None = None


class SelectionState(_Model):
    """The selected pose: ``file`` index into :attr:`ViewerState.files`, ``pose`` 0-based position."""

    file: int = Field(ge=0)
    pose: int = Field(ge=0)


class CameraView(_Model):
    """The 3D camera: position and look-at point in the scene frame, metres (z up)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]


class ViewerState(_Model):
    """Everything a tab restores (see the module docstring)."""

    version: int = STATE_VERSION
    files: list[LoadedFile] = Field(default_factory=list)
    mode: Mode = "time"
    rate: float = Field(default=0.5, ge=0.0, le=5.0)
    active: int | None = Field(default=None, ge=0)
    selection: SelectionState | None = None
    camera: str | None = None
    pinned: bool = False
    step_over: StepOver = "sampled"
    view: CameraView | None = None
    #: The Scene folder's settings (``scene_panel.SceneSettings`` fields), None = its defaults.
    scene: dict[str, Any] | None = None

    def to_json(self) -> str:
        """Canonical JSON text (the same state always gives the same text)."""
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str | bytes) -> ViewerState:
        """Parse saved text. Raises ConfError for anything that is not a state of this version."""
        try:
            state = cls.model_validate_json(text)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "state"
            raise ConfError(f"not a viewer state: {where}: {first['msg']}") from None
        if state.version != STATE_VERSION:
            raise ConfError(f"viewer state version {state.version} is not supported (expected {STATE_VERSION})")
        chosen = None if state.selection is None else state.selection.file
        for name, index in (("active", state.active), ("selection.file", chosen)):
            if index is not None and index >= len(state.files):
                raise ConfError(f"viewer state: {name} {index} but only {len(state.files)} file(s)")
        return state


def camera_view(position: Any, look_at: Any) -> CameraView:
    """A :class:`CameraView` rounded to :data:`CAMERA_DECIMALS`."""
    def r(v: Any) -> tuple[float, float, float]:
        x, y, z = (round(float(c), CAMERA_DECIMALS) + 0.0 for c in v)
        return x, y, z
    return CameraView(position=r(position), look_at=r(look_at))


class SaveTracker:
    """Whether the state differs from the last save. ``saved`` is the last saved JSON (None: never)."""

    def __init__(self, saved: str | None = None) -> None:
        self.saved = saved

    def mark_saved(self, state: ViewerState) -> None:
        self.saved = state.to_json()

    def indicator(self, state: ViewerState) -> str:
        """:data:`NOT_SAVED`, :data:`SAVED` or :data:`CHANGED` for the current ``state``."""
        if self.saved is None:
            return NOT_SAVED
        return SAVED if state.to_json() == self.saved else CHANGED
