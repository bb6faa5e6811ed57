"""Compute jobs: persistent records, worker processes, job kinds from plugins (docs/jobs.md).

``JobRunner`` (runner.py) is the service the API and the CLI use; ``JobKind`` (kinds.py) is what a
plugin registers with ``registry.add_job_kind``; ``Executor`` (executor.py) is the interface a
distributed engine would implement instead of ``LocalExecutor``.
"""

from odoviz_server.jobs.executor import Executor, LocalExecutor, Outcome, TaskSpec
from odoviz_server.jobs.job_store import JobRecord, JobStateError, JobStore
from odoviz_server.jobs.kinds import InputSpec, JobCancelled, JobEnv, JobKind, Reporter, numbered_file_inputs
from odoviz_server.jobs.runner import JobRunner

__all__ = ["Executor", "InputSpec", "JobCancelled", "JobEnv", "JobKind", "JobRecord", "JobRunner", "JobStateError",
           "JobStore", "LocalExecutor", "Outcome", "Reporter", "TaskSpec", "numbered_file_inputs"]
