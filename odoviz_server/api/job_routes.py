"""Compute jobs: kinds, submission, records with progress and log tail, cancel, results.

The runner (``odoviz_server.jobs.JobRunner``) lives on ``app.state.jobs``; jobs run in worker
processes, so every route here answers at once. Result files are served only for succeeded jobs and
only from inside their ``result/`` folder (docs/jobs.md).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.api.deps import UserDep
from odoviz_server.api.job_submit import submit_checked
from odoviz_server.auth import Forbidden, User, may_modify
from odoviz_server.jobs import JobRunner

router = APIRouter(prefix="/api/jobs", tags=["jobs"])
Status = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]


async def get_jobs(request: Request) -> JobRunner:
    """The job runner of the app serving ``request``."""
    runner: JobRunner = request.app.state.jobs
    return runner


JobsDep = Annotated[JobRunner, Depends(get_jobs)]


class JobRequest(BaseModel):
    """Body of ``POST /api/jobs``."""

    model_config = ConfigDict(extra="forbid")

    kind: str = Field(description="a name from GET /api/jobs/kinds")
    params: dict[str, Any] = Field(default_factory=dict, description="the kind's parameters")
    inputs: dict[str, str] | list[str] = Field(
        default_factory=dict, description="input name -> path relative to the data root (or paths in declared order)")


@router.get("/kinds")
def kinds(jobs: JobsDep) -> list[dict[str, Any]]:
    """Every job kind: name, description, JSON schema of its parameters, declared inputs, and
    ``requires_extra`` (the optional extra it needs, e.g. ``"train"``, or null) with ``available``
    (whether that extra is installed on this server)."""
    return jobs.kinds()


@router.post("", status_code=202, responses={
    413: {"description": "params over Settings.max_job_params_bytes (LimitError)"},
    429: {"description": "Settings.max_queued_jobs queued jobs already (QueueFullError)"}})
async def submit(body: JobRequest, jobs: JobsDep, user: UserDep, request: Request) -> dict[str, Any]:
    """Queue a job (202 with its record). 422 ConfError for an unknown kind or a bad parameter or
    input (named), an unknown parser, conf key or camera, an integer outside 64 bits; 403/404 for an
    input path outside the data root or missing; 413 for params over the size limit; 429 when the
    submitter's queue is full; 501 MissingExtraError for a kind whose optional extra is not
    installed (it names the extra). See api/job_submit.py and docs/limits.md."""
    record = await run_in_threadpool(submit_checked, request, jobs, body.kind, body.params, body.inputs,
                                     None if user is None else user.name)
    return record.to_dict()


@router.get("")
def list_jobs(jobs: JobsDep, status: list[Status] = Query(default=[]),  # noqa: B008 (FastAPI idiom)
              kind: str | None = None, limit: int = Query(default=100, ge=1, le=10_000)) -> list[dict[str, Any]]:
    """Job records, newest first; ``?status=running&status=queued`` and ``?kind=`` filter."""
    return [r.to_dict() for r in jobs.list(status, kind, limit)]


@router.get("/{job_id}")
def get_job(job_id: str, jobs: JobsDep) -> dict[str, Any]:
    """One record: status, progress (fraction, message), log tail, times, error, summary."""
    return jobs.get(job_id).to_dict()


@router.post("/{job_id}/cancel", responses={403: {"description": "not your job (and not an admin)"}})
def cancel(job_id: str, jobs: JobsDep, user: UserDep) -> dict[str, Any]:
    """Cancel an active job; the record as it is now (a running job turns ``cancelled`` shortly).
    403 Forbidden unless you submitted it or are an admin (with accounts; docs/auth.md)."""
    _check_may_modify(jobs, job_id, user, "cancel")
    return jobs.cancel(job_id).to_dict()


@router.delete("/{job_id}", status_code=204, responses={403: {"description": "not your job (and not an admin)"}})
def delete(job_id: str, jobs: JobsDep, user: UserDep) -> Response:
    """Forget a finished job and its files (409 JobStateError while it is queued or running;
    403 Forbidden unless you submitted it or are an admin)."""
    _check_may_modify(jobs, job_id, user, "delete")
    jobs.delete(job_id)
    return Response(status_code=204)


@router.get("/{job_id}/result")
def result(job_id: str, jobs: JobsDep) -> dict[str, Any]:
    """A succeeded job's summary and result files (409 JobStateError for any other state)."""
    files = jobs.result_files(job_id)
    record = jobs.get(job_id)
    return {"id": job_id, "kind": record.kind, "summary": record.summary, "files": files}


@router.get("/{job_id}/files/{path:path}")
def result_file(job_id: str, path: str, jobs: JobsDep) -> FileResponse:
    """One file of a succeeded job's result folder (403 for a path leaving it, 409 unless succeeded)."""
    return FileResponse(jobs.result_file(job_id, path))


def _check_may_modify(jobs: JobRunner, job_id: str, user: User | None, what: str) -> None:
    """Forbidden (403) unless ``user`` may change job ``job_id`` (its submitter or an admin; anyone
    without accounts). NotFoundError (404) for no such job."""
    submitted_by = jobs.get(job_id).submitted_by
    if not may_modify(user, submitted_by):
        whose = f"{submitted_by}'s job" if submitted_by else "a job without a submitter"
        raise Forbidden(f"only the job's submitter or an admin may {what} it ({whose})")
