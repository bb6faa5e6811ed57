"""The job runner as one tab's panels see it: submissions carry the tab's user, and cancel/delete
obey the same ownership rule as the API (docs/auth.md, "Jobs and ownership").

``PanelContext.jobs`` is a :class:`PanelJobs` around the app's runner, so every panel (built-in,
the bundled plugins, a lab's own) records who submitted a job without passing anything itself:
``context.jobs.submit(kind, params, inputs)`` is the submitting user's, and that user may cancel
it from the API, the CLI or the tab; others get Forbidden (403) there as on the API.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from odoviz_server.auth import Forbidden, User, may_modify
from odoviz_server.jobs import JobRunner
from odoviz_server.jobs.job_store import JobRecord
from odoviz_server.jobs.submit_checks import ParserLookup, submit_checked


class PanelJobs(JobRunner):
    """A view of ``runner`` for the tab of ``user`` (None: auth ``none``, or no user known).

    It is a :class:`JobRunner` (panels and plugins type ``context.jobs`` as one) but holds no state of
    its own: every method not overridden here is forwarded to ``runner`` (see the loop at the end
    of this module), and attributes (``settings``, ``store`` ...) are read from it.
    """

    def __init__(self, runner: JobRunner, user: User | None,
                 parsers: ParserLookup | None = None) -> None:  # no super(): a view, not a runner
        self._runner, self.user, self.parsers = runner, user, parsers

    def __getattr__(self, name: str) -> Any:
        if name == "_runner":  # not yet set (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self._runner, name)

    def submit(self, kind: str, params: Mapping[str, Any] | None = None,
               inputs: Mapping[str, str] | Sequence[str] | None = None, submitted_by: str | None = None) -> JobRecord:
        """:meth:`JobRunner.submit` as the tab's user (``submitted_by`` is ignored when the tab has
        one: a panel cannot submit for someone else), through the same checks and per-user queue cap
        as ``POST /api/jobs`` (:func:`~odoviz_server.jobs.submit_checks.submit_checked`).

        Raises:
            QueueFullError (429), ConfError (422), LimitError (413), and whatever ``JobRunner.submit``
            raises.
        """
        who = self.user.name if self.user is not None else submitted_by
        return submit_checked(self._runner, self.parsers, kind, params or {}, inputs or {}, who)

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
