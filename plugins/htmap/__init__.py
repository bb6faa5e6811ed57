"""HTMap (docs/htmap.md, docs/htmap_mapper.md): one built-in plugin, registered as any lab's plugin is.

* ``routes.py``: the overlay API under ``/api/plugins/htmap/`` (result sets, folder search, overlay);
* ``job_kind.py``: the ``htmap`` job kind, mapping a trajectory's sampled images in a worker process;
* ``panel.py``: the **HTMap** folder of every 3D-viewer tab, with its *Run HTMap* sub-folder
  (``run_folder.py``) that submits and follows ``htmap`` jobs.

The algorithms, the file formats and what the API and the panel share are the cores in
``odoviz_server.htmap``.
"""

from __future__ import annotations

from odoviz_server.plugins.htmap.htmap_panel import HTMapPanel
from odoviz_server.plugins.htmap.htmap_routes import router
from odoviz_server.plugins.htmap.job_kind import HTMapKind
from odoviz_server.registry import Registry


def register(registry: Registry) -> None:
    """The overlay router, the ``htmap`` job kind and the viewer panel."""
    registry.add_router(router)
    registry.add_job_kind(HTMapKind)
    registry.add_viewer_panel(HTMapPanel)
