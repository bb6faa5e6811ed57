"""Viewer panels contributed by plugins (the ``add_viewer_panel`` hook).

A plugin registers a factory; every tab's session calls it once with a :class:`PanelContext`, after
its own folders, and the factory adds its own GUI folder and scene nodes through ``context.gui`` and
``context.scene``. The session then tells each panel what happened through the three methods of
:class:`ViewerPanel`; all of them are called with the session's lock held, so a panel sees the layers
in a consistent state and must not block for long (fetch slow things in its own thread).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

logger = logging.getLogger(__name__)

if TYPE_CHECKING:
    from odoviz_server.memo import Memo
    from odoviz_server.store import TrajectoryStore
    from odoviz_server.viewer.layers import TrajectoryLayer


@dataclass(frozen=True)
class PanelContext:
    """What a plugin panel of one tab may use.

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
        lock: the session's lock (re-entrant); hold it when reading ``layers()`` from your own thread.
        load: ``load(data-root path, parser or None)`` loads and draws a trajectory as the Data folder
            does (it becomes the active one); returns its layer, or None (the error is shown).
        activate: ``activate(label)`` makes a loaded trajectory the active one.
        resample: ``resample(every_m, every_deg)`` samples the active trajectory as the Sampling
            folder does.
        jobs: the app's job runner (``odoviz_server.jobs.JobRunner``), or None where there is none.
    """

    gui: Any
    scene: Any
    layers: Callable[[], list[TrajectoryLayer]]
    data_root: Path
    store: TrajectoryStore
    memo: Memo
    notify: Callable[[str, str], object]
    download: Callable[[str, bytes], object]
    lock: Any
    load: Callable[[str, str | None], TrajectoryLayer | None] = lambda relative, parser: None
    activate: Callable[[str], None] = lambda label: None
    resample: Callable[[float, float], None] = lambda every_m, every_deg: None
    jobs: Any = None


class ViewerPanel(Protocol):
    """What the session calls on a plugin panel."""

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
    """Call ``event`` ("redraw", "layers_changed" or "close") on every panel; failures are logged."""
    for name, panel in panels.items():
        try:
            getattr(panel, event)()
        except Exception:
            logger.exception("viewer panel of plugin %r failed in %s()", name, event)
