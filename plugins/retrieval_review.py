"""Top-k retrieval review (METHODS.md §6): API under ``/api/plugins/retrieval_review/``, the page
``/static/review.html``, and a "Retrieval" folder in every 3D-viewer tab. See docs/review.md.

Registered as any lab's plugin would be: ``register(registry)`` adds the router and the viewer panel.
Both share this app's computed reviews (a :class:`ReviewStore` made per registry, so two apps in one
process never share one).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server import review_service as svc
from odoviz_server.api.deps import MemoDep, SettingsDep, StoreDep
from odoviz_server.errors import NotFoundError
from odoviz_server.paths import resolve_in_root
from odoviz_server.store import LoadedTrajectory, TrajectoryStore, stamp
from odoviz_server.topk import DEFAULT_MAX_BYTES
from odoviz_server.viewer.extensions import PanelContext

NAME = "retrieval_review"
TRAJECTORY_ID = re.compile(r"^[0-9a-f]{16}$")
#: Scene colours: anchor yellow, matches blue, lines green (true positive) or red (false positive).
ANCHOR_RGB, MATCH_RGB = (255, 210, 0), (40, 110, 255)
TP_RGB, FP_RGB, UNKNOWN_RGB = (40, 200, 80), (230, 50, 50), (160, 160, 160)
NONE = "(none)"


class ReviewRequest(BaseModel):
    """POST body of a form (b) review: descriptor files (data-root paths) and how to rank them."""

    model_config = ConfigDict(extra="forbid")
    query: str = Field(description="query descriptors (.npy or .npz, N×D), data-root path")
    database: str = Field(description="database descriptors (.npy or .npz), data-root path")
    k: int = Field(default=svc.MAX_TABLE_K, ge=1, le=100, description="neighbours per query")
    metric: Literal["euclidean", "cosine"] = "euclidean"
    threshold_m: float = Field(default=25.0, ge=0, description="true-positive radius, metres")
    trajectory: str | None = Field(default=None, description="loaded trajectory id or data-root path the "
                                   "query rows follow (their npz then holds 'poses', pose positions)")
    database_trajectory: str | None = Field(default=None, description="the same for the database rows; "
                                            "defaults to 'trajectory'")
    parser: str | None = Field(default=None, description="parser for trajectory paths (None: detect)")


def _folder(root: Path, folder: str) -> Path:
    path = resolve_in_root(root, folder)
    if not path.is_dir():
        raise NotFoundError(f"{folder!r} is not a folder")
    return path


def _trajectory(store: TrajectoryStore, root: Path, ref: str | None, parser: str | None) -> LoadedTrajectory | None:
    """A loaded trajectory by id, else a data-root path opened through the store."""
    if ref is None:
        return None
    if TRAJECTORY_ID.match(ref):
        try:
            return store.get(ref)
        except NotFoundError:
            pass
    return store.open(resolve_in_root(root, ref), parser)


def make_router(reviews: svc.ReviewStore) -> APIRouter:
    """The plugin's API over ``reviews`` (this app's computed reviews)."""
    router = APIRouter()

    @router.get("/discover")
    def discover(settings: SettingsDep, max_depth: int = Query(svc.DISCOVER_DEPTH, ge=0, le=8)) -> dict[str, Any]:
        """Folders under the data root holding ``distances_*.npz`` (bounded depth and time)."""
        return svc.discover(settings.data_root, max_depth)

    @router.get("/folder")
    def folder_info(settings: SettingsDep, memo: MemoDep, folder: str) -> dict[str, Any]:
        """A folder's epochs (number, file, B), whether it has data.json, the largest table K."""
        return svc.folder_summary(settings.data_root, svc.load_folder(memo, _folder(settings.data_root, folder)))

    @router.get("/metrics")
    def metrics(settings: SettingsDep, memo: MemoDep, folder: str,
                k_max: int = Query(svc.MAX_TABLE_K, ge=1, le=1000), keep_twins: bool = True) -> dict[str, Any]:
        """``metrics.epoch_metrics`` of every epoch of ``folder`` (memoised by file stamps)."""
        path = _folder(settings.data_root, folder)
        return {"folder": folder, "k_max": k_max, "keep_twins": keep_twins,
                "epochs": svc.folder_metrics(memo, path, k_max, keep_twins)}

    @router.get("/table")
    def table(settings: SettingsDep, memo: MemoDep, folder: str, epoch: int,
              k: int = Query(svc.MAX_TABLE_K, ge=1, le=svc.MAX_TABLE_K), keep_twins: bool = True) -> dict[str, Any]:
        """One epoch's review table: every anchor slot with its top-``k`` (see review_service.epoch_table)."""
        f = svc.load_folder(memo, _folder(settings.data_root, folder))
        return {"folder": folder, **svc.epoch_table(settings.data_root, f, epoch, k, keep_twins)}

    @router.post("/reviews")
    def create_review(body: ReviewRequest, settings: SettingsDep, store: StoreDep) -> dict[str, Any]:
        """Compute (or find) the exact top-k of query against database descriptors: the review's summary."""
        root = settings.data_root
        q_path, d_path = resolve_in_root(root, body.query), resolve_in_root(root, body.database)
        q_traj = _trajectory(store, root, body.trajectory, body.parser)
        d_traj = _trajectory(store, root, body.database_trajectory, body.parser) or q_traj
        rid = svc.review_id([stamp(q_path), stamp(d_path), body.k, body.metric, body.threshold_m,
                             q_traj.id if q_traj else None, d_traj.id if d_traj else None])
        found = reviews.find(rid)
        if found is None:
            found = svc.compute_review(rid, svc.read_side(root, q_path, q_traj), svc.read_side(root, d_path, d_traj),
                                       body.k, body.metric, body.threshold_m, DEFAULT_MAX_BYTES)
            reviews.put(found)
        return svc.review_summary(root, found)

    @router.get("/reviews")
    def list_reviews(settings: SettingsDep) -> list[dict[str, Any]]:
        """Summaries of the computed reviews, oldest first."""
        return [svc.review_summary(settings.data_root, r) for r in reviews.all()]

    @router.get("/reviews/{rid}")
    def get_review(rid: str, settings: SettingsDep, k: int = Query(svc.MAX_TABLE_K, ge=1, le=100),
                   offset: int = Query(0, ge=0), limit: int = Query(1000, ge=1, le=10_000)) -> dict[str, Any]:
        """Rows of a computed review (the table shape of /table) with positions, metrics and a map."""
        return svc.review_table(settings.data_root, reviews.get(rid), k, offset, limit)

    return router


# -- the viewer panel -----------------------------------------------------------------------------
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
            self.status = gui.add_markdown("Compute a review on the review page (form b).")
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
            self.review.value = options[-1]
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
        self._remove()

    def _remove(self) -> None:
        for node in self._nodes:
            node.remove()
        self._nodes = []


def register(registry: Any) -> None:
    """Add the API router and the viewer panel, sharing one store of computed reviews."""
    reviews = svc.ReviewStore()
    registry.add_router(make_router(reviews))
    registry.add_viewer_panel(lambda context: RetrievalPanel(context, reviews))
