"""The review plugin's API, mounted under ``/api/plugins/retrieval_review/`` (docs/review.md).

Thin edges over ``odoviz_server.review.review_service``: form (a) reads a folder of ``distances_*.npz``
epochs (a data-root ``folder``, or a job's review set by ``job`` id and ``set``, read through an
opener confined to that job's folder ``state_dir/jobs/<id>/``), form (b) computes the exact top-k of
two descriptor files and keeps it in this app's
:class:`~odoviz_server.review.review_service.ReviewStore` (shared with the viewer panel).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.deps import MemoDep, SettingsDep, StoreDep
from odoviz_server.errors import ConfError, NotFoundError, OdovizError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore, stamp
from odoviz_server.paths import resolve_in_root
from odoviz_server.review import review_service as svc
from odoviz_server.review.readers import find_epochs
from odoviz_server.review.topk import DEFAULT_MAX_BYTES
from odoviz_server.settings import Settings

TRAJECTORY_ID = re.compile(r"^[0-9a-f]{16}$")
#: A job id (uuid4 hex); anything else is no job and never reaches the file system.
JOB_ID = re.compile(r"^[0-9a-f]{32}$")
#: The newest jobs whose review files the discovery lists.
JOB_LIMIT = 100


class ReviewRequest(BaseModel):
    """POST body of a form (b) review: descriptor files (data-root paths) and how to rank them."""

    model_config = ConfigDict(extra="forbid")
    query: str = Field(description="query descriptors (.npy or .npz, N×D), data-root path, or 'job:<id>' "
                                   "(the descriptors.npz of a succeeded embed job)")
    database: str = Field(description="database descriptors (.npy or .npz), data-root path or 'job:<id>'")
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


#: A descriptor file named as an embed job's result (form b): ``job:<id>``.
JOB_FILE = re.compile(r"^job:([0-9a-f]{32})$")
#: The job kinds whose result form (b) reads, and the file it reads from each.
DESCRIPTOR_JOBS = {"embed": "descriptors.npz"}


def descriptor_file(root: Path, jobs: Any, ref: str) -> tuple[Path, ConfinedFiles | None]:
    """(path, opener) of a form (b) descriptor file: a data-root path (opener None: the data root's),
    or ``job:<id>``, the descriptors of a succeeded embed job, read through an opener confined to its
    result folder.

    Raises:
        PathError / NotFoundError: a bad data-root path; no such job, or one without that file.
        ConfError: a job of another kind. JobStateError (409): it has not succeeded.
    """
    match = JOB_FILE.match(ref)
    if match is None:
        return resolve_in_root(root, ref), None
    if jobs is None:
        raise NotFoundError("this server runs no jobs")
    record = jobs.get(match.group(1))
    if record.kind not in DESCRIPTOR_JOBS:
        raise ConfError(f"{ref}: a {record.kind!r} job; descriptors come from "
                        f"{', '.join(sorted(DESCRIPTOR_JOBS))} jobs")
    path = jobs.result_file(record.id, DESCRIPTOR_JOBS[record.kind])
    return path, ConfinedFiles(path.parent, label=f"the result of job {record.id[:8]}")


async def get_jobs(request: Request) -> Any:
    """This app's job runner (``odoviz_server.jobs.JobRunner``), or None where it runs no jobs."""
    return getattr(request.app.state, "jobs", None)


JobsDep = Annotated[Any, Depends(get_jobs)]


@dataclass(frozen=True)
class Source:
    """A review folder as a request names it: a data-root ``folder`` or a job's review set.

    ``path`` is read through ``files`` (the data root's opener, or one confined to the job's folder);
    ``names`` is what the answers repeat (``{"folder"}``, or ``{"folder": None, "job", "set"}``).
    """

    path: Path
    files: ConfinedFiles
    in_data_root: bool
    names: dict[str, Any]


def job_review(jobs: Any, job_id: str) -> tuple[Any, svc.JobReview | None]:
    """The record and review files of job ``job_id``; NotFoundError (404) for an id that is not one."""
    if jobs is None:
        raise NotFoundError("this server runs no jobs")
    if not JOB_ID.match(job_id):  # never build a path from anything but a job id
        raise NotFoundError(f"no job with id {job_id!r}")
    record = jobs.get(job_id)
    result = jobs.state_dir / record.result_path if record.status == "succeeded" and record.result_path else None
    return record, svc.job_review(jobs.job_dir(job_id), result)


def source(settings: Settings, jobs: Any, folder: str | None, job: str | None, set_name: str) -> Source:
    """Exactly one of ``folder`` (a data-root path) and ``job`` (a job id, with the review set ``set_name``)."""
    if (folder is None) == (job is None):
        raise ConfError("give exactly one of 'folder' (a data-root folder) and 'job' (a job id)")
    if folder is not None:
        return Source(_folder(settings.data_root, folder), ConfinedFiles(settings.data_root), True,
                      {"folder": folder})
    assert job is not None
    record, review = job_review(jobs, job)
    if review is None:
        raise NotFoundError(f"job {job} ({record.kind}, {record.status}) has no review files "
                            "(distances_*.npz) yet")
    return Source(review.folder(set_name), review.files, False, {"folder": None, "job": job, "set": set_name})


def job_entries(jobs: Any, limit: int = JOB_LIMIT) -> list[dict[str, Any]]:
    """The newest ``limit`` jobs' review sets, one entry each: ``{"job", "kind", "status", "set",
    "label", "epoch_files", "progress", "message"}``."""
    if jobs is None:
        return []
    out = []
    for record in jobs.list(limit=limit):
        try:
            _, review = job_review(jobs, record.id)
            sets = [] if review is None else [(name, len(find_epochs(review.folder(name), review.files)))
                                              for name in review.sets]
        except OdovizError:  # deleted meanwhile, or a planted link: not offered (opening it says why)
            continue
        for name, count in sets:
            out.append({"job": record.id, "kind": record.kind, "status": record.status, "set": name,
                        "label": f"{record.kind} {record.id[:8]} · {record.status} · {name} · {count} evaluations",
                        "epoch_files": count, "progress": record.progress, "message": record.message})
    return out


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
    def discover(settings: SettingsDep, jobs: JobsDep,
                 max_depth: int = Query(svc.DISCOVER_DEPTH, ge=0, le=8)) -> dict[str, Any]:
        """Folders under the data root holding ``distances_*.npz`` (bounded depth and time), and the
        jobs (newest first) whose folders hold them: a running job's evaluations so far included."""
        return {**svc.discover(settings.data_root, max_depth), "jobs": job_entries(jobs)}

    @router.get("/folder")
    def folder_info(settings: SettingsDep, memo: MemoDep, jobs: JobsDep, folder: str | None = None,
                    job: str | None = None, set_name: str = Query("val", alias="set")) -> dict[str, Any]:
        """A folder's epochs (number, file, B), whether it has data.json, the largest table K; for a
        job also its record's kind, status, progress and message (a running job gains epochs)."""
        src = source(settings, jobs, folder, job, set_name)
        summary = svc.folder_summary(settings.data_root, svc.load_folder(memo, src.path, src.files))
        out = {**summary, **src.names}
        if job is not None:
            record = jobs.get(job)
            out["job_record"] = {"kind": record.kind, "status": record.status, "progress": record.progress,
                                 "message": record.message}
        return out

    @router.get("/metrics")
    def metrics(settings: SettingsDep, memo: MemoDep, jobs: JobsDep, folder: str | None = None,
                job: str | None = None, set_name: str = Query("val", alias="set"),
                k_max: int = Query(svc.MAX_TABLE_K, ge=1, le=1000), keep_twins: bool = True) -> dict[str, Any]:
        """``metrics.epoch_metrics`` of every epoch of the folder (memoised by file stamps)."""
        src = source(settings, jobs, folder, job, set_name)
        return {**src.names, "k_max": k_max, "keep_twins": keep_twins,
                "epochs": svc.folder_metrics(memo, src.path, k_max, keep_twins, src.files)}

    @router.get("/table")
    def table(settings: SettingsDep, memo: MemoDep, jobs: JobsDep, epoch: int, folder: str | None = None,
              job: str | None = None, set_name: str = Query("val", alias="set"),
              k: int = Query(svc.MAX_TABLE_K, ge=1, le=svc.MAX_TABLE_K), keep_twins: bool = True) -> dict[str, Any]:
        """One epoch's review table: every anchor slot with its top-``k`` (see review_service.epoch_table)."""
        src = source(settings, jobs, folder, job, set_name)
        f = svc.load_folder(memo, src.path, src.files)
        return {**src.names, **svc.epoch_table(settings.data_root, f, epoch, k, keep_twins, src.in_data_root)}

    @router.post("/reviews")
    def create_review(body: ReviewRequest, settings: SettingsDep, store: StoreDep,
                      jobs: JobsDep) -> dict[str, Any]:
        """Compute (or find) the exact top-k of query against database descriptors (data-root files or
        embed jobs' results): the review's summary."""
        root = settings.data_root
        (q_path, q_files), (d_path, d_files) = (descriptor_file(root, jobs, body.query),
                                                descriptor_file(root, jobs, body.database))
        q_traj = _trajectory(store, root, body.trajectory, body.parser)
        d_traj = _trajectory(store, root, body.database_trajectory, body.parser) or q_traj
        rid = svc.review_id([stamp(q_path), stamp(d_path), body.k, body.metric, body.threshold_m,
                             q_traj.id if q_traj else None, d_traj.id if d_traj else None])
        found = reviews.find(rid)
        if found is None:
            found = svc.compute_review(rid, svc.read_side(root, q_path, q_traj, files=q_files),
                                       svc.read_side(root, d_path, d_traj, files=d_files),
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


