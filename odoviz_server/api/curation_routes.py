"""Curation on loaded trajectories: adaptive sampling, pose correspondences, location classes, exports.

Sampling answers in milliseconds so that the viewer can follow a slider being dragged: a
trajectory's prefix sums are computed once (memoised) and each request is one ``sample_steps``.
Samplings and matches are kept encoded (``api/answers.py``): a repeated one is answered from memory.
Matching and location classes run in the thread pool; the pipelines are those of the CLI
(``odoviz_server/curation/pipelines.py``). Export records name files relative to the data root.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.answers import JSON_MEDIA_TYPE, AnswersDep, cached_json
from odoviz_server.api.deps import MemoDep, SettingsDep, StoreDep
from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal, sampled_poses_record
from odoviz_server.curation.matching import Matches, MatchParams
from odoviz_server.curation.pipelines import Sampling, sampled
from odoviz_server.curation.text_exports import check_format, export_files, pick_file
from odoviz_server.errors import ConfError
from odoviz_server.model.columns import to_json
from odoviz_server.model.memo import Memo
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.model.trajectory import check_positions
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore
from odoviz_server.settings import Settings

router = APIRouter(prefix="/api", tags=["curation"])
JSON: dict[int | str, dict[str, Any]] = {200: {"content": {"application/json": {}}}}


class CurationRequest(BaseModel):
    """Body of the match, locations and export requests (each reads the fields it needs)."""

    model_config = ConfigDict(extra="forbid")

    reference: str = Field(description="id of the reference traversal (the queries come from it)")
    targets: list[str] = Field(default_factory=list, description="ids of the traversals matched to it")
    queries: Literal["sampled", "all"] | list[int] = Field(
        default="sampled", description="'sampled' (adaptive sampling of the reference), 'all', or pose positions")
    sampling: Sampling = Field(default_factory=Sampling)
    params: dict[str, float] | None = Field(default=None, description="MatchParams overrides, e.g. {'tau_loss': 8}")
    camera: str | None = Field(default=None, description="camera of the exported images (default: each one's first)")
    d_loc_m: float = Field(default=1.0, description="locations: new location after more than d_loc metres")
    theta_loc_deg: float = Field(default=15.0, description="... or more than θ_loc degrees of heading change")
    g_plus: int = Field(default=10, description="consecutive locations per class")
    g_minus: int = Field(default=5, description="classes within g_minus of each other are not negatives")


class ExportRequest(CurationRequest):
    """Body of ``POST /api/curation/export``."""

    kind: Literal["sampled_poses", "correspondences", "location_classes"]
    format: Literal["json", "tum", "kitti", "kitti_times", "csv"] = Field(
        default="json", description="json (the record), tum, kitti (poses), kitti_times (the KITTI times file) or "
        "csv; location_classes: json or csv (docs/exports.md)")
    side: Literal["reference", "target"] = Field(
        default="target", description="correspondences in tum/kitti: the matched queries' reference poses or "
        "their matches' poses (row i of one matches row i of the other)")
    target_index: int = Field(default=0, ge=0, description="correspondences in tum/kitti: which of targets")


@router.get("/trajectories/{traj_id}/sample", response_class=Response, responses=JSON)
async def sample(traj_id: str, store: StoreDep, memo: MemoDep, answers: AnswersDep,
                 every_m: float | None = Query(default=None, description="τ_d in metres; default: the parser's"),
                 every_deg: float | None = Query(default=None, description="τ_θ in degrees, 'inf' = uniform; default: the parser's"),
                 ) -> Response:
    """Adaptive sampling (Algorithm 1): ``{"count", "indices", "every_m", "every_deg"}``; indices are
    0-based pose positions. ∞ is written as null in the answer."""
    def encode() -> bytes:
        kept = sampled(memo, store.get(traj_id), Sampling(every_m=every_m, every_deg=every_deg))
        return to_json({"id": traj_id, "count": len(kept.indices), "indices": kept.indices,
                        "every_m": threshold_to_json(kept.every_m), "every_deg": threshold_to_json(kept.every_deg)})

    store.check_known(traj_id)
    return await cached_json(answers, ("sample", traj_id, every_m, every_deg), encode)


@router.post("/curation/match", response_class=Response, responses=JSON)
async def match(body: CurationRequest, store: StoreDep, memo: MemoDep, answers: AnswersDep) -> Response:
    """Pose correspondences (Eq. 3.1) of the reference's queries in each target traversal."""
    def encode() -> bytes:
        reference, targets = _traversals(store, body, need_targets=True)
        params = MatchParams.from_dict(body.params)
        queries, _ = query_positions(memo, store.get(body.reference), body)
        found = curation.match(reference, queries, targets, params)
        return to_json({"reference": body.reference, "queries": queries, "params": params.to_dict(),
                        "targets": [matches_json(t, m) for t, m in zip(body.targets, found, strict=True)]})

    for traj_id in (body.reference, *body.targets):
        store.check_known(traj_id)
    if not isinstance(body.queries, str):  # explicit positions: too many keys to be worth keeping
        return Response(await run_in_threadpool(encode), media_type=JSON_MEDIA_TYPE)
    key = ("match", body.reference, tuple(body.targets), body.queries, body.sampling.every_m,
           body.sampling.every_deg, tuple(sorted((body.params or {}).items())))
    return await cached_json(answers, key, encode)


