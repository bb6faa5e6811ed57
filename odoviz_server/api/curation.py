"""Curation on loaded trajectories: adaptive sampling, pose correspondences, location classes, exports.

Sampling answers in milliseconds so that the viewer can follow a slider being dragged: a
trajectory's prefix sums are computed once (memoised) and each request is one ``sample_steps``.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.deps import MemoDep, StoreDep
from odoviz_server.columns import to_json
from odoviz_server.errors import ConfError
from odoviz_server.matching import Matches, MatchParams, match_traversals
from odoviz_server.memo import Memo
from odoviz_server.sampling import Steps, sample_steps, steps_of
from odoviz_server.store import LoadedTrajectory

router = APIRouter(prefix="/api", tags=["curation"])


class Sampling(BaseModel):
    """Adaptive sampling thresholds; an omitted value takes the parser's default. ``"inf"`` is ∞."""

    model_config = ConfigDict(extra="forbid")

    every_m: float | None = Field(default=None, description="τ_d in metres (>= 0)")
    every_deg: float | None = Field(default=None, description="τ_θ in degrees (>= 0, 'inf' = uniform)")


class MatchRequest(BaseModel):
    """Body of ``POST /api/curation/match``."""

    model_config = ConfigDict(extra="forbid")

    reference: str = Field(description="id of the traversal the queries come from")
    targets: list[str] = Field(min_length=1, description="ids of the traversals to match against")
    queries: Literal["sampled", "all"] | list[int] = Field(
        default="sampled", description="'sampled' (adaptive sampling of the reference), 'all', or pose positions")
    sampling: Sampling = Field(default_factory=Sampling)
    params: dict[str, float] | None = Field(default=None, description="MatchParams overrides, e.g. {'tau_loss': 8}")


def cached_steps(memo: Memo, loaded: LoadedTrajectory) -> Steps:
    """Prefix sums of ``loaded`` for sampling, computed once per trajectory."""
    return memo.get((loaded.id, "steps"), lambda: steps_of(loaded.trajectory, loaded.parser.ground_axes))


def resolve_sampling(loaded: LoadedTrajectory, every_m: float | None, every_deg: float | None) -> tuple[float, float]:
    """Thresholds with the parser's defaults filled in."""
    defaults = loaded.parser.default_sampling
    return (defaults.every_m if every_m is None else every_m,
            defaults.every_deg if every_deg is None else every_deg)


def sampled_indices(memo: Memo, loaded: LoadedTrajectory, sampling: Sampling) -> tuple[np.ndarray, float, float]:
    every_m, every_deg = resolve_sampling(loaded, sampling.every_m, sampling.every_deg)
    return sample_steps(cached_steps(memo, loaded), every_m, every_deg), every_m, every_deg


@router.get("/trajectories/{traj_id}/sample", response_class=Response,
            responses={200: {"content": {"application/json": {}}}})
def sample(traj_id: str, store: StoreDep, memo: MemoDep,
           every_m: float | None = Query(default=None, description="τ_d in metres; default: the parser's"),
           every_deg: float | None = Query(default=None, description="τ_θ in degrees, 'inf' = uniform; default: the parser's"),
           ) -> Response:
    """Adaptive sampling (Algorithm 1): ``{"count", "indices", "every_m", "every_deg"}``; indices are
    0-based pose positions. ∞ is written as null in the answer."""
    loaded = store.get(traj_id)
    kept, tau_d, tau_theta = sampled_indices(memo, loaded, Sampling(every_m=every_m, every_deg=every_deg))
    return Response(to_json({"id": traj_id, "count": len(kept), "indices": kept, "every_m": _finite(tau_d),
                             "every_deg": _finite(tau_theta)}), media_type="application/json")


@router.post("/curation/match", response_class=Response, responses={200: {"content": {"application/json": {}}}})
async def match(body: MatchRequest, store: StoreDep, memo: MemoDep) -> Response:
    """Pose correspondences (Eq. 3.1) of the reference's queries in each target traversal."""
    params = MatchParams.from_dict(body.params)
    reference = store.get(body.reference)
    targets = [store.get(t) for t in body.targets]
    queries = query_positions(memo, reference, body.queries, body.sampling)
    found = await run_in_threadpool(match_traversals, reference.trajectory, queries,
                                    [t.trajectory for t in targets], params, reference.parser.ground_axes)
    return Response(to_json({
        "reference": reference.id, "queries": queries, "params": params.to_dict(),
        "targets": [matches_json(t.id, m) for t, m in zip(targets, found, strict=True)],
    }), media_type="application/json")


def query_positions(memo: Memo, reference: LoadedTrajectory, queries: str | list[int],
                    sampling: Sampling) -> np.ndarray:
    """(Q,) int64 query pose positions in the reference, as the request asked."""
    n = len(reference.trajectory)
    if queries == "sampled":
        return sampled_indices(memo, reference, sampling)[0]
    if queries == "all":
        return np.flatnonzero(reference.trajectory.valid)
    positions = np.asarray(queries, np.int64)
    if len(positions) and (positions.min() < 0 or positions.max() >= n):
        raise ConfError(f"queries: pose positions must lie in 0..{n - 1}")
    return positions


def matches_json(target_id: str, m: Matches) -> dict[str, Any]:
    """One target's matches as columns (NaN written as null)."""
    return {"target": target_id, "matched": int(m.matched.sum()), "matches": m.matches, "delta_m": m.delta_m,
            "delta_deg": m.delta_deg, "beta_star": m.beta_star, "loss": m.loss}


def _finite(value: float) -> float | None:
    return None if math.isinf(value) else value

