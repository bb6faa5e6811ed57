"""The viewer's savable state (METHODS.md §5, "Save and restore") and the folder "State".

:class:`ViewerState` is what a tab can save and restore: the loaded files with their parser,
sampling thresholds and offsets, time-on-z mode and rate, the active trajectory, the selection
(trajectory, pose, camera, pin, what stepping goes over), the Scene folder's settings and the
camera view. It is plain JSON (pydantic, extra keys refused,
a ``version`` number) so the same text goes to the browser's local storage (one key per origin, so
per user and browser), to a downloaded file and back from an uploaded one.

:class:`SaveTracker` decides the indicator ("saved" / "changed since last save") by comparing the
canonical JSON of the current state with the last saved one; :class:`StatePanel` holds the widgets.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from odoviz_server.errors import ConfError

log = logging.getLogger(__name__)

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
#: How often the State folder compares the tab's state with the last save, seconds.
WATCH_PERIOD_S = 0.5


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


def deg_to_json(every_deg: float) -> float | None:
    """∞ (never sample by heading) as None, for JSON."""
    return None if math.isinf(every_deg) else float(every_deg)


def deg_from_json(every_deg: float | None) -> float:
    return math.inf if every_deg is None else float(every_deg)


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


class StatePanel:
    """Folder "State": buttons "Save", "Download state", upload "Import state", a hidden
    "Restore last session" (shown when the browser holds a saved state) and the indicator markdown.

    Args:
        gui: the client's GUI API.
        on_save, on_download, on_restore_saved: button callbacks (no arguments).
        on_import: called with the uploaded file's bytes.
    """

    def __init__(self, gui: Any, on_save: Callable[[], object], on_download: Callable[[], object],
                 on_import: Callable[[bytes], object], on_restore_saved: Callable[[], object]) -> None:
        with gui.add_folder("State"):
            self.restore_saved = gui.add_button("Restore last session", visible=False,
                                                hint="load the files and settings saved in this browser")
            self.save = gui.add_button("Save", hint="keep this view, its files and settings in this browser")
            self.download = gui.add_button("Download state", hint="the same state as a JSON file")
            self.upload = gui.add_upload_button("Import state", mime_type="application/json",
                                                hint="restore a downloaded state file")
            self.indicator = gui.add_markdown(NOT_SAVED)
            self.message = gui.add_markdown("")
        self.save.on_click(lambda _: on_save())
        self.download.on_click(lambda _: on_download())
        self.restore_saved.on_click(lambda _: on_restore_saved())
        self.upload.on_upload(lambda _: on_import(bytes(self.upload.value.content)))

    def show(self, indicator: str) -> None:
        if self.indicator.content != indicator:
            self.indicator.content = indicator

    def say(self, message: str) -> None:
        self.message.content = message


class Watcher:
    """A daemon thread calling ``tick()`` every ``period_s`` until :meth:`close` (the session ended)."""

    def __init__(self, tick: Callable[[], None], period_s: float = WATCH_PERIOD_S) -> None:
        self._stop = threading.Event()
        self._tick, self._period = tick, period_s
        self.thread = threading.Thread(target=self._run, name="odoviz-state-watch", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self._tick()
            except Exception:  # e.g. the client went away mid-update; close() ends the loop
                if self._stop.is_set():
                    return
                log.exception("viewer: state watcher tick failed")

    def close(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self.thread is not threading.current_thread():
            self.thread.join(timeout_s)
