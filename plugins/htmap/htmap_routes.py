"""The HTMap plugin's API (mounted under ``/api/plugins/htmap/``): an HTMap result
(``htmap_img2loc_N.txt`` with the loops) on a loaded, sampled trajectory: poses coloured by location,
loop closures as pose pairs, location statistics and, with a ground truth, HTMap's precision/recall.

A thin edge over ``odoviz_server.htmap`` (``service.py`` holds what it shares with the viewer panel,
``panel.py``). See docs/htmap.md, "The overlay plugin".
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.deps import MemoDep, SettingsDep, StoreDep
from odoviz_server.curation.pipelines import Sampling, sampled
from odoviz_server.htmap.evaluate import DEFAULT_MARGIN, DEFAULT_T_CI
from odoviz_server.htmap.overlay_service import (
    DISCOVER_MAX_DEPTH,
    DISCOVER_MAX_DIRS,
    answer_json,
    compute_overlay,
    discover_folders,
    list_sets,
    resolve_folder,
)
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.model.columns import to_json
from odoviz_server.model.thresholds import threshold_to_json

router = APIRouter()
JSON: dict[int | str, dict[str, Any]] = {200: {"content": {"application/json": {}}}}


class OverlayRequest(BaseModel):
    """Body of ``POST /api/plugins/htmap/overlay``."""

    model_config = ConfigDict(extra="forbid")

    folder: str = Field(description="data-root folder holding htmap_img2loc_N.txt and the loops")
    inliers: int | None = Field(default=None, description="which run (N of the file names); optional if only one")
    trajectory: str = Field(description="id of a loaded trajectory (POST /api/trajectories)")
    sampling: Sampling = Field(default_factory=Sampling,
                               description="the sampling HTMap ran on; omitted values take the parser's defaults")
    t_ci: int = Field(default=DEFAULT_T_CI, ge=1, description="continuity threshold (images per location)")
    ground_truth: str | None = Field(default=None, description="optional data-root path of loops_*.csv / .mat")
    margin: int = Field(default=DEFAULT_MARGIN, ge=0, description="evaluation margin m (docs/htmap.md, Evaluation)")


@router.get("/results")
def results(settings: SettingsDep, folder: str = Query(description="data-root folder")) -> dict[str, Any]:
    """The result sets of ``folder``: ``{"folder", "sets": [{"inliers", "kinds", "loadable",
    "n_images", "loops_file"}]}``, ascending inliers N."""
    sets = list_sets(resolve_folder(settings.data_root, folder), ConfinedFiles(settings.data_root))
    return {"folder": folder, "sets": sets}


@router.get("/folders")
def folders(settings: SettingsDep, under: str = Query(default="", description="data-root folder to search"),
            max_depth: int = Query(default=DISCOVER_MAX_DEPTH, ge=0, le=DISCOVER_MAX_DEPTH),
            ) -> dict[str, Any]:
    """Folders holding an ``htmap_img2loc_N.txt`` under ``under``, breadth first, bounded (at most
    ``DISCOVER_MAX_DIRS`` folders visited): ``{"folders": [...], "truncated": bool}``."""
    found, truncated = discover_folders(settings.data_root, under, max_depth=max_depth)
    return {"under": under, "folders": found, "truncated": truncated, "max_dirs": DISCOVER_MAX_DIRS}


@router.post("/overlay", response_class=Response, responses=JSON)
def overlay(body: OverlayRequest, settings: SettingsDep, store: StoreDep, memo: MemoDep) -> Response:
    """The overlay of one run on the trajectory's sampled poses: per pose its location and colour,
    the loop pairs as trajectory pose positions, the statistics and, with ``ground_truth``, the
    evaluation (see docs/htmap.md). The image count must equal the sampled pose count (422 naming both)."""
    loaded = store.get(body.trajectory)
    kept = sampled(memo, loaded, body.sampling)
    answer = compute_overlay(memo, settings.data_root, body.folder, body.inliers, kept.indices, t_ci=body.t_ci,
                             ground_truth=body.ground_truth, margin=body.margin)
    payload = answer_json(answer, settings.data_root, folder=body.folder, trajectory=body.trajectory,
                          sampling={"every_m": threshold_to_json(kept.every_m), "every_deg": threshold_to_json(kept.every_deg)})
    return Response(to_json(payload), media_type="application/json")