@router.post("/curation/locations", response_class=Response, responses=JSON)
async def locations(body: CurationRequest, store: StoreDep, memo: MemoDep, settings: SettingsDep) -> Response:
    """Location classes (docs/methods.md §4) of the reference, matched densely in the targets: counts,
    class sizes and per-target matches (the full record is ``POST /api/curation/export``)."""
    result = await run_in_threadpool(location_classes, memo, store, settings, body)
    classes = result.classes
    return _json({"reference": body.reference, "n_locations": classes.n_locations, "n_classes": len(classes),
                  "items": int(classes.sizes().sum()), "class_sizes": classes.sizes(),
                  "location_ids": result.location_ids,
                  "matched": [int(m.matched.sum()) for m in result.matches]})


@router.post("/curation/export", response_class=Response, responses=JSON)
async def export(body: ExportRequest, store: StoreDep, memo: MemoDep, settings: SettingsDep) -> Response:
    """An export record (docs/exports.md) as a download: the JSON record with its provenance, or
    one of its TUM, KITTI (poses, times) or CSV files."""
    fmt = "kitti" if body.format == "kitti_times" else body.format
    check_format(body.kind, fmt)  # before any work: a wrong format is the caller's mistake
    pairs = body.kind == "correspondences" and fmt in ("tum", "kitti")
    if pairs and body.target_index >= len(body.targets):
        raise ConfError(f"target_index {body.target_index}: the request has {len(body.targets)} targets")
    record = await run_in_threadpool(build_export, memo, store, settings, body)
    traversals = [] if body.kind == "location_classes" else _all_traversals(store, body)
    files = await run_in_threadpool(export_files, record, traversals, fmt)
    chosen = pick_file(files, times=body.format == "kitti_times", target=body.target_index, side=body.side,
                       pairs=pairs)
    name = chosen.name(f"{body.kind}_{body.reference}")
    return Response(chosen.data, media_type=chosen.media_type,
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})


def build_export(memo: Memo, store: TrajectoryStore, settings: Settings, body: ExportRequest) -> dict[str, Any]:
    """The record of ``body.kind``; paths relative to the data root."""
    if body.kind == "location_classes":
        return location_classes(memo, store, settings, body).record
    reference, targets = _traversals(store, body, need_targets=body.kind == "correspondences")
    queries, sampling = query_positions(memo, store.get(body.reference), body)
    if body.kind == "sampled_poses":
        return sampled_poses_record(reference, queries, sampling, settings.data_root)
    params = MatchParams.from_dict(body.params)
    found = curation.match(reference, queries, targets, params)
    return curation.correspondences_export(reference, targets, found, sampling, params, body.camera,
                                           settings.data_root)


def location_classes(memo: Memo, store: TrajectoryStore, settings: Settings,
                     body: CurationRequest) -> curation.Locations:
    """Memoised :func:`curation.locations`: dense matching runs once per reference, targets and settings."""
    reference, targets = _traversals(store, body, need_targets=True)
    params = MatchParams.from_dict(body.params)
    key = ("locations", body.reference, tuple(body.targets), body.d_loc_m, body.theta_loc_deg, body.g_plus,
           body.g_minus, tuple(sorted(params.to_dict().items())), body.camera)
    return memo.get(key, lambda: curation.locations(
        reference, targets, d_loc_m=body.d_loc_m, theta_loc_deg=body.theta_loc_deg, g_plus=body.g_plus,
        g_minus=body.g_minus, params=params, camera=body.camera, base=settings.data_root))


def query_positions(memo: Memo, reference: LoadedTrajectory,
                    body: CurationRequest) -> tuple[np.ndarray, dict[str, Any]]:
    """(Q,) int64 query pose positions in the reference as the request asked, and how they were chosen."""
    n = len(reference.trajectory)
    if body.queries == "sampled":
        kept = sampled(memo, reference, body.sampling)
        return kept.indices, kept.settings
    if body.queries == "all":
        return np.flatnonzero(reference.trajectory.valid), {"all": True}
    return check_positions(body.queries, n, "queries"), {"given": True}


def matches_json(target_id: str, m: Matches) -> dict[str, Any]:
    """One target's matches as columns (NaN written as null)."""
    return {"target": target_id, "matched": int(m.matched.sum()), "matches": m.matches, "delta_m": m.delta_m,
            "delta_deg": m.delta_deg, "beta_star": m.beta_star, "loss": m.loss}


def _traversals(store: TrajectoryStore, body: CurationRequest,
                need_targets: bool) -> tuple[Traversal, list[Traversal]]:
    if need_targets and not body.targets:
        raise ConfError("targets: give at least one traversal to match against")
    return Traversal.of(store.get(body.reference)), [Traversal.of(store.get(t)) for t in body.targets]


def _all_traversals(store: TrajectoryStore, body: CurationRequest) -> list[Traversal]:
    """The request's traversals, reference first (the order of an export's provenance)."""
    reference, targets = _traversals(store, body, need_targets=False)
    return [reference, *targets]


def _json(payload: dict[str, Any]) -> Response:
    return Response(to_json(payload), media_type="application/json")
