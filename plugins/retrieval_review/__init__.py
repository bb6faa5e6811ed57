"""Top-k retrieval review (docs/review.md): one built-in plugin, registered as any lab's plugin is.

* ``review_routes.py``: the API under ``/api/plugins/retrieval_review/`` (data-root folders, and the
  review files of the server's jobs addressed by job id);
* ``review_panel.py``: the **Retrieval** folder in every 3D-viewer tab;
* ``static/``: the review page, served at ``/plugins/retrieval_review/review.html`` (``add_static``).

The maths are the cores in ``odoviz_server.review`` (readers, top-k, metrics, descriptors, service).
The router and the panel share this app's computed reviews: a :class:`ReviewStore` made per
registry, so two apps in one process never share one.
"""

from __future__ import annotations

from pathlib import Path

from odoviz_server.plugins.retrieval_review.review_panel import RetrievalPanel
from odoviz_server.plugins.retrieval_review.review_routes import make_router
from odoviz_server.registry import Registry
from odoviz_server.review.review_service import ReviewStore

#: The review page's files (HTML, ES modules, CSS), served under /plugins/retrieval_review/.
STATIC = Path(__file__).parent / "static"


def register(registry: Registry) -> None:
    """Add the API router, the viewer panel and the page, sharing one store of computed reviews."""
    reviews = ReviewStore()
    registry.add_router(make_router(reviews))
    registry.add_viewer_panel(lambda context: RetrievalPanel(context, reviews))
    registry.add_static(STATIC, page="review.html")
