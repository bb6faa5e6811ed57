"""Viewer panels: the folders of a tab, built-in or contributed by plugins (the ``add_viewer_panel`` hook).

Every folder of a tab is a :class:`ViewerPanel` built from one :class:`PanelContext`: the session
builds its own folders first (Data … Animate), then calls each plugin's factory once, then adds the
State folder. A panel adds its GUI folder and scene nodes through ``context.gui`` and
``context.scene``, changes the tab only through the actions of ``context.tab`` (the
:class:`~odoviz_server.viewer.tab.Tab` protocol), and hears what changed through the
:class:`ViewerPanel` methods. ``redraw``, ``layers_changed`` and ``selection_changed`` are called
with the tab's lock held, so a panel sees the layers in a consistent state and must not block for
long (fetch slow things in its own thread); ``close`` is called once the tab is marked closed,
without the lock, so a panel may join a thread of its own that takes it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

# Re-exported: part of the published plugin interface (plugins may import only this module of the
# viewer), e.g. to type what ``PanelContext.layers()`` returns.
from odoviz_server.viewer.layers import TrajectoryLayer as TrajectoryLayer
from odoviz_server.viewer.tab import Tab as Tab
from odoviz_server.viewer.widgets import set_value as set_value

logger = logging.getLogger(__name__)

if TYPE_CHECKING:
    from viser import GuiApi, SceneApi

    from odoviz_server.auth import User
    from odoviz_server.jobs.runner import JobRunner
    from odoviz_server.model.memo import Memo
    from odoviz_server.model.trajectory_store import TrajectoryStore

#: The events a panel must handle, and those it may (called only where the panel defines them).
EVENTS = ("redraw", "layers_changed", "close")
OPTIONAL_EVENTS = ("selection_changed",)


@dataclass(frozen=True)
class PanelContext:
    """What a panel of one tab may use (the same for built-in and plugin panels).

    Attributes:
        gui: the tab's ``client.gui`` (add a folder: ``with gui.add_folder("Mine"): ...``).
        scene: the tab's ``client.scene``; name nodes ``/plugins/<plugin>/...``.
        layers: the tab's loaded trajectories, the active one (the one the folders edit) first. Each
            ``TrajectoryLayer`` has ``loaded`` (the shared LoadedTrajectory), ``positions`` ((N, 3)
            float32 scene positions, following time on z and offsets), ``sampled`` ((K,) pose
            positions of the current sampling), ``label`` and ``point_size``.
        data_root: the data root; resolve user paths with ``paths.resolve_in_root``.
        store: the app's trajectory store; memo: the app's memo.
        notify: ``notify(title, message)`` shows a notification in the tab.
        download: ``download(file name, bytes)`` sends a file to the tab.
        lock: the tab's lock (re-entrant); hold it when reading ``layers()`` from your own thread.
        load: ``load(data-root path, parser or None)`` loads and draws a trajectory as the Data folder
            does (it becomes the active one); returns its layer, or None (the error is shown).
        activate: ``activate(label)`` makes a loaded trajectory the active one.
        resample: ``resample(every_m, every_deg)`` samples the active trajectory as the Sampling
            folder does.
        jobs: the app's job runner (``odoviz_server.jobs.JobRunner``) as this tab's user sees it, or
            None where there is none: ``jobs.submit`` records the user as the job's submitter and
            ``jobs.cancel``/``jobs.delete`` raise Forbidden for another user's job (viewer/panel_jobs.py).
        user: the logged-in user of this tab (``odoviz_server.auth.User``: ``name``, ``role``,
            ``is_admin``), None when the server runs without accounts.
        tab: the tab itself: its model (layers, active, view, selection) and every action the
            built-in folders use (``load``, ``activate`` and ``resample`` above are its shortcuts).
    """

    gui: GuiApi
    scene: SceneApi
    layers: Callable[[], list[TrajectoryLayer]]
    data_root: Path
    store: TrajectoryStore
    memo: Memo
    notify: Callable[[str, str], object]
    download: Callable[[str, bytes], object]
    lock: threading.RLock
    load: Callable[[str, str | None], TrajectoryLayer | None] = lambda relative, parser: None
    activate: Callable[[str], None] = lambda label: None
    resample: Callable[[float, float], None] = lambda every_m, every_deg: None
    jobs: JobRunner | None = None
    tab: Tab = field(kw_only=True)
    user: User | None = field(default=None, kw_only=True)


class ViewerPanel(Protocol):
    """What the session calls on every panel. A panel may also define ``selection_changed()``
    (the selected pose, the Pin, the camera or what stepping goes over changed)."""

    def redraw(self) -> None:
        """Scene positions changed (time on z, offsets): move or redraw your nodes."""

    def layers_changed(self) -> None:
        """A trajectory was loaded, removed, made active or resampled."""

    def close(self) -> None:
        """The tab has gone: stop threads; scene nodes go with the client."""


#: The factory a plugin registers: called once per tab.
PanelFactory = Callable[[PanelContext], ViewerPanel]


def start_panels(factories: Mapping[str, PanelFactory], context: PanelContext) -> dict[str, ViewerPanel]:
    """One panel per plugin name; a factory that fails is logged and left out (a plugin's bug must
    not break the tab)."""
    panels: dict[str, ViewerPanel] = {}
    for name, factory in factories.items():
        try:
            panels[name] = factory(context)
        except Exception:
            logger.exception("viewer panel of plugin %r failed to start", name)
    return panels


def tell(panels: Mapping[str, ViewerPanel], event: str) -> None:
    """Call ``event`` (one of :data:`EVENTS` or :data:`OPTIONAL_EVENTS`) on every panel, in order;
    a panel without an optional event is skipped, failures are logged (one panel's bug must not
    stop the others)."""
    for name, panel in panels.items():
        method = getattr(panel, event, None)
        if method is None and event in OPTIONAL_EVENTS:
            continue
        try:
            method()  # type: ignore[misc]
        except Exception:
            logger.exception("viewer panel %r failed in %s()", name, event)
