"""The job runner as one tab's panels see it: submissions carry the tab's user, and cancel/delete
obey the same ownership rule as the API (docs/auth.md, "Jobs and ownership").

``PanelContext.jobs`` is a :class:`PanelJobs` around the app's runner, so every panel (built-in,
the bundled plugins, a lab's own) records who submitted a job without passing anything itself:
``context.jobs.submit(kind, params, inputs)`` is the submitting user's, and that user may cancel
it from the API, the CLI or the tab; others get Forbidden (403) there as on the API.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from odoviz_server.auth import Forbidden, User, may_modify
from odoviz_server.errors import QueueFullError
from odoviz_server.jobs import JobRunner
from odoviz_server.jobs.job_store import JobRecord

_QUEUE_LOCK = threading.Lock()  # the queue count and the submission, together (no overshoot from tabs)


class PanelJobs(JobRunner):
    """A view of ``runner`` for the tab of ``user`` (None: auth ``none``, or no user known).

    It is a :class:`JobRunner` (panels and plugins type ``context.jobs`` as one) but holds no state of
    its own: every method not overridden here is forwarded to ``runner`` (see the loop at the end
    of this module), and attributes (``settings``, ``store`` ...) are read from it.
    """

    def __init__(self, runner: JobRunner, user: User | None) -> None:  # no super(): a view, not a runner
        self._runner, self.user = runner, user

    def __getattr__(self, name: str) -> Any:
        if name == "_runner":  # not yet set (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self._runner, name)

    def submit(self, kind: str, params: Mapping[str, Any] | None = None,
               inputs: Mapping[str, str] | Sequence[str] | None = None, submitted_by: str | None = None) -> JobRecord:
        """:meth:`JobRunner.submit` as the tab's user (``submitted_by`` is ignored when the tab has
        one: a panel cannot submit for someone else), within ``Settings.max_queued_jobs``.

        Raises:
            QueueFullError (429): the user's queue is full; and whatever ``JobRunner.submit`` raises.
        """
        who = self.user.name if self.user is not None else submitted_by
        cap = self._runner.settings.max_queued_jobs
        with _QUEUE_LOCK:
            queued = sum(1 for r in self._runner.list(("queued",), limit=1_000_000) if r.submitted_by == who)
            if queued >= cap:
                owner = f"user {who!r}" if who else "the server (no accounts: one shared queue)"
                raise QueueFullError(f"a new job ({queued} already queued for {owner})", cap,
                                     "max_queued_jobs", "ODOVIZ_MAX_QUEUED_JOBS", "queued jobs")
            return self._runner.submit(kind, params, inputs, who)

    def cancel(self, job_id: str) -> JobRecord:
        """:meth:`JobRunner.cancel`; Forbidden unless the tab's user submitted the job or is an admin."""
        self._check(job_id, "cancel")
        return self._runner.cancel(job_id)

    def delete(self, job_id: str) -> None:
        """:meth:`JobRunner.delete`; Forbidden unless the tab's user submitted the job or is an admin."""
        self._check(job_id, "delete")
        self._runner.delete(job_id)

    def _check(self, job_id: str, what: str) -> None:
        submitted_by = self._runner.get(job_id).submitted_by
        if not may_modify(self.user, submitted_by):
            whose = f"{submitted_by}'s job" if submitted_by else "a job without a submitter"
            raise Forbidden(f"only the job's submitter or an admin may {what} it ({whose})")


def _forward(name: str) -> Callable[..., Any]:
    def forwarded(self: PanelJobs, *args: Any, **kwargs: Any) -> Any:
        return getattr(self._runner, name)(*args, **kwargs)

    forwarded.__name__ = forwarded.__qualname__ = name
    return forwarded


# Every other method of JobRunner runs on the runner itself: inherited as is, it would run with the
# view as ``self`` and could set attributes (``start`` sets ``store``) on the view instead.
for _name, _member in vars(JobRunner).items():
    if callable(_member) and not _name.startswith("__") and _name not in vars(PanelJobs):
        setattr(PanelJobs, _name, _forward(_name))
