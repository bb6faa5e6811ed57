"""The review plugin's API, mounted under ``/api/plugins/retrieval_review/`` (docs/review.md).

Thin edges over ``odoviz_server.review.review_service``: form (a) reads a folder of ``distances_*.npz``
epochs, form (b) computes the exact top-k of two descriptor files and keeps it in this app's
:class:`~odoviz_server.review.review_service.ReviewStore` (shared with the viewer panel).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.deps import MemoDep, SettingsDep, StoreDep
from odoviz_server.errors import NotFoundError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore, stamp
from odoviz_server.paths import resolve_in_root
from odoviz_server.review import review_service as svc
from odoviz_server.review.topk import DEFAULT_MAX_BYTES

TRAJECTORY_ID = re.compile(r"^[0-9a-f]{16}$")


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
        return svc.folder_summary(settings.data_root, svc.load_folder(memo, _folder(settings.data_root, folder), ConfinedFiles(settings.data_root)))

    @router.get("/metrics")
    def metrics(settings: SettingsDep, memo: MemoDep, folder: str,
                k_max: int = Query(svc.MAX_TABLE_K, ge=1, le=1000), keep_twins: bool = True) -> dict[str, Any]:
        """``metrics.epoch_metrics`` of every epoch of ``folder`` (memoised by file stamps)."""
        path = _folder(settings.data_root, folder)
        return {"folder": folder, "k_max": k_max, "keep_twins": keep_twins,
                "epochs": svc.folder_metrics(memo, path, k_max, keep_twins, ConfinedFiles(settings.data_root))}

    @router.get("/table")
    def table(settings: SettingsDep, memo: MemoDep, folder: str, epoch: int,
              k: int = Query(svc.MAX_TABLE_K, ge=1, le=svc.MAX_TABLE_K), keep_twins: bool = True) -> dict[str, Any]:
        """One epoch's review table: every anchor slot with its top-``k`` (see review_service.epoch_table)."""
        f = svc.load_folder(memo, _folder(settings.data_root, folder), ConfinedFiles(settings.data_root))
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


