"""The review plugin's viewer panel: the **Retrieval** folder of every 3D-viewer tab (docs/review.md).

It offers the reviews computed through the API (form b) and draws a chosen anchor with its top-k on
the scene positions of the trajectories the review follows, when this tab has them loaded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from odoviz_server.review import review_service as svc
from odoviz_server.viewer.extensions import PanelContext, set_value

NAME = "retrieval_review"
#: Scene colours: anchor yellow, matches blue, lines green (true positive) or red (false positive).
ANCHOR_RGB, MATCH_RGB = (255, 210, 0), (40, 110, 255)
TP_RGB, FP_RGB, UNKNOWN_RGB = (40, 200, 80), (230, 50, 50), (160, 160, 160)
NONE = "(none)"
#: Where the plugin's page is served (``add_static``), linked from the folder.
PAGE_URL = f"/plugins/{NAME}/review.html"


class RetrievalPanel:
    """The "Retrieval" folder of one viewer tab: pick a computed review and an anchor; the anchor
    (yellow) and its top-k (blue, lines green for true positives, red otherwise) are drawn on the
    scene positions of the trajectories the review follows, when they are loaded in this tab."""

    def __init__(self, context: PanelContext, reviews: svc.ReviewStore) -> None:
        self.context, self.reviews = context, reviews
        self._nodes: list[Any] = []
        self._ids: dict[str, str] = {}
        gui = context.gui
        with gui.add_folder("Retrieval", expand_by_default=False):
            self.review = gui.add_dropdown("Review", options=(NONE,), initial_value=NONE)
            self.anchor = gui.add_number("Anchor", initial_value=0, min=0, max=0, step=1)
            self.k = gui.add_slider("k", min=1, max=svc.MAX_TABLE_K, step=1, initial_value=5)
            self.status = gui.add_markdown(f"Compute a review on the [review page]({PAGE_URL}) (form b).")
        self.review.on_update(lambda _: self.redraw())
        self.anchor.on_update(lambda _: self.redraw())
        self.k.on_update(lambda _: self.redraw())
        self._stop = reviews.listen(self.refresh)
        self.refresh()

    def refresh(self) -> None:
        """Offer every computed review; keep the chosen one if it is still there."""
        self._ids = {f"{r.id[:8]} {r.query.descriptors.path.name} → {r.database.descriptors.path.name}": r.id
                     for r in self.reviews.all()}
        options = tuple(self._ids) or (NONE,)
        self.review.options = options
        if self.review.value not in options:
            set_value(self.review, options[-1])
        self.redraw()

    def chosen(self) -> svc.Review | None:
        rid = self._ids.get(self.review.value)
        return None if rid is None else self.reviews.find(rid)

    def redraw(self) -> None:
        """Draw (again) the chosen anchor and its top-k at the layers' current scene positions."""
        with self.context.lock:
            self._remove()
            r = self.chosen()
            if r is None:
                return
            self.anchor.max = len(r.indices) - 1
            a = int(min(max(self.anchor.value, 0), len(r.indices) - 1))
            self.status.content = self._draw(r, a, int(self.k.value))

    def _draw(self, r: svc.Review, a: int, k: int) -> str:
        if r.query.poses is None or r.database.poses is None:
            return "This review is not tied to a trajectory: nothing to draw (see docs/review.md)."
        layers = {la.loaded.id: la for la in self.context.layers()}
        q_layer, d_layer = layers.get(r.query.trajectory_id or ""), layers.get(r.database.trajectory_id or "")
        if q_layer is None or d_layer is None:
            return "Load the review's trajectory in this tab to see the anchor and its top-k."
        rows = r.indices[a, :k]
        anchor = q_layer.positions[r.query.poses[a]].astype(np.float32)
        matches = d_layer.positions[r.database.poses[rows]].astype(np.float32)
        tp = self._true_positives(r, a, rows)
        colours = np.array([UNKNOWN_RGB if t is None else TP_RGB if t else FP_RGB for t in tp], np.uint8)
        size = max(q_layer.point_size * 4.0, 0.1)
        scene = self.context.scene
        self._nodes = [
            scene.add_line_segments(f"/plugins/{NAME}/lines", np.stack([np.repeat(anchor[None], len(rows), 0),
                                                                        matches], axis=1),
                                    colors=np.repeat(colours[:, None], 2, axis=1), thickness=2.0,
                                    thickness_units="screen"),
            scene.add_point_cloud(f"/plugins/{NAME}/matches", points=matches, colors=MATCH_RGB, point_size=size,
                                  precision="float32"),
            scene.add_point_cloud(f"/plugins/{NAME}/anchor", points=anchor[None], colors=ANCHOR_RGB,
                                  point_size=size * 1.5, precision="float32"),
        ]
        hits = sum(1 for t in tp if t)
        return f"Anchor {a}: {hits} of {len(rows)} within {r.threshold_m:g} m."

    @staticmethod
    def _true_positives(r: svc.Review, a: int, rows: np.ndarray) -> list[bool | None]:
        if r.query.positions is None or r.database.positions is None:
            return [None] * len(rows)
        gap = r.database.positions[rows] - r.query.positions[a]
        return [bool(v) for v in np.einsum("kp,kp->k", gap, gap) <= r.threshold_m ** 2]

    def layers_changed(self) -> None:
        self.redraw()

    def close(self) -> None:
        self._stop()
        with self.context.lock:  # close() comes without the tab's lock; a redraw may be running
            self._remove()

    def _remove(self) -> None:
        for node in self._nodes:
            node.remove()
        self._nodes = []


