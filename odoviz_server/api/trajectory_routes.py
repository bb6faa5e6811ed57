"""Loading trajectories and reading their poses.

Parsing is CPU work of up to seconds, so :meth:`TrajectoryStore.open` runs in the thread pool and
the server keeps answering other requests meanwhile; concurrent loads of one file parse it once. A
trajectory already in memory is answered on the event loop, and so are its poses once encoded
(``api/answers.py``).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.answers import AnswersDep, cached_json
from odoviz_server.api.deps import SettingsDep, StoreDep
from odoviz_server.errors import ConfError
from odoviz_server.model.columns import pose_columns, to_json
from odoviz_server.paths import resolve_in_root

router = APIRouter(prefix="/api/trajectories", tags=["trajectories"])


class LoadRequest(BaseModel):
    """Body of ``POST /api/trajectories``."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="file relative to the data root, e.g. 'kitti/poses/00.txt'")
    parser: str | None = Field(default=None, description="parser name; detected from the file when omitted")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf; unknown keys are an error")


@router.post("", response_class=Response,
             responses={200: {"content": {"application/json": {}},
                              "description": "the trajectory's summary with `id` and `from_cache`"}})
async def load(body: LoadRequest, settings: SettingsDep, store: StoreDep) -> Response:
    """Load (or find already loaded) a trajectory; answers its summary with ``id`` and ``from_cache``.

    One already in memory and unchanged is answered on the event loop (a few stats); a real load,
    parsing or reading the disk cache, runs in the thread pool."""
    target = resolve_in_root(settings.data_root, body.path)
    if target.is_dir():
        raise ConfError(f"{body.path!r} is a directory; give a trajectory file")
    loaded = store.loaded_now(target, body.parser, body.conf)
    if loaded is None:
        loaded = await run_in_threadpool(store.open, target, body.parser, body.conf)
    # orjson: the summary is a few kB that FastAPI's own encoder walks slowly.
    return Response(to_json({**loaded.summary, "from_cache": loaded.from_cache}), media_type="application/json")


@router.get("")
def list_loaded(store: StoreDep) -> list[dict[str, Any]]:
    """Summaries of the trajectories loaded so far."""
    return store.summaries()


@router.get("/{traj_id}")
def summary(traj_id: str, store: StoreDep) -> dict[str, Any]:
    """One loaded trajectory's summary; 404 for an unknown id."""
    return dict(store.get(traj_id).summary)


@router.get("/{traj_id}/poses", response_class=Response,
            responses={200: {"content": {"application/json": {}},
                             "description": '{"n": N, "fields": {name: column}}'}})
async def poses(traj_id: str, store: StoreDep, answers: AnswersDep,
                fields: str | None = Query(default=None, description="comma-separated, e.g. 'position,image.stereo_centre'")
                ) -> Response:
    """The poses as columns (see ``odoviz_server.model.columns``); NaN is null; 422 for an unknown field."""
    wanted = [f.strip() for f in fields.split(",") if f.strip()] if fields else None
    store.check_known(traj_id)
    return await cached_json(answers, ("poses", traj_id, None if wanted is None else tuple(wanted)),
                             lambda: to_json(pose_columns(store.get(traj_id).trajectory, wanted)))
