"""``POST /api/jobs`` before the runner: the checks that make a submission fail at once, not later in
a worker (issue 12, item 5; docs/limits.md).

In order: the kind and its parameters (as the runner checks them), parameters JSON can store and
no larger than ``Settings.max_job_params_bytes``, the inputs, the ``parser``/``conf``/``camera``
parameters (:func:`~odoviz_server.jobs.submit_checks.check_parser_params`), then the submitter's
queue: at most ``Settings.max_queued_jobs`` queued jobs per user (one shared bucket without
accounts). The queue count and the submission hold one lock, so concurrent submissions cannot
overshoot the cap.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import Request

from odoviz_server.errors import QueueFullError
from odoviz_server.jobs import JobRunner
from odoviz_server.jobs.job_store import JobRecord
from odoviz_server.jobs.kinds import plain_params, resolve_inputs
from odoviz_server.jobs.submit_checks import check_parser_params, params_json

_LOCK_GUARD = threading.Lock()  # only creates each app's own submission lock


def submit_checked(request: Request, jobs: JobRunner, kind: str, params: Mapping[str, Any],
                   inputs: Mapping[str, str] | Sequence[str], submitted_by: str | None) -> JobRecord:
    """Check the submission (module docstring), then ``jobs.submit`` it; the queued record.

    Raises:
        ConfError / UnknownParserError (422), LimitError (413), QueueFullError (429), and whatever
        :meth:`JobRunner.submit` raises.
    """
    settings = request.app.state.settings
    job = jobs.kind(kind)
    raw = plain_params(dict(params))
    params_json(raw, settings.max_job_params_bytes)
    parsed = job.parse_params(raw)
    _, absolute = resolve_inputs(job, inputs, settings.data_root)
    check_parser_params(kind, parsed, absolute, request.app.state.registry)
    with _submit_lock(request):
        queued = sum(1 for r in jobs.list(("queued",), limit=1_000_000) if r.submitted_by == submitted_by)
        if queued >= settings.max_queued_jobs:
            who = f"user {submitted_by!r}" if submitted_by else "the server (no accounts: one shared queue)"
            raise QueueFullError(f"a new job ({queued} already queued for {who})", settings.max_queued_jobs,
                                 "max_queued_jobs", "ODOVIZ_MAX_QUEUED_JOBS", "queued jobs")
        return jobs.submit(kind, params, inputs, submitted_by)


def _submit_lock(request: Request) -> threading.Lock:
    state = request.app.state
    with _LOCK_GUARD:
        lock: threading.Lock | None = getattr(state, "job_submit_lock", None)
        if lock is None:
            lock = state.job_submit_lock = threading.Lock()
    return lock
