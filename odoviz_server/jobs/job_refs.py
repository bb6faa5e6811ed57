"""Jobs as inputs of jobs: a parameter naming an earlier job whose result file a job reads
(docs/training.md, "A job's result as another job's input"), e.g. ``embed``'s ``model_job`` (a
``train_descriptor`` or ``train_vae`` job) and ``htmap``'s ``descriptors_job`` (an ``embed`` job).

A kind declares them in :attr:`JobKind.job_refs`. The runner checks every reference at submission,
in the server (:func:`check_job_refs`), so a bad one is refused at once with a typed error instead
of failing the job later; the worker then finds the file with :func:`job_result_file`, which builds
a path only from a well-formed job id and keeps it inside that job's ``result/`` folder.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.jobs.job_store import JobStateError
from odoviz_server.paths import resolve_in_root

#: A job id (uuid4 hex): the only text a path to another job's folder is ever built from.
JOB_ID = re.compile(r"^[0-9a-f]{32}$")


@dataclass(frozen=True)
class JobRef:
    """One parameter that names an earlier job.

    Attributes:
        param: the parameter (a field of the kind's ``params_model``) holding the job id (None: no reference).
        files: the kinds it may name -> the result file the job reads from such a job.
    """

    param: str
    files: Mapping[str, str]

    def to_dict(self) -> dict[str, Any]:
        return {"param": self.param, "kinds": sorted(self.files), "files": dict(self.files)}


def check_job_refs(kind: str, refs: tuple[JobRef, ...], params: Any, get_record: Callable[[str], Any],
                   state_dir: Path) -> None:
    """Refuse a submission whose job references cannot be read.

    Args:
        kind: the submitted kind (named in the errors).
        params: the parsed parameters (attributes named by each ref's ``param``).
        get_record: job id -> its record (``kind``, ``status``, ``result_path``); NotFoundError if none.
    Raises:
        ConfError: not a job id, or a job of a kind the parameter does not take.
        NotFoundError: no such job, or its result lacks the file.
        JobStateError (409): the job has not succeeded (queued, running, failed, ...).
    """
    for ref in refs:
        job_id = getattr(params, ref.param, None)
        if job_id is None:
            continue
        where = f"job kind {kind!r}: params.{ref.param}"
        if not isinstance(job_id, str) or not JOB_ID.match(job_id):
            raise ConfError(f"{where}: {job_id!r} is not a job id (32 hex digits, as GET /api/jobs lists)")
        try:
            record = get_record(job_id)
        except NotFoundError:
            raise NotFoundError(f"{where}: no job {job_id}") from None
        if record.kind not in ref.files:
            raise ConfError(f"{where}: job {job_id[:8]} is a {record.kind!r} job; this parameter takes "
                            f"{' or '.join(repr(k) for k in sorted(ref.files))} jobs")
        if record.status != "succeeded":
            raise JobStateError(f"{where}: job {job_id[:8]} ({record.kind}) is {record.status}, "
                                   "not succeeded: it has no result to read")
        job_result_file(state_dir, job_id, ref.files[record.kind])


def job_result_file(state_dir: Path, job_id: str, name: str) -> Path:
    """``state_dir/jobs/<job_id>/result/<name>``, confined to that result folder.

    Raises:
        ConfError: ``job_id`` is not a job id. PathError: ``name`` (or a link) leads out of the folder.
        NotFoundError: the job has no such result file (not succeeded, deleted, another kind).
    """
    if not JOB_ID.match(job_id):
        raise ConfError(f"{job_id!r} is not a job id (32 hex digits)")
    base = Path(state_dir) / "jobs" / job_id / "result"
    try:
        path = resolve_in_root(base, name)
    except NotFoundError:
        path = None
    if path is None or not path.is_file():
        raise NotFoundError(f"job {job_id[:8]} has no result file {name!r} (not a succeeded job of the "
                            "kind that writes it, or deleted)")
    return path


def first_result_file(state_dir: Path, job_id: str, names: tuple[str, ...]) -> Path:
    """The first of ``names`` that job ``job_id``'s result holds (a reference that takes several kinds).

    Raises:
        ConfError, PathError: as :func:`job_result_file`. NotFoundError: it holds none of them.
    """
    for name in names:
        try:
            return job_result_file(state_dir, job_id, name)
        except NotFoundError:
            continue
    raise NotFoundError(f"job {job_id[:8]} has none of the result files {', '.join(names)}")
