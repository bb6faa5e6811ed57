"""``POST /api/jobs`` before the runner: the checks that make a submission fail at once, not later in
a worker (issue 12, item 5; docs/limits.md). The checks themselves are the job framework's
(:func:`odoviz_server.jobs.submit_checks.submit_checked`, shared with the viewer's panels, so both
meet the same checks and one per-user queue cap); this module hands it the app's runner and
registry.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import Request

from odoviz_server.jobs import JobRunner
from odoviz_server.jobs.job_store import JobRecord
from odoviz_server.jobs.submit_checks import submit_checked as checked


def submit_checked(request: Request, jobs: JobRunner, kind: str, params: Mapping[str, Any],
                   inputs: Mapping[str, str] | Sequence[str], submitted_by: str | None) -> JobRecord:
    """Check the submission against the app's settings and registry, then queue it; the record.

    Raises:
        ConfError / UnknownParserError (422), LimitError (413), QueueFullError (429), and whatever
        :meth:`JobRunner.submit` raises.
    """
    return checked(jobs, request.app.state.registry, kind, params, inputs, submitted_by)
